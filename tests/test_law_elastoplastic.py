"""Verification of the paper's elasto-plastic contact law (DESIGN 4, rung 1).

* the consistent tangent of every branch against central finite differences, at
  hypothesis-generated states and strains (points within a few FD steps of a branch switch are
  rejected), full 2x2 ``D``;
* the 1D stress path against its closed form (linear softening, unloading with ``E_n``,
  tension to break, reloading of the broken contact);
* return mappings land on the yield surface to round-off;
* bond breakage in tension and in shear; broken contacts are unilateral Coulomb;
* the paper's parameter sets (DESIGN 1.6, 1.7).

The expected values below are written from the equations (docs/law.md), not from the code.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from fem_contact.kernels import elastoplastic_jit as _jit
from fem_contact.kernels.elastoplastic import (
    PAPER_SETS,
    ElastoPlastic,
    Exponential,
    NormalBranch,
    Quadratic,
    ShearModulusFN,
    TangentialBranch,
    YieldBranch,
    drive_path,
    law_from_config,
    uniaxial_path_normal,
)
from fem_contact.kernels.laws import (
    FLAG_BONDED,
    FLAG_BROKEN,
    FLAG_CLOSED,
    FLAG_SLIP,
    FLAG_YIELD_N,
    ContactLaw,
)

NB, TB = NormalBranch, TangentialBranch
SETTINGS = settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# ---------------------------------------------------------------------------------------------
# a test law whose branches are all well separated and all reachable
# ---------------------------------------------------------------------------------------------
E = 3.6e9
G0 = 1.0e9
C, ETA, MU = 1.0e6, 0.7, 0.5  # mu_broken != eta on purpose
SC, RES_C = 1.13e6, 0.8e6
ST = 1.17e6
AREA = 1.0e-6


def Hc(a):  # softening to a minimum at a = 5e-4, then hardening; floor 0.8e6 on (2.08e-4, 7.92e-4)
    return 2e12 * a * a - 2e9 * a


def Ht(a):  # tension: capacity exhausted at a = 7.116e-4
    return 5e11 * a * a - 2e9 * a


def Hs(a):
    return 2e10 * a * a - 0.6e9 * a


def S_c(a):
    return max(SC + Hc(a), RES_C)


def S_t(a):
    return max(ST + Ht(a), 0.0)


def Y_bond(sn, a):
    return max(ETA * (C + sn) + Hs(a), 0.0)


def alpha_star_t():
    return (2e9 - math.sqrt(4e18 - 4 * 5e11 * ST)) / (2 * 5e11)


def alpha_star_s(sn):
    """First root of eta (c + sn) + Hs(a) = 0."""
    r = ETA * (C + sn)
    return (0.6e9 - math.sqrt(0.36e18 - 4 * 2e10 * r)) / (2 * 2e10)


LAW = ElastoPlastic(
    E_n=E,
    l_n=2e-4,
    l_t=5e-3,
    compression=YieldBranch(SC, Quadratic(2e12, -2e9, 0.0), residual=RES_C),
    tension=YieldBranch(ST, Quadratic(5e11, -2e9, 0.0)),
    shear_H=Quadratic(2e10, -0.6e9, 0.0),
    c=C,
    eta=ETA,
    G=G0,
    mu_broken=MU,
)
# floored below sigma_n ~ 4.98e4 Pa (F_N = 0.0498 N); G_min + H_t' > 0 keeps slip stable
GFN = ShearModulusFN(R=0.018, m=2e9, G_min=7e8, F_reg=1e-3)
GFN0 = ShearModulusFN(R=0.0, m=2e10, G_min=1e6, F_reg=1e-3)  # regularised cube root unfloored
LAW_FN = dataclasses.replace(LAW, G=GFN)
LAW_FN0 = dataclasses.replace(LAW, G=GFN0)


class Opaque:
    """Wraps a hardening function so that the law cannot see it is quadratic (generic Newton)."""

    def __init__(self, H):
        self._H = H

    def value(self, a):
        return self._H.value(a)

    def slope(self, a):
        return self._H.slope(a)


LAW_GENERIC = dataclasses.replace(
    LAW,
    compression=YieldBranch(SC, Opaque(Quadratic(2e12, -2e9, 0.0)), residual=RES_C),
    tension=YieldBranch(ST, Opaque(Quadratic(5e11, -2e9, 0.0))),
    shear_H=Opaque(Quadratic(2e10, -0.6e9, 0.0)),
)
LAW_EXP = dataclasses.replace(LAW, compression=YieldBranch(SC, Exponential(0.6e6, 4e-4)))
RES_T, RES_S = 0.3e6, 0.2e6
# positive tension and shear residuals: floors on (4.97e-4, 7.116e-4) in alpha_tn and near alpha*
LAW_RES = dataclasses.replace(
    LAW, tension=YieldBranch(ST, Quadratic(5e11, -2e9, 0.0), residual=RES_T), shear_residual=RES_S
)


def G_of(law, sn):
    """Shear modulus from the equations (independent of the implementation)."""
    g = law.G
    if not isinstance(g, ShearModulusFN):
        return g
    F = sn * AREA
    fp = 0.5 * (F + math.sqrt(F * F + g.F_reg**2))
    return max(g.G_min, (fp ** (1 / 3) - g.R) * g.m)


def make_state(law, bonded=1.0, **fields):
    s = law.initial_state(1, np.array([bonded > 0.5]))
    for k, v in fields.items():
        s[k] = np.array([float(v)])
    return s


def one(law, en, et, state, area=None):
    return law.evaluate(np.array([en]), np.array([et]), state, area=area)


class Case(NamedTuple):
    law: ElastoPlastic
    en: float
    et: float
    state: dict
    area: float | None
    normal: tuple
    tangential: tuple
    G_floored: bool | None = None


# ---------------------------------------------------------------------------------------------
# generators of states and strains, one per branch
# ---------------------------------------------------------------------------------------------
fl = st.floats


def draw_normal(data, kind, law=LAW, bonded=1.0, broken=0.0):
    """(eps_n, state fields) landing on the normal branch ``kind``."""
    enp = data.draw(fl(-3e-4, 6e-4), label="eps_n_p")
    f = dict(eps_n_p=enp, broken=broken)
    if kind == "comp_elastic":
        a = data.draw(fl(0.0, 1.5e-3), label="alpha_c")
        sig = data.draw(fl(0.05, 0.95)) * S_c(a)
        f["alpha_c"] = a
    elif kind in ("comp_soft", "comp_hard", "comp_floor"):
        lo, hi = {
            "comp_soft": (0.0, 1.6e-4),
            "comp_hard": (8.2e-4, 2e-3),
            "comp_floor": (1.5e-4, 7.0e-4),
        }[kind]
        a = data.draw(fl(lo, hi), label="alpha_c")
        sig = S_c(a) + data.draw(fl(1e3, 1e5), label="overshoot")
        f["alpha_c"] = a
    elif kind == "comp_any":
        return draw_normal(
            data,
            data.draw(st.sampled_from(["comp_elastic", "comp_soft", "comp_hard", "comp_floor"])),
            law,
            bonded,
            broken,
        )
    elif kind == "tens_elastic":
        a = data.draw(fl(0.0, 6e-4), label="alpha_tn")
        sig = -data.draw(fl(0.05, 0.95)) * S_t(a)
        f["alpha_tn"] = a
    elif kind == "tens_plastic":
        a = data.draw(fl(0.0, 5e-4), label="alpha_tn")
        sig = -(S_t(a) + data.draw(fl(1e3, 1e5), label="overshoot"))
        f["alpha_tn"] = a
    else:  # pragma: no cover
        raise ValueError(kind)
    return enp + sig / E, f


def sigma_after_normal(law, en, fields, bonded, area):
    s = make_state(law, bonded, **fields)
    s["eps_t_p"] = np.zeros(1)
    r, _ = one(law, en, 0.0, s, area)
    return float(r.sigma_n[0])


def sign(data):
    return data.draw(st.sampled_from([-1.0, 1.0]), label="sign")


def scenario(name, data):
    """A random point on the branch ``name``."""
    et_p = data.draw(fl(-2e-3, 2e-3), label="eps_t_p")
    if name in (
        "comp_elastic",
        "comp_soft",
        "comp_hard",
        "comp_floor",
        "tens_elastic",
        "tens_plastic",
    ):
        tens = name.startswith("tens")
        bonded, broken = (
            (1.0, 0.0)
            if tens
            else (data.draw(st.sampled_from([(1.0, 0.0), (1.0, 1.0), (0.0, 0.0)])))
        )
        en, f = draw_normal(data, name, LAW, bonded, broken)
        sn = sigma_after_normal(LAW, en, f, bonded, None)
        a_s = data.draw(fl(0.0, 1e-3), label="alpha_s")
        Y = Y_bond(sn, a_s) if broken == 0.0 and bonded == 1.0 else MU * sn
        et = et_p + data.draw(fl(-0.9, 0.9)) * Y / G0
        code = {
            "comp_elastic": NB.COMP_ELASTIC,
            "comp_soft": NB.COMP_PLASTIC,
            "comp_hard": NB.COMP_PLASTIC,
            "comp_floor": NB.COMP_FLOOR,
            "tens_elastic": NB.TENS_ELASTIC,
            "tens_plastic": NB.TENS_PLASTIC,
        }[name]
        st_ = make_state(LAW, bonded, eps_t_p=et_p, alpha_s=a_s, **f)
        if name == "comp_soft":  # must end on the softening part
            assume(LAW.compression.H.slope(one(LAW, en, et, st_)[0].state["alpha_c"][0]) < 0)
        if name == "comp_hard":
            assume(LAW.compression.H.slope(one(LAW, en, et, st_)[0].state["alpha_c"][0]) > 0)
        return Case(LAW, en, et, st_, None, (code,), (TB.STICK, TB.COULOMB_STICK))

    if name in (
        "bond_stick",
        "bond_slip",
        "fn_stick",
        "fn_slip",
        "fn_near_floor_stick",
        "fn_near_floor_slip",
        "fn_floored",
        "fn_reg_stick",
        "fn_reg_slip",
        "generic_slip",
    ):
        if name.startswith("fn_reg"):
            law = LAW_FN0
        elif name.startswith("fn"):
            law = LAW_FN
        elif name.startswith("generic"):
            law = LAW_GENERIC
        else:
            law = LAW
        area = AREA if law.depends_on_force else None
        if name.startswith("fn_near"):  # G just above its floor (F_N ~ 0.052..0.08 N)
            f = dict(eps_n_p=data.draw(fl(-1e-4, 1e-4)))
            en = f["eps_n_p"] + data.draw(fl(5.2e4, 8e4)) / E
        elif name == "fn_floored":
            if data.draw(st.booleans(), label="tension bond"):
                en, f = draw_normal(data, "tens_elastic", law)
            else:
                f = dict(eps_n_p=data.draw(fl(-1e-4, 1e-4)))
                en = f["eps_n_p"] + data.draw(fl(1e2, 4.8e4)) / E
        elif name.startswith("fn_reg"):  # |F_N| ~ F_reg: the regularisation matters
            f = dict(eps_n_p=data.draw(fl(-1e-4, 1e-4)))
            en = f["eps_n_p"] + data.draw(fl(-2e3, 5e3)) / E
        elif name.startswith("fn"):
            f = dict(eps_n_p=data.draw(fl(-1e-4, 1e-4)))
            en = f["eps_n_p"] + data.draw(fl(3e5, 1.1e6)) / E
        else:
            kind = data.draw(
                st.sampled_from(
                    [
                        "comp_elastic",
                        "comp_soft",
                        "comp_hard",
                        "comp_floor",
                        "tens_elastic",
                        "tens_plastic",
                    ]
                ),
                label="normal",
            )
            en, f = draw_normal(data, kind, law)
        sn = sigma_after_normal(law, en, f, 1.0, area)
        a_s = data.draw(fl(0.0, 1e-3), label="alpha_s")
        Y0 = Y_bond(sn, a_s)
        assume(Y0 > 5e4)
        G = G_of(law, sn)
        slip = name.endswith("slip")
        if slip:
            mag = (Y0 + data.draw(fl(2e3, 2e5), label="overshoot")) / G
        else:
            mag = data.draw(fl(0.0, 0.9)) * Y0 / G
        et = et_p + sign(data) * mag
        gfl = None
        if name.startswith("fn"):
            gfl = name == "fn_floored"
        tcode = (TB.SLIP,) if slip else (TB.STICK,)
        if name == "fn_floored":
            tcode = (TB.STICK,)
        return Case(
            law,
            en,
            et,
            make_state(law, 1.0, eps_t_p=et_p, alpha_s=a_s, **f),
            area,
            tuple(NB),
            tcode,
            gfl,
        )

    if name in ("coulomb_stick", "coulomb_slip", "fn_coulomb_stick", "fn_coulomb_slip"):
        law, area = (LAW_FN, AREA) if name.startswith("fn") else (LAW, None)
        bonded, broken = data.draw(st.sampled_from([(1.0, 1.0), (0.0, 0.0)]))
        en, f = draw_normal(data, "comp_any", law, bonded, broken)
        sn = sigma_after_normal(law, en, f, bonded, area)
        assume(sn > 1e5)
        G = G_of(law, sn)
        Y = MU * sn
        v = data.draw(fl(1.05, 3.0)) if name.endswith("slip") else data.draw(fl(0.0, 0.95))
        et = et_p + sign(data) * v * Y / G
        tcode = TB.COULOMB_SLIP if name.endswith("slip") else TB.COULOMB_STICK
        return Case(
            law, en, et, make_state(law, bonded, eps_t_p=et_p, **f), area, tuple(NB), (tcode,)
        )

    if name == "break_tension":
        a = data.draw(fl(0.0, 6.5e-4), label="alpha_tn")
        enp = data.draw(fl(-3e-4, 3e-4))
        w = data.draw(fl(alpha_star_t() - a + 1e-6, 3e-3), label="opening")
        et = et_p + data.draw(fl(-1e-3, 1e-3))
        return Case(
            LAW,
            enp - w,
            et,
            make_state(LAW, 1.0, eps_n_p=enp, alpha_tn=a, eps_t_p=et_p),
            None,
            (NB.TENS_BREAK,),
            (TB.OPEN,),
        )

    if name in (
        "break_shear_stick",
        "break_shear_slip",
        "fn_break_shear_stick",
        "fn_break_shear_slip",
    ):
        law, area = (LAW_FN, AREA) if name.startswith("fn") else (LAW, None)
        kind = data.draw(st.sampled_from(["comp_elastic", "comp_soft", "comp_floor"]))
        en, f = draw_normal(data, kind, law)
        sn = sigma_after_normal(law, en, f, 1.0, area)
        assume(2e5 < sn < 3e6)
        ast = alpha_star_s(sn)
        a_s = data.draw(fl(0.0, 0.95), label="alpha_s / alpha*") * ast
        G = G_of(law, sn)
        v = data.draw(fl(1.05, 3.0)) if name.endswith("slip") else data.draw(fl(0.02, 0.95))
        mag = (ast - a_s) + v * MU * sn / G
        et = et_p + sign(data) * mag
        tcode = TB.BREAK_SLIP if name.endswith("slip") else TB.BREAK_STICK
        return Case(
            law,
            en,
            et,
            make_state(law, 1.0, eps_t_p=et_p, alpha_s=a_s, **f),
            area,
            tuple(NB),
            (tcode,),
        )

    if name == "break_shear_open":  # shear capacity exhausted while the bond is in tension
        en, f = draw_normal(data, data.draw(st.sampled_from(["tens_elastic", "tens_plastic"])))
        sn = sigma_after_normal(LAW, en, f, 1.0, None)
        ast = alpha_star_s(sn) if ETA * (C + sn) > 0 else 0.0
        a_s = data.draw(fl(0.0, 0.95)) * ast
        mag = (ast - a_s) + data.draw(fl(1e-5, 1e-3))
        et = et_p + sign(data) * mag
        return Case(
            LAW,
            en,
            et,
            make_state(LAW, 1.0, eps_t_p=et_p, alpha_s=a_s, **f),
            None,
            (NB.TENS_ELASTIC, NB.TENS_PLASTIC),
            (TB.BREAK_OPEN,),
        )

    if name == "tens_floor":  # on a positive tension residual
        a = data.draw(fl(5.1e-4, 6.8e-4), label="alpha_tn")
        enp = data.draw(fl(-3e-4, 3e-4))
        en = enp - (RES_T + data.draw(fl(1e3, 1e5), label="overshoot")) / E
        return Case(
            LAW_RES,
            en,
            et_p,
            make_state(LAW_RES, 1.0, eps_n_p=enp, alpha_tn=a, eps_t_p=et_p),
            None,
            (NB.TENS_FLOOR,),
            (TB.STICK,),
        )

    if name == "shear_floor":  # slipping on a positive shear residual
        en, f = draw_normal(data, "comp_elastic", LAW_RES)
        sn = sigma_after_normal(LAW_RES, en, f, 1.0, None)
        a_s = data.draw(fl(0.9, 0.99), label="alpha_s / alpha*") * alpha_star_s(sn)
        mag = (RES_S + data.draw(fl(1e3, 1e4), label="overshoot")) / G0
        et = et_p + sign(data) * mag
        state = make_state(LAW_RES, 1.0, eps_t_p=et_p, alpha_s=a_s, **f)
        return Case(LAW_RES, en, et, state, None, tuple(NB), (TB.SLIP_FLOOR,))

    if name == "open":
        bonded, broken = data.draw(st.sampled_from([(1.0, 1.0), (0.0, 0.0)]))
        enp = data.draw(fl(-6e-4, 6e-4))
        en = enp - data.draw(fl(1e-6, 1e-3))
        et = et_p + data.draw(fl(-1e-3, 1e-3))
        return Case(
            LAW,
            en,
            et,
            make_state(LAW, bonded, eps_n_p=enp, broken=broken, eps_t_p=et_p),
            None,
            (NB.OPEN,),
            (TB.OPEN,),
        )
    raise ValueError(name)  # pragma: no cover


BRANCH_SCENARIOS = [
    "comp_elastic",
    "tens_elastic",
    "comp_soft",
    "comp_hard",
    "comp_floor",
    "tens_plastic",
    "bond_stick",
    "bond_slip",
    "coulomb_stick",
    "coulomb_slip",
    "fn_stick",
    "fn_slip",
    "fn_near_floor_stick",
    "fn_near_floor_slip",
    "fn_floored",
    "fn_reg_stick",
    "fn_reg_slip",
    "fn_coulomb_stick",
    "fn_coulomb_slip",
    "break_tension",
    "break_shear_stick",
    "break_shear_slip",
    "fn_break_shear_stick",
    "fn_break_shear_slip",
    "break_shear_open",
    "open",
    "generic_slip",
    "tens_floor",
    "shear_floor",
]

H_FD = 2e-10  # FD step in strain; branch switches closer than 3 H_FD are rejected


def codes(law, en, et, state, area):
    _, info = one(law, en, et, state, area)
    return int(info.normal[0]), int(info.tangential[0]), bool(info.G_floored[0])


def fd_tangent(law, en, et, state, area, h=H_FD):
    def s(a, b):
        r, _ = one(law, a, b, state, area)
        return np.array([r.sigma_n[0], r.tau[0]])

    D = np.empty((2, 2))
    D[:, 0] = (s(en + h, et) - s(en - h, et)) / (2 * h)
    D[:, 1] = (s(en, et + h) - s(en, et - h)) / (2 * h)
    return D


def check_case(case: Case):
    law, en, et, state, area = case.law, case.en, case.et, case.state, case.area
    res, info = one(law, en, et, state, area)
    c0 = codes(law, en, et, state, area)
    assume(c0[0] in case.normal and c0[1] in case.tangential)
    if case.G_floored is not None:
        assume(c0[2] == case.G_floored)
    for dn, dt in ((1, 0), (-1, 0), (0, 1), (0, -1)):  # reject points near a branch switch
        assume(codes(law, en + 3 * H_FD * dn, et + 3 * H_FD * dt, state, area) == c0)
    assert not res.failed[0]
    D = res.D[0]
    assert D[0, 1] == 0.0
    np.testing.assert_allclose(D, fd_tangent(law, en, et, state, area), rtol=1e-5, atol=1e-6 * E)
    return res, info


@pytest.mark.parametrize("name", BRANCH_SCENARIOS)
@SETTINGS
@given(data=st.data())
def test_tangent_matches_finite_differences(name, data):
    check_case(scenario(name, data))


@SETTINGS
@given(data=st.data())
def test_coupling_block_is_significant_in_slip(data):
    """d tau/d eps_n is large on the slip branches: a frozen-limit tangent (D_tn = 0) fails."""
    case = scenario(data.draw(st.sampled_from(["bond_slip", "coulomb_slip", "fn_slip"])), data)
    res, _ = check_case(case)
    Dfd = fd_tangent(case.law, case.en, case.et, case.state, case.area)
    assume(abs(res.D[0, 0, 0]) > 0.1 * E)  # not on the normal floor
    assert abs(Dfd[1, 0]) > 0.05 * E
    if not case.law.depends_on_force:  # then d tau/d eps_n = sign(tau) D_nn x (positive)
        assert np.sign(res.D[0, 1, 0]) == np.sign(res.tau[0]) * np.sign(res.D[0, 0, 0])


@SETTINGS
@given(data=st.data())
def test_force_dependent_G_couples_stick(data):
    """In stick, G(F_N) gives d tau/d eps_n = G'(sigma_n) A (eps_t - eps_t_p) E_n != 0."""
    case = scenario(data.draw(st.sampled_from(["fn_stick", "fn_reg_stick"])), data)
    res, _ = check_case(case)
    e = case.et - case.state["eps_t_p"][0]
    assume(abs(e) > 1e-5)
    assert abs(res.D[0, 1, 0]) > 1e-3 * E * abs(e) / 1e-3


def test_area_is_required_only_for_force_dependent_G():
    s = LAW_FN.initial_state(2)
    with pytest.raises(ValueError, match="area"):
        LAW_FN.update(np.full(2, 1e-4), np.zeros(2), s)
    with pytest.raises(ValueError, match="area"):
        LAW_FN.update(np.full(2, 1e-4), np.zeros(2), s, area=np.array([1e-6, -1.0]))
    out = LAW_FN.update(np.full(2, 1e-4), np.zeros(2), s, area=1e-6)  # scalar broadcasts
    assert out.sigma_n.shape == (2,)
    LAW.update(np.full(2, 1e-4), np.zeros(2), LAW.initial_state(2))  # constant G: no area
    LAW.update(np.full(2, 1e-4), np.zeros(2), LAW.initial_state(2), area=None)


def test_shear_modulus_fn_regularisation_and_floor():
    g = GFN0
    F = np.array([-1.0, -1e-3, 0.0, 1e-3, 1.0, 1e3])
    G = g.value(F)
    assert np.all(G >= g.G_min) and np.all(np.diff(G) > 0)  # monotone, positive
    np.testing.assert_allclose(g.value(1e3), 2e10 * 10.0, rtol=1e-9)  # = m F^(1/3) for F >> F_reg
    assert np.all(np.isfinite(g.slope(F)))
    assert GFN.value(-1.0) == GFN.G_min and GFN.slope(-1.0) == 0.0  # tension: floored
    assert g.value(-1e6) < 2 * g.G_min  # F_+ -> 0 in tension (not |F_N|): no stiffening
    fd = (g.value(F + 1e-9) - g.value(F - 1e-9)) / 2e-9
    np.testing.assert_allclose(g.slope(F[1:-1]), fd[1:-1], rtol=1e-5)
    with pytest.raises(ValueError):
        ShearModulusFN(R=0.0, m=1.0, G_min=0.0, F_reg=1.0)


# ---------------------------------------------------------------------------------------------
# the return mapping lands on the yield surface; the elastic law holds with the new history
# ---------------------------------------------------------------------------------------------
SURFACE_SCENARIOS = [
    "comp_soft",
    "comp_hard",
    "comp_floor",
    "tens_plastic",
    "bond_slip",
    "coulomb_slip",
    "fn_slip",
    "break_shear_slip",
    "generic_slip",
    "tens_floor",
    "shear_floor",
]


@pytest.mark.parametrize("name", SURFACE_SCENARIOS)
@SETTINGS
@given(data=st.data())
def test_return_mapping_lands_on_the_yield_surface(name, data):
    case = scenario(name, data)
    law = case.law
    res, info = one(law, case.en, case.et, case.state, case.area)
    assume(info.normal[0] in case.normal and info.tangential[0] in case.tangential)
    s = {k: v[0] for k, v in res.state.items()}
    sn, tau = res.sigma_n[0], res.tau[0]
    tol = 1e-10 * SC
    # elastic laws with the new plastic strains
    assert abs(sn - E * (case.en - s["eps_n_p"])) <= tol
    G = G_of(law, sn)
    assert abs(tau - G * (case.et - s["eps_t_p"])) <= tol
    nb = info.normal[0]
    if nb == NB.COMP_PLASTIC or nb == NB.COMP_FLOOR:
        assert abs(sn - S_c(s["alpha_c"])) <= tol
        assert s["alpha_c"] - case.state["alpha_c"][0] == pytest.approx(
            s["eps_n_p"] - case.state["eps_n_p"][0], rel=1e-12, abs=1e-18
        )
    if nb == NB.TENS_PLASTIC:
        assert abs(-sn - S_t(s["alpha_tn"])) <= tol
    tb = info.tangential[0]
    if tb == TB.SLIP:
        assert abs(abs(tau) - Y_bond(sn, s["alpha_s"])) <= tol
    if tb in (TB.COULOMB_SLIP, TB.BREAK_SLIP):
        assert abs(abs(tau) - MU * sn) <= tol
    if nb == NB.TENS_FLOOR:
        assert abs(-sn - RES_T) <= tol and ST + Ht(s["alpha_tn"]) < RES_T
    if tb == TB.SLIP_FLOOR:
        assert abs(abs(tau) - RES_S) <= tol and 0 < ETA * (C + sn) + Hs(s["alpha_s"]) < RES_S


def test_generic_newton_agrees_with_closed_form():
    rng = np.random.default_rng(7)
    n = 400
    s = LAW.initial_state(n, rng.random(n) < 0.7)
    s["eps_n_p"] = rng.uniform(-2e-4, 4e-4, n)
    s["alpha_c"] = rng.uniform(0, 1.5e-3, n)
    s["alpha_tn"] = rng.uniform(0, 7e-4, n)
    s["alpha_s"] = rng.uniform(0, 2e-3, n)
    s["eps_t_p"] = rng.uniform(-1e-3, 1e-3, n)
    s["broken"] = np.where(rng.random(n) < 0.2, 1.0, 0.0)
    en = s["eps_n_p"] + rng.uniform(-1.5e-3, 1.5e-3, n)
    et = s["eps_t_p"] + rng.uniform(-4e-3, 4e-3, n)
    a, ia = LAW.evaluate(en, et, s)
    b, ib = LAW_GENERIC.evaluate(en, et, s)
    assert not b.failed.any()
    np.testing.assert_array_equal(ia.normal, ib.normal)
    np.testing.assert_array_equal(ia.tangential, ib.tangential)
    for k in a.state:
        np.testing.assert_allclose(b.state[k], a.state[k], rtol=1e-9, atol=1e-15, err_msg=k)
    np.testing.assert_allclose(b.sigma_n, a.sigma_n, rtol=1e-9, atol=1e-4)
    np.testing.assert_allclose(b.tau, a.tau, rtol=1e-9, atol=1e-4)
    np.testing.assert_allclose(b.D, a.D, rtol=1e-7, atol=1e-3)
    assert len(set(ia.normal)) >= 6 and len(set(ia.tangential)) >= 6  # many branches at once


@SETTINGS
@given(a0=fl(0.0, 2e-3), over=fl(1e2, 3e6), enp=fl(-1e-4, 1e-4))
def test_exponential_hardening_newton(a0, over, enp):
    """Non-polynomial H: local Newton lands on the surface and its tangent is consistent."""
    br = LAW_EXP.compression
    en = enp + (br.strength(a0) + over) / E
    state = make_state(LAW_EXP, 0.0, eps_n_p=enp, alpha_c=a0)
    res, info = one(LAW_EXP, en, 0.0, state)
    assert info.normal[0] == NB.COMP_PLASTIC and not res.failed[0]
    a1 = res.state["alpha_c"][0]
    expected = SC - 0.6e6 * (1 - math.exp(-a1 / 4e-4))
    assert abs(res.sigma_n[0] - expected) <= 1e-10 * SC
    Hp = -0.6e6 / 4e-4 * math.exp(-a1 / 4e-4)
    assert res.D[0, 0, 0] == pytest.approx(E * Hp / (E + Hp), rel=1e-9)
    np.testing.assert_allclose(
        res.D[0], fd_tangent(LAW_EXP, en, 0.0, state, None), rtol=1e-5, atol=1e-6 * E
    )


def test_failed_points_are_marked_not_raised():
    class Bad:
        def value(self, a):
            a = np.asarray(a, dtype=float)
            return np.where(a > 1e-4, np.nan, -1e9 * a)

        def slope(self, a):
            return np.full(np.shape(a), -1e9)

    law = dataclasses.replace(LAW, compression=YieldBranch(SC, Bad()))
    s = law.initial_state(3)
    en = np.array([1e-4, 2e-3, 3.2e-4])  # elastic, return runs into NaN, return fine
    out = law.update(en, np.zeros(3), s)
    assert out.failed.tolist() == [False, True, False]
    assert np.all(np.isfinite(out.sigma_n)) and np.all(np.isfinite(out.D))
    assert law.update(np.array([np.nan]), np.zeros(1), law.initial_state(1)).failed[0]


# ---------------------------------------------------------------------------------------------
# vectorisation: a batch equals its points one by one
# ---------------------------------------------------------------------------------------------
@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_batch_equals_pointwise(data):
    names = data.draw(
        st.lists(
            st.sampled_from([n for n in BRANCH_SCENARIOS if not n.startswith(("fn", "generic"))]),
            min_size=2,
            max_size=12,
        )
    )
    cases = [scenario(n, data) for n in names]
    en = np.array([c.en for c in cases])
    et = np.array([c.et for c in cases])
    state = {k: np.concatenate([c.state[k] for c in cases]) for k in LAW.state_fields}
    batch = LAW.update(en, et, state)
    for i, c in enumerate(cases):
        r, _ = one(LAW, c.en, c.et, c.state)
        assert batch.sigma_n[i] == r.sigma_n[0] and batch.tau[i] == r.tau[0]
        np.testing.assert_array_equal(batch.D[i], r.D[0])
        assert batch.flags[i] == r.flags[0]
        for k in state:
            assert batch.state[k][i] == r.state[k][0]
    for k in state:  # state_old is never mutated
        np.testing.assert_array_equal(state[k], np.concatenate([c.state[k] for c in cases]))


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_elastic_shortcut_is_the_full_return_mapping(data):
    """Intact bonds whose trial state is elastic get their answer without the return
    mappings (ElastoPlastic._elastic_bonds): bit for bit what the full kernel returns, for
    every point of a batch that mixes every branch (the shortcut must pick no point whose
    branch is another), with either apex reading."""
    names = data.draw(st.lists(st.sampled_from(
        [n for n in BRANCH_SCENARIOS if not n.startswith("fn")]), min_size=4, max_size=16))
    # the shortcut's own points, and points it must leave to the return mappings
    names += ["comp_elastic", "tens_elastic", "bond_stick", "comp_soft", "bond_slip"]
    cases = [scenario(n, data) for n in names]
    en = np.array([c.en for c in cases])
    et = np.array([c.et for c in cases])
    state = {k: np.concatenate([c.state[k] for c in cases]) for k in LAW.state_fields}
    for law in (cases[0].law, dataclasses.replace(cases[0].law, apex="slip")):
        assume(not law.depends_on_force)
        easy = law._elastic_bonds(en, et, state)
        assume(easy.any())
        assert not easy.all()
        fast, fi = law.evaluate(en, et, state)
        full, ki = law._kernel(en, et, state, state, None)
        for a, b in ((fast.sigma_n, full.sigma_n), (fast.tau, full.tau), (fast.D, full.D),
                     (fast.flags, full.flags), (fast.failed, full.failed),
                     (fi.normal, ki.normal), (fi.tangential, ki.tangential)):
            np.testing.assert_array_equal(a, b)
        for k in full.state:
            np.testing.assert_array_equal(fast.state[k], full.state[k], err_msg=k)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_compiled_kernel_is_the_numpy_kernel_bit_for_bit(data):
    """The compiled kernel (kernels/elastoplastic_jit.py, used for quadratic hardening and a
    constant G) returns every output of the numpy one (its elastic shortcut and return
    mappings) bit for bit, on batches that mix every branch, with both apex readings, with
    and without residual strengths, and on non-finite strains (failed points)."""
    names = data.draw(st.lists(st.sampled_from(
        [n for n in BRANCH_SCENARIOS if not n.startswith(("fn", "generic"))]),
        min_size=1, max_size=16))
    names += ["comp_elastic", "bond_slip", "break_tension", "break_shear_slip", "open"]
    cases = [scenario(n, data) for n in names]
    en = np.array([c.en for c in cases])
    et = np.array([c.et for c in cases])
    if data.draw(st.booleans()):
        en[0], et[-1] = np.nan, np.inf
    state = {k: np.concatenate([c.state[k] for c in cases]) for k in LAW.state_fields}
    for law in (LAW, LAW_RES, dataclasses.replace(LAW, apex="slip"), LAW_SLIP, MICRO):
        assert law._jit_params is not None  # the compiled path applies
        prev = _jit.ENABLED
        try:
            _jit.ENABLED = True
            fast, fi = law.evaluate(en, et, state)
            _jit.ENABLED = False
            ref, ri = law.evaluate(en, et, state)
        finally:
            _jit.ENABLED = prev
        pairs = {"sigma_n": (fast.sigma_n, ref.sigma_n), "tau": (fast.tau, ref.tau),
                 "D": (fast.D, ref.D), "flags": (fast.flags, ref.flags),
                 "failed": (fast.failed, ref.failed), "normal": (fi.normal, ri.normal),
                 "tangential": (fi.tangential, ri.tangential), "G": (fi.G, ri.G),
                 "G_floored": (fi.G_floored, ri.G_floored)}
        for what, (a, b) in pairs.items():
            assert a.dtype == b.dtype, what
            np.testing.assert_array_equal(a.view(np.uint8), b.view(np.uint8),
                                          err_msg=f"{what} ({law.apex}, {names})")
        assert list(fast.state) == list(ref.state)
        for k in ref.state:
            np.testing.assert_array_equal(fast.state[k].view(np.uint64),
                                          ref.state[k].view(np.uint64), err_msg=k)


def test_compiled_kernel_applies_only_to_quadratic_hardening_and_constant_G():
    assert _jit.AVAILABLE  # numba is a dependency
    for law in (LAW, LAW_RES, MICRO, ElastoPlastic.from_paper("macro")):
        assert law._jit_params is not None
    for law in (LAW_FN, LAW_GENERIC, LAW_EXP):
        assert law._jit_params is None


# ---------------------------------------------------------------------------------------------
# 1D stress paths against closed forms
# ---------------------------------------------------------------------------------------------
MICRO = ElastoPlastic.from_paper("micro")


def test_compression_path_linear_softening_closed_form():
    """Peak at sigma_c, then sigma_c + E H'/(E+H') (eps - eps_peak); unloading with E_n."""
    law = dataclasses.replace(MICRO, compression=YieldBranch(1.13e6, Quadratic.linear(-1.216e9)))
    Ep, Hp, sc = 3.6e9, -1.216e9, 1.13e6
    Et = Ep * Hp / (Ep + Hp)
    e_pk = sc / Ep

    def envelope(e):
        return np.where(e <= e_pk, Ep * e, np.maximum(sc + Et * (e - e_pk), 0.0))

    e1, e2, e3 = 6e-4, 3e-4, 1.1e-3
    legs = [
        np.union1d(np.linspace(0, e1, 61), [e_pk]),
        np.linspace(e1, e2, 31)[1:],
        np.linspace(e2, e3, 81)[1:],
    ]
    eps = np.concatenate(legs)
    p = uniaxial_path_normal(law, eps, bonded=False)
    s1 = float(envelope(e1))
    ep1 = e1 - s1 / Ep  # plastic strain after the first leg
    k1, k2 = len(legs[0]), len(legs[0]) + len(legs[1])
    expected = np.concatenate(
        [
            envelope(legs[0]),
            np.maximum(Ep * (legs[1] - ep1), 0.0),  # unloading; unbonded: opens at sigma = 0
            np.where(legs[2] <= e1, np.maximum(Ep * (legs[2] - ep1), 0.0), envelope(legs[2])),
        ]
    )
    np.testing.assert_allclose(p.sigma_n, expected, rtol=1e-12, atol=1e-6)
    assert p.sigma_n.max() == pytest.approx(sc, rel=1e-12)
    # tangents along the path
    Dnn = p.D[:, 0, 0]
    soft = (eps > e_pk + 1e-9) & (expected > 1.0) & (np.arange(len(eps)) < k1)
    np.testing.assert_allclose(Dnn[soft], Et, rtol=1e-12)
    unl = np.arange(k1, k2)
    closed_unl = unl[expected[unl] > 0]
    np.testing.assert_allclose(Dnn[closed_unl], Ep, rtol=1e-15)  # unloading slope E_n
    np.testing.assert_allclose(
        np.diff(p.sigma_n[closed_unl]) / np.diff(eps[closed_unl]), Ep, rtol=1e-9
    )
    # beyond eps = alpha* = sc/|H'| the strength is exhausted: sigma = 0 with zero tangent
    gone = (np.arange(len(eps)) >= k2) & (eps > sc / -Hp + 1e-9)
    assert gone.sum() > 5 and np.all(Dnn[gone] == 0.0) and np.all(p.sigma_n[gone] == 0.0)
    # unbonded: open (not closed, D = 0) while unloaded below the plastic strain
    opened = unl[Ep * (eps[unl] - ep1) < 0]
    assert opened.size > 5 and not np.any(p.flags[opened] & FLAG_CLOSED)
    assert np.all(p.D[opened] == 0.0)
    assert not p.failed.any()


def test_tension_path_to_break_and_broken_reloading():
    """Bonded tension: elastic, linear softening, break at zero strength; then unilateral."""
    Hp = -2e9
    # c > sigma_t: the tension branch, not the apex of the Coulomb envelope (sigma_n = -c),
    # decides where a pure pull breaks the bond
    law = dataclasses.replace(LAW, tension=YieldBranch(ST, Quadratic.linear(Hp)), c=2.0e6)
    Et = E * Hp / (E + Hp)
    e_pk = -ST / E
    a_star = ST / -Hp  # plastic strain at exhaustion
    eps = np.concatenate([np.linspace(0, -1.2e-3, 121), np.linspace(-1.2e-3, -3.5e-4, 86)[1:]])
    p = uniaxial_path_normal(law, eps, bonded=True)
    first = eps[:121]
    env = np.where(first >= e_pk, E * first, np.minimum(-ST + Et * (first - e_pk), 0.0))
    np.testing.assert_allclose(p.sigma_n[:121], env, rtol=1e-12, atol=1e-6)
    kb = int(np.argmax(p.state["broken"] > 0))
    assert kb > 0 and p.state["broken"][kb - 1] == 0.0
    # broken exactly where the plastic strain reaches alpha*: eps_n_p = -alpha*
    assert p.state["alpha_tn"][kb] == pytest.approx(a_star, rel=1e-12)
    assert p.state["eps_n_p"][kb] == pytest.approx(-a_star, rel=1e-12)
    assert p.flags[kb] & FLAG_BROKEN and not p.flags[kb] & (FLAG_BONDED | FLAG_CLOSED)
    assert np.all(p.flags[:kb] & FLAG_BONDED)
    # after the break: no tension ever; compression E (eps - eps_p) from eps_p = -alpha*
    after = np.arange(kb, len(eps))
    np.testing.assert_allclose(
        p.sigma_n[after], np.maximum(E * (eps[after] + a_star), 0.0), rtol=1e-12, atol=1e-6
    )
    assert np.all(p.sigma_n[after] >= 0.0)
    assert np.all(p.flags[after] & FLAG_BROKEN)


def test_tension_residual_holds_until_exhaustion_then_drops():
    """With a positive tension residual the floor carries -RES_T until sigma_t + H = 0, where
    the bond breaks and the stress drops to 0 (a discontinuity chosen by the user)."""
    eps = np.linspace(0.0, -1.2e-3, 241)
    p = uniaxial_path_normal(dataclasses.replace(LAW_RES, c=2.0e6), eps, bonded=True)  # c > st
    kb = int(np.argmax(p.state["broken"] > 0))
    floor = (p.state["alpha_tn"] > 4.98e-4) & (np.arange(len(eps)) < kb)
    assert floor.sum() > 3
    np.testing.assert_allclose(p.sigma_n[floor], -RES_T, rtol=1e-12)
    assert np.all(p.D[floor, 0, 0] == 0.0)
    assert p.state["alpha_tn"][kb] == pytest.approx(alpha_star_t(), rel=1e-12)
    assert np.all(p.sigma_n[kb:] == 0.0)


def test_compression_does_not_break_a_bond():
    law = MICRO
    # crushed to zero strength (eps_n_p = 1.5e-3), then unloaded into tension of about
    # -0.5 MPa, within the cohesion c = 1 MPa (beyond -c the bond would break in tension)
    eps = np.concatenate([np.linspace(0, 1.5e-3, 151), np.linspace(1.5e-3, 1.36e-3, 51)[1:]])
    p = uniaxial_path_normal(law, eps, bonded=True)
    assert np.all(p.state["broken"] == 0.0) and np.all(p.flags & FLAG_BONDED)
    # crushed to zero strength, then unloaded: the intact bond goes into tension
    assert p.sigma_n[-1] == pytest.approx(E * (eps[-1] - p.state["eps_n_p"][-1]), rel=1e-12)
    assert p.sigma_n[-1] < 0.0


# ---------------------------------------------------------------------------------------------
# bonds: breakage in tension and in shear; broken contacts are unilateral Coulomb
# ---------------------------------------------------------------------------------------------
def test_broken_contact_carries_no_tension_and_follows_coulomb():
    n = 5
    s = LAW.initial_state(n, np.ones(n, bool))
    s["broken"][:] = 1.0
    s["eps_n_p"] = np.array([0.0, 1e-4, -3e-4, 0.0, 0.0])
    en = np.array([-1e-4, 5e-5, -2e-4, 1e-4, 1e-4])
    et = np.array([1e-3, 0.0, 1e-3, 1e-5, -1e-3])
    out = LAW.update(en, et, s)
    sig = np.maximum(E * (en - s["eps_n_p"]), 0.0)
    np.testing.assert_allclose(out.sigma_n, sig, rtol=1e-14)
    assert np.all(out.sigma_n >= 0)
    # open points: zero everything, elastic slip released
    op = sig == 0
    assert np.all(out.tau[op] == 0) and np.all(out.D[op] == 0)
    np.testing.assert_array_equal(out.state["eps_t_p"][op], et[op])
    # closed: stick below mu sigma_n, slip on it, with mu_broken (not eta) and no cohesion
    assert out.tau[3] == pytest.approx(G0 * 1e-5) and not out.flags[3] & FLAG_SLIP
    assert out.tau[4] == pytest.approx(-MU * sig[4]) and out.flags[4] & FLAG_SLIP
    assert np.all(out.flags & FLAG_BROKEN) and not np.any(out.flags & FLAG_BONDED)


def test_unbonded_point_is_unilateral_from_the_start():
    out = LAW.update(np.array([-1e-4, 1e-4]), np.array([0.0, 1.0]), LAW.initial_state(2))
    assert out.sigma_n[0] == 0.0 and out.tau[1] == pytest.approx(MU * E * 1e-4)
    assert not np.any(out.flags & (FLAG_BONDED | FLAG_BROKEN))


def test_bond_breaks_in_shear_under_compression():
    """Constant compression, increasing slip: peak eta(c+sigma_n), softening on H_t, break
    when the strength reaches 0, then the rest of the slip loads the Coulomb contact."""
    sn = 0.5e6
    et = np.linspace(0.0, 6e-3, 601)
    p = drive_path(LAW, np.full(et.shape, sn / E), et, bonded=True)
    np.testing.assert_allclose(p.sigma_n, sn, rtol=1e-14)
    Y0 = ETA * (C + sn)
    assert p.tau.max() == pytest.approx(Y0, rel=1e-12)  # peak exactly at r(sigma_n)
    kb = int(np.argmax(p.state["broken"] > 0))
    assert kb > 0
    # before the break: tau = Y(alpha_s) on slip, and tau = G (eps_t - eps_t_p) always
    pre = np.arange(kb)
    np.testing.assert_allclose(p.tau[pre], G0 * (et[pre] - p.state["eps_t_p"][pre]), atol=1e-6)
    sl = pre[(p.flags[pre] & FLAG_SLIP) > 0]
    assert sl.size > 10
    np.testing.assert_allclose(
        p.tau[sl], [Y_bond(sn, a) for a in p.state["alpha_s"][sl]], atol=1e-4
    )
    assert np.all(np.diff(p.tau[sl]) < 0)  # softening
    # the break happens at the exhaustion point alpha*
    a_star = alpha_star_s(sn)
    assert p.state["alpha_s"][kb - 1] < a_star
    # slip is monotone here, so eps_t_p = alpha_s; at exhaustion tau = 0, so the broken
    # contact starts from zero shear stress at eps_t* = alpha* and reloads with G
    np.testing.assert_allclose(p.state["eps_t_p"][:kb], p.state["alpha_s"][:kb], atol=1e-15)
    e_star = a_star
    post = np.arange(kb, len(et))
    expected = np.minimum(G0 * (et[post] - e_star), MU * sn)
    np.testing.assert_allclose(p.tau[post], expected, rtol=1e-9, atol=1e-3)
    assert np.all(p.flags[post] & FLAG_BROKEN) and np.all(p.flags[post] & FLAG_CLOSED)
    assert p.flags[-1] & FLAG_SLIP and p.tau[-1] == pytest.approx(MU * sn)


def test_bond_breaks_in_shear_under_tension_and_opens():
    sn = -0.3e6
    et = np.linspace(0.0, 5e-3, 201)
    p = drive_path(LAW, np.full(et.shape, sn / E), et, bonded=True)
    kb = int(np.argmax(p.state["broken"] > 0))
    assert kb > 0
    np.testing.assert_allclose(p.sigma_n[:kb], sn, rtol=1e-14)
    assert np.all(p.sigma_n[kb:] == 0.0) and np.all(p.tau[kb:] == 0.0)
    assert np.all(p.D[kb:] == 0.0) and not np.any(p.flags[kb:] & FLAG_CLOSED)


def test_shear_strength_vanishes_when_tension_exceeds_cohesion():
    """sigma_n < -c: r = eta (c + sigma_n) < 0, past the apex of the Coulomb envelope: the
    bond breaks (and opens) whatever its slip, exactly zero included. (It used to break
    only on |tau| > 0, so that in a pure pull the round-off of tau decided.)"""
    sn = -1.05e6  # tensile strength is 1.17e6 > c
    s = make_state(LAW, 1.0)
    for et in (0.0, 1e-15, -1e-15, 1e-6):
        r, info = one(LAW, sn / E, et, s)
        assert info.tangential[0] == TB.BREAK_OPEN, et
        assert r.sigma_n[0] == 0.0 and r.tau[0] == 0.0 and r.flags[0] & FLAG_BROKEN
        assert np.all(r.D == 0.0)
    # just inside the apex the bond holds its tension with no shear
    r, _ = one(LAW, -0.99e6 / E, 0.0, s)
    assert r.flags[0] & FLAG_BONDED and not r.flags[0] & FLAG_BROKEN
    assert r.sigma_n[0] == pytest.approx(-0.99e6)


def test_flags():
    s = LAW.initial_state(4, np.array([True, True, False, True]))
    en = np.array([SC / E * 1.2, -ST / E * 0.5, -1e-4, 1e-4])
    et = np.array([0.0, 0.0, 0.0, 1e-2])
    out = LAW.update(en, et, s)
    f = out.flags
    assert f[0] & FLAG_YIELD_N and f[0] & FLAG_CLOSED and f[0] & FLAG_BONDED
    assert f[1] & FLAG_CLOSED and f[1] & FLAG_BONDED and not f[1] & FLAG_YIELD_N
    assert f[2] == 0
    assert f[3] & FLAG_SLIP and f[3] & FLAG_BROKEN and f[3] & FLAG_CLOSED
    assert out.state["bonded"].tolist() == [1.0, 1.0, 0.0, 1.0]  # bonded records the start


# ---------------------------------------------------------------------------------------------
# Newton with the consistent tangent: quadratic convergence to the law's own answer
# ---------------------------------------------------------------------------------------------
def newton(law, state, U, K, use_coupling=True, it=25):
    e = np.zeros(2)
    norms = []
    for _ in range(it):
        r, info = law.evaluate(e[:1], e[1:], state)
        R = np.array([r.sigma_n[0], r.tau[0]]) + K @ (e - U)
        norms.append(np.linalg.norm(R))
        if norms[-1] < 1e-9 * norms[0]:
            break
        J = r.D[0].copy()
        if not use_coupling:
            J[1, 0] = 0.0
        e = e - np.linalg.solve(J + K, R)
    return e, norms, r, info


def test_newton_converges_quadratically_and_limit_follows_current_sigma_n():
    K = np.array([[6.0e9, -1.0e9], [-1.0e9, 4.0e9]])  # coupled surroundings
    state = make_state(LAW, 1.0, alpha_s=5e-4)
    # the far-field strains U are chosen so that e* (bond slip, coupled) is the solution
    e_star = np.array([2e-4, (Y_bond(E * 2e-4, 5e-4) + 1e5) / G0 + 1e-4])
    r_star = LAW.update(e_star[:1], e_star[1:], state)
    U = e_star + np.linalg.solve(K, np.array([r_star.sigma_n[0], r_star.tau[0]]))
    e, norms, r, info = newton(LAW, state, U, K)
    np.testing.assert_allclose(e, e_star, rtol=1e-9)
    assert info.tangential[0] == TB.SLIP and info.normal[0] == NB.COMP_ELASTIC
    assert len(norms) <= 8
    rates = [
        math.log(norms[k + 1] / norms[0]) / math.log(norms[k] / norms[0])
        for k in range(1, len(norms) - 1)
        if norms[k] < 1e-2 * norms[0]
    ]
    assert rates and max(rates) > 1.8  # quadratic
    # the converged tau sits on the limit of the *converged* sigma_n
    a = r.state["alpha_s"][0]
    assert abs(r.tau[0]) == pytest.approx(Y_bond(r.sigma_n[0], a), rel=1e-12)
    # without the coupling block the same iteration is only linear
    _, norms_frozen, _, _ = newton(LAW, state, U, K, use_coupling=False)
    assert len(norms_frozen) > len(norms) + 5


# ---------------------------------------------------------------------------------------------
# the paper's parameter sets (DESIGN 1.6, 1.7)
# ---------------------------------------------------------------------------------------------
def test_paper_sets_match_design_tables():
    m, M = ElastoPlastic.from_paper("micro"), ElastoPlastic.from_paper(set="macro")
    assert (m.E_n, m.l_n, m.l_t, m.G, m.c, m.eta, m.mu_broken) == (
        3.6e9,
        2.0e-4,
        5.0e-3,
        1.0e9,
        1.0e6,
        0.7,
        0.7,
    )
    assert m.compression == YieldBranch(1.13e6, Quadratic(0.0, -1.216e9, 0.0))
    assert m.tension == YieldBranch(1.17e6, Quadratic(1.5e9, -2.0e9, 0.0))
    assert m.shear_H == Quadratic(1.5e9, -2.8e9, 0.0)
    assert (M.E_n, M.l_n, M.l_t, M.G) == (1788e9, 2.5e-4, 5.8e-3, 490e9)
    assert M.compression.H == Quadratic(0.0, -5.95841e10, 0.0)
    assert M.tension.H == Quadratic(3.60151e10, -9.8e10, 0.0)
    assert M.shear_H == Quadratic(3.60151e10, -1.372e10, 0.0)
    assert ElastoPlastic.from_paper("micro", mu_broken=0.4).mu_broken == 0.4
    r = ElastoPlastic.from_paper("micro", compression_residual=0.565e6)
    assert r.compression.residual == 0.565e6
    with pytest.raises(ValueError):
        ElastoPlastic.from_paper("mezzo")
    assert set(PAPER_SETS) == {"micro", "macro"}
    assert isinstance(m, ContactLaw) and m.is_bonding


def test_paper_micro_compression_peak_and_softening_length():
    """Peak 1.13 MPa; the strength is gone at a strain ~3x the elastic strain at peak."""
    e_pk = 1.13e6 / 3.6e9
    eps = np.union1d(np.linspace(0.0, 1.5e-3, 3001), [e_pk])
    p = uniaxial_path_normal(MICRO, eps, bonded=False)
    assert p.sigma_n.max() == pytest.approx(1.13e6, rel=1e-12)
    assert eps[np.argmax(p.sigma_n)] == e_pk
    k0 = int(np.argmax((eps > e_pk) & (p.sigma_n <= 0.0)))
    e_zero = eps[k0]
    ratio = e_zero / e_pk  # = E/|b2| = 2.96: DESIGN 1.6's "about three times"
    assert 2.8 < ratio < 3.1
    assert ratio == pytest.approx(3.6e9 / 1.216e9, abs=5e-7 / e_pk)
    # the descending branch itself spans (E/|b2| - 1) = 1.96 peak strains
    assert (e_zero - e_pk) / e_pk == pytest.approx(3.6e9 / 1.216e9 - 1, abs=5e-7 / e_pk)


def test_paper_sets_snap_back_thresholds():
    """N contacts in series with one softening snap back iff N > E/|H'| (DESIGN 1.5 note)."""
    M = ElastoPlastic.from_paper("macro")
    n_crit = M.E_n / abs(M.compression.H.slope(0.0))
    assert 29 < n_crit < 31 and 49 > n_crit  # a 49-contact column snaps back
    eps_pk = M.compression.sigma_y / M.E_n
    alpha_zero = M.compression.sigma_y / abs(M.compression.H.b2)
    assert alpha_zero / eps_pk == pytest.approx(n_crit)


def test_paper_micro_shear_is_brittle():
    """Micro set: G + H_t'(0) = 1e9 - 2.8e9 < 0, so the bond has no stable shear softening
    under strain control: the first root of the return is on the floor and the bond breaks
    at the first plastic step (the only admissible root)."""
    sn = 0.5e6
    Y0 = 0.7 * (1e6 + sn)
    et = np.linspace(0.0, 2 * Y0 / 1e9, 401)
    p = drive_path(MICRO, np.full(et.shape, sn / MICRO.E_n), et, bonded=True)
    k1 = int(np.argmax(p.flags & FLAG_SLIP))
    assert p.tau[k1 - 1] <= Y0 and et[k1] * 1e9 > Y0
    assert p.state["broken"][k1] == 1.0 and p.state["broken"][k1 - 1] == 0.0
    assert abs(p.tau[k1]) <= 0.7 * sn + 1e-6


def test_law_from_config_duck_typed():
    class NS:
        def __init__(self, **kw):
            self.__dict__.update(kw)

    spec = NS(
        E_n=3.6e9,
        l_n=2e-4,
        l_t=5e-3,
        G=None,
        G_FN=NS(R=0.2, m=1.25e9, G_min=7e8, F_reg=1e-3),
        compression=NS(sigma_y=1.13e6, b1=0.0, b2=-1.216e9, b3=0.0, residual=0.5e6),
        tension=NS(sigma_y=1.17e6, b1=1.5e9, b2=-2e9, b3=0.0, residual=0.0),
        shear=NS(b1=1.5e9, b2=-2.8e9, b3=0.0, residual=0.0),
        c=1e6,
        eta=0.7,
        mu_broken=0.6,
    )
    law = law_from_config(spec)
    assert law.depends_on_force and law.G == ShearModulusFN(0.2, 1.25e9, 7e8, 1e-3)
    assert law.compression.residual == 0.5e6 and law.mu_broken == 0.6
    spec.G, spec.G_FN = 1e9, None
    assert law_from_config(spec).G == 1e9


def test_parameter_validation():
    with pytest.raises(ValueError):
        dataclasses.replace(LAW, E_n=0.0)
    with pytest.raises(ValueError):
        dataclasses.replace(LAW, G=-1.0)
    with pytest.raises(ValueError):
        YieldBranch(1e6, Quadratic(), residual=-1.0)
    with pytest.raises(TypeError):
        dataclasses.replace(LAW, shear_H=3.0)
    with pytest.raises(ValueError, match="state_old"):
        LAW.update(np.zeros(1), np.zeros(1), {"eps_t": np.zeros(1)})


# ---------------------------------------------------------------------------------------------
# apex = "slip": past the apex of the Coulomb envelope a bond in tension slips, it does not break
# ---------------------------------------------------------------------------------------------
RES_APEX = 5.0e4  # (not RES_S: that is LAW_RES's shear residual)
LAW_SLIP = dataclasses.replace(LAW, apex="slip", shear_residual=RES_APEX)
LAW_SLIP0 = dataclasses.replace(LAW, apex="slip")  # no residual: slips at tau = 0


@pytest.mark.parametrize("normal", ["tens_elastic", "tens_plastic"])
@pytest.mark.parametrize(("law", "stick"), [(LAW_SLIP, True), (LAW_SLIP, False),
                                             (LAW_SLIP0, False)], ids=["stick", "slip", "slip0"])
@SETTINGS
@given(data=st.data())
def test_apex_slip_tangent_matches_finite_differences(normal, law, stick, data):
    """An intact bond in tension past the apex (eta (c + sigma_n) + H_t < 0): on the tension
    branch it was on (elastic or softening), with tau on the floored shear strength (stick
    below it, slip on it); still intact. The tangent equals central finite differences."""
    # tension between -c and the tension strength (above c while alpha_tn < 5.5e-5)
    enp = data.draw(fl(-3e-4, 6e-4), label="eps_n_p")
    a_tn = data.draw(fl(0.0, 4e-5), label="alpha_tn")
    if normal == "tens_elastic":
        sig = -(C + 2e4 + data.draw(fl(0.0, 1.0)) * (S_t(a_tn) - C - 3e4))
    else:
        sig = -(S_t(a_tn) + data.draw(fl(1e3, 1e5), label="overshoot"))
    en, f = enp + sig / E, dict(eps_n_p=enp, alpha_tn=a_tn)
    sn = sigma_after_normal(law, en, f, 1.0, None)
    a_s = data.draw(fl(0.0, 1e-3), label="alpha_s")
    assume(ETA * (C + sn) + Hs(a_s) < -1e4)  # past the apex, not at it
    et_p = data.draw(fl(-2e-3, 2e-3), label="eps_t_p")
    if stick:
        et = et_p + data.draw(fl(-0.9, 0.9)) * RES_APEX / G0
    else:
        et = et_p + sign(data) * data.draw(fl(1.1, 50.0)) * max(law.shear_residual, 1e3) / G0
    state = make_state(law, 1.0, eps_t_p=et_p, alpha_s=a_s, **f)
    nb = NB.TENS_ELASTIC if normal == "tens_elastic" else NB.TENS_PLASTIC
    tb = TB.STICK if stick else TB.SLIP_FLOOR
    res, _ = check_case(Case(law, en, et, state, None, (nb,), (tb,)))
    assert res.flags[0] & FLAG_BONDED and not res.flags[0] & FLAG_BROKEN
    assert res.sigma_n[0] == pytest.approx(sn, rel=1e-12)
    assert abs(res.tau[0]) <= law.shear_residual * (1 + 1e-12)
    if not stick:
        assert abs(res.tau[0]) == pytest.approx(law.shear_residual, abs=1e-9)
        assert res.D[0, 1, 1] == 0.0 and res.D[0, 1, 0] == 0.0


def test_apex_slip_pure_pull_reaches_the_tension_branch_and_breaks_there():
    """A pull with a little slip: "break" breaks the bond at sigma_n = -c (the apex);
    "slip" carries the tension on to sigma_t, softens on H(alpha_tn) and breaks where that is
    exhausted, with |tau| at most the residual past the apex."""
    eps = np.linspace(0.0, -1.2e-3, 241)
    et = 1e-6 * np.linspace(0.0, 1.0, eps.size)
    brk = drive_path(LAW, eps, et, bonded=True)
    kb = int(np.argmax(brk.state["broken"] > 0))
    assert kb > 0 and -brk.sigma_n[:kb].min() < C * (1 + 1e-12)  # broke at the apex
    for law in (LAW_SLIP, LAW_SLIP0):
        p = drive_path(law, eps, et, bonded=True)
        ks = int(np.argmax(p.state["broken"] > 0))
        assert ks > kb
        assert -p.sigma_n[:ks].min() == pytest.approx(ST, rel=0.01)  # the tension peak
        assert p.state["alpha_tn"][ks] == pytest.approx(alpha_star_t(), rel=1e-12)
        past = p.sigma_n < -C  # past the apex (H_t <= 0 for these small slips)
        assert past.sum() > 10
        assert np.all(np.abs(p.tau[past]) <= law.shear_residual * (1 + 1e-12))
        assert np.all(p.flags[:ks] & FLAG_BONDED)
        assert np.all(p.sigma_n[ks:] == 0.0) and np.all(p.flags[ks:] & FLAG_BROKEN)


def test_apex_slip_still_breaks_in_shear_under_compression():
    sn = 0.5e6
    et = np.linspace(0.0, 6e-3, 601)
    a = drive_path(LAW, np.full(et.shape, sn / E), et, bonded=True)
    b = drive_path(LAW_SLIP0, np.full(et.shape, sn / E), et, bonded=True)
    assert np.any(b.state["broken"] > 0)
    np.testing.assert_array_equal(a.tau, b.tau)
    np.testing.assert_array_equal(a.state["broken"], b.state["broken"])


def test_apex_reading_is_validated():
    with pytest.raises(ValueError, match="apex"):
        dataclasses.replace(LAW, apex="tension")
