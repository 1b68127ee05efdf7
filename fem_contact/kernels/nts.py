"""Node-to-segment (NTS) contact kinematics and element vectors, batched over pairs.

A pair is a slave node ``x_s`` and a straight master segment ``x_1 -> x_2`` (current
coordinates). Its 6 DOFs are ordered ``u = [x_s, x_1, x_2]`` (x, y each). With

    d = x_2 - x_1,  l = |d|,  t = d / l,  n = (t_y, -t_x)  (outward: right-hand normal),
    r = x_s - x_1,

the kinematic quantities are (DESIGN 1.1)

    xi  = r.d / (d.d)                projection parameter (0 at x_1, 1 at x_2)
    g   = r.n = (r_x d_y - r_y d_x) / l    normal gap, positive open
    s   = l (xi - xi_ref)                  slip since the last converged state [m]

``xi_ref`` is the last converged contact point expressed in this segment's parameter. All
three are written as functions of ``q = [r, d]`` (4 variables, ``q = B u`` with a constant
``B``), so gradients and Hessians are exact (variation of ``xi``, of ``n`` and of ``l``
included; Wriggers, *Computational Contact Mechanics*, ch. 9).

The element residual and tangent follow from the virtual work of the contact stresses

    delta Pi = A (l_n sigma_n delta eps_n + l_t tau delta eps_t),
    eps_n = -(g - g_0) / l_n,  eps_t = eps_t_old + s / l_t,

so ``r_e = w A (-sigma_n grad g + tau grad s)`` (``Shape: (n, 6)``) in the internal-force
convention, and ``K_e = d r_e / d u`` (``Shape: (n, 6, 6)``, unsymmetric with friction).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# q = [r_x, r_y, d_x, d_y] = B @ [xs_x, xs_y, x1_x, x1_y, x2_x, x2_y]
_B = np.array(
    [
        [1.0, 0.0, -1.0, 0.0, 0.0, 0.0],
        [0.0, 1.0, 0.0, -1.0, 0.0, 0.0],
        [0.0, 0.0, -1.0, 0.0, 1.0, 0.0],
        [0.0, 0.0, 0.0, -1.0, 0.0, 1.0],
    ]
)
_R = np.array([[0.0, 1.0], [-1.0, 0.0]])  # n = R t
_I2 = np.eye(2)


@dataclass(frozen=True)
class Kinematics:
    """Gap, projection and slip of n pairs, with exact first and second derivatives.

    Gradients have shape (n, 6), Hessians (n, 6, 6), w.r.t. ``[x_s, x_1, x_2]``. With
    ``fixed`` given, the Hessians hold only the pairs whose frame is not fixed (``~fixed``,
    in order: fixed frames are linear, their Hessians zero), or are None (not computed).
    """

    g: np.ndarray
    xi: np.ndarray
    s: np.ndarray
    normal: np.ndarray  # (n, 2)
    tangent: np.ndarray  # (n, 2)
    length: np.ndarray  # (n,)
    dg: np.ndarray
    ds: np.ndarray
    d2g: np.ndarray | None
    d2s: np.ndarray | None
    fixed: np.ndarray | None = None  # (n,) bool: pairs whose frame (normal, tangent) is fixed


def _outer(a, b):
    return np.einsum("ni,nj->nij", a, b)


def kinematics(xs, x1, x2, xi_ref, *, second: bool = True) -> Kinematics:
    """Evaluate the NTS kinematics of n pairs.

    ``xs, x1, x2``: (n, 2) current coordinates; ``xi_ref``: (n,) reference projection.
    ``second=False`` skips the Hessians (None is returned), for residual-only evaluations.
    """
    xs = np.asarray(xs, dtype=float)
    x1 = np.asarray(x1, dtype=float)
    x2 = np.asarray(x2, dtype=float)
    xi_ref = np.asarray(xi_ref, dtype=float)
    n = xs.shape[0]
    r = xs - x1
    d = x2 - x1
    qq = np.einsum("ni,ni->n", d, d)  # l^2
    l = np.sqrt(qq)
    t = d / l[:, None]
    nrm = t @ _R.T  # n = R t  -> (t_y, -t_x)
    c = r[:, 0] * d[:, 1] - r[:, 1] * d[:, 0]
    g = c / l
    p = np.einsum("ni,ni->n", r, d)
    xi = p / qq
    w = xi - xi_ref
    s = l * w

    Rtr = r @ _R  # R^T r  (row-vector form: (R^T r)_j = sum_i R_ij r_i)
    # gradients w.r.t. q = [r, d]
    gq = np.concatenate([nrm, (Rtr - g[:, None] * t) / l[:, None]], axis=1)
    xi_d = r / qq[:, None] - 2.0 * (p / qq**2)[:, None] * d
    xiq = np.concatenate([d / qq[:, None], xi_d], axis=1)
    lq = np.concatenate([np.zeros((n, 2)), t], axis=1)
    sq = w[:, None] * lq + l[:, None] * xiq

    dg = gq @ _B
    ds = sq @ _B
    if not second:
        return Kinematics(g, xi, s, nrm, t, l, dg, ds, None, None)

    l3 = l**3
    # Hessian of g in q
    Hg = np.zeros((n, 4, 4))
    g_rd = (_R[None, :, :] - _outer(nrm, t)) / l[:, None, None]
    Hg[:, 0:2, 2:4] = g_rd
    Hg[:, 2:4, 0:2] = np.transpose(g_rd, (0, 2, 1))
    Hg[:, 2:4, 2:4] = (
        -(_outer(Rtr, d) + _outer(d, Rtr)) / l3[:, None, None]
        - (c / l3)[:, None, None] * _I2
        + 3.0 * (c / l**5)[:, None, None] * _outer(d, d)
    )
    # Hessian of xi in q
    Hxi = np.zeros((n, 4, 4))
    xi_rd = _I2[None] / qq[:, None, None] - 2.0 * _outer(d, d) / (qq**2)[:, None, None]
    Hxi[:, 0:2, 2:4] = xi_rd
    Hxi[:, 2:4, 0:2] = np.transpose(xi_rd, (0, 2, 1))
    Hxi[:, 2:4, 2:4] = (
        -2.0 * (_outer(r, d) + _outer(d, r)) / (qq**2)[:, None, None]
        - 2.0 * (p / qq**2)[:, None, None] * _I2
        + 8.0 * (p / qq**3)[:, None, None] * _outer(d, d)
    )
    # Hessian of l in q
    Hl = np.zeros((n, 4, 4))
    Hl[:, 2:4, 2:4] = (_I2[None] - _outer(t, t)) / l[:, None, None]
    # s = l w, w = xi - xi_ref
    Hs = w[:, None, None] * Hl + _outer(lq, xiq) + _outer(xiq, lq) + l[:, None, None] * Hxi

    BT = _B.T
    d2g = BT @ Hg @ _B
    d2s = BT @ Hs @ _B
    return Kinematics(g, xi, s, nrm, t, l, dg, ds, d2g, d2s)


def element_vectors(kin: Kinematics, sigma_n, tau, D, area, l_n, l_t, *, tangent: bool = True):
    """Residual (n, 6) and tangent (n, 6, 6) of n pairs from the law's stresses and tangent.

    ``area`` (n,) is the weight of each pair (tributary area times pass weight) [m^2];
    ``D`` (n, 2, 2) the law's tangent d(sigma_n, tau)/d(eps_n, eps_t); ``l_n, l_t`` scalars or
    (n,) arrays. The strains are ``eps_n = -(g - g0)/l_n`` and ``eps_t = eps_t_old + s/l_t``.
    """
    a = np.asarray(area, dtype=float)
    res = a[:, None] * (-sigma_n[:, None] * kin.dg + tau[:, None] * kin.ds)
    if not tangent:
        return res, None
    l_n = np.broadcast_to(np.asarray(l_n, dtype=float), a.shape)
    l_t = np.broadcast_to(np.asarray(l_t, dtype=float), a.shape)
    deps_n = -kin.dg / l_n[:, None]
    deps_t = kin.ds / l_t[:, None]
    dsig = D[:, 0, 0, None] * deps_n + D[:, 0, 1, None] * deps_t
    dtau = D[:, 1, 0, None] * deps_n + D[:, 1, 1, None] * deps_t
    K = _outer(kin.ds, dtau) - _outer(kin.dg, dsig)
    if kin.d2g is None:
        raise ValueError("element_vectors: the tangent needs the Hessians (second=True)")
    if kin.fixed is None:
        K += -sigma_n[:, None, None] * kin.d2g + tau[:, None, None] * kin.d2s
    elif not kin.fixed.all():  # bond frames are linear: Hessian terms for the others only
        f = ~kin.fixed
        K[f] += -sigma_n[f, None, None] * kin.d2g + tau[f, None, None] * kin.d2s
    return res, a[:, None, None] * K


def project(xs, x1, x2):
    """Projection parameter and gap only, (n,) each: cheap version for the search."""
    r = xs - x1
    d = x2 - x1
    qq = np.einsum("ni,ni->n", d, d)
    xi = np.einsum("ni,ni->n", r, d) / qq
    g = (r[:, 0] * d[:, 1] - r[:, 1] * d[:, 0]) / np.sqrt(qq)
    return xi, g
