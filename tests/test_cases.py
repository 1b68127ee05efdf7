"""End-to-end runs of the shipped cases (DESIGN 3 output contract, DESIGN 4 verification).

Every ``cases/**/*.toml`` is discovered by glob, so a new case is covered by the generic
checks (exit 0, status completed, every result file, readable VTK series) without editing
this file. Skipped: files under a ``hard/`` or ``slow/`` folder of ``cases/``, and files with
a comment line ``# pytest: slow`` (set ``FEM_CONTACT_RUN_SLOW=1`` to run those too).

Each case is run ONCE per session, through the CLI in-process
(``cli.main(["run", CASE, "--out", DIR, "--quiet"])``), lazily, by conftest.py's
``shipped_run`` (shared with test_tuff_micro.py and test_resume.py, across xdist workers);
every test then checks that one output folder.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
CASES = REPO / "cases"
SKIP_DIRS = {"hard", "slow"}
SLOW_MARK = re.compile(r"^#\s*pytest:\s*slow\b", re.MULTILINE)
RUN_SLOW = os.environ.get("FEM_CONTACT_RUN_SLOW", "") not in ("", "0")

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _discover():
    params = []
    for path in sorted(CASES.rglob("*.toml")):
        rel = path.relative_to(CASES)
        if SKIP_DIRS & set(rel.parts[:-1]):
            continue
        marks = []
        if SLOW_MARK.search(path.read_text(encoding="utf-8")):
            marks.append(pytest.mark.slow)
            if not RUN_SLOW:
                marks.append(pytest.mark.skip(reason="case marked '# pytest: slow'"))
        params.append(pytest.param(path, id=rel.with_suffix("").as_posix(), marks=marks))
    return params


SHIPPED = _discover()


def test_shipped_cases_are_discovered():
    names = {p.id for p in SHIPPED}
    assert {"hertz_disk_on_block", "hertz_two_disks", "disk_drag"} <= names, names


# --------------------------------------------------------------------------- one run per case


@pytest.fixture(scope="module")
def case_runs(shipped_run):
    """``get(path) -> ShippedRun``: the case run from the CLI the first time any test of the
    session asks for it (conftest.py ``shipped_run``), then the same run; a failed run is
    kept too, not run again."""
    return shipped_run


def _named(name: str) -> Path:
    path = CASES / f"{name}.toml"
    assert path.is_file(), f"shipped case {path} is missing"
    return path


# --------------------------------------------------------------------------- generic checks


@pytest.mark.parametrize("path", SHIPPED)
def test_case_runs_and_writes_every_result_file(case_runs, path):
    run = case_runs(path).require_ok()
    assert "Traceback" not in run.stderr
    assert "completed" in run.stdout
    s = run.summary
    assert s["status"] == "completed", s
    assert s["steps"] >= 1
    for name in ("summary.json", "history.csv", "newton.csv", "bodies.pvd", "contacts.pvd"):
        assert (run.out / name).is_file(), f"{run.name}: {name} missing"
    pngs = sorted(run.out.glob("*.png"))
    assert pngs, f"{run.name}: no PNG plot"
    for p in pngs:
        assert p.read_bytes()[:8] == PNG_SIGNATURE, f"{p} is not a PNG"
    if run.case.output.curve is not None:
        assert (run.out / "curve.png").is_file()

    # history.csv: one row per converged step, in time order, ending at end_time (with
    # path following the pseudo-time is the load factor, which falls on a snap-back; a
    # specimen's stop criterion may end the run before end_time)
    h = run.history
    assert list(h["step"]) == list(range(1, s["steps"] + 1))
    t = h["time"]
    if run.case.solver.path is None:
        assert np.all(np.diff(t) > 0)
    stop = getattr(run.case.specimen, "stop_fraction", None) if run.case.specimen else None
    if stop is None:
        assert t[-1] == pytest.approx(run.case.loading.end_time, rel=1e-12)
    else:
        assert s["specimen"]["final_over_peak"] < stop, s["message"]
    assert s["end_time"] == pytest.approx(t[-1], rel=1e-12)
    for col, arr in h.items():
        assert np.all(np.isfinite(np.asarray(arr, dtype=float))), f"history.csv {col} not finite"

    # newton.csv: every iteration, with residual norms and line-search factor
    n = run.newton
    for col in ("step", "attempt", "iteration", "residual", "rel_residual", "alpha"):
        assert col in n, f"newton.csv lacks {col!r}"
    assert set(np.unique(n["step"])) == set(range(1, s["steps"] + 1))
    assert s["newton_iterations"] >= int(np.sum(h["iterations"]))


@pytest.mark.parametrize("path", SHIPPED)
def test_case_vtk_series_open_with_pyvista(case_runs, path):
    pv = pytest.importorskip("pyvista")
    run = case_runs(path).require_ok()
    out_opts = run.case.output
    if not out_opts.vtk:
        pytest.skip(f"{run.name} has output.vtk = false")
    s, h = run.summary, run.history
    written = [i for i, step in enumerate(h["step"]) if step % out_opts.vtk_every == 0]
    n_nodes = sum(b["nodes"] for b in s["bodies"].values())
    # assemblies of rigid disks: stress is not computed (NaN), only on them
    rigid = any(getattr(b, "type", None) == "assembly" and b.model == "rigid"
                for b in run.case.bodies.values())
    if rigid:
        assert all(getattr(b, "type", None) == "assembly" for b in run.case.bodies.values())

    for series, arrays in (("bodies", ("displacement", "stress", "von_mises")),
                           ("contacts", ("gap", "sigma_n", "tau", "force"))):
        reader = pv.get_reader(str(run.out / f"{series}.pvd"))
        assert reader.number_time_points == len(written) == s["steps"] // out_opts.vtk_every
        # the load factor, or with path following the step number (docs/outputs.md)
        times = (h["time"][written] if run.case.solver.path is None
                 else np.asarray(h["step"], dtype=float)[written])
        np.testing.assert_allclose(reader.time_values, times, rtol=1e-12)
        for tp in sorted({0, reader.number_time_points - 1}):
            reader.set_active_time_point(tp)
            data = reader.read()
            grid = data[0] if isinstance(data, pv.MultiBlock) else data
            assert grid is not None and grid.n_points > 0, f"{series} @ {tp}: empty grid"
            for name in arrays:
                assert name in grid.point_data, (
                    f"{run.name} {series}.pvd lacks point array {name!r}; "
                    f"has {list(grid.point_data)}")
                a = np.asarray(grid.point_data[name])
                assert a.shape[0] == grid.n_points
                if series == "bodies" and name != "displacement" and rigid:
                    assert np.all(np.isnan(a)), f"{series}.{name}: rigid grains have no stress"
                    continue
                assert np.all(np.isfinite(a)), f"{series}.{name} not finite"
            if series == "contacts" and any(
                    law.type == "elastoplastic" for law in run.case.laws.values()):
                # the law's history per contact point (issue 3: written to VTK)
                for name in ("eps_n_p", "alpha_c", "alpha_tn", "alpha_s", "eps_t_p",
                             "bonded", "broken", "flags"):
                    assert name in grid.point_data, f"{run.name} contacts lack {name!r}"
            if series == "bodies":
                assert grid.n_points == n_nodes
                assert grid.point_data["displacement"].shape == (n_nodes, 3)
                assert grid.point_data["stress"].shape == (n_nodes, 4)
                assert rigid or np.all(np.asarray(grid.point_data["von_mises"]) >= 0)


# --------------------------------------------------------------------------- key numbers


@pytest.mark.parametrize(("name", "tol"), [("hertz_disk_on_block", 0.01),
                                           ("hertz_two_disks", 0.015)])
def test_hertz_cases_match_hertz(case_runs, name, tol):
    run = case_runs(_named(name)).require_ok()
    hz = run.summary.get("hertz")
    assert hz is not None and "error" not in hz, hz
    assert abs(hz["a_rel_error"]) <= tol, hz
    assert abs(hz["p0_rel_error"]) <= tol, hz
    # the errors are what they claim to be
    assert hz["a_rel_error"] == pytest.approx(hz["a_computed"] / hz["a_analytic"] - 1, abs=1e-9)
    assert hz["p0_rel_error"] == pytest.approx(hz["p0_computed"] / hz["p0_analytic"] - 1,
                                               abs=1e-9)
    # global equilibrium of the last step: the prescribed groups' reactions balance
    h = run.history
    fy = [h[c][-1] for c in h if c.endswith(".fy")]
    assert len(fy) >= 2 and max(abs(f) for f in fy) > 0
    assert abs(sum(fy)) <= 1e-6 * max(abs(f) for f in fy)


def test_disk_drag_reaches_the_coulomb_limit(case_runs):
    run = case_runs(_named("disk_drag")).require_ok()
    case = run.case
    mu = case.laws[case.contacts["disk_block"].law].mu
    assert mu == pytest.approx(0.3)
    h = run.history

    # end of the drag: every closed contact node slips, and F_t = mu F_n
    closed, slip = int(h["disk_block.closed"][-1]), int(h["disk_block.slip"][-1])
    assert closed > 0
    assert slip == closed, f"{slip} of {closed} closed nodes slip"
    fx, fy = h["disk.load.fx"][-1], h["disk.load.fy"][-1]
    ratio = abs(fx / fy)
    assert ratio == pytest.approx(mu, rel=0.02), f"|fx/fy| = {ratio:.5f}, mu = {mu}"
    assert h["disk.load.ux"][-1] == pytest.approx(4e-5)  # the drag was applied

    # end of the pressing (t = 1.0, an amplitude breakpoint, so a step lands on it)
    i = np.flatnonzero(np.isclose(h["time"], 1.0, rtol=0, atol=1e-12))
    assert len(i) == 1, f"no history row at t = 1.0: {h['time']}"
    i = int(i[0])
    assert h["disk.load.ux"][i] == 0.0
    assert h["disk_block.closed"][i] > 0
    assert abs(h["disk.load.fx"][i] / h["disk.load.fy"][i]) < 0.01


# --------------------------------------------------------------------------- Newton


EPS = float(np.finfo(float).eps)
ROUNDOFF = 1e3 * EPS  # |R| below ROUNDOFF * force scale is round-off, not Newton progress
ASYMPTOTIC = 1e-2  # r / r_0 below which an iterate is taken to be in Newton's basin
MIN_ORDER = 1.6


@dataclass
class StepOrder:
    step: int
    attempt: int
    iteration: int | None  # k of the triple (r_{k-2}, r_{k-1}, r_k) that decided
    order: float | None
    kind: str  # "decisive", "lower bound" or "skipped: <why>"
    residuals: tuple  # r / r_0 of the attempt, for the report


def newton_orders(cols, *, min_order=MIN_ORDER, asymptotic=ASYMPTOTIC, roundoff=ROUNDOFF):
    """Observed order of convergence of the final (converged) attempt of each step.

    ``cols``: newton.csv as read by ``read_history``. The estimate for a triple of
    consecutive residuals is ``q = log(r_k/r_{k-1}) / log(r_{k-1}/r_{k-2})`` (2 for Newton
    with a Lipschitz tangent, 1 for a linearly convergent method).

    How a step is judged, and why:

    * Only the last attempt of a step is used: earlier attempts were cut back.
    * A triple counts only when BOTH r_{k-2} and r_{k-1} are below ``asymptotic * r_0``
      (r_0: the attempt's first residual). The estimate assumes r_{j+1} = C r_j^2 with one C
      over both pairs; an r_{k-2} from the global phase (active-set changes, line search, or
      one nearly exact step of a nearly linear problem) breaks that. Example (code of
      2026-12-13): hertz_disk_on_block step 4 had r/r_0 = 1, 0.52, 5.1e-6, 4.9e-9, and
      (0.52, 5.1e-6, 4.9e-9) gives q = 0.6, while continuing that step (rtol = 1e-30,
      atol = 1e-9) gave r/r_0 = 2.7e-14 next, q >= 1.74: it was quadratic all along.
    * Round-off. The floor of |R| is set by the size of the force terms summed into R
      (about E t |u| per term: the whole displacement, not the increment), not by the
      reaction forces: with the reaction-force ``ref`` of newton.py, 1e3 eps * ref
      (= ``rel_residual <= 1e3 eps``) is AT the observed floor (hertz step 1 stalls at
      |R| = 2e-10 = 1.4e-13 * ref when driven on). The floor used is therefore
      ``roundoff * max(ref_k, r_0 * t / dt)``, ``ref_k = residual / rel_residual`` and
      ``r_0 * t / dt`` the residual the whole prescribed displacement would make (r_0 is
      proportional to the increment dt). Measured floors are 15 to 60 times below it.
    * r_{k-1} must be above the floor, else the triple says nothing.
    * If r_k is above the floor the triple is *decisive*: q must be >= ``min_order``.
      If r_k is at the floor, the computed r_k is larger than the exact one, so q is only a
      *lower bound*: q >= ``min_order`` is a pass, anything else is inconclusive, and the
      previous triple is tried (disk_drag step 11: 2.2e-4 -> 8.4e-10 hits the floor with
      q = 1.36, and the triple before it gives q = 2.63).
    * The last conclusive triple of the step decides; a step with none is skipped (e.g. a
      step that converges in one or two iterations because the contact state was right).
    """
    out = []
    step_col, att_col = np.asarray(cols["step"]), np.asarray(cols["attempt"])
    t_prev = 0.0
    for s in np.unique(step_col):
        sel = step_col == s
        a = att_col[sel].max()
        sel &= att_col == a
        order = np.argsort(np.asarray(cols["iteration"])[sel], kind="stable")
        r = np.asarray(cols["residual"], dtype=float)[sel][order]
        rel = np.asarray(cols["rel_residual"], dtype=float)[sel][order]
        t = float(np.asarray(cols["time"], dtype=float)[sel][0])
        r0 = r[0]
        ref = np.where(rel > 0, r / np.where(rel > 0, rel, 1.0), 0.0)
        scale = r0 * t / (t - t_prev) if t > t_prev else r0
        floor = roundoff * np.maximum(ref, scale)
        t_prev = t
        res = StepOrder(int(s), int(a), None, None, "skipped: no triple in Newton's basin",
                        tuple(r / r0))
        for k in range(len(r) - 1, 1, -1):
            ra, rb, rc = r[k - 2], r[k - 1], r[k]
            if not (ra <= asymptotic * r0 and rb <= asymptotic * r0):
                continue
            if rb <= floor[k - 1]:
                continue
            if rc == 0.0:
                q = math.inf
            elif rb >= ra or rc <= 0 or not math.isfinite(rc):
                q = -math.inf  # no progress in the basin: not Newton
            else:
                q = math.log(rc / rb) / math.log(rb / ra)
            if rc > floor[k]:
                res = StepOrder(int(s), int(a), k, q, "decisive", tuple(r / r0))
                break
            if q >= min_order:
                res = StepOrder(int(s), int(a), k, q, "lower bound", tuple(r / r0))
                break
        out.append(res)
    return out


def _synthetic(rel):
    rel = np.asarray(rel, dtype=float)
    n = len(rel)
    return {"step": np.ones(n, int), "attempt": np.zeros(n, int), "iteration": np.arange(n),
            "time": np.ones(n), "residual": 1e4 * rel, "rel_residual": rel}


def test_order_check_itself():
    """The Newton check must be able to fail: linear convergence is caught, quadratic
    passes, round-off tails neither pass nor fail on their own."""
    quad = [1.0, 0.3, 5e-3, 1.25e-4, 7.8e-8, 3.0e-14]  # r_{k+1} = 5 r_k^2, floor at the end
    (o,) = newton_orders(_synthetic(quad))
    assert o.kind == "lower bound" and o.order == pytest.approx(2.0, abs=0.05)

    linear = [1.0] + list(5e-2 ** np.arange(1, 8))  # r_{k+1} = 0.05 r_k
    (o,) = newton_orders(_synthetic(linear))
    assert o.kind == "decisive" and o.order == pytest.approx(1.0) and o.order < MIN_ORDER

    stalled = [1.0, 4e-3, 8e-5, 3.2e-8, 1e-14, 9e-15]  # last triple is pure round-off
    (o,) = newton_orders(_synthetic(stalled))
    assert o.iteration == 4 and o.order >= MIN_ORDER

    (o,) = newton_orders(_synthetic([1.0, 0.7, 1e-10]))  # one exact step: nothing to judge
    assert o.kind.startswith("skipped")

    stagnating = [1.0, 1e-3, 9e-4, 8.9e-4]
    (o,) = newton_orders(_synthetic(stagnating))
    assert o.kind == "decisive" and o.order < MIN_ORDER


@pytest.mark.parametrize(("name", "min_judged"), [("hertz_disk_on_block", 2), ("disk_drag", 3)])
def test_newton_converges_quadratically(case_runs, name, min_judged):
    """For every step, the last conclusive triple of residuals in Newton's basin shows an
    observed order >= 1.6 (see :func:`newton_orders` for what is judged and what is
    skipped). At least ``min_judged`` steps must be judged, so the check is never vacuous."""
    run = case_runs(_named(name)).require_ok()
    orders = newton_orders(run.newton)
    assert len(orders) == run.summary["steps"]
    judged = [o for o in orders if o.order is not None]
    report = "\n".join(
        f"step {o.step} (attempt {o.attempt}): {o.kind}"
        + (f", q = {o.order:.2f} at k = {o.iteration}" if o.order is not None else "")
        + "  r/r0 = " + " ".join(f"{x:.1e}" for x in o.residuals)
        for o in orders)
    assert len(judged) >= min_judged, f"only {len(judged)} steps could be judged:\n{report}"
    bad = [o for o in judged if not o.order >= MIN_ORDER]
    assert not bad, f"observed order < {MIN_ORDER}:\n{report}"
