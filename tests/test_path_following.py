"""Path following through snap-back, and the hard cases that need the stepper's remedies.

* A block bonded to a rigid platen by the paper's softening law, soft enough that the
  specimen snaps back (the block gives back more than the contact opens): arc length and
  indirect (opening) control trace the exact series-spring path, the 1D law in the
  contact strain, to round-off, down to where the load factor has fallen by more than half;
  plain displacement control stops at the peak with a reason.
* ``cases/hard/snapback_tension.toml``: two bonded soft disks, the bond unzips node by node.
* ``cases/hard/floating_disk.toml``: a disk held only by initially open contacts.
"""

import re
from pathlib import Path

import numpy as np
import pytest

from fem_contact.interfaces.config import load_case
from fem_contact.interfaces.output import read_history
from fem_contact.interfaces.runner import run_case
from fem_contact.kernels.elastoplastic import law_from_config, uniaxial_path_normal
from fem_contact.kernels.newton import NewtonOptions, newton

REPO = Path(__file__).resolve().parents[1]
BLOCK = REPO / "cases" / "uniform_block.toml"
SNAP = REPO / "cases" / "hard" / "snapback_tension.toml"
FLOAT = REPO / "cases" / "hard" / "floating_disk.toml"
# E = 3 GPa: block stiffness E w t / H = 3e6 N/m < the softening slope of the bond,
# E_n |H'| / (E_n + H') * A / l_n = 9.2e6 N/m: snap-back
SOFT = ["materials.grain.E=3e9", "loading.amplitudes.programme=[[0.0,0.0],[1.0,-60.0]]",
        "output.vtk=false", "output.plots=false"]
SIGMA_Y = 1.13e6


def _run(tmp_path, path, sets, name="out"):
    case = load_case(path, sets)
    summary, code = run_case(case, tmp_path / name)
    return case, summary, code, read_history(tmp_path / name / "history.csv")


def _law_deviation(case, h):
    """Largest |sigma - law(eps_contact)| over the peak: the block is uniform (nu = 0), so
    the contact strain is the specimen strain less the block's own shortening."""
    b = case.bodies["block"]
    E = case.materials[b.material].E
    law = case.laws["tuff"]
    sig = np.asarray(h["specimen.stress"])
    eps = np.asarray(h["specimen.strain"]) - sig * b.height / (E * law.l_n)
    ref = uniaxial_path_normal(law_from_config(law), np.concatenate([[0.0], eps]),
                               bonded=True).sigma_n[1:]
    return float(np.abs(sig - ref).max() / SIGMA_Y)


@pytest.mark.parametrize("path", [
    'solver.path={method="arc_length"}',
    'solver.path={method="indirect",control={"glue.opening"=1.0}}',
])
def test_snap_back_of_a_softening_block_is_traced_exactly(tmp_path, path):
    vtk = ["output.vtk=true", "output.vtk_every=1"] if "arc_length" in path else []
    case, summary, code, h = _run(tmp_path, BLOCK, [*SOFT, path, *vtk])
    assert code == 0, summary["message"]
    assert summary["path_following_from_step"] == 1
    assert _law_deviation(case, h) < 1e-8
    t, s = np.asarray(h["time"]), np.asarray(h["specimen.stress"])
    i = int(np.argmax(s))
    assert s[i] == pytest.approx(SIGMA_Y, rel=0.03)  # peak sampled by the steps
    # snap-back: the prescribed displacement falls to less than half of its peak value
    # while the contact softens to zero stress, then grows again (free separation)
    assert t[i:].min() < 0.5 * t[i]
    assert np.all(np.diff(t[i:int(np.argmin(t[i:])) + i]) <= 1e-12)
    assert abs(s[-1]) < 1e-6 * SIGMA_Y and t[-1] == pytest.approx(1.0)
    if vtk:
        # the load factor falls on the snap-back; ParaView orders a series by its times,
        # which are therefore the step numbers under path following
        pvd = (tmp_path / "out" / "bodies.pvd").read_text()
        times = [float(x) for x in re.findall(r'timestep="([^"]+)"', pvd)]
        files = re.findall(r'file="vtk/bodies_(\d+)\.vtu"', pvd)
        assert len(times) == len(files) > 10
        assert times == [float(int(f)) for f in files]


def test_a_path_step_whose_driving_force_jumps_is_refined(tmp_path):
    """Indirect control of the softening block from 4 ramp steps: path steps so long that
    the stress falls by 0.4 of its peak in one. A path step whose driving force falls by
    more than solver.jump_tolerance (0.25) of its peak is refined, as under displacement
    control: no step falls by more, and the curve is still the exact series-spring path.
    Without refinements the jump is kept and reported; with jump_tolerance = 0 (off) it is
    neither refined nor reported. The same for the last step to end_time, made under load
    control."""
    path = 'solver.path={method="indirect",control={"glue.opening"=1.0}}'
    sets = [*SOFT, path, "loading.steps=4"]

    def largest_drop(h):
        s = np.asarray(h["specimen.stress"])
        return float((-np.diff(s)).max() / s.max())

    case, summary, code, h = _run(tmp_path, BLOCK, sets, "on")
    assert code == 0, summary["message"]
    assert summary["jump_refinements"] >= 1 and not summary["warnings"]
    assert largest_drop(h) <= 0.25
    assert _law_deviation(case, h) < 1e-8
    case, summary, code, h = _run(tmp_path, BLOCK, sets + ["solver.jump_refinements=0"], "kept")
    assert code == 0 and largest_drop(h) > 0.3
    assert any("unstable jump" in w for w in summary["warnings"])
    case, summary, code, h = _run(tmp_path, BLOCK, sets + ["solver.jump_tolerance=0"], "off")
    assert code == 0 and largest_drop(h) > 0.3
    assert summary["jump_refinements"] == 0 and not summary["warnings"]
    # the last step to end_time (load control, from t = 0.35, still elastic, with steps
    # of up to the whole ramp): it went through the peak and the whole softening in one
    # step (the stress 0.54 MPa -> 0, the peak never sampled); now the path goes on first
    last = [*SOFT, path, "solver.growth=4", "loading.max_step=1.0"]
    case, summary, code, h = _run(tmp_path, BLOCK, last, "last")
    assert code == 0 and summary["jump_refinements"] >= 1 and not summary["warnings"]
    assert largest_drop(h) <= 0.25 and np.max(h["specimen.stress"]) > 0.9 * SIGMA_Y
    assert _law_deviation(case, h) < 1e-8
    case, summary, code, h = _run(tmp_path, BLOCK, last + ["solver.jump_tolerance=0"],
                                  "last_off")
    assert code == 0 and largest_drop(h) == pytest.approx(1.0)
    assert np.max(h["specimen.stress"]) < 0.5 * SIGMA_Y


def test_displacement_control_stops_at_the_snap_back_with_a_reason(tmp_path):
    case = load_case(BLOCK, SOFT, drop=["solver.path"])
    summary, code = run_case(case, tmp_path / "out")
    h = read_history(tmp_path / "out" / "history.csv")
    assert code == 1 and summary["status"] == "failed"
    assert "no convergence" in summary["message"]
    # every converged step is kept, and the last is at the peak
    assert len(h["time"]) == summary["steps"] > 10
    assert h["specimen.stress"][-1] == pytest.approx(SIGMA_Y, rel=1e-3)


@pytest.fixture(scope="module")
def snap_indirect(tmp_path_factory):
    return _run(tmp_path_factory.mktemp("snap"), SNAP, [])


def test_two_disk_snap_back_unzips_the_bond(snap_indirect):
    case, summary, code, h = snap_indirect
    assert code == 0, summary["message"]
    t, s = np.asarray(h["time"]), np.asarray(h["specimen.stress"])
    i = int(np.argmax(s))
    assert 0.6e6 < s[i] < 1.17e6  # the bond's edges yield before its centre
    assert t[i:].min() < 0.35 * t[i]  # strong snap-back
    bonded = summary["contact_slave_nodes"]["bond"]
    assert h["bond.broken"][-1] > 0 and h["bond.broken"][-1] == h["bond.broken"].max()
    assert bonded >= h["bond.broken"][-1] >= 15
    assert abs(s[-1]) < 1e-9 * s[i] and t[-1] == pytest.approx(1.0)
    # the crack runs: the number of broken nodes never decreases
    assert np.all(np.diff(h["bond.broken"]) >= 0)


def test_two_disk_snap_back_by_arc_length_agrees(tmp_path, snap_indirect):
    _, _, _, h_ref = snap_indirect
    case, summary, code, h = _run(tmp_path, SNAP, ['solver.path={method="arc_length"}'])
    assert code == 0, summary["message"]
    t, s = np.asarray(h["time"]), np.asarray(h["specimen.stress"])
    tr, sr = np.asarray(h_ref["time"]), np.asarray(h_ref["specimen.stress"])
    assert s.max() == pytest.approx(sr.max(), rel=0.01)
    i, ir = int(np.argmax(s)), int(np.argmax(sr))
    assert t[i:].min() == pytest.approx(tr[ir:].min(), rel=0.05)
    assert h["bond.broken"][-1] == h_ref["bond.broken"][-1]


def test_two_disk_snap_back_under_displacement_control_stops(tmp_path):
    case = load_case(SNAP, drop=["solver.path"])
    summary, code = run_case(case, tmp_path / "out")
    assert code == 1, summary["message"]
    h = read_history(tmp_path / "out" / "history.csv")
    assert len(h["time"]) == summary["steps"] > 5


@pytest.fixture(scope="module")
def floating(tmp_path_factory):
    return _run(tmp_path_factory.mktemp("float"), FLOAT, [])


def test_floating_disk_is_held_by_measured_stabilisation(floating):
    case, summary, code, h = floating
    assert code == 0, summary["message"]
    f_top, f_bot = np.asarray(h["upper.fy"]), np.asarray(h["lower.fy"])
    stab = np.asarray(h["stabilisation.force"])
    final = abs(f_top[-1])
    assert final > 1e3
    # while the disk floats (both gaps open, then pushed by the top platen alone) the
    # platen force is only the springs' reaction
    floating_steps = np.asarray(h["bottom.closed"]) == 0
    assert floating_steps.sum() >= 5
    assert np.abs(f_top[floating_steps]).max() < 1e-6 * final
    # equilibrium of the disk: the platens' reactions balance up to the springs' force
    assert abs(f_top[-1] + f_bot[-1]) < 1e-6 * final
    assert stab[-1] < 1e-6 * final


def test_floating_disk_without_stabilisation_names_the_singular_tangent(tmp_path):
    case, summary, code, h = _run(tmp_path, FLOAT, ["solver.stabilisation=0"])
    assert code == 1
    assert "singular tangent" in summary["message"]
    assert "rigid-body mode" in summary["message"]


def test_tuff_tension_reports_the_brittle_jump(tmp_path):
    """The paper's micro tension is brittle (c < sigma_t): displacement control completes
    but says that the drop is an unstable jump, not a quasi-static path."""
    case, summary, code, h = _run(tmp_path, REPO / "cases" / "tuff_micro_tension.toml",
                                  ["output.vtk=false"])
    assert code == 0, summary["message"]
    assert any("unstable jump" in w for w in summary["warnings"])
    assert summary["jump_refinements"] >= 1


def test_newton_detects_active_set_cycling():
    """A residual whose 'contact state' flips each iteration with no progress: Newton gives
    up with the cycling reason instead of iterating to the limit."""
    import scipy.sparse as sp

    state = {"k": 0}

    def fun(u, tangent=True):
        state["k"] += 1
        side = state["k"] % 2
        # two linear branches whose solutions are each on the other's side
        K = sp.csr_matrix([[1.0]])
        R = np.array([u[0] - (1.0 if side else -1.0)])
        return R, K, {"signature": side, "force_scale": 1.0}

    res = newton(fun, np.array([0.0]), NewtonOptions(line_search=False, max_iterations=25))
    assert not res.converged
    assert res.reason.startswith("active-set cycling")
    assert res.iterations < 10


def _kink(calls):
    """R(u) = u - 1 below the kink at u = 0.5 (state 0, elastic), -0.5 - 4 (u - 0.5) above
    it (state 1, softening): continuous, and each branch's root lies on the other side.
    Newton from 0 cycles between u = 0.375 (|R| = 0.625) and u = 1 (|R| = 2.5)."""
    import scipy.sparse as sp

    def fun(u, tangent=True):
        calls.append(float(u[0]))
        up = u[0] >= 0.5
        R = np.array([-0.5 - 4.0 * (u[0] - 0.5) if up else u[0] - 1.0])
        K = sp.csr_matrix([[-4.0 if up else 1.0]]) if tangent else None
        return R, K, {"signature": int(up)}

    return fun


@pytest.mark.parametrize("ref, offered", [(1e5, True), (10.0, False)])
def test_a_cycle_at_a_kink_offers_its_iterate_that_meets_the_tolerance(ref, offered):
    """An active set cycling at a kink fails as before; with rtol * ref = 1 the elastic
    iterate (|R| = 0.625) meets the tolerance, and the result offers it: accepting
    evaluates it last (the contacts' trial state is its own) and returns it converged.
    With rtol * ref = 1e-4 no iterate does and nothing is offered."""
    calls = []
    opts = NewtonOptions(line_search=False, rtol=1e-5)
    res = newton(_kink(calls), np.array([0.0]), opts, ref_norm=ref)
    assert not res.converged and res.reason.startswith("active-set cycling")
    assert ("kink_accept" in res.info) == offered
    if offered:
        acc = res.info["kink_accept"]()
        assert acc.converged and "at a kink" in acc.reason
        assert acc.u[0] == pytest.approx(0.375) and calls[-1] == pytest.approx(0.375)


def _held(base):
    """``(fun, constraint)`` for newton_path from a newton residual ``base``: no load term,
    and a constraint that holds the load factor at 1."""
    def fun(u, t, tangent=True):
        R, K, info = base(u, tangent)
        return R, K, (np.zeros(1) if tangent else None), info

    def constraint(u, t):
        return t - 1.0, np.zeros(1), 1.0

    return fun, constraint


def test_newton_path_offers_the_cycle_iterate_too():
    from fem_contact.kernels.newton import newton_path

    calls = []
    fun, constraint = _held(_kink(calls))

    opts = NewtonOptions(line_search=False, rtol=1e-5)
    res = newton_path(fun, constraint, np.array([0.0]), 1.0, opts, ref_norm=1e5)
    assert not res.converged and res.reason.startswith("active-set cycling")
    acc = res.info["kink_accept"]()
    assert acc.converged and "at a kink" in acc.reason
    assert acc.u[0] == pytest.approx(0.375) and calls[-1] == pytest.approx(0.375)
    assert acc.info["t"] == 1.0


def _uphill(calls):
    """R(u) = u - 1 with a tangent of the wrong sign: every Newton correction climbs, and
    the line search (no trial below the start) takes its shortest trial, a little higher.
    From u = 1.5 (|R| = 0.5) the iterates rise by 1/256 of |R| per iteration, with no
    contact state change: the line search stalls."""
    import scipy.sparse as sp

    def fun(u, tangent=True):
        calls.append(float(u[0]))
        K = sp.csr_matrix([[-1.0]]) if tangent else None
        return np.array([u[0] - 1.0]), K, {"signature": 0, "changes": 0}

    return fun


@pytest.mark.parametrize("ref, offered", [(0.501e5, True), (0.499e5, False)])
def test_a_stalled_line_search_offers_its_iterate_that_meets_the_tolerance(ref, offered):
    """ls_stall = 2: the attempt fails after two short line-search steps, as before. With a
    tolerance rtol * ref = 0.501 the start (|R| = 0.5) met it (not the energy criterion:
    no correction was made yet) and the result offers it; accepting evaluates it last and
    returns it converged. With 0.499 no iterate met it and nothing is offered."""
    calls = []
    opts = NewtonOptions(rtol=1e-5, ls_stall=2)
    res = newton(_uphill(calls), np.array([1.5]), opts, ref_norm=ref)
    assert not res.converged and res.reason.startswith("line search stalled")
    assert res.iterations == 2
    assert ("kink_accept" in res.info) == offered
    if offered:
        acc = res.info["kink_accept"]()
        assert acc.converged and "the line search stalled" in acc.reason
        assert acc.u[0] == 1.5 and calls[-1] == 1.5


def test_stagnation_offers_its_iterate_that_meets_the_tolerance_in_path_newton():
    """newton_path: the same climb without ls_stall stagnates (no decrease in 5 iterations,
    judged from the 10th), and offers, of its last four iterates that met the tolerance
    (set between the 9th, |R| = 0.5 (1 + 1/256)^9, and the 10th), the one of smallest
    residual (the 7th), with its load factor."""
    from fem_contact.kernels.newton import newton_path

    calls = []
    fun, constraint = _held(_uphill(calls))

    opts = NewtonOptions(rtol=1e-5)
    tol = 0.5 * (1 + 1 / 256) ** 9.5
    res = newton_path(fun, constraint, np.array([1.5]), 1.0, opts, ref_norm=tol / 1e-5)
    assert not res.converged and res.reason.startswith("stagnated")
    assert res.iterations == 10
    acc = res.info["kink_accept"]()
    assert acc.converged and "Newton stagnated" in acc.reason
    assert acc.u[0] - 1.0 == pytest.approx(0.5 * (1 + 1 / 256) ** 7, rel=1e-12)
    assert calls[-1] == acc.u[0] and acc.info["t"] == 1.0


# the macro cases as they were measured to fail: the bonds' tributary weights on the
# contact mesh of then (the cases now set bond.weights = "moments" and h_contact = 6.67e-5,
# and on their path the tension at growth 1.1 completes without the last resort:
# docs/assemblies.md, "Bond quadrature")
TRIBUTARY = ['bodies.specimen.contact.bond.weights="tributary"',
             'contacts.base.bond.weights="tributary"', 'contacts.cap.bond.weights="tributary"',
             "bodies.specimen.h_contact=4.0e-5"]


@pytest.mark.slow
@pytest.mark.parametrize("case_name, sets, why", [
    ("tuff_macro_compression", ["solver.growth=1.25", "solver.path.max_steps=1500",
                                *TRIBUTARY], "active-set cycling"),
    ("tuff_macro_tension", ["solver.growth=1.1", *TRIBUTARY], "line search stalled"),
])
def test_the_macro_cases_complete_where_a_step_would_fail_at_the_tolerance(tmp_path,
                                                                          case_name, sets,
                                                                          why):
    """The 1250-disk rigid compression with solver.growth = 1.25: at step 189 every attempt
    cycles about a bond at its yield point, down to a 3.7e-15 m step, and the run failed
    (measured, 2026-12-17). The rigid tension with solver.growth = 1.1: at step 42, on its
    peak, every attempt's line search stalls with the residual hovering at the tolerance
    (9.2e-6 to 1.1e-5 of the reactions, rtol 1e-5), down to the smallest step, and the run
    failed (measured, 2026-12-21). As a last resort the iterate of the last attempt that
    met the tolerance is accepted, and each run reaches half the peak. Without it
    (cycle_accept = false) each fails there as before."""
    case_file = REPO / "cases" / f"{case_name}.toml"
    sets = sets + ["output.vtk=false"]
    case, summary, code, h = _run(tmp_path / "on", case_file, sets)
    assert code == 0, summary["message"]
    assert summary["kink_accepts"] >= 1
    if why == "line search stalled":
        assert any("the line search stalled" in w for w in summary["warnings"])
    assert summary["specimen"]["final_over_peak"] <= 0.5
    case, summary, code, h = _run(tmp_path / "off", case_file,
                                  sets + ["solver.cycle_accept=false"])
    assert code == 1 and why in summary["message"]


@pytest.mark.slow
def test_the_condensed_macro_tension_is_traced_to_half_its_peak(tmp_path):
    """The 1250 condensed disks in tension with the case's defaults: at the session start
    (2026-12-21) the run failed on its peak (step 35, every attempt's line search stalled
    at the residual tolerance) and, given that step, jumped in its last one from 0.55 to
    0.058 of the peak. With the stalled line search's last resort and the path's jump
    refinement it is traced down to half its peak. Its peak is the rigid disks' (0.206979
    MPa) to 2e-4: measured +1.1e-4, the fourth session's condensed run +1e-4 (the grains'
    own compliance, ~1 % of a contact's, docs/assemblies.md). With the bonds' tributary
    weights, as measured (with the case's exact moments the condensed peak is 0.207136 MPa,
    +0.42 % from the rigid disks' 0.20626, and +0.03 % at h_contact 2.86e-5: docs/assemblies.md,
    "Bond quadrature")."""
    case_file = REPO / "cases" / "tuff_macro_tension.toml"
    sets = ['bodies.specimen.model="condensed"', "output.vtk=false", *TRIBUTARY]
    case, summary, code, h = _run(tmp_path, case_file, sets)
    assert code == 0, summary["message"]
    assert summary["kink_accepts"] >= 1
    sp = summary["specimen"]
    assert 0.45 <= sp["final_over_peak"] <= 0.5
    assert sp["peak_stress"] == pytest.approx(0.206979e6, rel=2e-4)
    s = np.asarray(h["specimen.stress"])
    assert (-np.diff(s)).max() <= 0.25 * s.max()


def test_newton_path_traces_an_analytic_snap_back():
    """Kernel level: a smoothly softening spring f(u) = k1 u exp(-u/u0) in series with a
    linear spring k pulled at its end t. Equilibrium t = u + f(u)/k turns back where
    f'(u) < -k (here k = 0.05 k1 < k1 e^-2). Indirect control on u, and the spherical
    constraint with both roots offered, follow it to round-off."""
    import scipy.sparse as sp

    from fem_contact.kernels.newton import newton_path

    k1, u0, k = 1.0, 1.0, 0.05

    def f(u):
        return k1 * u * np.exp(-u / u0), k1 * np.exp(-u / u0) * (1 - u / u0)

    def fun(uv, t, tangent=True):
        fu, dfu = f(uv[0])
        R = np.array([fu - k * (t - uv[0])])
        K = sp.csr_matrix([[dfu + k]]) if tangent else None
        q = np.array([-k]) if tangent else None
        return R, K, q, {"force_scale": 1.0, "constraint_scale": 1.0}

    def t_exact(u):
        return u + f(u)[0] / k

    opts = NewtonOptions(rtol=1e-12, atol=1e-14)
    # indirect: u grows by 0.05 per step, t is found
    u, t = 0.0, 0.0
    ts = []
    for _ in range(160):  # u to 8: t falls from u ~ 1.15 to u ~ 4.15, then rises
        def g_ind(uv, tt, _u=u):
            return float(uv[0] - _u - 0.05), np.array([1.0]), 0.0
        res = newton_path(fun, g_ind, np.array([u + 0.05]), t, opts)
        assert res.converged, res.reason
        u, t = float(res.u[0]), float(res.info["t"])
        assert t == pytest.approx(t_exact(u), abs=1e-10)
        ts.append(t)
    ts = np.array(ts)
    assert np.any(np.diff(ts) < 0)  # the snap-back was traced ...
    assert np.all(np.diff(ts[100:]) > 0)  # ... and the path rises again after it

    # spherical: |(du, dt)| = L, both roots offered, the smaller residual taken
    class Sphere:
        def __init__(self, u_n, t_n, L):
            self.u_n, self.t_n, self.L = u_n, t_n, L

        def __call__(self, uv, tt):
            du, dt = uv[0] - self.u_n, tt - self.t_n
            n = np.hypot(du, dt) or 1.0
            return float(np.hypot(du, dt) - self.L), np.array([du / n]), dt / n

        def roots(self, uv, tt, a, b):
            w, dt0 = uv[0] - self.u_n + a[0], tt - self.t_n
            A, B, C = b[0] ** 2 + 1.0, 2 * (w * b[0] + dt0), w * w + dt0 * dt0 - self.L ** 2
            disc = B * B - 4 * A * C
            if disc < 0:
                return None
            return ((-B + np.sqrt(disc)) / (2 * A), (-B - np.sqrt(disc)) / (2 * A))

    u, t, du_prev, dt_prev = 0.0, 0.0, 0.0, 1.0
    us = []
    for _ in range(120):
        L = 0.3
        c = Sphere(u, t, L)
        d = np.array([du_prev, dt_prev]) / np.hypot(du_prev, dt_prev)
        res = newton_path(fun, c, np.array([u + L * d[0]]), t + L * d[1], opts)
        assert res.converged, res.reason
        un, tn = float(res.u[0]), float(res.info["t"])
        assert np.hypot(un - u, tn - t) == pytest.approx(L, rel=1e-8)
        assert tn == pytest.approx(t_exact(un), abs=1e-9)
        du_prev, dt_prev, u, t = un - u, tn - t, un, tn
        us.append(u)
    assert np.all(np.diff(us) > 0)  # it went on along the path, through the turning points
    assert us[-1] > 6.0


def test_a_retried_path_step_reuses_its_predictor_and_changes_nothing(tmp_path, monkeypatch):
    """6 x 12 disks of the macro compression through its peak, with cut-backs: taking a
    retry's predictor from the first attempt (the same converged state) gives the same
    files bit for bit as forming and solving it again, with fewer solves. (Bit for bit
    without low-rank updates, which make a solve's round-off depend on the first matrix
    factorised in the attempt; with them, the same steps and the curve to round-off.)"""
    from fem_contact.interfaces.bench_specimen import specimen_overrides
    from fem_contact.orchestration.stepping import Stepper

    macro = REPO / "cases" / "tuff_macro_compression.toml"
    sets = specimen_overrides(6, 12) + ["solver.path.max_steps=22", "output.vtk=false",
                                        "output.plots=false"]
    # (the predictor a hair along the last increment, evaluated: not Newton's last tangent)
    monkeypatch.setattr(Stepper, "NEWTON_PREDICTOR", False)
    runs = {}
    for low_rank in (False, True):
        for reuse in (True, False):
            monkeypatch.setattr(Stepper, "REUSE_PREDICTOR", reuse)
            out = tmp_path / f"{low_rank}{reuse}"
            case = load_case(macro, sets + [f"solver.low_rank_updates={str(low_rank).lower()}"])
            runs[low_rank, reuse] = run_case(case, out, log_file=False)[0]
    assert runs[False, True]["cutbacks"] + runs[False, True]["jump_refinements"] >= 5
    for f in ("history.csv", "newton.csv"):
        assert ((tmp_path / "FalseTrue" / f).read_bytes()
                == (tmp_path / "FalseFalse" / f).read_bytes())
    ev = {k: r["evaluations"] for k, r in runs.items()}
    assert ev[False, True]["linear_solves"] < ev[False, False]["linear_solves"]
    h = {k: read_history(tmp_path / f"{k[0]}{k[1]}" / "history.csv") for k in runs}
    for k in [(True, True), (True, False)]:
        assert runs[k]["steps"] == runs[False, True]["steps"]
        s0, s1 = (np.asarray(h[j]["specimen.stress"]) for j in [(False, True), k])
        assert np.abs(s1 - s0).max() <= 1e-9 * np.abs(s0).max()
    assert ev[False, True]["tangents"] < ev[False, False]["tangents"]
    # the stepper's evaluation of each converged state is Newton's last one, not made again
    assert ev[False, True]["repeated"] >= runs[False, True]["steps"]


def _predictor_variants(tmp_path, monkeypatch, flag):
    """6 x 12 disks of the macro compression through its peak (22 path steps, no low-rank
    updates), with the Stepper switch ``flag`` off and on (REUSE_PREDICTOR on), and on
    with REUSE_PREDICTOR off: ``(runs, histories)`` keyed ``(flag, reuse)``. Checks what
    both predictor tests ask of the switch: the same steps and contact states step by step,
    the curve to 1e-9 of the peak, and that a retry starts as its first attempt (taking the
    first attempt's predictor or not: the same files bit for bit)."""
    from fem_contact.interfaces.bench_specimen import specimen_overrides
    from fem_contact.orchestration.stepping import Stepper

    macro = REPO / "cases" / "tuff_macro_compression.toml"
    sets = specimen_overrides(6, 12) + ["solver.path.max_steps=22", "output.vtk=false",
                                        "output.plots=false", "solver.low_rank_updates=false"]
    runs = {}
    for on, reuse in [(False, True), (True, True), (True, False)]:
        monkeypatch.setattr(Stepper, flag, on)
        monkeypatch.setattr(Stepper, "REUSE_PREDICTOR", reuse)
        out = tmp_path / f"{on}{reuse}"
        runs[on, reuse] = run_case(load_case(macro, sets), out, log_file=False)[0]
    h = {k: read_history(tmp_path / f"{k[0]}{k[1]}" / "history.csv") for k in runs}
    assert runs[True, True]["steps"] == runs[False, True]["steps"]
    s0, s1 = (np.asarray(h[k]["specimen.stress"]) for k in [(False, True), (True, True)])
    assert np.abs(s1 - s0).max() <= 1e-9 * np.abs(s0).max()
    for col in ("specimen.contacts.yield_n", "specimen.contacts.broken"):
        assert np.array_equal(h[False, True][col], h[True, True][col])
    for f in ("history.csv", "newton.csv"):
        assert ((tmp_path / "TrueTrue" / f).read_bytes()
                == (tmp_path / "TrueFalse" / f).read_bytes())
    return runs, h


def test_the_predictor_takes_newtons_last_tangent_and_the_path_is_the_same(tmp_path,
                                                                          monkeypatch):
    """6 x 12 disks of the macro compression through its peak: a path step's predictor
    solved with the last Newton tangent of the step before (NEWTON_PREDICTOR) instead of a
    tangent evaluated a hair along the last increment: the same steps, the same contact
    states step by step, the curve to 1e-9 of the peak, with fewer tangents and residual
    evaluations. Its retries start as its first attempt: taking the first attempt's
    predictor or not gives the same files bit for bit (without low-rank updates)."""
    runs, _ = _predictor_variants(tmp_path, monkeypatch, "NEWTON_PREDICTOR")
    old, new = runs[False, True], runs[True, True]
    assert new["cutbacks"] + new["jump_refinements"] >= 5  # retries happen
    assert new["evaluations"]["tangents"] < old["evaluations"]["tangents"]
    assert new["evaluations"]["residuals"] < old["evaluations"]["residuals"]


def test_a_step_converged_at_its_predictor_passes_it_on(tmp_path, monkeypatch):
    """6 x 12 disks of the macro compression through its peak: a path step that converged
    at its predictor, no Newton iteration and no contact state change, gives that predictor
    to the next step (REPEAT_PREDICTOR) instead of evaluating, factorising and solving a
    tangent for it: the same steps and contact states step by step, the curve to 1e-9 of
    the peak, fewer tangents and solves. Retries start as their first attempt: taking the
    first attempt's predictor or not gives the same files bit for bit."""
    runs, h = _predictor_variants(tmp_path, monkeypatch, "REPEAT_PREDICTOR")
    old, new = runs[False, True], runs[True, True]
    at_predictor = int(np.sum(np.asarray(h[True, True]["iterations"]) == 0))
    assert at_predictor >= 5
    assert new["cutbacks"] + new["jump_refinements"] >= 3  # retries happen
    # one tangent and one solve fewer for (nearly) every step after one at its predictor
    assert new["evaluations"]["tangents"] <= old["evaluations"]["tangents"] - at_predictor + 2
    assert new["evaluations"]["linear_solves"] < old["evaluations"]["linear_solves"]


def test_a_lazy_tangent_is_made_only_for_a_solve():
    """newton_path asks ``fun(u, t, LAZY)``: a fun may answer with a LazyTangent, made only
    when a solve needs it; the converged iterate's and the full steps that the line search
    shortens are never made, and the answer is the eager fun's bit for bit."""
    import scipy.sparse as sp

    from fem_contact.kernels.newton import LAZY, LazyTangent, newton_path

    def parts(uv, t):
        u = uv[0]
        R = np.array([np.arctan(4.0 * u) + 0.05 * u - 0.5 * t])  # a line search is needed
        K = sp.csr_matrix([[4.0 / (1.0 + 16.0 * u * u) + 0.05]])
        return R, K, np.array([-0.5])

    made, asked = [], []

    def lazy(uv, t, tangent=True):
        R, K, q = parts(uv, t)
        asked.append(tangent)
        if tangent == LAZY:
            return R, LazyTangent(lambda: (made.append(1), (K, q))[1]), None, {}
        return R, (K if tangent else None), (q if tangent else None), {}

    def eager(uv, t, tangent=True):
        R, K, q = parts(uv, t)
        return R, (K if tangent else None), (q if tangent else None), {}

    def g(uv, t):  # the load factor is held at 2: u with arctan(4u) + 0.05 u = 1
        return t - 2.0, np.zeros(1), 1.0

    opts = NewtonOptions(rtol=1e-12, atol=1e-14)
    a = newton_path(lazy, g, np.array([3.0]), 2.0, opts)
    b = newton_path(eager, g, np.array([3.0]), 2.0, opts)
    assert a.converged and b.converged
    assert a.u.tobytes() == b.u.tobytes() and a.iterations == b.iterations
    assert any(r["alpha"] < 1.0 for r in a.rows)  # a step was shortened
    assert len(made) == a.iterations  # one tangent per solve, none for the converged one
    assert asked.count(LAZY) > len(made)
