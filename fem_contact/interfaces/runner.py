"""Run a validated case end to end: build, step, write results (DESIGN 3 contracts).

``run_case`` never raises for a run that started: a solver failure or an output fault (a
full disk) ends the run with ``status = "failed"`` and a message in ``summary.json`` (when
it can still be written) and in the returned summary, and every converged step written so
far is kept. Bad input, including an output folder that is not empty or not writable,
raises :class:`fem_contact.errors.CaseError` before anything is meshed or written.

Progress goes to an optional callback (``progress(RunProgress)``); the run's log records
go to ``run.log`` in the output folder. Nothing here prints.

Checkpoint and restart: after every converged step (but the last) the run replaces
``checkpoint.npz`` in the output folder with everything the continuation depends on (the
stepper's state, the contacts' history, this module's observer state, the VTK series so
far); when the run ends, with the final summary instead. ``run_case(..., resume=True)``
continues an interrupted run from it and ends with the files an uninterrupted run writes
(:func:`resume_point` says whether and where a folder can be resumed).
"""

from __future__ import annotations

import errno
import functools
import hashlib
import json
import logging
import logging.handlers
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fem_contact.errors import CaseError, FemContactError, caused_by_interrupt
from fem_contact.interfaces.output import (
    CASE,
    CHECKPOINT,
    SUMMARY,
    OutputError,
    ResultWriter,
    VtkGrid,
    check_out_dir,
    merge_grids,
    read_checkpoint,
    read_history,
)
from fem_contact.kernels.laws import FLAG_BROKEN, FLAG_CLOSED, FLAG_SLIP, FLAG_YIELD_N
from fem_contact.kernels.newton import blas_on_one_thread
from fem_contact.orchestration.build import build
from fem_contact.orchestration.stepping import Stepper
from fem_contact.orchestration.verification import hertz_check

log = logging.getLogger(__name__)

#: attribute set (``extra``) on the log records that a console need not show (one per step,
#: which a progress line shows, and the run's end, which the CLI prints): run.log keeps them
FILE_ONLY = "fem_contact_file_only"
LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"
#: summary.json keys that change from run to run (and between a run and its resumption)
TIMING_KEYS = ("wall_time", "time_build", "time_output", "time_split", "peak_memory_mib",
               "evaluations")
RESUME_KEYS = ("resumed_from_step",)
CHECKPOINT_FORMAT = "fem_contact checkpoint"
CHECKPOINT_VERSION = 1


@dataclass(frozen=True)
class RunProgress:
    """What a ``progress`` callback of :func:`run_case` is given.

    ``event`` is ``"step"`` when a step has converged (``time`` is the pseudo-time reached)
    and ``"attempt"`` when a step is being tried again (``time`` is the pseudo-time
    tried). ``iterations`` are the Newton iterations of that step or attempt;
    ``total_iterations`` and ``retries`` count the whole run so far (``retries``: the
    attempts that took a step again, after one that failed, smaller or with bond breakage
    frozen, or after one that converged and was refined; ``summary.json`` counts these
    apart: ``cutbacks``, ``freeze_retries``, ``jump_refinements``); ``elapsed`` is the
    wall time since :func:`run_case` started [s].
    """

    event: str
    step: int
    time: float
    end_time: float
    iterations: int
    total_iterations: int
    retries: int
    elapsed: float

    @property
    def fraction(self) -> float:
        """Load level: the pseudo-time as a fraction of ``loading.end_time``, in [0, 1]."""
        return min(max(self.time / self.end_time, 0.0), 1.0) if self.end_time > 0 else 1.0


class _Observer:
    def __init__(self, built, writer: ResultWriter, case, progress=None, t_start=None,
                 checkpoint: dict | None = None):
        self.b = built
        self.w = writer
        self.case = case
        self.progress = progress
        self.t_start = time.perf_counter() if t_start is None else t_start
        self.timing = {"output": 0.0, "checkpoint": 0.0}
        self.checkpoints = 0  # written in this session
        # checkpoints are written at most every output.checkpoint_interval seconds; the
        # state of a boundary in between is kept (_pending) and written on Ctrl-C
        self.checkpoint_interval = float(case.output.checkpoint_interval)
        self._pending = None
        self._last_written = None  # perf_counter() of the last checkpoint written
        # identity of the run for its checkpoints ({"case_sha256", "model_sha256"}), or
        # None: no checkpoints
        self.identity = checkpoint
        self.curve = []  # (specimen strain, stress) per converged step
        self.steps = 0  # converged steps written
        self.total_iterations = 0
        self.retries = 0  # attempts that took a step again (RunProgress.retries)
        self._t_prev = 0.0  # time of the previous converged step (history column dt)
        self._flags_prev: dict[str, np.ndarray] = {}  # its contact flags (.changed)
        self._attempt = None  # (step, attempt) of the Newton rows coming in
        self._newton_rows: list[dict] = []
        self._attempt_iterations = 0

    # ---- checkpoints
    def state_dict(self) -> dict:
        """What the next history rows, the specimen summary, the stop criterion and the
        progress counters depend on (at a step boundary: no Newton rows pending)."""
        return {"curve": np.asarray(self.curve, dtype=float).reshape(-1, 2),
                "t_prev": float(self._t_prev),
                "flags_prev": {k: v.copy() for k, v in self._flags_prev.items()},
                "steps": int(self.steps), "total_iterations": int(self.total_iterations),
                "retries": int(self.retries)}

    def load_state_dict(self, d) -> None:
        self.curve = [(float(e), float(s)) for e, s in np.asarray(d["curve"])]
        self._t_prev = float(d["t_prev"])
        self._flags_prev = {k: np.asarray(v, dtype=np.uint8).copy()
                            for k, v in d["flags_prev"].items()}
        self.steps = int(d["steps"])
        self.total_iterations = int(d["total_iterations"])
        # ("cutbacks": the same count, named so by checkpoints before 2026-12-24)
        self.retries = int(d["retries"] if "retries" in d else d["cutbacks"])
        self._attempt, self._newton_rows, self._attempt_iterations = None, [], 0

    def _checkpoint_head(self, final: bool, step: int, t: float) -> dict:
        return {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "final": final,
                "step": int(step), "time": float(t), **self.identity,
                "series": self.w.series_state()}

    def on_checkpoint(self, state) -> None:
        """The stepper's state after a converged step: replace ``checkpoint.npz``, or, when
        the last one was written less than ``output.checkpoint_interval`` seconds ago, keep
        it (complete, as of this boundary) to be written on Ctrl-C (:meth:`flush_checkpoint`)
        or replaced by the next. A killed run resumes from the last one written: at most
        that interval of steps is computed again, to the same bits. Measured on the 1250
        rigid disks' compression (VTK on, three pairs alternately): written after each of
        its 178 steps, 0.7 MB and two fsyncs each, the output thread was busy 5.6-5.8 of
        the run's 6.2-6.5 s and the run waited 0.5 s for it at the end; every 1 s (5
        written), 2.8-3.2 s and 5.0-5.8 s."""
        if self.identity is None:
            return
        t0 = time.perf_counter()
        ck = self._checkpoint_head(False, state["counters"]["step"], state["t"])
        ck.update(observer=self.state_dict(), stepper=state)
        if (self._last_written is not None
                and t0 - self._last_written < self.checkpoint_interval):
            self._pending = ck
        else:
            self._write_checkpoint(ck, t0)
        dt = time.perf_counter() - t0
        self.timing["output"] += dt
        self.timing["checkpoint"] += dt

    def _write_checkpoint(self, ck, t0) -> None:
        self._pending = None
        self._last_written = t0
        self.w.write_checkpoint(ck)
        self.checkpoints += 1

    def flush_checkpoint(self) -> None:
        """Write the checkpoint of the last boundary if it was kept back (on Ctrl-C: the
        continuation then starts from the last converged step)."""
        if self._pending is not None:
            t0 = time.perf_counter()
            self._write_checkpoint(self._pending, t0)
            self.timing["output"] += time.perf_counter() - t0

    def final_checkpoint(self, summary, steps: int, t: float) -> None:
        """The run has ended: the checkpoint becomes its final summary (without timings),
        so that ``--resume`` knows there is nothing left to run."""
        if self.identity is None:
            return
        t0 = time.perf_counter()
        self._pending = None  # (the final checkpoint replaces any kept back)
        ck = self._checkpoint_head(True, steps, t)
        ck["summary"] = {k: v for k, v in summary.items()
                         if k not in TIMING_KEYS and k not in RESUME_KEYS}
        self.w.write_checkpoint(ck)
        self.timing["output"] += time.perf_counter() - t0

    def _report(self, event, step, t, iterations):
        if self.progress is None:
            return
        self.progress(RunProgress(event, step, float(t), float(self.case.loading.end_time),
                                  int(iterations), self.total_iterations, self.retries,
                                  time.perf_counter() - self.t_start))

    def on_newton(self, step, attempt, t, row):
        if self._attempt != (step, attempt):  # (the stepper numbers every attempt)
            self.flush_newton()  # the earlier attempt's rows
            # the attempts since the step's last one seen (its number counts the attempts
            # before it, one without rows included: Stepper._notify_newton)
            seen = self._attempt[1] if self._attempt is not None and self._attempt[0] == step else 0
            self._attempt, self._attempt_iterations = (step, attempt), 0
            if attempt > seen:  # the same step tried again (no on_step since)
                self.retries += attempt - seen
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
        row = {"step": step, "time": t, "dt": t - self._t_prev}
        self._t_prev = t
        prev = self._flags_prev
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
            # the .pvd time: the load factor, or the step number where path following can
            # make the load factor fall (ParaView orders a series by its times)
            tv = float(step) if self.case.solver.path is not None else t
            try:
                self.write_vtk(step, tv, U)
            except OSError as exc:
                raise _output_error(exc, self.w.out_dir / "vtk") from exc
        self.steps = step
        self._attempt = None  # the next Newton rows are a new step's
        self.timing["output"] += time.perf_counter() - t0
        end = self.case.loading.end_time
        log.info("step %d: t = %.6g (%.1f%% of %.6g), %d Newton iterations, %d retries so "
                 "far", step, t, 100.0 * t / end if end > 0 else 100.0, end, nr.iterations,
                 self.retries, extra={FILE_ONLY: True})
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
        if sc.bodies:
            # the bodies' grid depends on the displacements only (a copy): made in the
            # writing thread (recovering 1250 condensed disks' interiors and stresses took
            # 0.4 s per snapshot)
            self.w.write_vtk("bodies", step, t, functools.partial(_bodies_grid, sc, U.copy()))
        # the contact points and force chains, each interface's point data made once for
        # both (in the writing thread instead, from the step's evaluations, they took ~3 s
        # of the 1250 rigid disks' compression out of the solver's thread, but its numpy
        # work held the GIL as long: docs/assemblies.md, eleventh session)
        Uc = sc.contact_U(U)
        passes = [p for ps in self.b.contacts.values() for p in ps]
        pd = {id(p): p.point_data(Uc) for p in passes}
        self.w.write_vtk("contacts", step, t, _points_grid([pd[id(p)] for p in passes]))
        for k, ps in enumerate(self.b.contacts.values()):
            chain = _force_chain(sc, ps[0], U, pd[id(ps[0])])
            if chain is not None:
                self.w.write_vtk(f"force_chains_{k}" if k else "force_chains", step, t, chain)


def _points_grid(pdicts):
    """The contact points of the interfaces' point data ``pdicts`` (None: no pairs) in one
    grid: every field on every point, NaN where an interface's law lacks a history field."""
    parts = []
    for pdict in pdicts:
        if pdict is not None:
            d = {k: pdict[k] for k in ("gap", "sigma_n", "tau", "force", "flags")}
            d.update(pdict["state"])  # the law's history (plastic strains, bonds)
            parts.append((pdict["x"], d))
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
    return VtkGrid(P, [("vertex", np.arange(len(P)).reshape(-1, 1))], pdata)


def _bodies_grid(sc, U):
    """Every body in one grid: displacements, nodal stresses (DESIGN 3)."""
    grids = []
    for i, body in enumerate(sc.bodies):
        u = U[sc.body_dofs(sc.body_names[i])]
        if hasattr(body, "output"):  # a group of bodies (assemblies)
            pts, cells, fields = body.output(u)
            grids.append(VtkGrid(pts, [cells], fields))
            continue
        st = body.nodal_stress(u)
        ctype, conn = body.vtk_cells()
        grids.append(VtkGrid(
            body.X, [(ctype, conn)],
            {"displacement": u.reshape(-1, 2),
             "stress": np.stack([st["sigma_xx"], st["sigma_yy"], st["sigma_xy"],
                                 st["sigma_zz"]], axis=1),
             "von_mises": st["von_mises"]}))
    return merge_grids(grids)


def _force_chain(sc, iface, U, pd):
    """An assembly's contact pairs as lines between the disks' centres (deformed), with the
    pair's normal force (compression positive) and shear force [N] and the broken fraction
    of its bond: the force chains, for ParaView (``pd``: the interface's point data at U).
    None for other interfaces."""
    pairs = getattr(iface, "pairs", None)
    group = next((b for b in sc.bodies if getattr(b, "centres", None) is not None), None)
    if pairs is None or group is None:
        return None
    P = len(pairs)
    C = group.centres
    e = C[pairs[:, 1]] - C[pairs[:, 0]]
    e /= np.linalg.norm(e, axis=1)[:, None]
    fn = np.zeros(P)
    ft = np.zeros(P)
    if pd is not None:
        grp = iface.slave_group[pd["slave"]]
        f = pd["force"]  # on the slave node (disk i), from disk j
        fn = -np.bincount(grp, weights=np.einsum("ij,ij->i", f, e[grp]), minlength=P)
        ft = np.bincount(grp, weights=f[:, 0] * -e[grp, 1] + f[:, 1] * e[grp, 0],
                         minlength=P)
    broken = np.zeros(P)
    if "broken" in iface.state and iface.bonded.any():
        b = iface.bonded
        nb = np.bincount(iface.slave_group[b], minlength=P)
        nbr = np.bincount(iface.slave_group[b], weights=iface.state["broken"][b], minlength=P)
        broken = np.where(nb > 0, nbr / np.maximum(nb, 1), np.nan)
    pts = C + group.centre_displacements(U[sc.body_dofs(group.name)])
    return VtkGrid(pts, [("line", pairs)], {},
                   {"normal_force": [fn], "shear_force": [ft], "broken": [broken]})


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


@dataclass(frozen=True)
class ResumePoint:
    """Where the run in a result folder can be continued (:func:`resume_point`).

    ``step``, ``time``: the last converged step saved and its pseudo-time; ``ended``: the
    run had ended (completed, failed, or stopped by ``specimen.stop_fraction``): there is
    nothing to run, ``summary`` is its final summary (timings aside); ``status``: the
    status in ``summary.json`` (``running`` after a kill, ``interrupted`` after Ctrl-C,
    ``failed`` after e.g. a full disk, or the final one)."""

    out_dir: Path
    step: int
    time: float
    ended: bool
    status: str
    summary: dict | None = None
    checkpoint: dict = field(default_factory=dict, repr=False)

    @property
    def summary_written(self) -> bool:
        """``summary.json`` already says how the run ended (nothing at all left to do)."""
        return self.ended and self.status not in ("running", "interrupted", "unknown")


def _case_header(case) -> str:
    source = f" from {case.path}" if case.path is not None else ""
    return (f"# the resolved case (every default filled in){source}\n"
            f"# relative paths are relative to the case file's folder\n\n")


def _case_body(case) -> str:
    from fem_contact.interfaces.config import case_to_dict, dump_toml

    return dump_toml(case_to_dict(case))


def _strip_header(text: str) -> list[str]:
    lines = text.splitlines()
    while lines and (not lines[0].strip() or lines[0].startswith("#")):
        lines.pop(0)
    return lines


def _sha256(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def resume_point(case, out_dir) -> ResumePoint:
    """Check that ``out_dir`` holds a run of ``case`` that can be resumed, and where.

    Raises :class:`CaseError` (``key="--resume"``, exit 2) naming the reason: no such
    folder, no ``checkpoint.npz`` (the run was stopped before its first step converged,
    or was not made by fem-contact), no ``case.toml``, a case that differs from the one
    the run was started with (the first differing line of the resolved case), or an
    unreadable checkpoint. Nothing is written."""
    out = Path(out_dir)
    if not out.is_dir():
        raise CaseError(f"output folder {out} does not exist: nothing to resume",
                        key="--resume")
    stored_case = out / CASE
    try:
        stored = stored_case.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise CaseError(f"{out} has no {CASE}: it does not hold a run to resume",
                        key="--resume") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise CaseError(f"cannot read {stored_case} ({exc})", key="--resume") from exc
    body = _case_body(case)
    a, b = _strip_header(stored), _strip_header(body)
    if a != b:
        i = next((k for k, (x, y) in enumerate(zip(a, b, strict=False)) if x != y),
                 min(len(a), len(b)))
        there = a[i] if i < len(a) else "(end of file)"
        here = b[i] if i < len(b) else "(end of file)"
        table = next((ln for ln in reversed(b[:i]) if ln.startswith("[")), "")
        raise CaseError(
            f"the case differs from the one the run in {out} was started with "
            f"({CASE}{', in ' + table if table else ''}: {there!r}, given: {here!r}); give "
            "the same case file and --set options, or start again with --overwrite",
            key="--resume")
    path = out / CHECKPOINT
    try:
        ck = read_checkpoint(path)
    except FileNotFoundError:
        raise CaseError(
            f"no checkpoint in {out} ({CHECKPOINT}): the run was stopped before its first "
            "step converged; start it again with --overwrite", key="--resume") from None
    if (not isinstance(ck, dict) or ck.get("format") != CHECKPOINT_FORMAT
            or ck.get("version") != CHECKPOINT_VERSION):
        raise CaseError(f"{path} is not a checkpoint this version of fem-contact reads",
                        key="--resume")
    if ck.get("case_sha256") != _sha256(body):
        raise CaseError(f"{path} was written for another case than {out / CASE} (was the "
                        "folder changed by hand?); start again with --overwrite",
                        key="--resume")
    try:
        status = str(json.loads((out / SUMMARY).read_text(encoding="utf-8"))["status"])
    except (OSError, ValueError, KeyError, TypeError):
        status = "unknown"
    return ResumePoint(out, int(ck["step"]), float(ck["time"]), bool(ck["final"]), status,
                       ck.get("summary"), ck)


def _peak_memory_mib() -> float | None:
    """The process' peak resident memory so far [MiB] (Linux/macOS; None elsewhere): the
    run's peak when the process ran only this case (the CLI)."""
    try:
        import resource
    except ImportError:  # pragma: no cover (Windows)
        return None
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss / (1024.0 * 1024.0) if sys.platform == "darwin" else rss / 1024.0


def run_case(case, out_dir, *, overwrite=False, progress=None, log_file=True,
             resume=False, checkpoint=True) -> tuple[dict, int]:
    """Run ``case`` into ``out_dir``; returns (summary, exit status 0 or 1).

    ``progress``: called with a :class:`RunProgress` after every converged step and when a
    step is tried again after a cut-back. ``log_file``: write the records of the
    'fem_contact' logger (at the level it is set to; the CLI sets INFO) to ``run.log`` in
    the output folder. The folder is checked (:func:`check_out_dir`, CaseError with
    ``key="--out"``) before anything else is done; it also receives ``case.toml`` (the
    resolved case) and a ``summary.json`` with ``status = "running"`` until the run ends.
    A case that cannot run (:func:`~fem_contact.interfaces.config.check_runnable`: a body
    that nothing holds) raises CaseError first.

    ``checkpoint``: keep ``checkpoint.npz`` (the state after the last converged step).
    ``resume``: continue the interrupted run in ``out_dir`` from it (:func:`resume_point`
    checks the folder first: CaseError, exit 2, if it cannot be resumed); the result files
    are then those of an uninterrupted run, and the summary has ``resumed_from_step``. A
    run that had ended is not run again: its summary is returned (and written, with the
    plots, if the end was interrupted). Ctrl-C ends a run with ``status = "interrupted"``
    in ``summary.json`` (and raises KeyboardInterrupt on).
    """
    from fem_contact.interfaces.config import check_runnable

    t_start = time.perf_counter()
    check_runnable(case)  # CaseError (exit 2): a body that nothing holds
    point = None
    if resume:
        if overwrite:
            raise CaseError("--resume continues the run in the output folder; it cannot be "
                            "combined with --overwrite", key="--resume")
        point = resume_point(case, out_dir)  # CaseError (exit 2) before meshing
        if point.summary_written:
            log.info("%s: the run in %s has already ended (%s); nothing to resume",
                     case.case.name, out_dir, point.status, extra={FILE_ONLY: True})
            return _stored_summary(point), 0 if point.status == "completed" else 1
    else:
        check_out_dir(out_dir, overwrite=overwrite)  # CaseError (exit 2) before meshing
    capture = _LogCapture(log_file)
    try:
        if point is not None and point.ended:
            return _finish_ended(case, point, capture, t_start)
        # the same bits on any number of cores (kernels/newton.py: blas_on_one_thread)
        with blas_on_one_thread():
            return _run(case, out_dir, overwrite, progress, capture, t_start, point,
                        checkpoint)
    finally:
        capture.close()


def _stored_summary(point: ResumePoint) -> dict:
    try:
        return json.loads((point.out_dir / SUMMARY).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return dict(point.summary or {})


def _finish_ended(case, point, capture, t_start):
    """The run had ended but was stopped while writing its plots or its summary: write
    them (the stepping is not repeated)."""
    writer = ResultWriter(point.out_dir, resume=True)
    writer.remove_temporary()
    capture.open(writer.log_path)
    log.info("%s: the run had ended at step %d; writing its plots and summary",
             case.case.name, point.step)
    summary = dict(point.summary or {})
    summary["resumed_from_step"] = point.step
    for k in TIMING_KEYS:
        summary[k] = 0.0
    summary["peak_memory_mib"] = _peak_memory_mib()
    try:
        _curve(case, writer)
    except Exception as exc:  # a plot must never lose results
        log.warning("plot failed: %s", exc)
    summary["wall_time"] = time.perf_counter() - t_start
    writer.write_summary(summary)
    return summary, 0 if summary.get("status") == "completed" else 1


def _retry_counts(stepper) -> dict:
    """summary.json's counts of retried attempts (``cutbacks``, ``jump_refinements``,
    ``freeze_retries``) of a run that raised, as a completed run's summary has them: the
    stepper's counts so far; none before the stepper ran."""
    c = stepper.counters() if stepper is not None else None
    if c is None:
        return {}
    return {k: c[k] for k in ("cutbacks", "jump_refinements", "freeze_retries")}


def _check_fits(ck, sc) -> None:
    """A checkpoint whose saved state does not fit the scene built now: CaseError."""
    try:
        st = ck["stepper"]
        if np.shape(st["U"]) != (sc.n_dofs,):
            raise ValueError(f"{np.size(st['U'])} DOFs saved, {sc.n_dofs} built")
        sc.load_state_dict(st["scene"])  # loaded again by Stepper.run(resume=...)
        for k in ("curve", "t_prev", "flags_prev", "steps", "total_iterations"):
            ck["observer"][k]  # noqa: B018 (present)
        if "retries" not in ck["observer"]:
            ck["observer"]["cutbacks"]  # noqa: B018 (an older checkpoint's name)
    except (KeyError, TypeError, ValueError) as exc:
        raise CaseError(f"the checkpoint does not fit the model built from the case ({exc}); "
                        "start again with --overwrite", key="--resume") from exc


def _time_solves(solver, acc, count=None):
    """Accumulate the wall time of ``solver.solve`` calls (and ``solve_bordered``'s, where
    the solver has one) into ``acc[0]`` (and their number into ``count[0]``)."""

    def timed(inner):
        def call(*args, **kwargs):
            t0 = time.perf_counter()
            if count is not None:
                count[0] += 1
            try:
                return inner(*args, **kwargs)
            finally:
                acc[0] += time.perf_counter() - t0

        return call

    solver.solve = timed(solver.solve)
    if getattr(solver, "solve_bordered", None) is not None:
        solver.solve_bordered = timed(solver.solve_bordered)


def _log_solver(solver) -> None:
    """run.log: what the linear solver did (counters of this process' part of the run)."""
    extra = ""
    if getattr(solver, "method", "") == "two_level":
        its = solver.iterations
        extra = (f" ({solver.n_refreshed} refreshed where K_c changed)"
                 f", two-level iterations per solve (last {len(its)}): median "
                 f"{np.median(its) if its else 0:g}, max {max(its, default=0)}; "
                 f"{solver.n_restarts} restart(s) from the true residual, "
                 f"{solver.n_fallbacks} direct fallback(s); {solver.n_bordered} bordered "
                 f"system(s) in one run ({solver.n_bordered_fallbacks} solved as two "
                 "columns instead)")
    if getattr(solver, "n_updates", 0):
        extra += (f", {solver.n_updates} low-rank updates of kept factors "
                  f"({solver.n_update_fallbacks} refused by their residual check)")
    log.info("linear solver %s: %d factorisations, %d reuses%s", solver.method,
             solver.n_factorisations, solver.n_reuses, extra, extra={FILE_ONLY: True})


def _run(case, out_dir, overwrite, progress, capture, t_start, point=None, checkpoint=True):
    built = build(case)  # CaseError (exit 2) before any output is made
    t_build = time.perf_counter() - t_start
    sc = built.scene
    solve_time = [0.0]
    solve_count = [0]
    ck = point.checkpoint if point is not None else None
    identity = {"case_sha256": _sha256(_case_body(case)), "model_sha256": sc.fingerprint()}
    if ck is not None and ck.get("model_sha256") != identity["model_sha256"]:
        raise CaseError(f"the model built from the case is not the one the run in {out_dir} "
                        "was made with (a mesh file or the mesh cache changed?); start "
                        "again with --overwrite", key="--resume")
    if ck is not None:
        _check_fits(ck, sc)
    # snapshots and checkpoints are written by a thread of their own (the output of the
    # 1250 condensed disks was a fifth of the run's time; docs/outputs.md)
    writer = ResultWriter(out_dir, overwrite=overwrite, resume=ck is not None,
                          background=True)
    if ck is not None:
        writer.resume_at(int(ck["step"]), ck["series"])
    capture.open(writer.log_path)
    obs = _Observer(built, writer, case, progress, t_start,
                    checkpoint=identity if checkpoint else None)
    summary = {"case": case.case.name, "status": "running", "message": "running",
               "dofs": int(sc.n_dofs),
               # nodes and elements of the output mesh (an assembly's contact node table
               # is fewer nodes: contact_slave_nodes)
               "bodies": {n: {"nodes": int(getattr(b, "n_output_nodes", b.n_nodes)),
                              "elements": int(getattr(b, "n_output_elements", b.n_elements))}
                          for n, b in zip(sc.body_names, sc.bodies, strict=True)},
               "contact_slave_nodes": {i.name: int(len(i.slaves)) for i in sc.interfaces}}
    if ck is not None:
        obs.load_state_dict(ck["observer"])
        summary["resumed_from_step"] = int(ck["step"])
        log.info("%s: resuming from the checkpoint of step %d (t = %.6g)", case.case.name,
                 int(ck["step"]), float(ck["time"]))
    code = 1
    stepper = None
    try:
        if ck is None:
            writer.write_text(CASE, _case_header(case) + _case_body(case))
        writer.write_summary(summary)
        summary.update(status="failed", message="")
        stepper = Stepper(sc, built.prescribed, built.newton, built.steps, obs, built.loads)
        _time_solves(stepper.solver, solve_time, solve_count)
        res = stepper.run(resume=ck["stepper"] if ck is not None else None)
        obs.flush_newton()  # the last attempt's rows (a run that failed)
        _log_solver(stepper.solver)
        # the linear solver used (what "auto" chose): "direct", "two_level", ...
        summary.update(linear_solver={"auto": "direct"}.get(stepper.solver.method,
                                                           stepper.solver.method),
                       status=res.status, message=res.message, steps=res.steps,
                       newton_iterations=res.iterations, cutbacks=res.cutbacks,
                       end_time=res.time, jump_refinements=res.refinements,
                       freeze_retries=res.freeze_retries, kink_accepts=res.kink_accepts,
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
        obs.final_checkpoint(summary, res.steps, res.time)
    except FemContactError as exc:
        msg = str(exc)
        if isinstance(exc, OutputError):
            msg += f"; the {obs.steps} step(s) written before are kept"
        summary.update(status="failed", message=msg, steps=obs.steps,
                       newton_iterations=obs.total_iterations, **_retry_counts(stepper))
        code = 1
        log.error("%s", msg, extra={FILE_ONLY: True})
    except (KeyboardInterrupt, Exception) as exc:
        # Ctrl-C, also as compiled code hands it on: wrapped in a SystemError (a Python
        # call-back of numba's), or in another error whose cause it is (errors.py)
        if not caused_by_interrupt(exc):  # (an error of another cause: a bug)
            raise
        try:
            obs.flush_checkpoint()  # the last converged step's, if it was kept back
        except FemContactError as err:  # (not ``exc``: an except clause unbinds its name)
            log.error("%s", err, extra={FILE_ONLY: True})
        summary.update(status="interrupted",
                       message=f"interrupted after {obs.steps} converged step(s); continue "
                       "with --resume", steps=obs.steps,
                       newton_iterations=obs.total_iterations, **_retry_counts(stepper))
        log.warning("%s: %s", case.case.name, summary["message"], extra={FILE_ONLY: True})
        if isinstance(exc, KeyboardInterrupt):
            raise
        raise KeyboardInterrupt from exc  # Ctrl-C inside compiled code's call-back
    finally:
        summary["time_build"] = t_build  # (wall_time: once the last files are written)
        summary["time_output"] = obs.timing["output"]
        # where the time went (docs/outputs.md): contact evaluation, assembly (scatter,
        # sparse matrices, node maps), linear solves (factorisation and solution), output
        summary["time_split"] = {"contact": sc.timing["contact"],
                                 "assembly": sc.timing["assembly"],
                                 "linear_solve": solve_time[0],
                                 "output": obs.timing["output"]}
        summary["peak_memory_mib"] = _peak_memory_mib()
        # what the time was spent on: residual evaluations (all / with the tangent) and
        # linear solves (this process' part of the run)
        summary["evaluations"] = {**sc.counts, "linear_solves": solve_count[0]}
        if obs.checkpoints:
            log.info("checkpoints: %d written, %.2f ms each", obs.checkpoints,
                     1e3 * obs.timing["checkpoint"] / obs.checkpoints,
                     extra={FILE_ONLY: True})
        try:
            obs.flush_newton()  # the last attempt's rows (a run that failed)
        except FemContactError as exc:
            log.error("%s", exc, extra={FILE_ONLY: True})
        t_close = time.perf_counter()
        try:
            writer.close()  # the background writes land (or the first failure is raised)
        except OutputError as exc:
            log.error("%s", exc, extra={FILE_ONLY: True})
            if summary["status"] != "failed":
                summary.update(status="failed",
                               message=f"{exc}; the {obs.steps} step(s) written before are "
                               "kept")
                code = 1
            elif str(exc) not in summary["message"]:
                summary["message"] += f"; {exc}"
        # the run is over when its files are: the wait for the writing thread's last
        # files counts in the wall time and in the output's share
        t_end = time.perf_counter()
        summary["wall_time"] = t_end - t_start
        summary["time_output"] += t_end - t_close
        summary["time_split"]["output"] = summary["time_output"]
        files, busy, cpu = writer.background_time
        if files:
            log.info("output thread: %d files written, %.2f s (%.2f s of CPU)", files, busy,
                     cpu, extra={FILE_ONLY: True})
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
    if not case.output.plots:
        return
    writer.flush()  # the tables' rows written by the background thread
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
