"""The paper's micromechanical model (section 2.1): two bonded Tage tuff disks.

Compression: a linear ascending branch with the contact stiffness, a peak at the value the
law implies (sigma_c, less at most one load increment on the softening slope), a softening
branch down to the strength's exhaustion near 2.96 peak strains, and quadratic Newton
convergence on the plastic steps. Tension: the paper's set has c < sigma_t, so the
failure criterion's shear limit eta (c + sigma_n) vanishes at sigma_n = -c before the
tensile yield: the bond breaks (brittle) below sigma_t, all of it, and carries nothing after.
Shear under a constant normal force (mixed control): slope G, brittle peak, then Coulomb.
"""

from pathlib import Path

import numpy as np
import pytest

from fem_contact.interfaces.config import load_case
from fem_contact.interfaces.output import read_history
from fem_contact.interfaces.runner import run_case
from fem_contact.orchestration.build import build

CASES = Path(__file__).resolve().parents[1] / "cases"
SIGMA_C, SIGMA_T, C = 1.13e6, 1.17e6, 1.0e6
E_N, H_C = 3.6e9, -1.216e9
SOFT = E_N * H_C / (E_N + H_C)  # softening slope in contact strain


def _run(tmp_path_factory, name, sets=()):
    case = load_case(CASES / f"{name}.toml", ["output.vtk=false", "output.plots=false", *sets])
    out = tmp_path_factory.mktemp(name) / "out"
    summary, code = run_case(case, out)
    assert code == 0, summary["message"]
    return summary, read_history(out / "history.csv"), read_history(out / "newton.csv")


def _shipped(shipped_run, name):
    """The shipped case's own run (the same run test_cases.py checks; conftest.py)."""
    r = shipped_run(CASES / f"{name}.toml").require_ok()
    return r.summary, r.history, r.newton


@pytest.fixture(scope="module")
def compression(shipped_run):
    return _shipped(shipped_run, "tuff_micro_compression")


@pytest.fixture(scope="module")
def tension(shipped_run):
    return _shipped(shipped_run, "tuff_micro_tension")


def test_compression_ascending_branch_is_linear(compression):
    _, h, _ = compression
    e, s = h["specimen.strain"], h["specimen.stress"]
    up = s < 0.9 * SIGMA_C
    up &= np.arange(len(s)) < np.argmax(s)
    slope, icpt = np.polyfit(e[up], s[up], 1)
    fit = slope * e[up] + icpt
    assert np.abs(fit - s[up]).max() < 1e-3 * SIGMA_C  # linear
    # the contact stiffness in series with the stiff grains: never above E_n (measured
    # 0.949 E_n with E_grain = 360 GPa, R = 0.5 mm)
    assert 0.9 * E_N < slope <= E_N


def test_compression_peak_and_softening(compression):
    summary, h, _ = compression
    e, s = h["specimen.strain"], h["specimen.stress"]
    de = np.diff(e).max()
    peak = summary["specimen"]["peak_stress"]
    assert peak <= SIGMA_C * (1 + 1e-6)
    assert peak >= SIGMA_C + SOFT * de - 0.005 * SIGMA_C
    i = int(np.argmax(s))
    soft = (np.arange(len(s)) > i + 1) & (s > 0.1 * SIGMA_C)
    assert soft.sum() >= 5
    slope = np.polyfit(e[soft], s[soft], 1)[0]
    assert slope == pytest.approx(SOFT, rel=0.03)
    # the strength is exhausted near 2.96 peak strains (DESIGN 1.6)
    assert s[-1] < 0.01 * SIGMA_C
    assert h["bond.yield_n"][-1] == h["bond.closed"][-1] > 10


def test_compression_newton_is_quadratic_on_plastic_steps(tmp_path_factory):
    """The consistent tangent on the softening branch: quadratic convergence. From u_n (no
    predictor), so that the plastic steps take enough iterations to measure the order."""
    _, h, nw = _run(tmp_path_factory, "tuff_micro_compression", ["solver.predictor=none"])
    plastic_steps = h["step"][h["bond.yield_n"] > 0]
    orders = []
    for st in plastic_steps:
        r = nw["rel_residual"][(nw["step"] == st) & (nw["attempt"] == 0)]
        r = r[r > 1e-13]  # above round-off
        if len(r) >= 3 and r[-2] < 0.1:  # plastic steps take ~3 iterations
            orders.append(np.log(r[-1] / r[-2]) / np.log(r[-2] / r[-3]))
    assert len(orders) >= 3
    assert np.median(orders) >= 1.8


def test_tension_is_brittle_below_sigma_t(tension):
    summary, h, _ = tension
    s = h["specimen.stress"]
    peak = summary["specimen"]["peak_stress"]
    assert 0.7 * C < peak < SIGMA_T
    i = int(np.argmax(s))
    assert np.all(np.abs(s[i + 1:]) < 1e-6 * C)  # nothing carried after the break
    assert h["bond.broken"][-1] > 10
    assert h["bond.closed"][-1] == 0


@pytest.fixture(scope="module")
def shear(shipped_run):
    return _shipped(shipped_run, "tuff_micro_shear")


def test_shear_under_constant_normal_force(shear):
    """Mixed control: the normal force stays prescribed while the platen is sheared; the
    elastic branch has the slope G, the peak is below eta (c + sigma_n) for the mean normal
    stress, and the broken bond slides at mu sigma_n."""
    summary, h, _ = shear
    G, ETA, SIG = 1.0e9, 0.7, 0.1 / 2.0e-7  # mean normal stress on the bond
    t = h["time"]
    assert np.allclose(h["top.fy"][t >= 1.0], -0.1, rtol=1e-9)
    e, s = h["specimen.strain"], h["specimen.stress"]
    i = int(np.argmax(s))
    el = (t > 1.0) & (np.arange(len(s)) <= i)
    assert el.sum() >= 3
    assert np.polyfit(e[el], s[el], 1)[0] == pytest.approx(G, rel=0.01)
    peak = summary["specimen"]["peak_stress"]
    assert 0.8 * ETA * (C + SIG) < peak <= ETA * (C + SIG)
    assert h["bond.broken"][-1] == h["bond.closed"][-1] > 10
    assert s[-1] == pytest.approx(ETA * SIG, rel=0.02)
    assert summary["cutbacks"] == 0


def test_bond_area_is_a_model_property_not_a_mesh_property():
    """DESIGN 1.5: the bond's extent is geometric (half-width lambda R): the bonded area is
    2 lambda R t at every mesh, including nodes above convex master vertices."""

    areas = []
    for h in (1e-5, 5e-6, 2.5e-6):
        b = build(load_case(CASES / "tuff_micro_compression.toml",
                            [f"bodies.upper.refine.0.h={h}", f"bodies.lower.refine.0.h={h}"]))
        iface = b.contacts["bond"][0]
        areas.append(iface.weights[iface.bonded].sum())
    areas = np.array(areas)
    assert np.allclose(areas, 2 * 0.2 * 5e-4 * 1e-3, rtol=5e-3)
    assert np.ptp(areas) < 1e-4 * areas.mean()


@pytest.mark.slow  # 45 s; G(F_N) through the contact element: test_hard_cases (gfn_through_zero)
def test_shear_with_normal_force_dependent_shear_modulus(tmp_path):
    """The paper's G = (F_N^(1/3) - R) m end to end (the contact passes each point's area
    to the law): the shear test still converges in few iterations, breaks below the peak
    and slides at mu sigma_n."""
    text = (CASES / "tuff_micro_shear.toml").read_text()
    assert "\nG = 1.0e9\n" in text
    text = text.replace("\nG = 1.0e9\n",
                        "\nG_FN = { R = 0.0, m = 7.5e9, G_min = 1.0e7, F_reg = 1.0e-6 }\n")
    (tmp_path / "shear_gfn.toml").write_text(text)
    case = load_case(tmp_path / "shear_gfn.toml", ["output.vtk=false", "output.plots=false"])
    summary, code = run_case(case, tmp_path / "out")
    assert code == 0, summary["message"]
    assert summary["cutbacks"] == 0
    # few iterations per step, except the steps in which the bond breaks (all but a node
    # or two of it at once)
    h = read_history(tmp_path / "out" / "history.csv")
    breaking = np.diff(np.concatenate([[0], h["bond.broken"]])) > 0
    assert 1 <= breaking.sum() <= 3
    assert h["iterations"][~breaking].max() <= 4
    assert h["iterations"][breaking].max() <= 12
    ETA, SIG = 0.7, 0.1 / 2.0e-7
    # at the peak the per-node limits eta (c + sigma_i) sum to eta (c A_b + F_n) in the bond
    # frame (A_b the bonded area, F_n the normal force across the bond); the frame is the
    # mean master normal over the bond, here tilted by a few mrad from the vertical
    # (the bond's centre node is not on the axis), so F_n is not exactly the 0.1 N applied
    iface = build(case).contacts["bond"][0]
    a_b = float(iface.weights[iface.bonded].sum())
    n_b = iface.bond_n[iface.bonded].mean(axis=0)
    n_b /= np.linalg.norm(n_b)
    i = int(np.argmax(h["specimen.stress"]))
    F = np.array([h["top.fx"][i], h["top.fy"][i]])
    f_n, f_t = abs(F @ n_b), abs(F @ np.array([-n_b[1], n_b[0]]))
    assert f_t <= ETA * (C * a_b + f_n) * (1 + 1e-9)
    assert 0.8 * ETA * (C + SIG) < summary["specimen"]["peak_stress"]
    assert summary["specimen"]["final_stress"] == pytest.approx(ETA * SIG, rel=0.02)
