"""Benchmarks of disk assemblies: ``fem-contact bench specimen`` / ``bench scaling`` /
``bench models``.

* ``scaling``: time per Newton iteration (tangent + residual, factorisation + solve) of the
  macro specimen (:file:`cases/tuff_macro_compression.toml`, aspect 1:2) at about 100, 400,
  1250 and 5000 disks for each body model, at an elastic state; the exponent ``p`` of a
  least-squares fit ``time ~ n_disks^p``. Medians of ``--repeat``.
* ``specimen``: the shipped macro cases from start to the stop criterion (half the peak on
  the post-peak branch), each in a subprocess of its own, ``--repeat`` rounds alternating
  over the variants: wall time and the share of it outside the linear solve (medians and
  ranges), steps, Newton iterations, peak memory (the subprocess' max RSS), the split of
  time into contact evaluation, assembly, linear solve and output (``summary.json:
  time_split``, medians), the peak.
* ``models``: speed against error on a 10 x 20 specimen: rigid, condensed, full P1 and P2
  disks, against the finest full model (P2, contact mesh halved): time, peak stress and its
  deviation, the deviation of the ascending branch and of the strain at the peak.

Quote medians and ratios from one run of a command: the machine is shared and noisy.
"""

from __future__ import annotations

import json
import logging
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp

log = logging.getLogger(__name__)

ROOT = Path(__file__).resolve().parents[2]
MACRO = ROOT / "cases" / "tuff_macro_compression.toml"
SIZES = ((7, 14), (14, 28), (25, 50), (50, 100))


def shipped_case(name: str) -> Path:
    """The path of a shipped case by its name (``cases/NAME.toml``); a
    :class:`~fem_contact.errors.CaseError` naming ``--case`` and the shipped ones if there
    is none (a checkout's ``cases/``: the benchmarks run from a checkout)."""
    from fem_contact.errors import CaseError

    path = ROOT / "cases" / f"{name}.toml"
    if not path.is_file():
        names = sorted(p.stem for p in (ROOT / "cases").glob("*.toml"))
        raise CaseError(f"no shipped case {name!r} (cases/: {', '.join(names) or 'none'})",
                        key="--case")
    return path


def specimen_overrides(nx, ny, radius=5.0e-4, thickness=1.0e-3):
    """Overrides that resize the macro specimen to nx x ny disks (platens, stress area and
    gauge length follow)."""
    W, H = 2 * radius * nx, 2 * radius * ny
    return [f"bodies.specimen.nx={nx}", f"bodies.specimen.ny={ny}",
            f"platens.top.point=[{W / 2!r}, {H!r}]", f"platens.bottom.point=[{W / 2!r}, 0.0]",
            f"platens.top.length={W + 4 * radius!r}",
            f"platens.bottom.length={W + 4 * radius!r}",
            f"specimen.area={W * thickness!r}", f"specimen.length={H!r}"]


def _fixed_dofs(built):
    return np.unique(np.concatenate([p.dofs for p in built.prescribed]))


def elastic_state(case):
    """The scene of a specimen case at an elastic state (one linear step of 5 % of its
    prescribed motion from rest): ``(scene, free, U, solver)``, the run's linear solver
    (``solver.linear_solver``) holding the ordering it computed."""
    from fem_contact.orchestration.build import build
    from fem_contact.orchestration.stepping import make_solver

    built = build(case)
    sc = built.scene
    fixed = _fixed_dofs(built)
    free = np.setdiff1d(np.arange(sc.n_dofs), fixed)
    U = np.zeros(sc.n_dofs)
    for p in built.prescribed:
        amp = 1.0 if p.amplitude is None else p.amplitude(0.05)
        U[p.dofs] = p.ref * amp
    sc.begin_step(np.zeros(sc.n_dofs))
    R, K, _ = sc.residual(U)
    solver = make_solver(case.solver.linear_solver, sc, free)
    U[free] += solver.solve(K[free][:, free], -R[free])  # a linear step: an elastic state
    return sc, free, U, solver


def specimen_system(nx=25, ny=50, model="rigid"):
    """The Newton system of the macro specimen (nx x ny disks, compression) at an elastic
    state: ``(K, b)``, the free-DOF tangent (CSC) and the out-of-balance force of a 1 %
    further increment of the prescribed motion (the right-hand side of a load step)."""
    from fem_contact.interfaces.config import load_case

    case = load_case(MACRO, specimen_overrides(nx, ny) + [f'bodies.specimen.model="{model}"'])
    sc, free, U, _ = elastic_state(case)
    U1 = 1.01 * U
    U1[free] = U[free]
    R, K, _ = sc.residual(U1)
    return K[free][:, free].tocsc(), R[free]


def iteration_time(case, repeat=3):
    """(n_dofs, nnz, t_tangent, t_solve) medians [s] of one Newton iteration at an elastic
    state of a specimen case: the tangent and residual, then factorisation and solve (the
    ordering is computed before timing, as a run reuses it)."""
    sc, free, U, solver = elastic_state(case)
    t_tan, t_sol = [], []
    for i in range(repeat):
        t0 = time.perf_counter()
        R, K, _ = sc.residual(U)
        Kff = K[free][:, free].tocsc()
        t1 = time.perf_counter()
        Kff.data *= 1.0 + 1e-12 * (i + 1)  # new values: no factorisation reuse
        solver.solve(Kff, -R[free])
        t2 = time.perf_counter()
        t_tan.append(t1 - t0)
        t_sol.append(t2 - t1)
    return sc.n_dofs, int(K.nnz), statistics.median(t_tan), statistics.median(t_sol)


def bench_scaling(models=("rigid", "condensed"), sizes=SIZES, repeat=3, full_max=1250):
    """Rows of time per Newton iteration against the number of disks; and fitted exponents."""
    from fem_contact.interfaces.config import load_case

    rows, fits = [], {}
    for model in models:
        n_list, t_list = [], []
        for nx, ny in sizes:
            n = nx * ny
            if model == "full" and n > full_max:
                continue
            case = load_case(MACRO, specimen_overrides(nx, ny)
                             + [f'bodies.specimen.model="{model}"'])
            dofs, nnz, tt, ts = iteration_time(case, repeat)
            rows.append({"model": model, "disks": n, "dofs": dofs, "nnz": nnz,
                         "tangent_s": tt, "solve_s": ts, "iteration_s": tt + ts})
            n_list.append(n)
            t_list.append(tt + ts)
            log.info("scaling %s %d disks: %.3f s per iteration", model, n, tt + ts)
        if len(n_list) >= 2:
            fits[model] = float(np.polyfit(np.log(n_list), np.log(t_list), 1)[0])
    return rows, fits


def scaling_table(rows, fits) -> str:
    out = ["| body model | disks | DOFs | tangent nnz | tangent + residual [s] | "
           "factorise + solve [s] | per iteration [s] |",
           "| --- | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for r in rows:
        out.append(f"| {r['model']} | {r['disks']} | {r['dofs']} | {r['nnz']} | "
                   f"{r['tangent_s']:.4f} | {r['solve_s']:.4f} | {r['iteration_s']:.4f} |")
    out.append("")
    out.append("Fitted exponent p of time per iteration ~ disks^p: "
               + ", ".join(f"{m} {p:.2f}" for m, p in fits.items()))
    return "\n".join(out)


_RUNNER = """
import json, sys
from fem_contact.interfaces.config import load_case
from fem_contact.interfaces.runner import run_case
case = load_case(sys.argv[1], json.loads(sys.argv[3]))
run_case(case, sys.argv[2], overwrite=True, log_file=False)
"""


def run_in_subprocess(case_path, overrides, out_dir):
    """Run a case in a fresh Python process: (summary dict, peak RSS [MiB], wall [s]); the
    peak is the summary's ``peak_memory_mib`` (the process ran only this case)."""
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", _RUNNER, str(case_path), str(out_dir),
                           json.dumps(list(overrides))], capture_output=True, text=True,
                          env={**os.environ, "PYTHONHASHSEED": "0"})
    wall = time.perf_counter() - t0
    summ = Path(out_dir) / "summary.json"
    if not summ.is_file():
        raise RuntimeError(f"{case_path}: no summary ({proc.stderr.strip()[-400:]})")
    s = json.loads(summ.read_text())
    return s, s.get("peak_memory_mib"), wall


def _peak(summary):
    sp = summary.get("specimen") or {}
    return sp.get("peak_stress"), sp.get("strain_at_peak")


def bench_specimen(cases=("tuff_macro_compression", "tuff_macro_tension"),
                   models=("rigid", "condensed"), vtk=True, repeat=1, size=None):
    """Each shipped case with each body model, ``repeat`` rounds, alternating (one run of
    every variant per round, so that the machine's drift falls on all of them alike); each
    run in a subprocess of its own. ``vtk``: the cases' own output (``True``: as shipped,
    what the issue's targets are about), or none. ``size``: ``(nx, ny)`` to resize the
    specimen (:func:`specimen_overrides`; the shipped 25 x 50 when None). Rows per
    variant, with every run's numbers in ``runs`` and the medians beside them."""
    variants = [(c, m) for c in cases for m in models]
    paths = {c: shipped_case(c) for c in cases}
    runs = {v: [] for v in variants}
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(repeat):
            for cname, model in variants:
                path = paths[cname]
                ov = [f'bodies.specimen.model="{model}"']
                if not vtk:
                    ov.append("output.vtk=false")
                if size is not None:
                    ov += specimen_overrides(*size)
                s, rss, wall = run_in_subprocess(path, ov, Path(tmp) / f"{cname}-{model}-{k}")
                log.info("%s, %s, round %d: %s in %.2f s", cname, model, k + 1,
                         s["status"], s.get("wall_time") or float("nan"))
                runs[(cname, model)].append((s, rss, wall))
    rows = []
    for (cname, model), rr in runs.items():
        s = rr[-1][0]
        walls = [r[0].get("wall_time") or float("nan") for r in rr]
        solves = [(r[0].get("time_split") or {}).get("linear_solve", float("nan")) for r in rr]
        outside = [(w - ls) / w for w, ls in zip(walls, solves, strict=True)]
        split = {key: statistics.median((r[0].get("time_split") or {}).get(key, float("nan"))
                                        for r in rr)
                 for key in ("contact", "assembly", "linear_solve", "output")}
        peak, _ = _peak(s)
        rows.append({"case": cname, "model": model,
                     "status": "/".join(sorted({r[0]["status"] for r in rr})),
                     "runs": len(rr), "wall": statistics.median(walls), "walls": walls,
                     "outside": statistics.median(outside), "outsides": outside,
                     "process_wall": statistics.median(r[2] for r in rr),
                     "build": statistics.median(r[0].get("time_build") or 0.0 for r in rr),
                     "steps": s.get("steps"), "iterations": s.get("newton_iterations"),
                     "cutbacks": s.get("cutbacks"), "rss": max(r[1] or 0.0 for r in rr),
                     "split": split, "peak": peak, "dofs": s.get("dofs"),
                     "same_path": len({(r[0].get("steps"), r[0].get("newton_iterations"),
                                        _peak(r[0])[0]) for r in rr}) == 1,
                     "message": s.get("message", "")})
    return rows


def specimen_table(rows) -> str:
    """Medians of the rounds (wall and the share outside the linear solve with their range
    over the rounds); ``same path``: every round took the same steps and iterations to
    the same peak (the runs are deterministic)."""
    out = ["| case | body model | DOFs | status | runs | wall [s], median (range) | build [s] | "
           "steps | Newton it. | cut-backs | peak RSS [MiB] | contact [s] | assembly [s] | "
           "linear solve [s] | output [s] | outside the solve, median (range) | peak [MPa] "
           "| same path |",
           "| --- | --- | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | "
           "---: | ---: | ---: | ---: | ---: | --- |"]
    nan = float("nan")
    for r in rows:
        ts = r["split"] or {}
        walls, outs = r.get("walls") or [r["wall"]], r.get("outsides") or [r["outside"]]
        out.append(
            f"| {r['case']} | {r['model']} | {r['dofs']} | {r['status']} | {r['runs']} | "
            f"{r['wall']:.2f} ({min(walls):.2f}-{max(walls):.2f}) | {r['build'] or 0:.2f} | "
            f"{r['steps']} | {r['iterations']} | {r['cutbacks']} | {r['rss'] or nan:.0f} | "
            f"{ts.get('contact', nan):.2f} | {ts.get('assembly', nan):.2f} | "
            f"{ts.get('linear_solve', nan):.2f} | {ts.get('output', nan):.2f} | "
            f"{r['outside']:.1%} ({min(outs):.1%}-{max(outs):.1%}) | "
            f"{(r['peak'] or nan) * 1e-6:.4f} | {'yes' if r['same_path'] else 'NO'} |")
    return "\n".join(out)


def _curve(out_dir):
    import csv

    with open(Path(out_dir) / "history.csv") as f:
        rows = list(csv.DictReader(f))
    return (np.array([float(r["specimen.strain"]) for r in rows]),
            np.array([float(r["specimen.stress"]) for r in rows]))


def ascending_deviation(eps, sig, eps_ref, sig_ref):
    """Largest stress difference of two curves' ascending branches on a common strain
    grid (50 points up to 95 % of the earlier peak strain), over the reference's peak."""
    i, i_ref = int(np.argmax(sig)), int(np.argmax(sig_ref))
    grid = np.linspace(0.0, 0.95 * min(eps[i], eps_ref[i_ref]), 50)
    a = np.interp(grid, eps[: i + 1], sig[: i + 1])
    b = np.interp(grid, eps_ref[: i_ref + 1], sig_ref[: i_ref + 1])
    return float(np.max(np.abs(a - b)) / sig_ref[i_ref])


MODEL_VARIANTS = (
    ("rigid", ['bodies.specimen.model="rigid"']),
    ("condensed P1", ['bodies.specimen.model="condensed"']),
    ("full P1", ['bodies.specimen.model="full"']),
    ("full P2", ['bodies.specimen.model="full"', "bodies.specimen.order=2"]),
    ("reference: full P2, contact mesh / 2",
     ['bodies.specimen.model="full"', "bodies.specimen.order=2",
      "bodies.specimen.h_contact=2.0e-5"]),
)


def bench_models(nx=10, ny=20, variants=MODEL_VARIANTS, extra=()):
    """Speed against error of the body models on an nx x ny specimen (compression)."""
    res = []
    with tempfile.TemporaryDirectory() as tmp:
        for label, ov in variants:
            out = Path(tmp) / label.replace(" ", "_").replace(":", "").replace("/", "")
            s, rss, wall = run_in_subprocess(
                MACRO, specimen_overrides(nx, ny) + ov + ["output.vtk=false", *extra], out)
            eps, sig = _curve(out)
            res.append({"label": label, "summary": s, "rss": rss, "eps": eps, "sig": sig})
    ref = res[-1]
    i_ref = int(np.argmax(ref["sig"]))
    rows = []
    for r in res:
        s = r["summary"]
        i = int(np.argmax(r["sig"]))
        peak, peak_ref = r["sig"][i], ref["sig"][i_ref]
        rows.append({"label": r["label"], "dofs": s.get("dofs"), "status": s["status"],
                     "wall": s.get("wall_time"), "steps": s.get("steps"),
                     "iterations": s.get("newton_iterations"), "rss": r["rss"],
                     "peak": peak, "peak_dev": peak / peak_ref - 1.0,
                     "eps_peak_dev": r["eps"][i] / ref["eps"][i_ref] - 1.0,
                     "branch_dev": ascending_deviation(r["eps"], r["sig"], ref["eps"], ref["sig"]),
                     "min_after_peak": float(r["sig"][i:].min() / peak)})
    return rows


def models_table(rows) -> str:
    out = ["| body model | DOFs | status | wall [s] | steps | Newton it. | peak RSS [MiB] | "
           "peak [MPa] | peak dev. | strain at peak dev. | ascending branch dev. | "
           "lowest stress after the peak / peak |",
           "| --- | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for r in rows:
        out.append(f"| {r['label']} | {r['dofs']} | {r['status']} | {r['wall']:.1f} | "
                   f"{r['steps']} | {r['iterations']} | {r['rss'] or float('nan'):.0f} | "
                   f"{r['peak'] * 1e-6:.5f} | {r['peak_dev']:+.2%} | "
                   f"{r['eps_peak_dev']:+.2%} | {r['branch_dev']:.2%} | "
                   f"{r['min_after_peak']:.2f} |")
    return "\n".join(out)


CONTACT_MESH = (1.0e-4, 6.67e-5, 5.0e-5, 4.0e-5, 2.86e-5, 2.0e-5)
FRACTIONS = (0.9, 0.8, 0.7, 0.6, 0.5)


def post_peak_strains(eps, sig, fractions=FRACTIONS):
    """The strain where the stress first falls below ``f`` times its peak after the peak,
    for each fraction ``f`` (NaN where it does not)."""
    i = int(np.argmax(sig))
    out = []
    for f in fractions:
        below = np.nonzero(sig[i:] < f * sig[i])[0]
        out.append(float(eps[i + below[0]]) if len(below) else float("nan"))
    return np.array(out)


def bench_contact_mesh(case="tuff_macro_compression", model="rigid", values=CONTACT_MESH,
                       extra=()):
    """Speed against error of the contact mesh (``bodies.specimen.h_contact``: the element
    size at the contact points, hence the slave nodes per bond, each a point of the law)
    on a shipped macro case, each value in a subprocess, VTK off; deviations against the
    finest (the smallest value). Rows: h_contact, slave nodes, status, wall, steps,
    iterations, peak, its deviation, the strain at the peak's, the ascending branch's, and
    the post-peak strains at :data:`FRACTIONS` of the peak (largest relative deviation)."""
    path = shipped_case(case)
    res = []
    with tempfile.TemporaryDirectory() as tmp:
        for h in values:
            out = Path(tmp) / f"h_{h:.3g}"
            ov = [f'bodies.specimen.model="{model}"', f"bodies.specimen.h_contact={h!r}",
                  "output.vtk=false", *extra]
            s, rss, _ = run_in_subprocess(path, ov, out)
            eps, sig = _curve(out)  # (a failed run writes its history too)
            res.append({"h": h, "summary": s, "rss": rss, "eps": eps, "sig": sig})
            log.info("contact mesh %g: %s in %.1f s", h, s["status"], s.get("wall_time", 0))
    ref = min(res, key=lambda r: r["h"])
    i_ref = int(np.argmax(ref["sig"]))
    post_ref = post_peak_strains(ref["eps"], ref["sig"])
    rows = []
    for r in res:
        s = r["summary"]
        i = int(np.argmax(r["sig"]))
        post = post_peak_strains(r["eps"], r["sig"])
        rows.append({"h": r["h"], "nodes": s.get("contact_slave_nodes"),
                     "status": s["status"], "wall": s.get("wall_time"),
                     "steps": s.get("steps"), "iterations": s.get("newton_iterations"),
                     "rss": r["rss"], "peak": r["sig"][i],
                     "peak_dev": r["sig"][i] / ref["sig"][i_ref] - 1.0,
                     "eps_peak_dev": r["eps"][i] / ref["eps"][i_ref] - 1.0,
                     "branch_dev": ascending_deviation(r["eps"], r["sig"], ref["eps"],
                                                       ref["sig"]),
                     "post": post, "post_dev": float(np.nanmax(np.abs(post / post_ref - 1.0)))
                     if np.isfinite(post).any() else float("nan")})
    return rows


def contact_mesh_table(rows) -> str:
    out = ["| h_contact [m] | slave nodes | status | wall [s] | steps | Newton it. | "
           "peak [MPa] | peak dev. | strain at peak dev. | ascending branch dev. | "
           "post-peak strain at " + " / ".join(f"{f:g}" for f in FRACTIONS)
           + " of the peak [1e-7] | largest post-peak dev. |",
           "| ---: | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- | ---: |"]
    for r in rows:
        nodes = r["nodes"]
        if isinstance(nodes, dict):  # the specimen's own interface (not the platens')
            nodes = nodes.get("specimen.contacts", sum(nodes.values()))
        out.append(f"| {r['h']:.3g} | {nodes} | {r['status']} | {r['wall']:.1f} | "
                   f"{r['steps']} | {r['iterations']} | {r['peak'] * 1e-6:.5f} | "
                   f"{r['peak_dev']:+.2%} | {r['eps_peak_dev']:+.2%} | {r['branch_dev']:.2%} | "
                   + " / ".join(f"{x * 1e7:.3f}" for x in r["post"])
                   + f" | {r['post_dev']:.1%} |")
    return "\n".join(out)


def bench_stall(nx=10, ny=20, values=(0, 2)):
    """The macro compression on an nx x ny specimen (rigid disks, to half the peak, VTK
    off) for each ``solver.ls_stall``: what giving up attempts whose line search keeps
    taking tiny steps saves (docs/solver.md), and that the curve stays the same."""
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for v in values:
            out = Path(tmp) / f"ls_stall_{v}"
            s, rss, wall = run_in_subprocess(
                MACRO, specimen_overrides(nx, ny) + ["output.vtk=false",
                                                     f"solver.ls_stall={v}"], out)
            eps, sig = _curve(out)
            rows.append({"ls_stall": v, "summary": s, "eps": eps, "sig": sig, "rss": rss})
    ref = rows[0]
    i_ref = int(np.argmax(ref["sig"]))
    out = [f"Macro compression, {nx} x {ny} rigid disks, start to half the peak:", "",
           "| solver.ls_stall | status | wall [s] | steps | Newton it. | cut-backs | "
           "contact [s] | peak [MPa] | peak dev. | ascending branch dev. |",
           "| ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for r in rows:
        s = r["summary"]
        i = int(np.argmax(r["sig"]))
        out.append(f"| {r['ls_stall']} | {s['status']} | {s['wall_time']:.1f} | {s['steps']} | "
                   f"{s['newton_iterations']} | {s['cutbacks']} | "
                   f"{s['time_split']['contact']:.1f} | {r['sig'][i] * 1e-6:.5f} | "
                   f"{r['sig'][i] / ref['sig'][i_ref] - 1:+.4%} | "
                   f"{ascending_deviation(r['eps'], r['sig'], ref['eps'], ref['sig']):.2e} |")
    return "\n".join(out)


def bench_residual(models=("rigid",), nx=25, ny=50, repeat=15):
    """Time of one residual (with and without the tangent) of the macro specimen, median of
    ``repeat``, split into contact evaluation and assembly (Scene.timing): what an
    iteration costs outside the linear solver. Two states: ``elastic`` (a linear step of
    the prescribed motion: every bond in its linear range, as most are in a run) and
    ``generic`` (random displacements of 1e-10 m: a third of the bonds yield or soften,
    every branch of the law at once). ``formed pairs``: the pairs whose tangent values the
    evaluation formed (the others keep their bonds' constant ones). ``numpy [ms]``: the
    same residual without the compiled law and bonds pass (``FEM_CONTACT_JIT=0``,
    kernels/elastoplastic_jit.py), timed alternately with the compiled one. A second table:
    the time to build the tangent's sparsity pattern for the specimen's contact pairs
    (Scene.TangentPattern, once per new set of pairs), median of ``repeat // 3`` (at least
    3)."""
    from fem_contact.interfaces.config import load_case
    from fem_contact.kernels import elastoplastic_jit as jit
    from fem_contact.model.scene import TangentPattern

    rows, builds = [], []
    for model in models:
        case = load_case(MACRO, specimen_overrides(nx, ny) + [f'bodies.specimen.model="{model}"',
                                                              "output.vtk=false"])
        sc, _, U_el, _ = elastic_state(case)
        states = {"elastic": U_el,
                  "generic": 1e-10 * np.random.default_rng(0).standard_normal(sc.n_dofs)}
        for state, U in states.items():
            for tangent in (True, False):
                times, split, plain = [], [], []
                prev = jit.ENABLED
                try:
                    for _ in range(repeat):
                        jit.ENABLED = False
                        t0 = time.perf_counter()
                        sc.residual(U, tangent=tangent)
                        plain.append(time.perf_counter() - t0)
                        jit.ENABLED = prev
                        c0, a0 = sc.timing["contact"], sc.timing["assembly"]
                        t0 = time.perf_counter()
                        sc.residual(U, tangent=tangent)
                        times.append(time.perf_counter() - t0)
                        split.append((sc.timing["contact"] - c0, sc.timing["assembly"] - a0))
                finally:
                    jit.ENABLED = prev
                i = int(np.argsort(times)[len(times) // 2])
                evs = [it.last for it in sc.interfaces if it.last is not None]
                formed = sum(len(e.pair_slave) if e.K_pairs is None else len(e.K_pairs)
                             for e in evs) if tangent else None
                rows.append({"model": model, "state": state, "disks": nx * ny,
                             "dofs": sc.n_dofs, "tangent": tangent,
                             "residual_ms": 1e3 * times[i], "contact_ms": 1e3 * split[i][0],
                             "assembly_ms": 1e3 * split[i][1], "formed": formed,
                             "numpy_ms": 1e3 * statistics.median(plain),
                             "pairs": sum(len(e.pair_slave) for e in evs)})
        pat = sc._pattern  # the last state's (the same pairs in both)
        times = []
        for _ in range(max(3, repeat // 3)):
            t0 = time.perf_counter()
            TangentPattern(pat.n, sc.T, pat.rows, pat.cols, pat.base)
            times.append(time.perf_counter() - t0)
        builds.append((model, nx * ny, sum(len(x) for x in pat.rows), len(pat.indices),
                       1e3 * statistics.median(times)))
    out = ["| body model | state | disks | DOFs | tangent | residual [ms] | contact [ms] | "
           "assembly [ms] | formed pairs / pairs | numpy [ms] | numpy / compiled |",
           "| --- | --- | ---: | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for r in rows:
        formed = "" if r["formed"] is None else f"{r['formed']} / {r['pairs']}"
        out.append(f"| {r['model']} | {r['state']} | {r['disks']} | {r['dofs']} | "
                   f"{r['tangent']} | {r['residual_ms']:.1f} | {r['contact_ms']:.1f} | "
                   f"{r['assembly_ms']:.1f} | {formed} | {r['numpy_ms']:.1f} | "
                   f"{r['numpy_ms'] / r['residual_ms']:.2f} |")
    out += ["", "| body model | disks | contact values | pattern entries | pattern build [ms] |",
            "| --- | ---: | ---: | ---: | ---: |"]
    out += [f"| {m} | {d} | {nv} | {ne} | {t:.1f} |" for m, d, nv, ne, t in builds]
    return "\n".join(out)


def bench_two_level(nx=25, ny=50, repeat=5):
    """The two-level solver on the condensed macro specimen's tangent at an elastic state
    (the first system of a load step), with K split into the disks' stiffness and the rest
    (``K = S + K_c``) and without (``CoarseSpace.stiffness`` empty), for one and two
    right-hand sides (the path-following Newton's): median time of ``repeat`` solves, each
    of a new tangent (``K_c`` scaled by 1 + 1e-12 k: the coarse matrix formed again), the
    iterations, the largest normwise backward error and the largest difference between the
    two answers relative to the largest entry. The first solve of each (the coarse
    ordering, once per run) is not timed."""
    from fem_contact.interfaces.config import load_case
    from fem_contact.kernels.two_level import CoarseSpace, TwoLevelSolver

    case = load_case(MACRO, specimen_overrides(nx, ny) + ['bodies.specimen.model="condensed"',
                                                          "output.vtk=false"])
    sc, free, U, _ = elastic_state(case)
    U1 = 1.01 * U
    U1[free] = U[free]
    R, K, _ = sc.residual(U1)
    K = K[free][:, free].tocsr()
    b = -R[free]
    B = np.column_stack([b, np.random.default_rng(0).standard_normal(len(b)) * np.abs(b).max()])
    space = sc.coarse_space(free)
    S = TwoLevelSolver(space)._S
    Kc = (K - S).tocsr()
    variants = {"split": space, "not split": CoarseSpace(space.P, space.blocks)}

    def timed(solver, call):
        """``call(solver, Kk)`` on ``repeat`` new tangents (``K_c`` scaled by 1 + 1e-12 k):
        median time, median iterations, the last answer and tangent."""
        times, its, x, Kk = [], [], None, None
        for k in range(repeat):
            Kk = (S + Kc * (1.0 + 1e-12 * (k + 1))).tocsr()
            t0 = time.perf_counter()
            x = call(solver, Kk)
            times.append(time.perf_counter() - t0)
            its.append(solver.iterations[-1])
        return 1e3 * statistics.median(times), int(np.median(its)), x, Kk

    rows, answers = [], {}
    for rhs in (1, 2):
        bb = B[:, 0] if rhs == 1 else B
        for name, space_v in variants.items():
            solver = TwoLevelSolver(space_v)
            solver.solve(K, bb)  # the coarse matrix' ordering, once per run: not timed
            t_ms, its, x, Kk = timed(solver, lambda s_, K_, bb=bb: s_.solve(K_, bb))
            X = x.reshape(len(b), -1)
            Bm = bb.reshape(len(b), -1)
            eta = max(float(np.linalg.norm(Kk @ X[:, j] - Bm[:, j])
                            / (np.linalg.norm(abs(Kk) @ np.abs(X[:, j]))
                               + np.linalg.norm(Bm[:, j]))) for j in range(X.shape[1]))
            answers[name, rhs] = X
            rows.append({"variant": name, "rhs": rhs, "time_ms": t_ms,
                         "iterations": its, "eta": eta,
                         "fallbacks": solver.n_fallbacks, "K_entries": int(K.nnz),
                         "Kc_entries": int(Kc.nnz) if name == "split" else int(K.nnz)})
    for r in rows:
        a, w = answers["split", r["rhs"]], answers["not split", r["rhs"]]
        r["difference"] = float(np.abs(a - w).max() / np.abs(w).max())
        ref = next(q for q in rows if q["rhs"] == r["rhs"] and q["variant"] == "not split")
        r["ratio"] = r["time_ms"] / ref["time_ms"]
    # the path following's bordered system [K q; c^T d] in one run (solve_bordered), against
    # its two columns (the "split, 2" row): q the second right-hand side, c a mean
    # displacement of 50 unknowns; ratio and difference against the two columns' answer
    q, c = B[:, 1], np.zeros(len(b))
    c[np.random.default_rng(1).choice(len(b), 50, replace=False)] = 1.0 / 50
    d, h = 0.3, 1e-3 * float(np.abs(B[:, 1]).max()) / float(np.abs(Kc.diagonal()).max())
    solver = TwoLevelSolver(space)
    solver.solve(K, b)
    t_ms, its, xt, Kk = timed(solver, lambda s_, K_: s_.solve_bordered(K_, q, c, d, b, h))
    ab = TwoLevelSolver(space).solve(Kk, np.column_stack([b, -q]))
    t2 = (h - float(c @ ab[:, 0])) / (d + float(c @ ab[:, 1]))
    x2 = ab[:, 0] + ab[:, 1] * t2
    A = sp.bmat([[Kk, q[:, None]], [c[None, :], np.array([[d]])]]).tocsr()
    X = np.append(*xt)
    bb = np.append(b, h)
    two = next(r for r in rows if r["rhs"] == 2 and r["variant"] == "split")
    rows.append({"variant": "split, bordered", "rhs": "[K q; c d]",
                 "time_ms": t_ms, "iterations": its,
                 "eta": float(np.linalg.norm(A @ X - bb) / (np.linalg.norm(abs(A) @ np.abs(X))
                                                            + np.linalg.norm(bb))),
                 "fallbacks": solver.n_bordered_fallbacks, "Kc_entries": int(Kc.nnz),
                 "difference": float(np.abs(xt[0] - x2).max() / np.abs(x2).max()),
                 "ratio": t_ms / two["time_ms"]})
    # the same bordered system as an inexact Newton's first iteration asks for it
    # (newton._linear_tol with R_0 = f and the default etol: sqrt(etol) |f|; the
    # constraint's row to LINEAR_FORCING of its tolerance, its scale h): ratio and
    # difference against the bordered row's exact answer
    from fem_contact.kernels import newton as nw

    exact_ms, x_exact = t_ms, X
    solver = TwoLevelSolver(space)
    solver.solve(K, b)
    atol = (nw._linear_tol(solver, nw.NewtonOptions(), np.inf, float(np.linalg.norm(b))),
            nw.LINEAR_FORCING * nw.G_RTOL * abs(h))
    t_ms, its, xt, Kk = timed(solver, lambda s_, K_: s_.solve_bordered(K_, q, c, d, b, h,
                                                                    atol=atol))
    X = np.append(*xt)
    rows.append({"variant": "split, bordered, inexact", "rhs": "[K q; c d]",
                 "time_ms": t_ms, "iterations": its,
                 "eta": float(np.linalg.norm(A @ X - bb) / (np.linalg.norm(abs(A) @ np.abs(X))
                                                            + np.linalg.norm(bb))),
                 "fallbacks": solver.n_bordered_fallbacks, "Kc_entries": int(Kc.nnz),
                 "difference": float(np.abs(X - x_exact).max() / np.abs(x_exact).max()),
                 "ratio": t_ms / exact_ms})
    out = [f"two-level solver, {nx} x {ny} condensed disks, {len(b)} unknowns, "
           f"median of {repeat} (the bordered row: ratio and difference against the split "
           "K's two columns, t eliminated; the inexact one: against the bordered row, solved "
           "to |r| <= 1e-8 |b|, an inexact Newton's first iteration)", "",
           "| K | right-hand sides | time [ms] | ratio | iterations | backward error | "
           "difference | fallbacks | entries of K (K_c) |",
           "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for r in rows:
        out.append(f"| {r['variant']} | {r['rhs']} | {r['time_ms']:.1f} | {r['ratio']:.2f} | "
                   f"{r['iterations']} | {r['eta']:.1e} | {r['difference']:.1e} | "
                   f"{r['fallbacks']} | {r['Kc_entries']} |")
    return "\n".join(out)


def bench_updates(nx=25, ny=50, disks=(1, 4, 16, 48), repeat=5):
    """Low-rank updates of kept factors (DirectSolver._updated) on the rigid macro
    specimen's tangent: K0 at an elastic state, K1 with ``m`` disks moved by 1e-10 m at
    random (their bonds yield or soften: the tangent changes in their rows and columns,
    ``|S|`` unknowns). Median of ``repeat``: a new factorisation of K1 and its solve (two
    right-hand sides, the path-following Newton's; the ordering kept, as in a run), the
    update's first solve of K1 (the columns of K0^-1 for S computed in it), and a second
    update on the same unknowns (K0 + 1.01 (K1 - K0): a next iteration, columns kept); the
    largest difference from the new factorisation's answer relative to its largest entry,
    and the relative residual of the update. ``by rows``: the second update with the
    matrices given as CSR (as the stepper's tangents are: compared and updated by rows,
    no conversion to CSC)."""
    from fem_contact.interfaces.config import load_case
    from fem_contact.kernels.newton import DirectSolver

    case = load_case(MACRO, specimen_overrides(nx, ny) + ["output.vtk=false"])
    sc, free, U, solver = elastic_state(case)
    _, K, _ = sc.residual(U)
    K0 = K[free][:, free].tocsc()
    rng = np.random.default_rng(0)
    B = rng.standard_normal((len(free), 2))
    rows = []
    for m in disks:
        U1 = U.copy()
        moved = free[rng.choice(len(free), 3 * m, replace=False)]
        U1[moved] += 1e-10 * rng.standard_normal(len(moved))
        _, K1, _ = sc.residual(U1)
        K1 = K1[free][:, free].tocsc()
        K1b = (K0 + 1.01 * (K1 - K0)).tocsc()
        t_new, t_up, t_up2, t_rows = [], [], [], []
        K0r, K1r, K1br = K0.tocsr(), K1.tocsr(), K1b.tocsr()
        for _ in range(repeat):
            d = DirectSolver("auto")
            d.ordering = solver.ordering
            d.low_rank = False
            t0 = time.perf_counter()
            x_new = d.solve(K1, B)
            t_new.append(time.perf_counter() - t0)
            u = DirectSolver("auto")
            u.ordering = solver.ordering
            u.solve(K0, B)  # the kept factors
            t0 = time.perf_counter()
            x_up = u.solve(K1, B)
            t_up.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            u.solve(K1b, B)
            t_up2.append(time.perf_counter() - t0)
            ur = DirectSolver("auto")
            ur.ordering = solver.ordering
            ur.solve(K0r, B)
            ur.solve(K1r, B)
            t0 = time.perf_counter()
            ur.solve(K1br, B)
            t_rows.append(time.perf_counter() - t0)
        r, c, _ = sp.find(K1 - K0)
        res = float(np.max(np.linalg.norm(K1 @ x_up - B, axis=0) / np.linalg.norm(B, axis=0)))
        rows.append({"disks": m, "S": len(np.union1d(r, c)), "new": statistics.median(t_new),
                     "up": statistics.median(t_up), "up2": statistics.median(t_up2),
                     "rows": statistics.median(t_rows),
                     "updates": u.n_updates, "diff": float(np.abs(x_up - x_new).max()
                                                           / np.abs(x_new).max()),
                     "res": res})
    out = [f"low-rank updates, {nx} x {ny} rigid disks, {len(free)} unknowns, 2 right-hand "
           f"sides, median of {repeat}", "",
           "| disks moved | unknowns changed | factorise + solve [ms] | update, first [ms] | "
           "ratio | update, columns kept [ms] | ratio | the same, by rows [ms] | difference | "
           "residual |",
           "| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for q in rows:
        out.append(f"| {q['disks']} | {q['S']} | {1e3 * q['new']:.2f} | {1e3 * q['up']:.2f} | "
                   f"{q['up'] / q['new']:.2f} | {1e3 * q['up2']:.2f} | "
                   f"{q['up2'] / q['new']:.2f} | {1e3 * q['rows']:.2f} | {q['diff']:.1e} | "
                   f"{q['res']:.1e} |")
    return "\n".join(out)


def bench_triangular(nx=25, ny=50, columns=(1, 2, 4, 16, 64), repeat=30):
    """Solves with the factors of the rigid macro specimen's tangent (at an elastic state,
    the "auto" ordering and equilibration): SuperLU's own solve (on one BLAS thread, as the
    low-rank updates called it for their columns before the compiled solve: its rounding
    then does not depend on the thread count) against the compiled block solve
    (kernels/triangular_jit.py) on blocks of ``columns`` random right-hand sides and
    on 16 unit columns (a low-rank update's new columns of K0^-1); medians of ``repeat``
    solves, the two timed alternately; the largest difference of the answers over the
    largest entry, and the compiled answer's relative residual."""
    from fem_contact.interfaces.config import load_case
    from fem_contact.kernels.newton import DirectSolver, _nested_dissection, _one_blas_thread

    case = load_case(MACRO, specimen_overrides(nx, ny) + ["output.vtk=false"])
    sc, free, U, _ = elastic_state(case)
    _, K, _ = sc.residual(U)
    K0 = K[free][:, free].tocsc()
    d = DirectSolver("auto")
    d._perm = _nested_dissection(K0)
    solve = d._factorise(K0)
    n = K0.shape[0]
    rng = np.random.default_rng(0)
    cases = [(f"{k} random", rng.standard_normal((n, k))) for k in columns]
    E = np.zeros((n, 16))
    E[rng.choice(n, 16, replace=False), np.arange(16)] = 1.0
    cases.append(("16 unit", E))
    solve.block(cases[0][1])  # made (and compiled) before the timing
    rows = []
    for label, B in cases:
        t_lu, t_jit = [], []
        for _ in range(repeat):
            t0 = time.perf_counter()
            with _one_blas_thread():
                x_lu = solve(B)
            t1 = time.perf_counter()
            x_jit = solve.block(B)
            t_jit.append(time.perf_counter() - t1)
            t_lu.append(t1 - t0)
        k = B.shape[1]
        rows.append({"rhs": label, "lu": statistics.median(t_lu),
                     "jit": statistics.median(t_jit),
                     "diff": float(np.abs(x_jit - x_lu).max() / np.abs(x_lu).max()),
                     "res": float(np.max(np.linalg.norm(K0 @ x_jit - B, axis=0)
                                         / np.linalg.norm(B, axis=0))), "k": k})
    out = [f"solves with the factors of {nx} x {ny} rigid disks' tangent ({n} unknowns, "
           f"{d.fill} entries in L + U), median of {repeat}", "",
           "| right-hand sides | SuperLU's solve [ms] | per column [ms] | compiled block "
           "solve [ms] | per column [ms] | ratio | difference | residual |",
           "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for q in rows:
        out.append(f"| {q['rhs']} | {1e3 * q['lu']:.3f} | {1e3 * q['lu'] / q['k']:.3f} | "
                   f"{1e3 * q['jit']:.3f} | {1e3 * q['jit'] / q['k']:.3f} | "
                   f"{q['jit'] / q['lu']:.2f} | {q['diff']:.1e} | {q['res']:.1e} |")
    return "\n".join(out)


SNAPSHOT_THRESHOLDS = (0.9, 0.6)  # vtu.INCOMPRESSIBLE: before the fifteenth session, now


def bench_snapshot(models=("rigid", "condensed"), nx=25, ny=50, repeat=5,
                   thresholds=SNAPSHOT_THRESHOLDS):
    """One VTK snapshot of the macro specimen (its bodies and its contact points, as ``run``
    writes them every ``output.vtk_every`` steps) at an elastic state, for each body model
    and each ``vtu.INCOMPRESSIBLE`` (an array whose first block zlib shrinks to more than it
    is stored): the time to make the grids and to encode and write each file, median of
    ``repeat`` snapshots (each of new displacements, 1 + 1e-3 k times the elastic ones, so
    that only the mesh's encodings are reused, as in a run), and the files' size. Written
    in this thread alone: in a run the output thread shares the machine with the solver
    (the condensed compression's thread spent 46 s of CPU at 0.9, 19 s at 0.6)."""
    from fem_contact.interfaces import runner, vtu
    from fem_contact.interfaces.config import load_case
    from fem_contact.interfaces.output import vtu_arrays

    rows = []
    old = vtu.INCOMPRESSIBLE
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "snapshot.vtu"
        for model in models:
            case = load_case(MACRO, specimen_overrides(nx, ny)
                             + [f'bodies.specimen.model="{model}"'])
            sc, _, U_el, _ = elastic_state(case)
            passes = list(sc.interfaces)
            for th in thresholds:
                vtu.INCOMPRESSIBLE = th
                vtu._ENCODINGS = vtu._Encodings()  # nothing kept from another threshold
                make = {"bodies": [], "contacts": []}
                write = {"bodies": [], "contacts": []}
                size = {}
                try:
                    for k in range(repeat + 2):  # two first: the mesh's encodings kept
                        U = (1.0 + 1e-3 * k) * U_el
                        sc.residual(U, tangent=False)
                        Uc = sc.contact_U(U)
                        t0 = time.perf_counter()
                        grids = {"bodies": runner._bodies_grid(sc, U)}
                        t1 = time.perf_counter()
                        grids["contacts"] = runner._points_grid(
                            [p.point_data(Uc) for p in passes])
                        t2 = time.perf_counter()
                        times = {"bodies": t1 - t0, "contacts": t2 - t1}
                        for name, g in grids.items():
                            t3 = time.perf_counter()
                            with open(path, "wb") as fh:
                                vtu.write_vtu(fh, *vtu_arrays(g))
                            dt = time.perf_counter() - t3
                            if k >= 2:
                                make[name].append(times[name])
                                write[name].append(dt)
                            size[name] = path.stat().st_size
                finally:
                    vtu.INCOMPRESSIBLE = old
                    vtu._ENCODINGS = vtu._Encodings()
                for name in ("bodies", "contacts"):
                    g = grids[name]
                    rows.append({"model": model, "file": name, "threshold": th,
                                 "points": g.n_points,
                                 "make_ms": 1e3 * statistics.median(make[name]),
                                 "write_ms": 1e3 * statistics.median(write[name]),
                                 "MB": size[name] / 1e6})
    out = ["| body model | file | points | stored above | grids [ms] | encode + write [ms] "
           "| size [MB] |", "| --- | --- | ---: | ---: | ---: | ---: | ---: |"]
    for r in rows:
        out.append(f"| {r['model']} | {r['file']} | {r['points']} | {r['threshold']:.2f} | "
                   f"{r['make_ms']:.1f} | {r['write_ms']:.1f} | {r['MB']:.2f} |")
    return "\n".join(out)
