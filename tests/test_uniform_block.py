"""Verification ladder rung 4: a uniform contact block on a rigid platen follows the 1D law.

``cases/uniform_block.toml``: compression past the peak, unloading, tension past the tensile
peak. The contact strain is the platen displacement less the block's own (uniform, exact)
compression, over l_n; driving the law as a single point through that strain history must
give the computed specimen stress within 0.5% of the peak at every step, unloading slope
included.
"""

from pathlib import Path

import numpy as np
import pytest

from fem_contact.interfaces.config import load_case
from fem_contact.interfaces.output import read_history
from fem_contact.interfaces.runner import run_case
from fem_contact.kernels.elastoplastic import law_from_config, uniaxial_path_normal

CASE = Path(__file__).resolve().parents[1] / "cases" / "uniform_block.toml"


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    case = load_case(CASE, ["output.vtk=false"])
    out = tmp_path_factory.mktemp("ub") / "out"
    summary, code = run_case(case, out)
    assert code == 0, summary["message"]
    return case, summary, read_history(out / "history.csv")


def _contact_strain(case, h):
    b = case.bodies["block"]
    E = case.materials[b.material].E
    law = case.laws["tuff"]
    sigma = h["specimen.stress"]
    # specimen strain = -u_platen / l_n; the block shortens by sigma * height / E
    return h["specimen.strain"] - sigma * b.height / (E * law.l_n), sigma


def test_curve_equals_1d_law(run):
    case, summary, h = run
    eps, sigma = _contact_strain(case, h)
    law = law_from_config(case.laws["tuff"])
    ref = uniaxial_path_normal(law, np.concatenate([[0.0], eps]), bonded=True).sigma_n[1:]
    peak = np.abs(ref).max()
    assert np.abs(sigma - ref).max() <= 0.005 * peak
    # the programme really went through every branch
    assert sigma.max() > 0.95 * 1.13e6 and sigma.min() < -0.9 * 1.17e6
    assert (h["glue.yield_n"] > 0).sum() >= 4


def test_unloading_slope_is_elastic(run):
    case, summary, h = run
    eps, sigma = _contact_strain(case, h)
    t = h["time"]
    unl = (t > 1.05) & (t < 1.6)  # after the compressive peak, before tensile yield
    slope = np.polyfit(eps[unl], sigma[unl], 1)[0]
    assert slope == pytest.approx(case.laws["tuff"].E_n, rel=0.005)


def test_peak_at_the_law_value(run):
    _, summary, h = run
    # the stepping samples the curve; the largest stress sits within one increment of the
    # yield stress and never above it
    assert summary["specimen"]["peak_stress"] <= 1.13e6 * (1 + 1e-9)
    assert summary["specimen"]["peak_stress"] > 0.97 * 1.13e6


def test_unload_reload_cycles_follow_the_law(tmp_path):
    """Unload-reload cycles in compression (past the peak, back to ~zero stress, beyond the
    previous maximum strain), then a reversal into tension: still the 1D law."""
    prog = ("[[0.0, 0.0], [1.0, -7.0], [1.5, -4.0], [2.5, -8.5], [3.0, -5.5], [4.0, -9.5],"
            " [5.0, 3.0]]")
    case = load_case(CASE, ["output.vtk=false", f"loading.amplitudes.programme={prog}",
                            "loading.steps=100"])
    summary, code = run_case(case, tmp_path / "out")
    assert code == 0, summary["message"]
    h = read_history(tmp_path / "out" / "history.csv")
    eps, sigma = _contact_strain(case, h)
    law = law_from_config(case.laws["tuff"])
    ref = uniaxial_path_normal(law, np.concatenate([[0.0], eps]), bonded=True).sigma_n[1:]
    assert np.abs(sigma - ref).max() <= 0.005 * np.abs(ref).max()
    # the cycles really unloaded elastically and reloaded past the previous maximum
    de = np.diff(eps)
    assert (de < 0).sum() > 10 and (de > 0).sum() > 10
    assert (h["glue.yield_n"] > 0).sum() >= 3
