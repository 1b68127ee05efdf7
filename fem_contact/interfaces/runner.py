"""Run a validated case end to end: build, step, write results (DESIGN 3 contracts).

``run_case`` never raises for a run that started: a solver failure or an output fault (a
full disk) ends the run with ``status = "failed"`` and a message in ``summary.json`` (when
it can still be written) and in the returned summary, and every converged step written so
far is kept. Bad input, including an output folder that is not empty or not writable,
raises :class:`fem_contact.errors.CaseError` before anything is meshed or written.

Progress goes to an optional callback (``progress(RunProgress)``); the run's log records
go to ``run.log`` in the output folder. Nothing here prints.
"""

from __future__ import annotations

import errno
import logging
import logging.handlers
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fem_contact.errors import CaseError, FemContactError
from fem_contact.interfaces.output import (
    CASE,
    OutputError,
    ResultWriter,
    VtkGrid,
    check_out_dir,
    merge_grids,
    read_history,
)
from fem_contact.kernels.laws import FLAG_BROKEN, FLAG_CLOSED, FLAG_SLIP, FLAG_YIELD_N
from fem_contact.orchestration.build import build
from fem_contact.orchestration.stepping import Stepper
from fem_contact.orchestration.verification import hertz_check

log = logging.getLogger(__name__)

#: attribute set (``extra``) on the log records that a console need not show (one per step,
#: which a progress line shows, and the run's end, which the CLI prints): run.log keeps them
FILE_ONLY = "fem_contact_file_only"
LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


@dataclass(frozen=True)
class RunProgress:
    """What a ``progress`` callback of :func:`run_case` is given.

    ``event`` is ``"step"`` when a step has converged (``time`` is the pseudo-time reached)
    and ``"attempt"`` when a step is being tried again after a cut-back (``time`` is the
    pseudo-time tried). ``iterations`` are the Newton iterations of that step or attempt;
    ``total_iterations`` and ``cutbacks`` count the whole run so far; ``elapsed`` is the
    wall time since :func:`run_case` started [s].
    """

    event: str
    step: int
    time: float
    end_time: float
    iterations: int
    total_iterations: int
    cutbacks: int
    elapsed: float

    @property
    def fraction(self) -> float:
        """Load level: the pseudo-time as a fraction of ``loading.end_time``, in [0, 1]."""
        return min(max(self.time / self.end_time, 0.0), 1.0) if self.end_time > 0 else 1.0


class _Observer:
    def __init__(self, built, writer: ResultWriter, case, progress=None, t_start=None):
        self.b = built
        self.w = writer
        self.case = case
        self.progress = progress
        self.t_start = time.perf_counter() if t_start is None else t_start
        self.timing = {"output": 0.0}
        self.curve = []  # (specimen strain, stress) per converged step
        self.steps = 0  # converged steps written
        self.total_iterations = 0
        self.cutbacks = 0  # attempts that retried a step (the stepper's own count is in
        # summary.json: it also counts a last attempt that failed)
        self._attempt = None  # (step, attempt) of the Newton rows coming in
        self._newton_rows: list[dict] = []
        self._attempt_iterations = 0

    def _report(self, event, step, t, iterations):
        if self.progress is None:
            return
        self.progress(RunProgress(event, step, float(t), float(self.case.loading.end_time),
                                  int(iterations), self.total_iterations, self.cutbacks,
                                  time.perf_counter() - self.t_start))

    def on_newton(self, step, attempt, t, row):
        if self._attempt != (step, attempt) or row["iteration"] == 0:
            self.flush_newton()  # the earlier attempt's rows
            retry = self._attempt is not None and self._attempt[0] == step
            self._attempt, self._attempt_iterations = (step, attempt), 0
            if retry:  # the same step tried again (no on_step since): a cut-back
                self.cutbacks += 1
                self._report("attempt", step - 1, t, 0)
        if row["iteration"] > 0:
            self.total_iterations += 1
            self._attempt_iterations = row["iteration"]
        rel = row["residual"] / row["ref"] if row["ref"] > 0 else 0.0
        # the rows of an attempt come in a burst after it: written together (one rewrite of
        # newton.csv per attempt), before the step's history row or the next attempt
        self._newton_rows.append({"step": step, "attempt": attempt, "time": t,
                                  "iteration": row["iteration"], "residual": row["residual"],
                                  "rel_residual": rel, "energy": row["energy"],
                                  "alpha": row["alpha"], "state_changes": row["changes"]})

    def flush_newton(self):
        rows, self._newton_rows = self._newton_rows, []
        try:
            self.w.append_newton_rows(rows)
        except OSError as exc:  # a writer that did not wrap it (OutputError is kept as is)
            raise _output_error(exc, self.w.out_dir / "newton.csv") from exc

    def history_row(self, step, t, U, R, nr):
        row = {"step": step, "time": t, "dt": t - getattr(self, "_t_prev", 0.0)}
        self._t_prev = t
        prev = getattr(self, "_flags_prev", {})
        for g, dofs in self.b.groups.items():
            row[f"{g}.ux"] = float(U[dofs[:, 0]].mean())
            row[f"{g}.uy"] = float(U[dofs[:, 1]].mean())
            row[f"{g}.fx"] = float(R[np.unique(dofs[:, 0])].sum())
            row[f"{g}.fy"] = float(R[np.unique(dofs[:, 1])].sum())
        for cname, passes in self.b.contacts.items():
            flags = [p.last.law.flags for p in passes if p.last is not None and p.last.law]
            f = np.concatenate(flags) if flags else np.zeros(0, np.uint8)
            row[f"{cname}.closed"] = int(np.count_nonzero(f & FLAG_CLOSED))
            row[f"{cname}.slip"] = int(np.count_nonzero(f & FLAG_SLIP))
            row[f"{cname}.yield_n"] = int(np.count_nonzero(f & FLAG_YIELD_N))
            row[f"{cname}.broken"] = int(np.count_nonzero(f & FLAG_BROKEN))
            # slave nodes whose state (closed, slip, yield, bonded, broken) differs from
            # the previous converged step
            full = np.concatenate([p._last_flags for p in passes]) if passes else f
            old = prev.get(cname, np.zeros_like(full))
            row[f"{cname}.changed"] = int(np.count_nonzero(full != old))
            prev[cname] = full.copy()
        self._flags_prev = prev
        sp_ = self.case.specimen
        if sp_ is not None:
            if sp_.force not in row or sp_.displacement not in row:
                raise CaseError(f"history has no column {sp_.force!r} / {sp_.displacement!r}",
                                key="specimen")
            row["specimen.stress"] = sp_.sign * row[sp_.force] / sp_.area
            row["specimen.strain"] = sp_.sign * row[sp_.displacement] / sp_.length
            self.curve.append((row["specimen.strain"], row["specimen.stress"]))
        if self.b.scene.stabilisation is not None:
            row["stabilisation.force"] = self.b.scene.stabilisation_force(U)
        row["iterations"] = nr.iterations
        return row

    def on_step(self, step, t, U, R, nr):
        t0 = time.perf_counter()
        row = self.history_row(step, t, U, R, nr)
        self.flush_newton()
        try:
            self.w.append_history(row)
        except OSError as exc:  # a writer that did not wrap it (OutputError is kept as is)
            raise _output_error(exc, self.w.out_dir / "history.csv") from exc
        out = self.case.output
        if out.vtk and (step % out.vtk_every == 0):
            try:
                self.write_vtk(step, t, U)
            except OSError as exc:
                raise _output_error(exc, self.w.out_dir / "vtk") from exc
        self.steps = step
        self._attempt = None  # the next Newton rows are a new step's
        self.timing["output"] += time.perf_counter() - t0
        end = self.case.loading.end_time
        log.info("step %d: t = %.6g (%.1f%% of %.6g), %d Newton iterations, %d cut-backs so "
                 "far", step, t, 100.0 * t / end if end > 0 else 100.0, end, nr.iterations,
                 self.cutbacks, extra={FILE_ONLY: True})
        self._report("step", step, t, nr.iterations)
        return self.stop_reason()

    def stop_reason(self):
        """``specimen.stop_fraction``: stop once the stress is below that fraction of its
        peak, after the peak."""
        sp_ = self.case.specimen
        if sp_ is None or sp_.stop_fraction is None or len(self.curve) < 2:
            return None
        s = np.asarray(self.curve)[:, 1]
        i = int(np.argmax(s))
        if s[i] > 0 and i < len(s) - 1 and s[-1] < sp_.stop_fraction * s[i]:
            return (f"specimen stress {s[-1]:.4g} fell below {sp_.stop_fraction:g} of its "
                    f"peak {s[i]:.4g}")
        return None

    def write_vtk(self, step, t, U):
        sc = self.b.scene
        grids = []
        for i, body in enumerate(sc.bodies):
            u = U[sc.body_dofs(sc.body_names[i])]
            st = body.nodal_stress(u)
            ctype, conn = body.vtk_cells()
            grids.append(VtkGrid(
                body.X, [(ctype, conn)],
                {"displacement": u.reshape(-1, 2),
                 "stress": np.stack([st["sigma_xx"], st["sigma_yy"], st["sigma_xy"],
                                     st["sigma_zz"]], axis=1),
                 "von_mises": st["von_mises"]}))
        if grids:
            self.w.write_vtk("bodies", step, t, merge_grids(grids))
        parts = []
        for passes in self.b.contacts.values():
            for p in passes:
                pdict = p.point_data(U)
                if pdict is not None:
                    d = {k: pdict[k] for k in ("gap", "sigma_n", "tau", "force", "flags")}
                    d.update(pdict["state"])  # the law's history (plastic strains, bonds)
                    parts.append((pdict["x"], d))
        # every field on every point: a contact whose law lacks a history field gets NaN
        names = sorted({k for _, d in parts for k in d} | {"gap", "sigma_n", "tau", "flags"})
        if parts:
            P = np.concatenate([x for x, _ in parts])
            pdata = {}
            for k in names:
                cols = []
                for x, d in parts:
                    if k in d:
                        cols.append(np.asarray(d[k], dtype=float))
                    else:
                        cols.append(np.full((len(x), 2) if k == "force" else len(x), np.nan))
                pdata[k] = np.concatenate(cols)
        else:
            P = np.zeros((0, 2))
            pdata = {k: np.zeros(0) for k in names}
            pdata["force"] = np.zeros((0, 2))
        self.w.write_vtk("contacts", step, t,
                         VtkGrid(P, [("vertex", np.arange(len(P)).reshape(-1, 1))], pdata))


def _output_error(exc: OSError, path) -> OutputError:
    if exc.errno in (errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC), errno.EFBIG):
        return OutputError(f"disk full: cannot write {path} ({exc.strerror or exc})", path=path)
    return OutputError(f"cannot write {path}: {exc.strerror or exc}", path=path)


class _RunLog(logging.FileHandler):
    """``run.log``: every record of the run, appended and flushed one at a time. A write
    that fails (a full disk) silences the handler instead of printing a traceback."""

    def __init__(self, path: Path):
        super().__init__(path, mode="a", encoding="utf-8")
        self.setFormatter(logging.Formatter(LOG_FORMAT))
        self.broken = False

    def emit(self, record):
        if not self.broken:
            super().emit(record)

    def handleError(self, record):  # noqa: N802 (logging's name)
        self.broken = True


class _LogCapture:
    """Attach ``run.log`` to the 'fem_contact' logger for one run: records made before the
    output folder exists (meshing) are held in memory and written first."""

    def __init__(self, enabled: bool):
        self.logger = logging.getLogger("fem_contact")
        self.memory = None
        self.file = None
        if enabled:
            self.memory = logging.handlers.MemoryHandler(
                capacity=100_000, flushLevel=logging.CRITICAL + 1, flushOnClose=False)
            self.logger.addHandler(self.memory)

    def open(self, path: Path) -> None:
        if self.memory is None:
            return
        try:
            self.file = _RunLog(path)
        except OSError as exc:
            log.warning("cannot write %s: %s", path, exc.strerror or exc)
            self.close()
            return
        self.memory.setTarget(self.file)
        self.memory.flush()
        self.logger.removeHandler(self.memory)
        self.memory.close()
        self.memory = None
        self.logger.addHandler(self.file)

    def close(self) -> None:
        for h in (self.memory, self.file):
            if h is not None:
                self.logger.removeHandler(h)
                h.close()
        self.memory = self.file = None


def run_case(case, out_dir, *, overwrite=False, progress=None,
             log_file=True) -> tuple[dict, int]:
    """Run ``case`` into ``out_dir``; returns (summary, exit status 0 or 1).

    ``progress``: called with a :class:`RunProgress` after every converged step and when a
    step is tried again after a cut-back. ``log_file``: write the records of the
    'fem_contact' logger (at the level it is set to; the CLI sets INFO) to ``run.log`` in
    the output folder. The folder is checked (:func:`check_out_dir`, CaseError with
    ``key="--out"``) before anything else is done; it also receives ``case.toml`` (the
    resolved case) and a ``summary.json`` with ``status = "running"`` until the run ends.
    A case that cannot run (:func:`~fem_contact.interfaces.config.check_runnable`: a body
    that nothing holds) raises CaseError first.
    """
    from fem_contact.interfaces.config import check_runnable

    t_start = time.perf_counter()
    check_runnable(case)  # CaseError (exit 2): a body that nothing holds
    check_out_dir(out_dir, overwrite=overwrite)  # CaseError (exit 2) before meshing
    capture = _LogCapture(log_file)
    try:
        return _run(case, out_dir, overwrite, progress, capture, t_start)
    finally:
        capture.close()


def _run(case, out_dir, overwrite, progress, capture, t_start):
    from fem_contact.interfaces.config import case_to_dict, dump_toml

    built = build(case)  # CaseError (exit 2) before any output is made
    t_build = time.perf_counter() - t_start
    sc = built.scene
    writer = ResultWriter(out_dir, overwrite=overwrite)
    capture.open(writer.log_path)
    obs = _Observer(built, writer, case, progress, t_start)
    summary = {"case": case.case.name, "status": "running", "message": "running",
               "dofs": int(sc.n_dofs),
               "bodies": {n: {"nodes": int(b.n_nodes), "elements": int(b.n_elements)}
                          for n, b in zip(sc.body_names, sc.bodies, strict=True)},
               "contact_slave_nodes": {i.name: int(len(i.slaves)) for i in sc.interfaces}}
    code = 1
    try:
        source = f" from {case.path}" if case.path is not None else ""
        writer.write_text(CASE, f"# the resolved case (every default filled in){source}\n"
                          f"# relative paths are relative to the case file's folder\n\n"
                          + dump_toml(case_to_dict(case)))
        writer.write_summary(summary)
        summary.update(status="failed", message="")
        stepper = Stepper(sc, built.prescribed, built.newton, built.steps, obs, built.loads)
        res = stepper.run()
        summary.update(status=res.status, message=res.message, steps=res.steps,
                       newton_iterations=res.iterations, cutbacks=res.cutbacks,
                       end_time=res.time, jump_refinements=res.refinements,
                       freeze_retries=res.freeze_retries,
                       warnings=res.warnings, path_following_from_step=res.path_from_step,
                       iterations_per_step={
                           "mean": float(np.mean(res.step_iterations)) if res.steps else None,
                           "max": int(np.max(res.step_iterations)) if res.steps else None})
        code = 0 if res.status == "completed" else 1
        if obs.curve:
            summary["specimen"] = specimen_summary(obs.curve)
        if res.steps and case.verification.hertz is not None:
            try:
                summary["hertz"] = _hertz(case, built, res.U)
            except ValueError as exc:
                summary["hertz"] = {"error": str(exc)}
    except FemContactError as exc:
        msg = str(exc)
        if isinstance(exc, OutputError):
            msg += f"; the {obs.steps} step(s) written before are kept"
        summary.update(status="failed", message=msg, steps=obs.steps,
                       newton_iterations=obs.total_iterations, cutbacks=obs.cutbacks)
        code = 1
        log.error("%s", msg, extra={FILE_ONLY: True})
    finally:
        summary["wall_time"] = time.perf_counter() - t_start
        summary["time_build"] = t_build
        summary["time_output"] = obs.timing["output"]
        try:
            obs.flush_newton()  # the last attempt's rows (a run that failed)
        except FemContactError as exc:
            log.error("%s", exc, extra={FILE_ONLY: True})
        writer.close()
        try:
            _curve(case, writer)
        except Exception as exc:  # a plot must never lose results
            log.warning("plot failed: %s", exc)
        try:
            writer.write_summary(summary)
        except OutputError as exc:  # e.g. the disk is full: say so, keep what is on disk
            log.error("summary.json not updated: %s", exc, extra={FILE_ONLY: True})
            if summary["status"] != "failed":
                summary.update(status="failed", message=str(exc))
                code = 1
            elif str(exc) not in summary["message"]:
                summary["message"] += f"; summary.json not updated ({exc})"
    log.info("%s: %s: %s", case.case.name, summary["status"], summary["message"],
             extra={FILE_ONLY: True})
    return summary, code


def specimen_summary(curve):
    """Peak stress, strain at peak, the strain reached after the peak and the final stress."""
    e, s = np.asarray(curve).T
    i = int(np.argmax(s))
    return {"peak_stress": float(s[i]), "strain_at_peak": float(e[i]),
            "final_strain": float(e[-1]), "final_stress": float(s[-1]),
            "post_peak_strain": float(e[-1] - e[i]),
            "final_over_peak": float(s[-1] / s[i]) if s[i] != 0 else None,
            "min_stress": float(s.min())}


def _hertz(case, built, U):
    name = case.verification.hertz.contact
    c = case.contacts[name]
    s, m = c.slave_ref, c.master_ref
    sc = built.scene
    passes = built.contacts[name]
    pd = [p.point_data(U) for p in passes]

    def radius(ref):
        b = case.bodies[ref.name] if ref.kind == "body" else None
        return b.radius if b is not None and b.type == "disk" else math.inf

    E1, nu1 = built.materials[s.name]
    E2, nu2 = built.materials[m.name] if m.kind == "body" else (math.inf, 0.0)
    r1, r2 = radius(s), radius(m)
    if math.isinf(r1):
        r1, r2 = r2, r1
    return hertz_check(pd, sc.bodies[0].thickness if hasattr(sc.bodies[0], "thickness")
                       else case.model.thickness, r1, r2, E1, nu1, E2, nu2)


def _curve(case, writer):
    if (writer.out_dir / "newton.csv").exists():
        writer.plot_newton()
    hist = writer.out_dir / "history.csv"
    if not hist.exists():
        return
    h = read_history(hist)
    cv = case.output.curve
    if cv is None:
        return
    if cv.x not in h or cv.y not in h:
        log.warning("output.curve: columns %s/%s not in history.csv", cv.x, cv.y)
        return
    writer.plot_curve(np.asarray(h[cv.x]) * cv.x_scale, np.asarray(h[cv.y]) * cv.y_scale,
                      xlabel=cv.xlabel or cv.x, ylabel=cv.ylabel or cv.y, title=case.case.name,
                      marker_peak=True)
