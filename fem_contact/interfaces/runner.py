"""Run a validated case end to end: build, step, write results (DESIGN 3 contracts).

``run_case`` never raises for a run that started: a solver failure or an output fault ends
the run with ``status = "failed"`` and a message in ``summary.json``, and every converged
step written so far is kept. Bad input raises :class:`fem_contact.errors.CaseError` before
anything is written.
"""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path

import numpy as np

from fem_contact.errors import CaseError, FemContactError
from fem_contact.interfaces.output import ResultWriter, VtkGrid, merge_grids, read_history
from fem_contact.kernels.laws import FLAG_BROKEN, FLAG_CLOSED, FLAG_SLIP, FLAG_YIELD_N
from fem_contact.orchestration.build import build
from fem_contact.orchestration.stepping import Stepper
from fem_contact.orchestration.verification import hertz_check

log = logging.getLogger(__name__)


class _Observer:
    def __init__(self, built, writer: ResultWriter, case, progress=None):
        self.b = built
        self.w = writer
        self.case = case
        self.progress = progress
        self.timing = {"output": 0.0}
        self.curve = []  # (specimen strain, stress) per converged step

    def on_newton(self, step, attempt, t, row):
        rel = row["residual"] / row["ref"] if row["ref"] > 0 else 0.0
        self.w.append_newton({"step": step, "attempt": attempt, "time": t,
                              "iteration": row["iteration"], "residual": row["residual"],
                              "rel_residual": rel, "energy": row["energy"],
                              "alpha": row["alpha"], "state_changes": row["changes"]})

    def history_row(self, step, t, U, R, nr):
        row = {"step": step, "time": t}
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
        sp_ = self.case.specimen
        if sp_ is not None:
            if sp_.force not in row or sp_.displacement not in row:
                raise CaseError(f"history has no column {sp_.force!r} / {sp_.displacement!r}",
                                key="specimen")
            row["specimen.stress"] = sp_.sign * row[sp_.force] / sp_.area
            row["specimen.strain"] = sp_.sign * row[sp_.displacement] / sp_.length
            self.curve.append((row["specimen.strain"], row["specimen.stress"]))
        row["iterations"] = nr.iterations
        return row

    def on_step(self, step, t, U, R, nr):
        t0 = time.perf_counter()
        row = self.history_row(step, t, U, R, nr)
        self.w.append_history(row)
        out = self.case.output
        if out.vtk and (step % out.vtk_every == 0):
            self.write_vtk(step, t, U)
        self.timing["output"] += time.perf_counter() - t0
        if self.progress is not None:
            self.progress(step, t, nr)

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


def run_case(case, out_dir, *, overwrite=False, progress=None) -> tuple[dict, int]:
    """Run ``case`` into ``out_dir``; returns (summary, exit status 0 or 1)."""
    t_start = time.perf_counter()
    out = Path(out_dir)
    if out.exists() and not overwrite and (not out.is_dir() or any(out.iterdir())):
        raise CaseError(f"output folder {str(out)!r} exists and is not empty "
                        "(use --overwrite to reuse it)", key="--out")
    built = build(case)  # CaseError (exit 2) before any output is made
    t_build = time.perf_counter() - t_start
    sc = built.scene
    writer = ResultWriter(out_dir, overwrite=overwrite)
    obs = _Observer(built, writer, case, progress)
    summary = {"case": case.case.name, "status": "failed", "message": "",
               "dofs": int(sc.n_dofs),
               "bodies": {n: {"nodes": int(b.n_nodes), "elements": int(b.n_elements)}
                          for n, b in zip(sc.body_names, sc.bodies, strict=True)},
               "contact_slave_nodes": {i.name: int(len(i.slaves)) for i in sc.interfaces}}
    code = 1
    try:
        stepper = Stepper(sc, built.prescribed, built.newton, built.steps, obs, built.loads)
        res = stepper.run()
        summary.update(status=res.status, message=res.message, steps=res.steps,
                       newton_iterations=res.iterations, cutbacks=res.cutbacks,
                       end_time=res.time,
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
        summary.update(status="failed", message=str(exc))
        code = 1
    finally:
        summary["wall_time"] = time.perf_counter() - t_start
        summary["time_build"] = t_build
        summary["time_output"] = obs.timing["output"]
        writer.close()
        try:
            _curve(case, writer)
        except Exception as exc:  # a plot must never lose results
            log.warning("plot failed: %s", exc)
        writer.write_summary(summary)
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
    writer.plot_newton()
