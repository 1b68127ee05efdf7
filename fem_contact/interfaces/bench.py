"""Benchmarks: ``fem-contact bench hertz`` (speed against error) and ``bench nts``.

``hertz`` runs ``cases/hertz_disk_on_block.toml`` for P1 and P2 elements on graded and
uniform meshes at three refinements each, and prints one Markdown table: DOFs, wall time
(median of ``--repeat`` runs, meshes already cached, VTK off), Newton iterations, and the
relative errors of the contact half-width and peak pressure against Hertz. Quote medians
and ratios from one run of this command: the machine is shared and noisy.

``nts`` times the batched NTS kinematics + element vectors per pair (the contact kernel).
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
        for label, h in uniform:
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
        rows = bench_hertz(repeat=args.repeat, quick=args.quick)
    else:
        rows = bench_nts(repeat=args.repeat)
    text = _table(rows)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    return 0
