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

``solvers`` times the linear solvers of the Newton iterations (``solver.linear_solver``,
:class:`fem_contact.kernels.newton.DirectSolver`) on the Hertz tangent and on synthetic
disk-assembly matrices: factorisation + solve on a known and on a new sparsity pattern
(medians of ``--repeat``), the first solve apart, the ratios to "auto" and the relative
residual of each solution; methods not installed get one row saying so
(:func:`bench_solvers`). A second table times whole runs of shipped cases with each solver
(:func:`bench_solver_runs`). See docs/linear_solvers.md.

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


def hertz_tangent_system(case_path=CASE):
    """The Newton system of the first load step of the Hertz case: the tangent at the
    step's converged state on the free DOFs (the contact zone closed), and as right-hand
    side the step's first residual (the out-of-balance force of the applied displacement).
    Returns ``(K, b)``."""
    from fem_contact.interfaces.config import load_case
    from fem_contact.kernels.newton import newton
    from fem_contact.orchestration.build import build

    built = build(load_case(case_path))
    scene = built.scene
    U = np.zeros(scene.n_dofs)
    fixed = np.zeros(scene.n_dofs, dtype=bool)
    t1 = built.steps.dt0
    for p in built.prescribed:
        fixed[p.dofs] = True
        U[p.dofs] = p.ref * (1.0 if p.amplitude is None else float(p.amplitude(t1)))
    free = np.nonzero(~fixed)[0]
    scene.begin_step(np.zeros(scene.n_dofs))

    def fun(uf, tangent=True):
        U[free] = uf
        R, K, info = scene.residual(U, tangent=tangent)
        return R[free], (K[free][:, free] if tangent else None), info

    R0, _, _ = fun(np.zeros(len(free)), tangent=False)
    nr = newton(fun, np.zeros(len(free)), built.newton)
    if not nr.converged:  # pragma: no cover - the shipped case converges
        log.warning("hertz: the first step did not converge (%s)", nr.reason)
    _, K, _ = fun(nr.u)
    return K.tocsr(), -R0


def disk_assembly_system(n_disks, block=96, links=3, seed=0):
    """A synthetic tangent of a disk assembly: ``n_disks`` dense SPD blocks of size
    ``block`` (a condensed elastic disk; 3 for a rigid disk: two translations and a
    rotation) on a 2D grid, each neighbouring pair (right and up) coupled by ``links``
    random springs between a DOF of each (contacts or bonds: symmetric positive
    semi-definite, so K stays SPD). Returns ``(K, b)`` (CSR, random b)."""
    import scipy.sparse as sp

    rng = np.random.default_rng(seed)
    Q, _ = np.linalg.qr(rng.normal(size=(block, block)))
    B = (Q * np.logspace(0, 3, block)) @ Q.T  # condition number 1e3
    B = 0.5 * (B + B.T)
    K = sp.kron(sp.identity(n_disks, format="csr"), sp.csr_matrix(B), format="csr")
    nx = int(np.ceil(np.sqrt(n_disks)))
    ids = np.arange(n_disks)
    pairs = [(i, i + 1) for i in ids if (i + 1) % nx and i + 1 < n_disks]
    pairs += [(i, i + nx) for i in ids if i + nx < n_disks]
    a = np.repeat(np.array(pairs), links, axis=0)
    i = a[:, 0] * block + rng.integers(0, block, len(a))
    j = a[:, 1] * block + rng.integers(0, block, len(a))
    k = rng.uniform(0.1, 1.0, len(a)) * np.linalg.norm(B, 2)
    rows = np.concatenate([i, j, i, j])
    cols = np.concatenate([i, j, j, i])
    vals = np.concatenate([k, k, -k, -k])
    n = n_disks * block
    K = (K + sp.csr_matrix((vals, (rows, cols)), shape=(n, n))).tocsr()
    return K, rng.normal(size=n)


def solver_systems(quick=False):
    """The systems of ``bench solvers``: ``[(label, K, b), ...]``; extend the list (e.g.
    with an assembly's tangent) and pass it to :func:`bench_solvers`."""
    out = [("hertz tangent (step 1)", *hertz_tangent_system())]
    sizes = (400,) if quick else (400, 1250, 5000)
    for block, what in ((96, "elastic"), (3, "rigid")):
        for nd in sizes:
            out.append((f"{nd} {what} disks ({block}x{block} blocks)",
                        *disk_assembly_system(nd, block=block)))
    # the real tangent of the macro specimen (rigid disks: rotations and translations in
    # one matrix, the case the equilibration of "auto" is for)
    from fem_contact.interfaces.bench_specimen import specimen_system

    nx, ny = (10, 20) if quick else (25, 50)
    out.append((f"macro specimen, {nx * ny} rigid disks (tangent)",
                *specimen_system(nx, ny, "rigid")))
    return out


def bench_solvers(systems, methods=("auto", "superlu", "umfpack", "pardiso"), repeat=3):
    """Each linear solver on each ``(label, K, b)`` system; any list of systems will do
    (:func:`solver_systems` gives the shipped ones). Times, each the median of ``repeat``:

    * ``refactor [s]``: factorisation + solve of a matrix whose pattern the solver has seen
      (the ordering of "auto" and the analysis of "pardiso" kept, as in a Newton run);
    * ``new pattern [s]``: the same after a change of the sparsity pattern (contacts
      opening or closing): "pardiso" analyses again, "auto" keeps its ordering (same size),
      so that for the SuperLU methods the two columns time the same operation;
    * ``first [s]``: the first solve of a new solver (METIS ordering of "auto", library
      start-up), once.

    ``ratio`` and ``ratio new`` are the method's time over that of "auto" on the same
    system ("auto" first in ``methods``, else NaN); ``residual`` is |K x - b| / |b| of its
    solution. A method that is not installed gets one row (for all systems) saying so."""
    from fem_contact.errors import SingularTangentError
    from fem_contact.kernels.newton import DirectSolver

    nan = float("nan")
    missing = {}
    for m in methods:
        try:
            DirectSolver(m).release()
        except ImportError as exc:
            missing[m] = str(exc)
            log.info("%s: not installed (%s)", m, exc)
    rows = []
    for label, K, b in systems:
        base = None
        for m in methods:
            if m in missing:
                continue
            row = {"system": label, "n": K.shape[0], "nnz": K.nnz, "method": m}
            solver = DirectSolver(m)
            try:
                t0 = time.perf_counter()
                x = solver.solve(K, b)
                first = time.perf_counter() - t0
                same, new = [], []
                for _ in range(repeat):
                    solver.forget()
                    t0 = time.perf_counter()
                    x = solver.solve(K, b)
                    same.append(time.perf_counter() - t0)
                for _ in range(repeat if m == "pardiso" else 0):
                    solver.release()  # drops the analysis too
                    t0 = time.perf_counter()
                    x = solver.solve(K, b)
                    new.append(time.perf_counter() - t0)
            except SingularTangentError as exc:
                rows.append({**row, **_blank(_SOLVER_COLUMNS), "note": f"failed: {exc}"})
                continue
            finally:
                solver.release()
            t_same = statistics.median(same) if same else first
            t_new = statistics.median(new) if new else t_same
            if m == "auto":
                base = (t_same, t_new)
            rows.append({**row, "refactor [s]": t_same,
                         "ratio": t_same / base[0] if base else nan,
                         "new pattern [s]": t_new, "ratio new": t_new / base[1] if base else nan,
                         "first [s]": first,
                         "residual": float(np.linalg.norm(K @ x - b) / np.linalg.norm(b)),
                         "note": ""})
            log.info("%s", rows[-1])
    for m in missing:
        hint = {"pardiso": "pip install fem_contact[fast]"}.get(m, "pip install scikit-umfpack")
        rows.append({"system": "(all)", "n": "-", "nnz": "-", "method": m,
                     **_blank(_SOLVER_COLUMNS), "note": f"not installed ({hint})"})
    return rows


_SOLVER_COLUMNS = ("refactor [s]", "ratio", "new pattern [s]", "ratio new", "first [s]",
                   "residual")


def _blank(keys):
    return dict.fromkeys(keys, "-")


SOLVER_RUNS = ("hertz_disk_on_block", "disk_drag", "hard/bond_break_many")


def bench_solver_runs(names=SOLVER_RUNS, methods=("auto", "pardiso"), repeat=3):
    """Whole runs (the stepper, no output files) of shipped cases with each installed
    linear solver: steps, Newton iterations, factorisations and reuses, the median wall
    time of ``repeat`` runs and its ratio to "auto", and the largest difference of the
    final displacements from those of "auto" (relative to their largest value)."""
    from fem_contact.interfaces.config import load_case
    from fem_contact.kernels.newton import DirectSolver
    from fem_contact.orchestration.build import build
    from fem_contact.orchestration.stepping import Stepper

    rows = []
    for name in names:
        case = load_case(CASE.parent / f"{name}.toml")
        U_auto, t_auto = None, None
        for m in methods:
            try:
                DirectSolver(m).release()
            except ImportError:
                continue  # bench_solvers says so
            times = []
            for _ in range(repeat):
                b = build(case)  # a new scene: a run changes its history
                st = Stepper(b.scene, b.prescribed, b.newton, b.steps, loads=b.loads)
                st.solver = DirectSolver(m)
                t0 = time.perf_counter()
                res = st.run()
                times.append(time.perf_counter() - t0)
                solver = st.solver
                solver.release()
            med = statistics.median(times)
            if m == "auto":
                U_auto, t_auto = res.U, med
            dU = (float(np.abs(res.U - U_auto).max() / max(np.abs(U_auto).max(), 1e-300))
                  if U_auto is not None else float("nan"))
            rows.append({"case": name, "dofs": b.scene.n_dofs, "method": m,
                         "status": res.status, "steps": res.steps, "newton": res.iterations,
                         "factorisations": solver.n_factorisations,
                         "reuses": solver.n_reuses, "time [s]": med,
                         "ratio": med / t_auto if t_auto else float("nan"),
                         "max dU / max U": dU})
            log.info("%s", rows[-1])
    return rows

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
    elif args.name == "solvers":
        text = (_table(bench_solvers(solver_systems(quick=args.quick), repeat=args.repeat))
                + "\n\n" + _table(bench_solver_runs(repeat=args.repeat)))
    elif args.name == "residual":
        from fem_contact.interfaces import bench_specimen as bs

        models = tuple(args.models.split(",")) if args.models else ("rigid", "condensed")
        text = bs.bench_residual(models, *((10, 20) if args.quick else (25, 50)),
                                 repeat=max(args.repeat, 5))
    elif args.name == "two_level":
        from fem_contact.interfaces import bench_specimen as bs

        text = bs.bench_two_level(*((10, 20) if args.quick else (25, 50)),
                                  repeat=max(args.repeat, 5))
    elif args.name == "updates":
        from fem_contact.interfaces import bench_specimen as bs

        text = bs.bench_updates(*((10, 20) if args.quick else (25, 50)),
                                repeat=max(args.repeat, 5))
    elif args.name == "triangular":
        from fem_contact.interfaces import bench_specimen as bs

        text = bs.bench_triangular(*((10, 20) if args.quick else (25, 50)),
                                   repeat=max(args.repeat, 30))
    elif args.name == "snapshot":
        from fem_contact.interfaces import bench_specimen as bs

        models = tuple(args.models.split(",")) if args.models else ("rigid", "condensed")
        text = bs.bench_snapshot(models, *((10, 20) if args.quick else (25, 50)),
                                 repeat=max(args.repeat, 5))
    elif args.name == "stall":
        from fem_contact.interfaces import bench_specimen as bs

        text = bs.bench_stall(*((6, 12) if args.quick else (10, 20)))
    elif args.name == "contact_mesh":
        from fem_contact.interfaces import bench_specimen as bs

        case = args.case or "tuff_macro_compression"
        model = args.models or "rigid"
        values = bs.CONTACT_MESH[:4] if args.quick else bs.CONTACT_MESH
        text = bs.contact_mesh_table(bs.bench_contact_mesh(case, model, values))
    elif args.name in ("scaling", "specimen", "models"):
        from fem_contact.interfaces import bench_specimen as bs

        models = tuple(args.models.split(",")) if getattr(args, "models", None) else (
            "rigid", "condensed")
        if args.name == "scaling":
            sizes = bs.SIZES[:3] if args.quick else bs.SIZES
            text = bs.scaling_table(*bs.bench_scaling(models, sizes, repeat=args.repeat))
        elif args.name == "specimen":
            cases = ((args.case,) if args.case
                     else ("tuff_macro_compression", "tuff_macro_tension"))
            text = bs.specimen_table(bs.bench_specimen(
                cases, models, repeat=args.repeat, size=(6, 12) if args.quick else None))
        else:
            text = bs.models_table(bs.bench_models())
    else:
        text = _table(bench_nts(repeat=args.repeat))
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    return 0
