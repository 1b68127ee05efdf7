"""Analytic checks that cases carry: Hertz line contact.

Plane strain Hertz (two cylinders, or a cylinder on a half-space), line load ``P`` [N/m]:

    1/E* = (1 - nu_1^2)/E_1 + (1 - nu_2^2)/E_2,   1/R = 1/R_1 + 1/R_2,
    a = sqrt(4 P R / (pi E*)),   p_0 = 2 P / (pi a),   p(x) = p_0 sqrt(1 - x^2 / a^2).

The computed half-width and peak pressure are estimated robustly by a least-squares fit of
``p(x)^2 = p_0^2 - (p_0/a)^2 (x - x_0)^2`` (a parabola in x, linear in its coefficients) to
the nodal contact pressures of the nodes in contact, not read off single nodes. Nodes whose
pressure is below ``cut`` x max are left out of the fit (the penalty smears the edge of the
contact zone over about one element). ``P`` is the computed total normal contact force per
unit thickness, so the comparison isolates the pressure *distribution*.
"""

from __future__ import annotations

import numpy as np


def hertz_analytic(P, R1, R2, E1, nu1, E2, nu2):
    """Half-width ``a`` [m] and peak pressure ``p0`` [Pa]; ``R2 = inf`` for a flat."""
    Es = 1.0 / ((1 - nu1**2) / E1 + (1 - nu2**2) / E2)
    R = 1.0 / (1.0 / R1 + (0.0 if np.isinf(R2) else 1.0 / R2))
    a = np.sqrt(4.0 * P * R / (np.pi * Es))
    return float(a), float(2.0 * P / (np.pi * a)), float(Es), float(R)


def fit_hertz_profile(x, p, cut: float = 0.05):
    """Fit ``p^2 = p0^2 - (p0/a)^2 (x - x0)^2``: returns (a, p0, x0, n_used)."""
    x = np.asarray(x, dtype=float)
    p = np.asarray(p, dtype=float)
    use = p > cut * p.max()
    if use.sum() < 3:
        raise ValueError("fewer than three nodes in contact: cannot fit a Hertz profile")
    A = np.stack([np.ones(use.sum()), x[use], x[use] ** 2], axis=1)
    c0, c1, c2 = np.linalg.lstsq(A, p[use] ** 2, rcond=None)[0]
    if c2 >= 0:
        raise ValueError("contact pressure profile is not Hertz-like (no maximum)")
    Cp = -c2
    x0 = c1 / (2 * Cp)
    p0sq = c0 + Cp * x0**2
    return float(np.sqrt(p0sq / Cp)), float(np.sqrt(p0sq)), float(x0), int(use.sum())


def hertz_check(pd_list, thickness, R1, R2, E1, nu1, E2, nu2):
    """Computed vs analytic half-width and peak pressure from contact point data.

    ``pd_list``: the point data of the contact's passes (first pass used for the profile).
    """
    pdict = pd_list[0]
    if pdict is None or len(pdict["sigma_n"]) == 0:
        raise ValueError("no contact points")
    n = pdict["force"]
    sig = pdict["sigma_n"]
    # total normal force of all passes (two-pass: each carries half)
    P = 0.0
    for pd in pd_list:
        if pd is not None:
            P += float(np.linalg.norm(pd["force"].sum(axis=0)))
    P /= thickness
    # contact tangent: perpendicular to the resultant force
    f = n.sum(axis=0)
    f = f / np.linalg.norm(f)
    tdir = np.array([-f[1], f[0]])
    x = pdict["x"] @ tdir
    a_fit, p0_fit, x0, used = fit_hertz_profile(x, sig)
    a, p0, Es, R = hertz_analytic(P, R1, R2, E1, nu1, E2, nu2)
    return {
        "line_load": P,
        "E_star": Es,
        "R_eff": R,
        "a_analytic": a,
        "p0_analytic": p0,
        "a_computed": a_fit,
        "p0_computed": p0_fit,
        "a_rel_error": a_fit / a - 1.0,
        "p0_rel_error": p0_fit / p0 - 1.0,
        "a_over_R": a / R1,
        "nodes_in_fit": used,
        "nodes_in_contact": int(np.count_nonzero(sig > 0)),
        "x0": x0,
    }
