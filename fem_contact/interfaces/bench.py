"""Benchmarks: ``fem-contact bench hertz`` (speed against error) and ``bench nts``.

``hertz`` runs ``cases/hertz_disk_on_block.toml`` for P1 and P2 elements on graded and
uniform meshes at three refinements each, and prints one Markdown table: DOFs, wall time
(median of ``--repeat`` runs, meshes already cached, VTK off), Newton iterations, and the
relative errors of the contact half-width and peak pressure against Hertz. Quote medians
and ratios from one run of this command: the machine is shared and noisy.

``tuff`` runs the tuff micro cases and uniform_block (steps, Newton iterations, cut-backs,
wall time, peak stress, strain reached after the peak), then tuff_micro_compression under
mesh and step refinement: DOFs, time, and the deviation of the peak and of the whole
curve (max over the finest run's strains) from the finest run.

``predictor`` compares the first iterate of a step, from u_n or from the tangent predictor
(``solver.predictor``), on shipped cases: Newton iterations, median wall time, the ratio.

``nts`` times the batched NTS kinematics + element vectors per pair (the contact kernel).

``hard`` runs every ``cases/hard/*.toml`` and its variants (the penalty sweep's decades,
both stiffness limits, ...: :mod:`fem_contact.interfaces.hard`) once each, into a temporary
directory, and prints one row per run: DOFs, steps, Newton iterations per step (mean/max),
cut-backs, path following (``solver.path``; "no" without one), wall time of ``run_case``
(VTK as the case asks; meshing included where a mesh is not cached yet), and the outcome:
the summary status and the case's check (PASS/FAIL with its numbers); a last row judges
the penalty sweep as a whole. ``--quick`` leaves out the extreme-penalty variant. With
``--out FILE`` the snap-back plot (traced paths and the displacement-controlled attempt)
is written beside it as ``snapback.png``.
"""

from __future__ import annotations

import logging
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

CASE = Path(__file__).resolve().parents[2] / "cases" / "hertz_disk_on_block.toml"


def _hertz_variants(quick: bool):
    hc = 2.5e-5  # the shipped default contact size
    graded = [f * hc for f in ((2.0, 1.0) if quick else (2.0, 1.0, 0.5))]
    uniform = [(f"uniform h={h:.3g}", h) for h in ((8e-4,) if quick else (8e-4, 4e-4, 2e-4))]
    out = []
    for order in (1, 2):
        for hcv in graded:
            # P2: the same DOF budget needs about twice the element size
            h_el = hcv * (2.0 if order == 2 else 1.0)
            sets = [f"bodies.disk.order={order}", f"bodies.block.order={order}",
                    f"bodies.disk.refine.0.h={h_el}", f"bodies.block.refine.0.h={h_el}"]
            out.append((f"P{order} graded h_c={h_el:.3g}", sets))
        for label, h in (uniform if order == 1 else ()):
            # P2 on uniform meshes: the contact half-width is below one element, the active
            # set cycles and runs take minutes before failing (measured: h = 0.8 mm, 632
            # Newton iterations, failed at step 13): left out
            sets = [f"bodies.disk.order={order}", f"bodies.block.order={order}",
                    "bodies.disk.refine=[]", "bodies.block.refine=[]",
                    f"bodies.disk.h={h}", f"bodies.block.h={h}"]
            out.append((f"P{order} {label}", sets))
    return out


def bench_hertz(repeat=3, quick=False, case_path=CASE):
    from fem_contact.interfaces.config import load_case
    from fem_contact.interfaces.runner import run_case

    rows = []
    for label, sets in _hertz_variants(quick):
        case = load_case(case_path, sets + ["output.vtk=false", "output.curve.x=step"])
        times, summ = [], None
        for _ in range(repeat + 1):  # the first run also meshes: not timed
            with tempfile.TemporaryDirectory() as d:
                t0 = time.perf_counter()
                summ, code = run_case(case, Path(d) / "out")
                times.append(time.perf_counter() - t0)
        hz = summ.get("hertz", {})
        rows.append({
            "variant": label, "dofs": summ["dofs"], "time_s": statistics.median(times[1:]),
            "newton": summ.get("newton_iterations"), "steps": summ.get("steps"),
            "a_err_pct": 100 * hz.get("a_rel_error", np.nan),
            "p0_err_pct": 100 * hz.get("p0_rel_error", np.nan), "status": summ["status"]})
        log.info("%s", rows[-1])
    return rows


def _run_variant(case_path, sets, repeat):
    from fem_contact.interfaces.config import load_case
    from fem_contact.interfaces.output import read_history
    from fem_contact.interfaces.runner import run_case

    case = load_case(case_path, list(sets) + ["output.vtk=false"])
    times, summ, hist = [], None, None
    for k in range(repeat + 1):  # the first run also meshes: not timed
        with tempfile.TemporaryDirectory() as d:
            t0 = time.perf_counter()
            summ, _ = run_case(case, Path(d) / "out")
            times.append(time.perf_counter() - t0)
            if k == 0:
                hist = read_history(Path(d) / "out" / "history.csv")
    return summ, hist, statistics.median(times[1:]) if repeat else times[0]


def bench_predictor(repeat=3, quick=False):
    """The first iterate of a step (``solver.predictor``): from u_n ("none") against the
    tangent predictor, on shipped cases; and what "auto" picks. Medians of ``repeat`` runs,
    the ratio tangent / none measured in the same run."""
    cases = CASE.parent
    names = ["hertz_disk_on_block", "tuff_micro_compression"]
    if not quick:
        names += ["tuff_micro_shear", "disk_drag"]
    rows = []
    for name in names:
        res = {p: _run_variant(cases / f"{name}.toml", [f"solver.predictor={p}"], repeat)
               for p in ("none", "tangent", "auto")}
        (sn, _, tn), (st, _, tt), (sa, _, ta) = res["none"], res["tangent"], res["auto"]
        from fem_contact.interfaces.config import load_case

        soft = any(law.type == "elastoplastic"
                   for law in load_case(cases / f"{name}.toml").laws.values())
        sp_n, sp_t = sn.get("specimen"), st.get("specimen")
        rows.append({
            "case": name, "dofs": sn["dofs"],
            "iterations none": sn["newton_iterations"], "time none [s]": tn,
            "iterations tangent": st["newton_iterations"], "time tangent [s]": tt,
            "time ratio tangent/none": tt / tn,
            "auto uses": "tangent" if soft else "none (tangent on a retry)",
            "iterations auto": sa["newton_iterations"], "time auto [s]": ta,
            "peak change [%]": (100 * (sp_t["peak_stress"] / sp_n["peak_stress"] - 1)
                                if sp_n and sp_t else float("nan"))})
    return rows


def bench_tuff(repeat=1, quick=False):
    """The tuff micro cases, and speed against error of tuff_micro_compression."""
    cases = CASE.parent
    rows = []
    for name in ("tuff_micro_compression", "tuff_micro_tension", "tuff_micro_shear",
                 "uniform_block"):
        s, h, t = _run_variant(cases / f"{name}.toml", [], repeat)
        sp_ = s.get("specimen", {})
        rows.append({"case": name, "status": s["status"], "dofs": s["dofs"],
                     "steps": s["steps"], "newton_mean": s["iterations_per_step"]["mean"],
                     "newton_max": s["iterations_per_step"]["max"], "cutbacks": s["cutbacks"],
                     "time_s": t, "peak_MPa": sp_.get("peak_stress", np.nan) / 1e6,
                     "post_peak_strain": sp_.get("post_peak_strain", np.nan)})
    study = []
    sizes = (1e-5, 5e-6) if quick else (1e-5, 5e-6, 2.5e-6)
    steps = (40, 100) if quick else (40, 100, 200)
    runs = {}
    for hc in sizes:
        for n in steps:
            sets = [f"bodies.upper.refine.0.h={hc}", f"bodies.lower.refine.0.h={hc}",
                    f"loading.steps={n}"]
            runs[(hc, n)] = _run_variant(cases / "tuff_micro_compression.toml", sets, repeat)
    ref_s, ref_h, _ = runs[(sizes[-1], steps[-1])]
    e_ref, s_ref = ref_h["specimen.strain"], ref_h["specimen.stress"]
    peak_ref = ref_s["specimen"]["peak_stress"]
    for (hc, n), (s, h, t) in runs.items():
        curve = np.interp(e_ref, h["specimen.strain"], h["specimen.stress"])
        pk = s["specimen"]["peak_stress"]
        study.append({"h_contact": hc, "steps": n, "dofs": s["dofs"], "time_s": t,
                      "newton": s["newton_iterations"], "peak_MPa": pk / 1e6,
                      "peak_dev_pct": 100 * (pk / peak_ref - 1),
                      "curve_dev_pct": 100 * np.abs(curve - s_ref).max() / peak_ref})
    return rows, study


def bench_nts(repeat=5, n=20000):
    from fem_contact.kernels import nts
    from fem_contact.kernels.laws import CoulombPenalty

    rng = np.random.default_rng(0)
    x1 = rng.normal(size=(n, 2))
    x2 = x1 + rng.normal(size=(n, 2))
    xs = 0.5 * (x1 + x2) + 0.01 * rng.normal(size=(n, 2))
    law = CoulombPenalty(1e3, 1e3, 0.3)
    st = law.initial_state(n)
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        k = nts.kinematics(xs, x1, x2, np.zeros(n))
        out = law.update(-k.g, k.s, st)
        nts.element_vectors(k, out.sigma_n, out.tau, out.D, np.ones(n), 1.0, 1.0)
        ts.append(time.perf_counter() - t0)
    med = statistics.median(ts)
    return [{"pairs": n, "median_s": med, "us_per_pair": 1e6 * med / n}]


def _table(rows):
    keys = list(rows[0])
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    for r in rows:
        cells = [f"{v:.4g}" if isinstance(v, float) else str(v) for v in r.values()]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(args) -> int:
    if args.name == "hertz":
        text = _table(bench_hertz(repeat=args.repeat, quick=args.quick))
    elif args.name == "hard":
        from fem_contact.interfaces.hard import bench_hard

        plot = Path(args.out).with_name("snapback.png") if args.out else None
        text = _table(bench_hard(quick=args.quick, plot=plot))
    elif args.name == "predictor":
        text = _table(bench_predictor(repeat=args.repeat, quick=args.quick))
    elif args.name == "tuff":
        rows, study = bench_tuff(repeat=args.repeat, quick=args.quick)
        text = _table(rows) + "\n\n" + _table(study)
    else:
        text = _table(bench_nts(repeat=args.repeat))
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    return 0
