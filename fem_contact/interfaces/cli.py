"""Command line: ``fem-contact run|check|show|plot|bench|sweep|calibrate``.

Exit status (DESIGN 3): 0 completed; 1 ran but did not complete (results up to the last
converged step kept, ``summary.json`` says why); 2 bad input (one line naming the key or
file, no traceback).

This is the only module that prints. ``run`` shows one updating progress line (rich) on
stderr when stderr is a terminal and ``--quiet`` is not given; the run's log records go to
``run.log`` in the output folder (:func:`fem_contact.interfaces.runner.run_case`).
``run --resume`` continues an interrupted run from the checkpoint in its output folder
(exit 2 when there is none or the case differs; a run that has ended is not rerun: exit
0 if it completed, 1 if it failed). Ctrl-C ends a run with exit status 130.
``sweep`` and ``calibrate`` (:mod:`fem_contact.interfaces.study`, docs/studies.md) exit 0
when every variant completed (the fit converged), 1 otherwise, 2 on bad input, 130 when
interrupted (a sweep then says how to ``--resume``).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import shlex
import sys
from pathlib import Path

from fem_contact.errors import CaseError, FemContactError, caused_by_interrupt

log = logging.getLogger("fem_contact")


def _step_arg(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None


def _scale_arg(text: str) -> float | str:
    if text == "auto":
        return text
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"a number or 'auto', got {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"a finite number or 'auto', got {text!r}")
    return v


class _Parser(argparse.ArgumentParser):
    """Usage errors on one line, like every other bad input (exit 2, DESIGN 3)."""

    def error(self, message):
        self.exit(2, f"fem-contact: error: {message} (see {self.prog} --help)\n")


def _region_arg(text: str) -> tuple[float, float, float, float]:
    try:
        v = tuple(float(x) for x in text.split(","))
    except ValueError:
        v = ()
    if len(v) != 4 or not all(math.isfinite(x) for x in v):
        raise argparse.ArgumentTypeError(f"four numbers XMIN,XMAX,YMIN,YMAX, got {text!r}")
    return v


def _parser():
    p = _Parser(prog="fem-contact", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="run a case")
    r.add_argument("case", type=Path)
    r.add_argument("--out", type=Path, default=None,
                   help="output folder (default: results/<case name>)")
    r.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a case value, e.g. bodies.top.radius=2e-3 (repeatable)")
    again = r.add_mutually_exclusive_group()
    again.add_argument("--overwrite", action="store_true",
                       help="reuse an existing output folder (start again)")
    again.add_argument("--resume", action="store_true",
                       help="continue the interrupted run in the output folder from its "
                            "checkpoint (the same case and --set options)")
    r.add_argument("--quiet", action="store_true",
                   help="no progress line and no information messages (warnings only)")
    c = sub.add_parser("check", help="validate a case and print it resolved")
    c.add_argument("case", type=Path)
    c.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    c.add_argument("--json", action="store_true", help="print JSON instead of TOML")
    s = sub.add_parser("show", help="render a step of a result folder (PNG or a window)")
    s.add_argument("result_dir", type=Path, metavar="RESULT_DIR")
    s.add_argument("--step", type=_step_arg, default=None, metavar="N",
                   help="step to show (default: the last written; -1 the last, -2 ...)")
    s.add_argument("--field", default="von_mises", metavar="NAME",
                   help="colour field (default von_mises; displacement, displacement_x, "
                        "stress_xx, ...; --list shows them)")
    s.add_argument("--scale", type=_scale_arg, default=1.0, metavar="S",
                   help="deformation scale, a number or 'auto' (default 1: the true shape)")
    s.add_argument("--out", type=Path, default=None, metavar="FILE.png",
                   help="write a PNG (default without a display: "
                        "RESULT_DIR/show_<field>_step<N>.png)")
    s.add_argument("--region", type=_region_arg, default=None, metavar="XMIN,XMAX,YMIN,YMAX",
                   help="view window [m]; write --region=-1e-3,1e-3,-5e-4,5e-4 when it "
                        "starts with a minus")
    s.add_argument("--backend", choices=["auto", "matplotlib", "pyvista"], default="auto",
                   help="auto: matplotlib for a PNG, pyvista for a window")
    s.add_argument("--size", type=int, nargs=2, default=(900, 700), metavar=("W", "H"),
                   help="picture size in pixels (default 900 700)")
    s.add_argument("--edges", action="store_true", help="draw the mesh edges")
    s.add_argument("--no-forces", dest="forces", action="store_false",
                   help="do not draw the contact forces")
    s.add_argument("--list", action="store_true", help="list the steps and fields, draw nothing")
    pl = sub.add_parser("plot", help="plot the main curve and the Newton history of a result")
    pl.add_argument("result_dir", type=Path, metavar="RESULT_DIR")
    pl.add_argument("--out", type=Path, default=None, metavar="FILE.png",
                    help="default RESULT_DIR/plot.png")
    pl.add_argument("--x", default=None, metavar="COLUMN", help="history.csv column for x")
    pl.add_argument("--y", default=None, metavar="COLUMN", help="history.csv column for y")
    b = sub.add_parser("bench", help="benchmarks (speed against error)")
    b.add_argument("name", choices=["hertz", "tuff", "nts", "hard", "predictor", "solvers",
                                    "scaling", "specimen", "models", "stall", "residual",
                                    "two_level", "updates", "triangular", "contact_mesh",
                                    "snapshot"],
                   help="which benchmark (scaling, specimen, models, stall, residual, "
                        "two_level: disk assemblies; stall: solver.ls_stall on the macro "
                        "lattice; residual: one residual and tangent of the macro specimen; "
                        "two_level: its linear solver on the condensed specimen; updates: "
                        "low-rank updates of kept factors on the rigid specimen's tangent; "
                        "triangular: SuperLU's solve against the compiled block solve with "
                        "its factors; contact_mesh: the macro case's h_contact against the "
                        "finest; snapshot: one VTK snapshot of the macro specimen)")
    b.add_argument("--models", default=None, metavar="M1,M2",
                   help="scaling/specimen/snapshot: body models (default rigid,condensed); "
                        "contact_mesh: one (default rigid)")
    b.add_argument("--case", default=None, metavar="NAME",
                   help="contact_mesh: the shipped case (default tuff_macro_compression); "
                        "specimen: one of the macro cases (default both)")
    b.add_argument("--repeat", type=int, default=3)
    b.add_argument("--out", type=Path, default=None, help="also write the table (Markdown)")
    b.add_argument("--quick", action="store_true",
                   help="fewer refinements (specimen: a 6 x 12 specimen)")
    _study_parsers(sub)
    return p


def _workers_arg(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if n < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {n}")
    return n


def _execution_args(p) -> None:
    """Where the runs of a study go (``sweep``, ``calibrate``)."""
    ex = p.add_mutually_exclusive_group()
    ex.add_argument("--workers", type=_workers_arg, default=None, metavar="N",
                    help="a local Dask cluster of N single-threaded worker processes, started "
                         "and stopped by the command (default: as many as cores); 0: "
                         "in-process, no Dask")
    ex.add_argument("--serial", action="store_true", help="in-process, no Dask (--workers 0)")
    ex.add_argument("--scheduler", default=None, metavar="ADDRESS",
                    help="run on an existing Dask cluster (e.g. tcp://host:8786); its workers "
                         "need fem_contact and must see the case and the output folder")


def _study_parsers(sub) -> None:
    sw = sub.add_parser("sweep", help="run a grid or a sample of variants of a case")
    sw.add_argument("case", type=Path)
    sw.add_argument("--vary", action="append", default=[], metavar="KEY=V1,V2,...",
                    help="values of a case key (TOML, as --set); several --vary: every "
                         "combination (repeatable)")
    sw.add_argument("--sample", action="append", default=[], metavar="KEY=LO:HI",
                    help="a range of a case key for a Latin hypercube of --n points "
                         "(repeatable)")
    sw.add_argument("--n", type=int, default=None, metavar="N", help="--sample: points")
    sw.add_argument("--seed", type=int, default=0, metavar="S",
                    help="--sample: seed of the design (default 0)")
    sw.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a case value for every variant (repeatable)")
    sw.add_argument("--out", type=Path, default=None,
                    help="output folder (default: results/<case file name>_sweep); each "
                         "variant runs into OUT/runs/<id>/")
    _execution_args(sw)
    again = sw.add_mutually_exclusive_group()
    again.add_argument("--overwrite", action="store_true",
                       help="reuse an existing output folder (run every variant again)")
    again.add_argument("--resume", action="store_true",
                       help="continue the sweep in the output folder: skip the variants "
                            "that have finished (the same case and options)")
    sw.add_argument("--quiet", action="store_true", help="warnings only")
    ca = sub.add_parser("calibrate",
                        help="fit case values to a target stress-strain curve")
    ca.add_argument("case", type=Path)
    ca.add_argument("--target", type=Path, required=True, metavar="CURVE.csv",
                    help="two columns: specimen strain, stress [Pa] (see --target-scale)")
    ca.add_argument("--free", action="append", default=[], required=True, metavar="KEY=LO:HI",
                    help="a case value to fit, within bounds; it starts from the case's "
                         "value (repeatable)")
    ca.add_argument("--weights", default=None, metavar="peak=W,post=W",
                    help="weight of the peak point and of the points after the peak "
                         "(default 1 and 1)")
    ca.add_argument("--points", type=int, default=100, metavar="N",
                    help="points of the strain grid the curves are compared on (default 100)")
    ca.add_argument("--target-scale", type=float, default=1.0, metavar="F",
                    help="factor to Pa of the target's stress column (1e6 for MPa)")
    ca.add_argument("--max-nfev", type=int, default=50, metavar="N",
                    help="function evaluations allowed (the Jacobian's runs aside; default 50)")
    ca.add_argument("--diff-step", type=float, default=1e-3, metavar="H",
                    help="finite-difference step of the Jacobian in the parameters scaled "
                         "to [0, 1] by their bounds (default 1e-3)")
    ca.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a case value for every run (repeatable)")
    ca.add_argument("--out", type=Path, default=None,
                    help="output folder (default: results/<case file name>_calibration)")
    _execution_args(ca)
    ca.add_argument("--overwrite", action="store_true", help="reuse an existing output folder")
    ca.add_argument("--quiet", action="store_true", help="warnings only")


class _NotFileOnly(logging.Filter):
    """Leave out the records meant for run.log only (one per step, the run's end): those
    with the attribute ``runner.FILE_ONLY`` (not imported here: it would load numpy)."""

    def filter(self, record):
        return not getattr(record, "fem_contact_file_only", False)


class _ConsoleHandler(logging.Handler):
    """Log records printed through rich's console, above the progress line."""

    def __init__(self, console):
        super().__init__()
        self.console = console

    def emit(self, record):
        try:
            self.console.print(self.format(record), markup=False, highlight=False,
                               soft_wrap=True)
        except Exception:  # pragma: no cover (as logging.StreamHandler does)
            self.handleError(record)


def _setup_logging(quiet: bool, console=None):
    """The 'fem_contact' logger at INFO; its console handler on stderr (through ``console``,
    a rich Console, while a progress line is shown), warnings only with ``--quiet``."""
    root = logging.getLogger("fem_contact")
    root.setLevel(logging.INFO)
    root.handlers.clear()
    h = _ConsoleHandler(console) if console is not None else logging.StreamHandler(sys.stderr)
    h.setLevel(logging.WARNING if quiet else logging.INFO)
    h.setFormatter(logging.Formatter("%(message)s"))
    h.addFilter(_NotFileOnly())
    root.addHandler(h)


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    _setup_logging(getattr(args, "quiet", False))
    try:
        if args.command == "check":
            return _check(args)
        if args.command == "run":
            return _run(args)
        if args.command == "show":
            return _show(args)
        if args.command == "plot":
            return _plot(args)
        if args.command == "sweep":
            return _sweep(args)
        if args.command == "calibrate":
            return _calibrate(args)
        if args.command == "bench":
            from fem_contact.interfaces.bench import main as bench_main

            return bench_main(args)
    except CaseError as exc:
        print(f"fem-contact: error: {exc}", file=sys.stderr)
        return 2
    except FemContactError as exc:
        print(f"fem-contact: failed: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("fem-contact: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. `fem-contact check CASE | head`
        sys.stderr.close()
        return 0
    except Exception as exc:  # Ctrl-C inside compiled code, handed on wrapped (errors.py)
        if not caused_by_interrupt(exc):
            raise
        print("fem-contact: interrupted", file=sys.stderr)
        return 130
    return 0


def _check(args) -> int:
    from fem_contact.interfaces.config import case_to_dict, check_runnable, dump_toml, load_case

    case = load_case(args.case, args.set)
    check_runnable(case)
    d = case_to_dict(case)
    print(json.dumps(d, indent=2) if args.json else dump_toml(d))
    return 0


def _clock(seconds: float) -> str:
    s = int(round(max(seconds, 0.0)))
    h, rest = divmod(s, 3600)
    return f"{h}:{rest // 60:02d}:{rest % 60:02d}" if h else f"{rest // 60}:{rest % 60:02d}"


class _ProgressLine:
    """One updating line on stderr (rich's Live display): step, load level (pseudo-time),
    Newton iterations, retried attempts (RunProgress.retries), elapsed and estimated
    remaining time; shortened to fit the terminal. The estimate is the pseudo-time rate
    over the last minute of steps."""

    WINDOW = 60.0  # [s] of wall time the rate is measured over

    def __init__(self, name: str):
        import time

        from rich.console import Console
        from rich.live import Live

        self._clock = time.perf_counter
        self.name = name
        self.console = Console(stderr=True)
        self.live = Live(self, console=self.console, refresh_per_second=4, transient=False)
        self.p = None
        self.t0 = self._clock()
        self.samples: list[tuple[float, float]] = []  # (wall, pseudo-time) per step

    def __enter__(self):
        self.live.start()
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is not None:  # bad input (or Ctrl-C): leave no half line behind the
            self.live.transient = True  # one-line message that follows
        self.live.stop()

    def __call__(self, p) -> None:
        now = self._clock()
        self.p = p
        if p.event == "step":
            self.samples.append((now, p.time))
            while len(self.samples) > 2 and now - self.samples[1][0] > self.WINDOW:
                self.samples.pop(0)
        self.live.refresh()

    def _remaining(self) -> str:
        p = self.p
        if p is None or len(self.samples) < 2 or p.time >= p.end_time:
            return "?" if p is None or p.time < p.end_time else "0:00"
        (w0, t0), (w1, t1) = self.samples[0], self.samples[-1]
        if t1 <= t0 or w1 <= w0:
            return "?"
        return _clock((p.end_time - p.time) * (w1 - w0) / (t1 - t0))

    def text(self, width: int) -> str:
        elapsed = _clock(self._clock() - self.t0)
        p = self.p
        if p is None:
            return f"{self.name}: meshing ({elapsed})"
        step = p.step + 1 if p.event == "attempt" else p.step
        what = "retrying step" if p.event == "attempt" else "step"
        pct = 100.0 * p.fraction
        eta = self._remaining()
        full = (f"{what} {step}  t {p.time:.4g}/{p.end_time:.4g} ({pct:3.0f}%)  Newton "
                f"{p.iterations} ({p.total_iterations} in all)  retries {p.retries}  "
                f"{elapsed} elapsed, ~{eta} left")
        if len(full) + 2 <= width:
            return full
        return (f"{'retry ' if p.event == 'attempt' else ''}step {step} {pct:.0f}% it "
                f"{p.iterations}/{p.total_iterations} retry {p.retries} {elapsed} ~{eta}")[:width]

    def __rich__(self):
        from rich.text import Text

        return Text(self.text(self.console.width), no_wrap=True, overflow="ellipsis")


def _run(args) -> int:
    from fem_contact.interfaces.config import load_case
    from fem_contact.interfaces.runner import resume_point, run_case

    case = load_case(args.case, args.set)
    out = args.out or Path("results") / case.case.name
    if args.resume:
        point = resume_point(case, out)  # CaseError (exit 2): nothing to resume
        if point.summary_written:
            summ = point.summary or {}
            print(f"{case.case.name}: the run in {out} has already ended ({point.status}, "
                  f"{summ.get('steps', point.step)} steps): nothing to resume")
            if point.status != "completed":
                print(f"fem-contact: did not complete: {summ.get('message', '')}",
                      file=sys.stderr)
            return 0 if point.status == "completed" else 1
    line = None
    if not args.quiet and sys.stderr.isatty():
        line = _ProgressLine(case.case.name)
        _setup_logging(args.quiet, line.console)
    kw = {"overwrite": args.overwrite, "resume": args.resume}
    try:
        if line is None:
            summary, code = run_case(case, out, **kw)
        else:
            with line:
                summary, code = run_case(case, out, progress=line, **kw)
    except KeyboardInterrupt:
        sets = "".join(f" --set {shlex.quote(x)}" for x in args.set)
        print(f"fem-contact: interrupted; the converged steps are kept in {out}; continue "
              f"with: fem-contact run {shlex.quote(str(args.case))} --out "
              f"{shlex.quote(str(out))}{sets} --resume", file=sys.stderr)
        return 130
    finally:
        if line is not None:
            _setup_logging(args.quiet)
    resumed = summary.get("resumed_from_step")
    msg = (f"{case.case.name}: {summary['status']} in {summary.get('steps', 0)} steps"
           + (f" (resumed from step {resumed})" if resumed is not None else "")
           + f", {summary.get('newton_iterations', 0)} Newton iterations, "
           f"{summary['wall_time']:.2f} s -> {out}")
    print(msg)
    if "hertz" in summary and "a_rel_error" in summary["hertz"]:
        hz = summary["hertz"]
        print(f"  Hertz: a = {hz['a_computed']:.5g} m (analytic {hz['a_analytic']:.5g}, "
              f"error {100 * hz['a_rel_error']:+.3f}%), p0 = {hz['p0_computed']:.5g} Pa "
              f"(analytic {hz['p0_analytic']:.5g}, error {100 * hz['p0_rel_error']:+.3f}%)")
    if code != 0:
        print(f"fem-contact: did not complete: {summary['message']}", file=sys.stderr)
    return code


def _show(args) -> int:
    from fem_contact.interfaces.show import ResultFolder, available_fields, show_results

    if args.list:
        folder = ResultFolder(args.result_dir)
        steps = folder.series("bodies")
        frame = folder.frame(args.step)
        print(f"steps: {', '.join(f'{s} (t = {t:.6g})' for s, t, _ in steps)}")
        print(f"fields: {', '.join(available_fields(frame.point_data))}")
        if frame.contact_data:
            print(f"contact fields: {', '.join(sorted(frame.contact_data))}")
        return 0
    path = show_results(args.result_dir, step=args.step, field_name=args.field,
                        scale=args.scale, out=args.out, region=args.region,
                        backend=args.backend, size=tuple(args.size), edges=args.edges,
                        forces=args.forces)
    if path is not None:
        print(f"wrote {path}")
    return 0


def _plot(args) -> int:
    from fem_contact.interfaces.show import plot_results

    path = plot_results(args.result_dir, out=args.out, x=args.x, y=args.y)
    print(f"wrote {path}")
    return 0


def _workers(args) -> int | None:
    return 0 if args.serial else args.workers


def _sweep(args) -> int:
    from fem_contact.interfaces.study import sweep

    out = args.out or Path("results") / f"{args.case.stem}_sweep"
    try:
        res = sweep(args.case, out, vary=args.vary, sample=args.sample, n=args.n,
                    seed=args.seed, sets=args.set, workers=_workers(args),
                    scheduler=args.scheduler, resume=args.resume, overwrite=args.overwrite)
    except KeyboardInterrupt:
        opts = "".join(f" --vary {shlex.quote(x)}" for x in args.vary)
        opts += "".join(f" --sample {shlex.quote(x)}" for x in args.sample)
        if args.sample:
            opts += f" --n {args.n} --seed {args.seed}"
        opts += "".join(f" --set {shlex.quote(x)}" for x in args.set)
        print(f"fem-contact: interrupted; the finished variants are in {out / 'sweep.csv'}; "
              f"continue with: fem-contact sweep {shlex.quote(str(args.case))}{opts} --out "
              f"{shlex.quote(str(out))} --resume", file=sys.stderr)
        return 130
    total = len(res.variants)
    skipped = f" ({len(res.skipped)} had finished before)" if res.skipped else ""
    print(f"sweep of {args.case}: {total} variants, {res.completed} completed, "
          f"{len(res.failed)} failed{skipped}, {res.wall_time:.1f} s on {res.executor} -> "
          f"{res.table}")
    if res.plot is not None:
        print(f"wrote {res.plot}")
    for r in res.failed:
        vals = ", ".join(f"{k}={r.get(k)}" for k in res.keys)
        print(f"fem-contact: variant {r['id']} ({vals}) {r['status']}: {r['message']}",
              file=sys.stderr)
    return 0 if res.completed == total else 1


def _calibrate(args) -> int:
    from fem_contact.interfaces.study import calibrate

    out = args.out or Path("results") / f"{args.case.stem}_calibration"
    res = calibrate(args.case, out, target=args.target, free=args.free, weights=args.weights,
                    sets=args.set, points=args.points, diff_step=args.diff_step,
                    max_nfev=args.max_nfev, stress_scale=args.target_scale,
                    workers=_workers(args), scheduler=args.scheduler,
                    overwrite=args.overwrite)
    print(f"calibration of {args.case}: {res.message} (status {res.status})")
    for k in res.keys:
        lo, hi = res.bounds[k]
        print(f"  {k}: {res.start[k]:.6g} -> {res.values[k]:.6g}  (bounds {lo:g}:{hi:g})")
    print(f"  misfit: cost {res.cost:.6g} (start {res.start_cost:.6g}), rms {res.rms:.4g}")
    print(f"  runs: {res.runs} ({res.failed_runs} did not complete), nfev {res.nfev}, njev "
          f"{res.njev}, {res.wall_time:.1f} s on {res.executor}")
    print(f"wrote {res.json_path}" + (f", {res.plot}" if res.plot is not None else ""))
    if not res.success:
        print(f"fem-contact: calibration did not converge: {res.message}", file=sys.stderr)
    return 0 if res.success else 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
