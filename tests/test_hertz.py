"""Verification ladder rung 5: Hertz half-width and peak pressure converge under refinement.

The rate is asserted as the log-log slope of the error against the contact element size
over three refinements where discretisation dominates (at finer sizes the error levels off
at ~0.2%: penalty compliance, the deformed-geometry effect O((a/R)^2) and the finite body
sizes; see docs/verification.md).
"""

from pathlib import Path

import numpy as np
import pytest

from fem_contact.interfaces.config import load_case
from fem_contact.interfaces.runner import run_case

CASE = Path(__file__).resolve().parents[1] / "cases" / "hertz_disk_on_block.toml"


@pytest.fixture(scope="module")
def refinement(tmp_path_factory):
    rows = []
    for hc in (1e-4, 5e-5, 2.5e-5):
        case = load_case(CASE, [f"bodies.disk.refine.0.h={hc}", f"bodies.block.refine.0.h={hc}",
                                "output.vtk=false"])
        summary, code = run_case(case, tmp_path_factory.mktemp("hertz") / "out")
        assert code == 0
        rows.append((hc, summary["hertz"]["a_rel_error"], summary["hertz"]["p0_rel_error"]))
    return np.array(rows)


@pytest.mark.parametrize("col,name", [(1, "half-width"), (2, "peak pressure")])
def test_hertz_converges_at_a_rate(refinement, col, name):
    h, err = refinement[:, 0], np.abs(refinement[:, col])
    slope = np.polyfit(np.log(h), np.log(err), 1)[0]
    assert slope > 1.2, f"{name}: observed rate {slope:.2f}"
    assert np.all(np.diff(err) < 0), f"{name}: errors not decreasing {err}"
    assert err[-1] < 0.01
