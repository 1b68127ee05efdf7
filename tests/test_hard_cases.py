"""The hard cases of issue 4 (``cases/hard/``), each run with its expected outcome asserted.

The runs, their variants (``--set`` overrides) and the numbers taken from their outputs are
in :mod:`fem_contact.interfaces.hard` (shared with ``fem-contact bench hard``); the
thresholds are here, and they are the ones each case file's header states. A case that
fails with the current solver is marked ``xfail(strict=True)`` with what fails, so that the
test starts to fail (XPASS) the day the solver copes, and the marker must go.

Each variant runs once per session (module-scoped cache), in-process, into a temporary
folder. The snap-back and floating-body cases have their own tests.
"""

from __future__ import annotations

import dataclasses
import math
import re

import numpy as np
import pytest

from fem_contact.interfaces import hard
from fem_contact.interfaces.hard import Variant

_RUNS: dict[Variant, hard.HardRun] = {}


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """``run(variant)``: the variant's finished run (run at most once per session)."""

    def get(v: Variant) -> hard.HardRun:
        if v not in _RUNS:
            out = tmp_path_factory.mktemp(re.sub(r"[^A-Za-z0-9]+", "_", v.label)[:40]) / "out"
            # the runs' own plots are not checked here (fem-contact bench hard draws them)
            quiet = dataclasses.replace(v, overrides=(*v.overrides, "output.plots=false"))
            _RUNS[v] = hard.run_variant(quiet, out)
        return _RUNS[v]

    return get


def _variant(case, i=0):
    return hard.VARIANTS.get(case, [Variant(case, case)])[i]


def _completed(r: hard.HardRun):
    assert r.summary["status"] == "completed", r.summary["message"]


def test_every_hard_case_states_its_expected_outcome():
    files = sorted(hard.HARD_DIR.glob("*.toml"))
    assert {"penalty_sweep", "ironing", "cyclic_shear", "gfn_through_zero",
            "stiffness_contrast", "bond_break_many"} <= {p.stem for p in files}
    for p in files:
        head = []
        for line in p.read_text(encoding="utf-8").splitlines():
            if not line.startswith("#"):
                break
            head.append(line)
        assert len(head) >= 3 and any("Expected" in h for h in head), p.name


# ------------------------------------------------------------------------- penalty sweep


@pytest.fixture(scope="module")
def sweep(run):
    return [run(v) for v in hard._sweep(hard.PENALTY_SWEEP)]


def test_penalty_sweep_spans_soft_to_far_stiffer_than_the_bodies(sweep):
    E = [r.case.laws["pen"].E_n for r in sweep]
    assert math.log10(max(E) / min(E)) >= 6
    # the bodies' stiffness scales: E*/a ~ 4e14 Pa/m, E/h_c ~ 4e15 Pa/m
    E_body = 210e9 / 5e-5
    assert min(E) <= 1e-3 * E_body and max(E) >= 1e4 * E_body


def test_penalty_sweep_every_run_converges(sweep):
    for r in sweep:
        _completed(r)
        assert r.summary["cutbacks"] == 0, (r.variant.label, r.summary)


def test_penalty_sweep_penetration_falls_as_one_over_penalty(sweep):
    chk = hard.check_penalty_sweep(sweep)
    v = chk.values
    E, pen = np.array(v["E_n"]), np.array(v["penetration"])
    body = E >= 1e16  # the bodies govern: the load has converged
    pe = pen[body] * E[body]
    assert body.sum() >= 5
    assert pe.max() / pe.min() - 1 <= 0.02, pe
    # each decade of penalty: ten times less penetration
    assert np.allclose(pen[body][:-1] / pen[body][1:], 10.0, rtol=0.02), pen
    # penalty-dominated end: the penalty takes nearly all of the prescribed 20 um
    assert v["soft_share"] >= 0.95
    assert v["load_monotone"]


def test_penalty_sweep_reports_iterations_and_condition(sweep):
    """Reported, not judged: Newton iterations per run, and the tangent's 1-norm condition
    estimate, which grows like E_n once the penalty dominates the tangent."""
    its = [r.summary["newton_iterations"] for r in sweep]
    assert all(i >= 1 for i in its)
    by_E = {r.case.laws["pen"].E_n: r for r in sweep}
    c = {e: hard.tangent_condition(by_E[e]) for e in (1e12, 1e18, 1e20)}
    assert all(np.isfinite(x) and x > 1 for x in c.values()), c
    assert 30 < c[1e20] / c[1e18] < 300, c


@pytest.mark.slow  # 32 s for a known limitation (run with -m slow)
@pytest.mark.xfail(strict=True, reason=(
    "E_n = 1e21 Pa/m (2.5e5 x E/h_c): completes only after cut-backs (11 cut-backs, 33 "
    "steps instead of 4; at e93c09e: 7, 37 steps). newton.csv, step 1 attempt 0: |R| 4.4e4 "
    "-> 1.2e7 after the first correction (line search down to alpha = 1/256), then stuck "
    "near 5e6 with state_changes 0-4 for 5 iterations; same pattern at half and quarter steps"))
def test_penalty_extreme_converges_without_cutbacks(run):
    r = run(hard._sweep(hard.PENALTY_EXTREME, " (extreme)")[0])
    _completed(r)
    assert r.summary["cutbacks"] == 0, r.summary


# ------------------------------------------------------------------------------- ironing


def test_ironing_tangential_force_is_smooth_and_coulomb(run):
    r = run(_variant("ironing"))
    _completed(r)
    m = hard.ironing_metrics(r)
    assert m["segments_crossed"] >= 15  # the contact zone slides across many segment ends
    assert m["slip_steps"] >= 30 and m["all_slip_after"], m
    # no chattering: second differences over the steps and the range of fx in full slip
    assert m["second_diff"] <= 0.02, m
    assert m["range"] <= 0.02, m
    # full slip: |fx| = mu |fy|
    assert m["ratio_dev"] <= 0.01, m
    assert hard.check_ironing(r).ok


# -------------------------------------------------------------------------- cyclic shear


def test_cyclic_shear_stick_slip_hysteresis(run):
    r = run(_variant("cyclic_shear"))
    _completed(r)
    assert r.summary["cutbacks"] == 0
    m = hard.cyclic_metrics(r)
    assert m["reversals"] >= 3
    for hc in m["halves"][1:]:  # each half cycle that starts at a reversal
        assert hc["first_step_slip"] == 0, hc  # all nodes stick right after the reversal
        assert hc["stick_steps"] >= 3, hc  # and keep sticking for a few steps
        assert hc["sign_flip"], hc  # the shear force changes sign
    for hc in m["halves"]:
        assert hc["end_all_slip"] and hc["end_sign_ok"], hc  # back to all slipping
    assert m["ratio_dev"] <= 0.01, m  # at +-mu N
    h = r.history
    # the loop encloses an area: dissipation, the work of fx over the cycles is positive
    work = np.sum(0.5 * (h["top.top.fx"][1:] + h["top.top.fx"][:-1]) * np.diff(h["top.top.ux"]))
    assert work > 0
    assert hard.check_cyclic(r).ok


# ------------------------------------------------------------------ G(F_N) through zero


def test_gfn_normal_force_through_zero(run):
    r = run(_variant("gfn_through_zero"))
    _completed(r)
    assert r.summary["cutbacks"] == 0
    assert r.summary["iterations_per_step"]["max"] <= 5
    m = hard.gfn_metrics(r)
    assert m["zero_crossings"] >= 3
    assert m["F_N_min"] < 0 < m["F_N_max"]
    assert m["yielded"] == 0 and m["broken"] == 0
    # the stiffness each stuck point shows is the regularised, floored law's G(F_N)
    assert m["points"] > 100 and m["finite"]
    assert m["law_dev"] <= 1e-6, m
    assert m["G_eff_min"] >= m["G_min"] * (1 - 1e-6)
    assert m["G_eff_min"] <= m["G_min"] * 1.01  # on the floor in tension
    assert m["G_eff_max"] < 2e9
    # the shear force follows: small in tension, recovered in compression
    assert m["fx_tension_over_compression"] < 0.05
    assert hard.check_gfn(r).ok


# ---------------------------------------------------------------- stiffness contrasts


def test_stiffness_contrast_stiff_contact_gives_hertz(run):
    r = run(_variant("stiffness_contrast", 0))
    _completed(r)
    assert r.summary["cutbacks"] == 0
    m = hard.contrast_metrics(r)
    assert m["stiffness_ratio"] == pytest.approx(1e4)
    assert abs(m["a_err"]) <= 0.01 and abs(m["p0_err"]) <= 0.01, m
    assert m["penetration"] * m["E_n"] == pytest.approx(m["p_max"], rel=1e-9)
    assert m["penetration"] < 1e-2 * m["delta"]
    assert hard.check_contrast(r).ok


def test_stiffness_contrast_soft_contact_gives_winkler(run):
    r = run(_variant("stiffness_contrast", 1))
    _completed(r)
    assert r.summary["cutbacks"] == 0
    m = hard.contrast_metrics(r)
    assert m["stiffness_ratio"] == pytest.approx(1e-4)
    assert abs(m["winkler_dev"]) <= 0.01, m
    assert m["penetration"] >= 0.99 * m["delta"]
    assert hard.check_contrast(r).ok


# --------------------------------------------------------------- many bonds break at once


def _assert_bonds_break_together(r):
    _completed(r)
    m = hard.bond_break_metrics(r)
    assert m["bonded"] >= 40
    assert m["break_step"] is not None, m
    assert m["broken_at_break"] == m["bonded"], m  # every bond in the same step
    assert m["broken_final"] == m["bonded"]
    assert 0.9 * m["strength"] < m["peak"] <= m["strength"] * (1 + 1e-6), m
    assert m["open_force"] <= 1e-9 * m["peak"], m  # zero in tension once broken
    assert m["reclosed"] and m["final_force"] < 0, m  # the crack carries compression again
    assert hard.check_bond_break(r).ok


def test_many_bonds_break_in_one_step(run):
    _assert_bonds_break_together(run(_variant("bond_break_many", 0)))


# The paper's c = 1 MPa < sigma_t: a pure pull reaches sigma_n = -c, the apex of the Coulomb
# envelope, first. This failed (strict xfail) while a bond at eta (c + sigma_n) <= 0 broke
# only on |tau| > 0, i.e. on the round-off of tau under a pure pull: no convergence at
# t = 0.597, 41 nodes flipping at every iteration. The law now breaks it there whatever tau.
def test_many_bonds_break_in_one_step_paper_cohesion(run):
    _assert_bonds_break_together(run(_variant("bond_break_many", 1)))


# ------------------------------------------------------------------- fem-contact bench hard


def test_bench_hard_table(tmp_path):
    from fem_contact.interfaces import cli
    from fem_contact.interfaces.bench import _table

    assert cli._parser().parse_args(["bench", "hard"]).name == "hard"
    rows = hard.bench_hard(["stiffness_contrast"], work_dir=tmp_path)
    assert [r["case"] for r in rows] == [v.label for v in hard.VARIANTS["stiffness_contrast"]]
    assert list(tmp_path.iterdir()) == []  # the runs went into a temporary directory
    for r in rows:
        assert r["path following"] == "no" and r["cut-backs"] == 0 and r["steps"] == 4
        assert r["outcome"].startswith("completed, PASS: "), r
    lines = _table(rows).splitlines()
    # cells with |...| are escaped: every line has the header's number of columns
    assert len({len(re.findall(r"(?<!\\)\|", ln)) for ln in lines}) == 1, lines
