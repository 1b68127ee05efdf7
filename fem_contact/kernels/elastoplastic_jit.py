"""The return mappings of :class:`~fem_contact.kernels.elastoplastic.ElastoPlastic`
compiled point by point with numba, for the laws whose three hardening functions are
:class:`~fem_contact.kernels.elastoplastic.Quadratic` (the paper's, and every law a case
file builds) and whose shear modulus is constant.

Why: the numpy kernel is vectorised over points, but a bonded assembly asks it for a few
dozen yielding points at a time among ~16,000 elastic ones, and on such small arrays its
~150 array operations cost ~1.2 ms per evaluation whatever their size (the 1250-disk rigid
compression: 4114 evaluations, 6.6 s of its 41 s in the law). Compiled, one loop over the
points does the same arithmetic in microseconds.

The same results, bit for bit: every expression is the numpy kernel's (``_kernel``,
``_return_1d``, ``_first_positive_root``, ``_exhaustion``), written in the same order with
the same operations (IEEE float64, no fast-math, no contraction into fused multiply-adds),
and ``np.maximum``/``np.minimum``'s propagation of NaN is kept (:func:`_fmax`). A test
draws points on every branch and compares both kernels' every output bit for bit
(``tests/test_law_elastoplastic.py``), and the tangent tests run on this kernel.

``AVAILABLE`` is False when numba cannot be imported: the numpy kernel is then used
(``FEM_CONTACT_JIT=0`` in the environment does the same, e.g. to compare). The compiled code
is cached next to this file (numba's ``cache=True``): the first run on a machine compiles
it (a few seconds, once), later ones load it.
"""

from __future__ import annotations

import logging
import math
import os

import numpy as np

log = logging.getLogger(__name__)

try:  # pragma: no cover - numba is a dependency; the numpy kernel remains if it is missing
    import numba
except ImportError:  # pragma: no cover
    numba = None

ENABLED = os.environ.get("FEM_CONTACT_JIT", "1").strip().lower() not in ("0", "false", "no")
AVAILABLE = numba is not None

# branch codes: the values of elastoplastic.NormalBranch / TangentialBranch (checked there)
NB_OPEN, NB_COMP_ELASTIC, NB_COMP_PLASTIC, NB_COMP_FLOOR = 0, 1, 2, 3
NB_TENS_ELASTIC, NB_TENS_PLASTIC, NB_TENS_FLOOR, NB_TENS_BREAK = 4, 5, 6, 7
TB_OPEN, TB_STICK, TB_SLIP, TB_SLIP_FLOOR = 0, 1, 2, 3
TB_BREAK_STICK, TB_BREAK_SLIP, TB_BREAK_OPEN, TB_COULOMB_STICK, TB_COULOMB_SLIP = 4, 5, 6, 7, 8
# state flags: laws.FLAG_* (checked there)
F_CLOSED, F_SLIP, F_YIELD_N, F_BONDED, F_BROKEN = 1, 2, 4, 8, 16


def _jit(f):
    if numba is None:  # pragma: no cover
        return f
    return numba.njit(cache=True, error_model="numpy")(f)


def _jit_inline(f):
    """A tiny helper, inlined where it is called (numba's own inlining: each call of a
    compiled function costs a few ns, ~7 of them per elastic point otherwise; inlining the
    return mappings too made the first compilation take 10 s instead of 2.5 s)."""
    if numba is None:  # pragma: no cover
        return f
    return numba.njit(cache=True, error_model="numpy", inline="always")(f)


def _jit_entry(f):
    if numba is None:  # pragma: no cover
        return f
    return numba.njit(cache=True, error_model="numpy")(f)


@_jit_inline
def _fmax(a, b):
    """``np.maximum`` of two floats: NaN if either is NaN."""
    if a != a or b != b:
        return np.nan
    return a if a >= b else b


@_jit_inline
def _fmin(a, b):
    """``np.minimum`` of two floats: NaN if either is NaN."""
    if a != a or b != b:
        return np.nan
    return a if a <= b else b


@_jit_inline
def _finite(x):
    return math.isfinite(x)


@_jit
def _first_positive_root(A, B, C):
    """``elastoplastic._first_positive_root`` for one point."""
    x_lin = -C / B if B < 0 else np.inf
    disc = B * B - 4.0 * A * C
    sq = np.sqrt(_fmax(disc, 0.0))
    qq = -0.5 * (B + np.copysign(sq, B))
    r1 = qq / A
    r2 = C / qq
    r1 = r1 if r1 > 0 else np.inf
    r2 = r2 if r2 > 0 else np.inf
    x_q = _fmin(r1, r2) if disc >= 0 else np.inf
    return x_lin if A == 0 else x_q


@_jit
def _return_1d(q, E, a0, sy, b1, b2, b3, res, tol):
    """``elastoplastic._return_1d`` for one point with quadratic ``H``:
    ``(dgamma, plastic, floored, slope, tangent, failed)``."""
    S0 = _fmax(sy + ((b1 * a0 + b2) * a0 + b3), res)
    plastic = q > S0 + tol
    failed = not (_finite(q) and _finite(S0))
    plastic = plastic and not failed
    dgamma = 0.0
    floored = False
    slope = 0.0
    if plastic:
        x_floor = (q - res) / E
        C = q - sy - ((b1 * a0 + b2) * a0 + b3)
        x_slope = _first_positive_root(-b1, -(E + (2.0 * b1 * a0 + b2)), C)
        fail = not _finite(C)
        on_floor = not (x_slope < x_floor)
        x = x_floor if on_floor else x_slope
        dgamma = x
        floored = on_floor
        ax = a0 + x
        slope = 0.0 if on_floor else 2.0 * b1 * ax + b2
        failed = failed or fail
    if not plastic:
        tangent = E
    elif floored:
        tangent = 0.0
    else:
        tangent = E * slope / (E + slope)
    return dgamma, plastic, floored, slope, tangent, failed


@_jit
def _exhaustion(a0, sy, b1, b2, b3, x_max):
    """``elastoplastic._exhaustion`` for one point with quadratic ``H``:
    ``(x_star, exhausted, dx_dsy, failed)``."""
    R0 = sy + ((b1 * a0 + b2) * a0 + b3)
    already = R0 <= 0
    x = _first_positive_root(b1, 2.0 * b1 * a0 + b2, 1.0 if already else R0)
    failed = not _finite(R0)
    if already:
        x = 0.0
    am = a0 + x_max
    end = sy + ((b1 * am + b2) * am + b3)
    exhausted = already or (x <= x_max) or (end <= 0)
    x = _fmin(x, x_max) if exhausted else 0.0
    if already or not exhausted:
        dx = 0.0
    else:
        ax = a0 + x
        dx = -1.0 / (2.0 * b1 * ax + b2)
    if not _finite(dx):
        dx = 0.0
    return x, exhausted, dx, failed


@_jit_inline
def _easy(sig_tr, ae, ac, atn, a_s, prm):
    """``ElastoPlastic._elastic_bonds`` for an intact bond with finite strains: its trial
    state elastic in both directions and far from a break (the same arithmetic)."""
    G, eta, c, tol = prm[1], prm[2], prm[3], prm[5]
    if sig_tr > 0:
        S_n = _fmax(prm[6] + ((prm[7] * ac + prm[8]) * ac + prm[9]), prm[10])
    else:
        S_n = _fmax(prm[11] + ((prm[12] * atn + prm[13]) * atn + prm[14]), prm[15])
    normal_ok = _finite(S_n) and (abs(sig_tr) <= S_n + tol)
    R_s = eta * (c + sig_tr) + ((prm[16] * a_s + prm[17]) * a_s + prm[18])
    S_s = _fmax(R_s, prm[19])
    q_t = G * ae
    return normal_ok and _finite(S_s) and (R_s > 0) and (q_t <= S_s + tol)


@_jit_inline
def _shortcut(en, et, epsnp0, etp0, ac0, atn0, as0, bonded, broken0, prm):
    """``(easy, sigma_n trial, eps_t trial - eps_t_p)``: whether a point takes the numpy
    kernel's elastic shortcut (ElastoPlastic._merge_elastic: an intact bond, finite
    strains, elastic in both directions and far from a break)."""
    if (bonded > 0.5) and (broken0 < 0.5) and _finite(en) and _finite(et):
        sig_tr = prm[0] * (en - epsnp0)
        e_tr = et - etp0
        return _easy(sig_tr, abs(e_tr), ac0, atn0, as0, prm), sig_tr, e_tr
    return False, 0.0, 0.0


@_jit_inline
def _shortcut_point(sig_tr, e_tr, etp0, epsnp0, ac0, atn0, as0, broken0, prm):
    """:func:`_point`'s answer on the elastic shortcut, whose answer is the return
    mappings' up to the sign of zeros: the history as it was, D = diag(E_n, G) with +0.0
    off the diagonal."""
    return (sig_tr, (-1.0 if e_tr < 0 else 1.0) * (prm[1] * abs(e_tr)), prm[0], 0.0, prm[1],
            etp0, epsnp0, ac0, atn0, as0, broken0, F_CLOSED | F_BONDED, False,
            NB_COMP_ELASTIC if sig_tr > 0 else NB_TENS_ELASTIC, TB_STICK)


@_jit_inline
def _point(en, et, epsnp0, etp0, ac0, atn0, as0, bonded, broken0, prm, apex_break):
    """One point's return mappings (``ElastoPlastic._kernel`` with a constant ``G``):
    ``(sigma_n, tau, D_nn, D_tn, D_tt, eps_t_p, eps_n_p, alpha_c, alpha_tn, alpha_s,
    broken, flags, failed, normal code, tangential code)``. ``prm``: E, G, eta, c, mu, tol,
    sy_c, b1_c, b2_c, b3_c, res_c, sy_t, b1_t, b2_t, b3_t, res_t, b1_s, b2_s, b3_s, res_s.
    The elastic shortcut (:func:`_shortcut`), else :func:`_return_mappings`."""
    easy, sig_tr, e_tr = _shortcut(en, et, epsnp0, etp0, ac0, atn0, as0, bonded, broken0,
                                   prm)
    if easy:
        return _shortcut_point(sig_tr, e_tr, etp0, epsnp0, ac0, atn0, as0, broken0, prm)
    return _return_mappings(en, et, epsnp0, etp0, ac0, atn0, as0, bonded, broken0, prm,
                            apex_break)


@_jit
def _return_mappings(en, et, epsnp0, etp0, ac0, atn0, as0, bonded, broken0, prm,
                     apex_break):
    """:func:`_point` off its elastic shortcut."""
    E, G, eta, c, mu, tol = prm[0], prm[1], prm[2], prm[3], prm[4], prm[5]
    syc, b1c, b2c, b3c, resc = prm[6], prm[7], prm[8], prm[9], prm[10]
    syt, b1t, b2t, b3t, rest = prm[11], prm[12], prm[13], prm[14], prm[15]
    b1s, b2s, b3s, ress = prm[16], prm[17], prm[18], prm[19]
    dG = 0.0  # a constant G
    intact0 = (bonded > 0.5) and (broken0 < 0.5)
    brk_i = broken0
    fail = not (_finite(en) and _finite(et))
    # ---------------- normal law
    sig_tr = E * (en - epsnp0)
    sn = 0.0
    Dnn = 0.0
    enp = epsnp0
    ac = ac0
    atn = atn0
    dg_n = 0.0
    code_n = NB_OPEN
    if sig_tr > 0:
        dgam, pl, fl, _, tg, rf = _return_1d(sig_tr, E, ac, syc, b1c, b2c, b3c, resc, tol)
        sn = sig_tr - E * dgam
        enp += dgam
        ac += dgam
        dg_n = dgam
        Dnn = tg
        if not pl:
            code_n = NB_COMP_ELASTIC
        elif fl:
            code_n = NB_COMP_FLOOR
        else:
            code_n = NB_COMP_PLASTIC
        fail = fail or rf
    elif intact0:
        q = -sig_tr
        dgam, pl, fl, _, tg, rf = _return_1d(q, E, atn, syt, b1t, b2t, b3t, rest, tol)
        xs, exh, _, xf = _exhaustion(atn, syt, b1t, b2t, b3t, dgam)
        brk = pl and exh
        dg = xs if brk else dgam
        sn = 0.0 if brk else -(q - E * dgam)
        enp -= dg
        atn += dg
        dg_n = dg
        Dnn = 0.0 if brk else tg
        if brk:
            code_n = NB_TENS_BREAK
        elif not pl:
            code_n = NB_TENS_ELASTIC
        elif fl:
            code_n = NB_TENS_FLOOR
        else:
            code_n = NB_TENS_PLASTIC
        if brk:
            brk_i = 1.0
        fail = fail or rf or (pl and xf)
    # ---------------- tangential law (sees the new sigma_n)
    closed = (code_n != NB_OPEN) and (code_n != NB_TENS_BREAK)
    intact = intact0 and (brk_i < 0.5)
    e_tr = et - etp0
    s = -1.0 if e_tr < 0 else 1.0
    ae = abs(e_tr)
    qt = G * ae
    t_i = 0.0
    Dtt = 0.0
    Dtn = 0.0
    etp_i = et
    a_si = as0
    dg_t = 0.0
    code_t = TB_OPEN
    if closed and intact:
        rr = eta * (c + sn)
        dgam, pl, fl, Sp, tg, rf = _return_1d(qt, G, a_si, rr, b1s, b2s, b3s, ress, tol)
        xs, exh, dxdr, xf = _exhaustion(a_si, rr, b1s, b2s, b3s, dgam)
        if apex_break:
            brk = exh and (pl or (sn < 0))
        else:
            brk = exh and pl and (sn > 0)
        dg = dgam
        dtn_slip = (eta * G + Sp * dG * (ae - dg)) / (G + Sp)
        t_b = s * (qt - G * dg)
        etp_b = etp0 + s * dg
        Dtt_b = tg
        if not pl:
            Dtn_b = s * Dnn * (dG * ae)
            code = TB_STICK
        elif fl:
            Dtn_b = s * Dnn * 0.0
            code = TB_SLIP_FLOOR
        else:
            Dtn_b = s * Dnn * dtn_slip
            code = TB_SLIP
        dgt = dg
        rem = _fmax(ae - xs, 0.0)
        Yb = mu * sn
        qrem = G * rem
        bstick = qrem <= Yb + tol
        bopen = brk and not (sn > 0)
        bs = brk and (not bopen) and bstick
        bl = brk and (not bopen) and (not bstick)
        if bs:
            t_b = s * qrem
            etp_b = etp0 + s * xs
            Dtt_b = G
            Dtn_b = s * Dnn * (dG * rem - G * eta * dxdr)
            dgt = xs
            code = TB_BREAK_STICK
        elif bl:
            t_b = s * Yb
            etp_b = et - s * Yb / G
            Dtt_b = 0.0
            Dtn_b = s * mu * Dnn
            dgt = ae - Yb / G
            code = TB_BREAK_SLIP
        if bopen:
            dgt = xs
            code = TB_BREAK_OPEN
            t_b = 0.0
            etp_b = et
            Dtt_b = 0.0
            Dtn_b = 0.0
        t_i, etp_i, Dtt, Dtn, dg_t, code_t = t_b, etp_b, Dtt_b, Dtn_b, dgt, code
        a_si += dgt
        if brk:
            brk_i = 1.0
        if bopen:
            sn = 0.0
            Dnn = 0.0
            closed = False
        fail = fail or rf or (pl and xf)
    elif closed and not intact0:
        Y = mu * sn
        slip = qt > Y + tol
        if slip:
            t_i = s * Y
            etp_i = et - s * Y / G
            Dtt = 0.0
            Dtn = s * Dnn * mu
            dg_t = ae - Y / G
            code_t = TB_COULOMB_SLIP
        else:
            t_i = s * qt
            etp_i = etp0
            Dtt = G
            Dtn = s * Dnn * (dG * ae)
            dg_t = 0.0
            code_t = TB_COULOMB_STICK
        a_si += dg_t
    # ---------------- outputs
    intact_new = intact0 and (brk_i < 0.5)
    fl_i = 0
    if closed:
        fl_i |= F_CLOSED
        if dg_t > 0:
            fl_i |= F_SLIP
    if dg_n > 0:
        fl_i |= F_YIELD_N
    if intact_new:
        fl_i |= F_BONDED
    if brk_i > 0.5:
        fl_i |= F_BROKEN
    bad = not (_finite(sn) and _finite(t_i) and _finite(Dnn) and _finite(Dtn)
               and _finite(Dtt))
    fail = fail or bad
    if fail:
        sn, t_i, Dnn, Dtn, Dtt = 0.0, 0.0, 0.0, 0.0, 0.0
    return (sn, t_i, Dnn, Dtn, Dtt, etp_i, enp, ac, atn, a_si, brk_i, fl_i, fail, code_n,
            code_t)


@_jit_entry
def kernel(eps_n, eps_t, epsnp0, etp0, ac0, atn0, as0, bonded, broken0, prm, apex_break,
           sigma_n, tau, D, etp, epsnp, a_c, a_tn, a_s, broken, flags, failed, nb, tb):
    """Every point's return mappings (:func:`_point`) into the output arrays (n,) and
    ``D`` (n, 2, 2)."""
    for i in range(eps_n.shape[0]):
        (sigma_n[i], tau[i], D[i, 0, 0], D[i, 1, 0], D[i, 1, 1], etp[i], epsnp[i], a_c[i],
         a_tn[i], a_s[i], broken[i], flags[i], failed[i], nb[i], tb[i]) = _point(
            eps_n[i], eps_t[i], epsnp0[i], etp0[i], ac0[i], atn0[i], as0[i], bonded[i],
            broken0[i], prm, apex_break)
        D[i, 0, 1] = 0.0


@_jit_inline
def _gap_slip(U, pdofs, dg, ds, p):
    """Pair ``p``'s gap change and slip, ``dg[p] . u`` and ``ds[p] . u`` with ``u =
    U[pdofs[p]]``, summed left to right (:func:`dot_rows`)."""
    g = dg[p, 0] * U[pdofs[p, 0]]
    s = ds[p, 0] * U[pdofs[p, 0]]
    for j in range(1, 6):
        g += dg[p, j] * U[pdofs[p, j]]
        s += ds[p, j] * U[pdofs[p, j]]
    return g, s


@_jit_inline
def _residual(res, rc, scatter, pdofs, dg, ds, p, w, sn, t):
    """Pair ``p``'s residual vector ``w (-sigma_n dg + tau ds)`` into ``res[p]``, and added
    into ``rc`` at its DOFs when ``scatter``."""
    for j in range(6):
        r = w * (-sn * dg[p, j] + t * ds[p, j])
        res[p, j] = r
        if scatter:
            rc[pdofs[p, j]] += r


@_jit_entry
def bonds(U, pdofs, l_n, l_t, idx, epsnp0, etp0, ac0, atn0, as0, bonded, broken0, prm,
          apex_break, E_lin, G_lin, weights, dg, ds, gd, sd, sigma_n, tau, D, flags,
          failed, nb, tb, lin, res, t_etp, t_epsnp, t_ac, t_atn, t_as, t_broken, t_eps_t,
          scatter, rc):
    """The bonded pairs of a contact interface in one pass, from the displacements ``U``:
    pair ``p`` (DOFs ``pdofs[p]``, slave ``i = idx[p]``, history read from the
    interface's arrays at ``i``) gets its gap change and slip ``gd[p] = dg[p] . u``,
    ``sd[p] = ds[p] . u`` (``u = U[pdofs[p]]``, summed left to right: :func:`dot_rows`),
    its strains ``-gd / l_n``, ``sd / l_t`` through :func:`_point`, its trial history
    written into the ``t_*`` arrays at ``i``, its residual vector ``res[p] = w (-sigma_n
    dg + tau ds)`` (``nts.element_vectors``' expression) and ``lin[p]``: its tangent is
    the linear one (``D == diag(E_lin, G_lin)``). ``scatter``: the residual vectors are also
    added into ``rc`` at their DOFs, pair after pair (``np.bincount``'s order)."""
    for p in range(pdofs.shape[0]):
        i = idx[p]
        g, s = _gap_slip(U, pdofs, dg, ds, p)
        gd[p] = g
        sd[p] = s
        en = -g / l_n
        et = s / l_t
        # _point with its return mappings a call only for the points off the shortcut
        # (inlined, they made this loop's body large: the 1250-disk specimen's pass at an
        # elastic state 370 against 264-285 us)
        easy, sig_tr, e_tr = _shortcut(en, et, epsnp0[i], etp0[i], ac0[i], atn0[i],
                                       as0[i], bonded[i], broken0[i], prm)
        if easy:
            (sn, t, Dnn, Dtn, Dtt, etp, enp, ac, atn, a_s, brk, fl, fail, cn,
             ct) = _shortcut_point(sig_tr, e_tr, etp0[i], epsnp0[i], ac0[i], atn0[i],
                                   as0[i], broken0[i], prm)
        else:
            (sn, t, Dnn, Dtn, Dtt, etp, enp, ac, atn, a_s, brk, fl, fail, cn,
             ct) = _return_mappings(en, et, epsnp0[i], etp0[i], ac0[i], atn0[i], as0[i],
                                    bonded[i], broken0[i], prm, apex_break)
        sigma_n[p] = sn
        tau[p] = t
        D[p, 0, 0] = Dnn
        D[p, 0, 1] = 0.0
        D[p, 1, 0] = Dtn
        D[p, 1, 1] = Dtt
        flags[p] = fl
        failed[p] = fail
        nb[p] = cn
        tb[p] = ct
        lin[p] = Dnn == E_lin and Dtt == G_lin and Dtn == 0.0
        t_etp[i] = etp
        t_epsnp[i] = enp
        t_ac[i] = ac
        t_atn[i] = atn
        t_as[i] = a_s
        t_broken[i] = brk
        t_eps_t[i] = et
        _residual(res, rc, scatter, pdofs, dg, ds, p, weights[p], sn, t)


@_jit_entry
def fixed_frame_tangents(a, dg, ds, D, w, l_n, l_t):
    """The tangents (k, 6, 6) of pairs ``a`` whose frames are fixed (bonds: no Hessian
    terms), from the full arrays of gap and slip gradients ``dg``, ``ds`` (m, 6), the law's
    ``D`` (m, 2, 2) and the weights ``w`` (m,): ``w (ds (x) dtau - dg (x) dsig)`` with
    ``dsig = D_nn deps_n + D_nt deps_t``, ``dtau = D_tn deps_n + D_tt deps_t``, ``deps_n =
    -dg / l_n``, ``deps_t = ds / l_t``: ``nts.element_vectors``' expressions, each product
    and sum in its order (the same bits; tested), without gathering the pairs' rows into
    arrays of their own (the formed bonds' tangents of ``tangent_of_last``)."""
    k = a.shape[0]
    K = np.empty((k, 6, 6))
    dsig = np.empty(6)
    dtau = np.empty(6)
    for q in range(k):
        p = a[q]
        d00 = D[p, 0, 0]
        d01 = D[p, 0, 1]
        d10 = D[p, 1, 0]
        d11 = D[p, 1, 1]
        for j in range(6):
            en = -dg[p, j] / l_n
            et = ds[p, j] / l_t
            dsig[j] = d00 * en + d01 * et
            dtau[j] = d10 * en + d11 * et
        wp = w[p]
        for i in range(6):
            for j in range(6):
                K[q, i, j] = wp * (ds[p, i] * dtau[j] - dg[p, i] * dsig[j])
    return K


@_jit_entry
def tied(U, pdofs, l_n, l_t, idx, bonded, E_n, E_t, weights, dg, ds, gd, sd, sigma_n, tau, D,
         flags, lin, res, t_eps_t, t_etp, scatter, rc):
    """The bonded pairs of a glued interface (:class:`~fem_contact.kernels.laws.TiedPenalty`)
    in one pass, as :func:`bonds` for the paper's law: ``gd``, ``sd`` and the strains from
    ``U``; a bonded point (``bonded[i] > 0``) bilateral, ``sigma_n = E_n eps_n``, ``tau =
    E_t eps_t``, the others unilateral and frictionless; the trial ``eps_t`` and
    ``eps_t_p`` (0 bonded, ``eps_t`` otherwise) written at ``i``; the residual vectors and
    ``lin`` (``D == diag(E_n, E_t)``). The same expressions as ``TiedPenalty.update``."""
    for p in range(pdofs.shape[0]):
        i = idx[p]
        g, s = _gap_slip(U, pdofs, dg, ds, p)
        gd[p] = g
        sd[p] = s
        en = -g / l_n
        et = s / l_t
        b = bonded[i] > 0
        closed = b or (en > 0.0)
        sn = E_n * en if closed else 0.0
        t = E_t * et if b else 0.0
        Dnn = E_n if closed else 0.0
        Dtt = E_t if b else 0.0
        sigma_n[p] = sn
        tau[p] = t
        D[p, 0, 0] = Dnn
        D[p, 0, 1] = 0.0
        D[p, 1, 0] = 0.0
        D[p, 1, 1] = Dtt
        flags[p] = (F_CLOSED if closed else 0) | (F_BONDED if b else 0)
        lin[p] = Dnn == E_n and Dtt == E_t
        t_eps_t[i] = et
        t_etp[i] = 0.0 if b else et
        _residual(res, rc, scatter, pdofs, dg, ds, p, weights[p], sn, t)


@_jit_entry
def max_abs_diff(a, b):
    """``max |a - b|`` (0 for empty arrays; NaN if a difference is NaN), in one pass."""
    m = 0.0
    for i in range(a.shape[0]):
        d = abs(a[i] - b[i])
        if d > m or d != d:
            m = d
            if d != d:
                return d
    return m


def dot_rows(A, B):
    """``sum_j A[:, j] B[:, j]`` summed left to right (what :func:`bonds` computes per
    pair; ``np.einsum`` may sum in another order)."""
    s = A[:, 0] * B[:, 0]
    for j in range(1, A.shape[1]):
        s += A[:, j] * B[:, j]
    return s
