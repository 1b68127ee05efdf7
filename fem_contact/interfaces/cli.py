"""Command line: ``fem-contact run|check|bench``.

Exit status (DESIGN 3): 0 completed; 1 ran but did not complete (results up to the last
converged step kept, ``summary.json`` says why); 2 bad input (one line naming the key or
file, no traceback).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from fem_contact.errors import CaseError, FemContactError

log = logging.getLogger("fem_contact")


def _parser():
    p = argparse.ArgumentParser(prog="fem-contact", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="run a case")
    r.add_argument("case", type=Path)
    r.add_argument("--out", type=Path, default=None,
                   help="output folder (default: results/<case name>)")
    r.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a case value, e.g. bodies.top.radius=2e-3 (repeatable)")
    r.add_argument("--overwrite", action="store_true", help="reuse an existing output folder")
    r.add_argument("--quiet", action="store_true", help="no progress output")
    c = sub.add_parser("check", help="validate a case and print it resolved")
    c.add_argument("case", type=Path)
    c.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    c.add_argument("--json", action="store_true", help="print JSON instead of TOML")
    b = sub.add_parser("bench", help="benchmarks (speed against error)")
    b.add_argument("name", choices=["hertz", "tuff", "nts"], help="which benchmark")
    b.add_argument("--repeat", type=int, default=3)
    b.add_argument("--out", type=Path, default=None, help="also write the table (Markdown)")
    b.add_argument("--quick", action="store_true", help="fewer refinements")
    return p


def _setup_logging(quiet: bool, logfile: Path | None = None):
    root = logging.getLogger("fem_contact")
    root.setLevel(logging.INFO)
    root.handlers.clear()
    h = logging.StreamHandler(sys.stderr)
    h.setLevel(logging.WARNING if quiet else logging.INFO)
    h.setFormatter(logging.Formatter("%(message)s"))
    root.addHandler(h)
    if logfile is not None:
        fh = logging.FileHandler(logfile)
        fh.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        root.addHandler(fh)


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    _setup_logging(getattr(args, "quiet", False))
    try:
        if args.command == "check":
            return _check(args)
        if args.command == "run":
            return _run(args)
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
    return 0


def _check(args) -> int:
    from fem_contact.interfaces.config import case_to_dict, dump_toml, load_case

    case = load_case(args.case, args.set)
    d = case_to_dict(case)
    print(json.dumps(d, indent=2) if args.json else dump_toml(d))
    return 0


def _run(args) -> int:
    from fem_contact.interfaces.config import load_case
    from fem_contact.interfaces.runner import run_case

    case = load_case(args.case, args.set)
    out = args.out or Path("results") / case.case.name

    def progress(step, t, nr):
        if not args.quiet:
            print(f"\rstep {step:4d}  t = {t:.4g}  iterations {nr.iterations:2d}", end="",
                  file=sys.stderr, flush=True)

    summary, code = run_case(case, out, overwrite=args.overwrite, progress=progress)
    if not args.quiet:
        print(file=sys.stderr)
    msg = (f"{case.case.name}: {summary['status']} in {summary.get('steps', 0)} steps, "
           f"{summary.get('newton_iterations', 0)} Newton iterations, "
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


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
