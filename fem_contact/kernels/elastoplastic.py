"""The paper's elasto-plastic contact law (Zavarise, Nardin, Schrefler 2002; DESIGN 1.3-1.7).

A pure kernel vectorised over contact points (numpy only, no Python loop over points). It
follows the law interface of :mod:`fem_contact.kernels.laws`::

    result = law.update(eps_n, eps_t, state_old, area=None)

with ``eps_n``, ``eps_t`` of shape (n,) (compression positive, ``eps_n = -(g_N - g_0)/l_n``,
``eps_t = slip/l_t``), ``state_old`` the committed history (dict of (n,) arrays, never
mutated) and ``area`` (n,) [m^2] the tributary area of each point, needed only when the shear
modulus depends on the normal force (:class:`ShearModulusFN`). The equations, branches and
decisions are written out in ``docs/law.md``; in short:

Normal law (compression positive)::

    sigma_n = E_n (eps_n - eps_n_p)
    f = |sigma_n| - S(alpha),   S(alpha) = max(sigma_y + H(alpha), residual)
    d eps_n_p = dgamma sign(sigma_n),   d alpha = dgamma

with ``(sigma_y, H, residual, alpha) = compression, alpha_c`` when the trial stress is
compressive and ``tension, alpha_tn`` when it is tensile. Tension exists only for an intact
bond; an unbonded or broken point with a trial stress <= 0 is open (all stresses and the
tangent zero, the elastic slip released: ``eps_t_p := eps_t``).

Tangential law, evaluated after the normal law with the new ``sigma_n``::

    tau = G (eps_t - eps_t_p)
    |tau| <= Y,  Y = max(eta (c + sigma_n) + H_t(alpha_s), shear_residual)  (intact bond)
                 Y = mu_broken sigma_n                                      (broken/unbonded)

Bonds break *in the same evaluation* in which their tensile capacity
(``sigma_t + H(alpha_tn) <= 0``) or their shear capacity (``eta (c + sigma_n) +
H_t(alpha_s) <= 0`` while slipping) is exhausted; the part of the strain increment beyond
the exhaustion point is then carried by the broken (unilateral Coulomb) contact.

All return mappings take the *first* root of the consistency condition along the plastic
increment (closed form for :class:`Quadratic` hardening, a bracketed and safeguarded Newton
iteration otherwise). The tangent ``D`` (n, 2, 2) is the consistent algorithmic tangent of
exactly the stresses returned, including the unsymmetric coupling ``D[:, 1, 0] = d tau /
d eps_n`` (through ``sigma_n`` in ``Y``, through ``G(F_N)``, and through the break point).
"""

from __future__ import annotations

import dataclasses
import enum
import functools
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from fem_contact.kernels import elastoplastic_jit as _jit
from fem_contact.kernels.laws import (
    FLAG_BONDED,
    FLAG_BROKEN,
    FLAG_CLOSED,
    FLAG_SLIP,
    FLAG_YIELD_N,
    ContactLaw,
    LawResult,
)

__all__ = [
    "Hardening",
    "Quadratic",
    "Exponential",
    "YieldBranch",
    "ShearModulusFN",
    "ElastoPlastic",
    "NormalBranch",
    "TangentialBranch",
    "LawInfo",
    "PathResult",
    "PAPER_SETS",
    "drive_path",
    "uniaxial_path_normal",
    "law_from_config",
]

_EPS = np.finfo(float).eps
_YIELD_RTOL = 1e-12  # a trial stress must exceed the strength by this (x stress scale) to yield
_ROOT_RTOL = 1e-13  # local Newton: |f| <= _ROOT_RTOL x stress scale


# --------------------------------------------------------------------------------------------
# hardening functions H(alpha)
# --------------------------------------------------------------------------------------------
@runtime_checkable
class Hardening(Protocol):
    """A hardening/softening function ``H(alpha)`` [Pa] of an internal variable ``alpha >= 0``.

    ``value`` and ``slope`` (``dH/dalpha``) take arrays of any shape and work elementwise. Any
    object with these two methods can be used; :class:`Quadratic` gets a closed-form return
    mapping, every other function the bracketed local Newton iteration.
    """

    def value(self, alpha: np.ndarray) -> np.ndarray: ...

    def slope(self, alpha: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class Quadratic:
    """The paper's ``H(alpha) = b1 alpha^2 + b2 alpha + b3`` [Pa] (b1, b2, b3 in Pa)."""

    b1: float = 0.0
    b2: float = 0.0
    b3: float = 0.0

    @classmethod
    def linear(cls, K: float, H0: float = 0.0) -> Quadratic:
        """``H = K alpha + H0`` (the paper's eq. 4, ``K`` the hardening modulus)."""
        return cls(0.0, K, H0)

    def value(self, alpha):
        alpha = np.asarray(alpha, dtype=float)
        return (self.b1 * alpha + self.b2) * alpha + self.b3

    def slope(self, alpha):
        alpha = np.asarray(alpha, dtype=float)
        return 2.0 * self.b1 * alpha + self.b2


@dataclass(frozen=True)
class Exponential:
    """Saturating softening ``H = -delta (1 - exp(-alpha / alpha_ref))`` [Pa].

    The strength decays from ``sigma_y`` towards ``sigma_y - delta``; a unique return needs
    ``E > delta / alpha_ref`` (the steepest slope). An example of a non-polynomial ``H``
    (solved by the local Newton iteration); ``delta < 0`` gives saturating hardening.
    """

    delta: float
    alpha_ref: float

    def __post_init__(self):
        if not self.alpha_ref > 0:
            raise ValueError(f"Exponential.alpha_ref must be > 0, got {self.alpha_ref}")

    def value(self, alpha):
        alpha = np.asarray(alpha, dtype=float)
        return -self.delta * (-np.expm1(-alpha / self.alpha_ref))

    def slope(self, alpha):
        alpha = np.asarray(alpha, dtype=float)
        return -(self.delta / self.alpha_ref) * np.exp(-alpha / self.alpha_ref)


@dataclass(frozen=True)
class YieldBranch:
    """One side of the normal yield condition: strength ``S = max(sigma_y + H(alpha), residual)``.

    ``sigma_y`` [Pa] >= 0 initial yield stress, ``H`` a :class:`Hardening`, ``residual`` [Pa]
    >= 0 the floor; ``dS/dalpha = H'(alpha)`` where ``sigma_y + H > residual``, 0 where floored.
    """

    sigma_y: float
    H: Hardening = field(default_factory=Quadratic)
    residual: float = 0.0

    def __post_init__(self):
        if not (np.isfinite(self.sigma_y) and self.sigma_y >= 0):
            raise ValueError(f"YieldBranch.sigma_y must be finite and >= 0, got {self.sigma_y}")
        if not (np.isfinite(self.residual) and self.residual >= 0):
            raise ValueError(f"YieldBranch.residual must be >= 0, got {self.residual}")
        _check_hardening(self.H, "YieldBranch.H")

    def raw(self, alpha):
        """``sigma_y + H(alpha)`` (unfloored; <= 0 means the capacity is exhausted)."""
        return self.sigma_y + self.H.value(alpha)

    def strength(self, alpha):
        """``max(sigma_y + H(alpha), residual)`` [Pa]."""
        return np.maximum(self.raw(alpha), self.residual)

    def slope(self, alpha):
        """``dS/dalpha``: ``H'(alpha)`` on the hardening/softening part, 0 where floored."""
        return np.where(self.raw(alpha) > self.residual, self.H.slope(alpha), 0.0)


def _check_hardening(H, name):
    if not (callable(getattr(H, "value", None)) and callable(getattr(H, "slope", None))):
        raise TypeError(f"{name} must have value(alpha) and slope(alpha) methods, got {H!r}")


# --------------------------------------------------------------------------------------------
# shear modulus G(F_N)
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ShearModulusFN:
    """The paper's force-dependent shear modulus (eq. 2), regularised and floored::

        F_+ = (F_N + sqrt(F_N^2 + F_reg^2)) / 2          smooth positive part of F_N [N]
        G   = max(G_min, (F_+^(1/3) - R) m)               [Pa]

    ``F_N = sigma_n * area`` is the normal contact force (compression positive). ``F_+`` is
    C-infinity, > 0 everywhere, equals ``F_N`` up to a relative ``(F_reg/2F_N)^2`` for
    ``F_N >> F_reg`` and tends to 0 (not to ``|F_N|``) in tension, so a bond in tension never
    gains shear stiffness. The cube root then has a finite slope everywhere
    (``dG/dF_N = m/3 F_+^(-2/3) dF_+/dF_N``), and the floor ``G_min > 0`` keeps the stick
    stiffness positive (slope 0 where floored). Units: ``R`` [N^(1/3)], ``m`` [Pa N^(-1/3)],
    ``G_min`` [Pa], ``F_reg`` [N].
    """

    R: float
    m: float
    G_min: float
    F_reg: float

    def __post_init__(self):
        for name in ("m", "G_min", "F_reg"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"ShearModulusFN.{name} must be finite and > 0, got {v}")
        if not np.isfinite(self.R):
            raise ValueError(f"ShearModulusFN.R must be finite, got {self.R}")

    def _fplus(self, F):
        F = np.asarray(F, dtype=float)
        root = np.hypot(F, self.F_reg)
        # (F + root)/2 written without cancellation for F << 0
        fp = np.where(F >= 0, 0.5 * (F + root), 0.5 * self.F_reg**2 / (root - F))
        dfp = 0.5 * (1.0 + F / root)
        return fp, dfp

    def raw(self, F_N):
        """Unfloored ``(F_+^(1/3) - R) m`` [Pa]."""
        fp, _ = self._fplus(F_N)
        return (np.cbrt(fp) - self.R) * self.m

    def value(self, F_N):
        """``G(F_N)`` [Pa]; ``F_N`` [N] any shape."""
        return np.maximum(self.raw(F_N), self.G_min)

    def slope(self, F_N):
        """``dG/dF_N`` [Pa/N]; 0 where floored."""
        fp, dfp = self._fplus(F_N)
        g = self.m / 3.0 * np.cbrt(fp) ** -2 * dfp
        return np.where(self.raw(F_N) > self.G_min, g, 0.0)

    def floored(self, F_N):
        """Where ``G`` sits on its floor ``G_min``."""
        return ~(self.raw(F_N) > self.G_min)


# --------------------------------------------------------------------------------------------
# scalar return mapping, vectorised over points
# --------------------------------------------------------------------------------------------
def _col(p, x):
    """Broadcast the per-point parameter ``p`` (m,) against ``x`` (m,) or (m, k)."""
    p = np.asarray(p, dtype=float)
    return p.reshape(p.shape + (1,) * (np.ndim(x) - p.ndim)) if p.ndim else p


def _first_positive_root(A, B, C):
    """Smallest ``x > 0`` with ``C + B x + A x^2 = 0``, for ``C > 0``; ``inf`` if none.

    Arrays broadcast; roots are computed without cancellation.
    """
    A, B, C = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (A, B, C)))
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        x_lin = np.where(B < 0, -C / B, np.inf)
        disc = B * B - 4.0 * A * C
        sq = np.sqrt(np.maximum(disc, 0.0))
        qq = -0.5 * (B + np.copysign(sq, B))
        r1 = qq / A
        r2 = C / qq
        r1 = np.where(r1 > 0, r1, np.inf)
        r2 = np.where(r2 > 0, r2, np.inf)
        x_q = np.where(disc >= 0, np.minimum(r1, r2), np.inf)
    return np.where(A == 0, x_lin, x_q)


def _first_root(F, dF, x_hi, ftol, ngrid=32, maxit=100):
    """First root of ``F`` on ``[0, x_hi]`` per point, given ``F(0) > 0``.

    ``F(x)``, ``dF(x)`` take ``x`` of shape (m,) or (m, k) (row = point). The first sign
    change is bracketed on a uniform grid of ``ngrid`` cells, then a Newton iteration
    safeguarded by bisection stays inside the bracket. Returns ``(x, failed)``: ``x = inf``
    where ``F > 0`` on the whole grid; ``failed`` where a value up to the first sign change
    is not finite or the iteration did not converge in ``maxit`` steps. (The first root is
    found exactly when ``F`` changes sign at most once per grid cell, e.g. for monotone ``F``.)
    """
    m = x_hi.shape[0]
    if m == 0:
        return np.zeros(0), np.zeros(0, dtype=bool)
    t = np.linspace(0.0, 1.0, ngrid + 1)
    X = x_hi[:, None] * t[None, :]
    with np.errstate(all="ignore"):
        V = F(X)
    finite = np.isfinite(V)
    stop = (V <= 0.0) | ~finite  # values after the first sign change do not matter
    stop[:, 0] = ~finite[:, 0]
    k = np.argmax(stop, axis=1)
    rows = np.arange(m)
    bad = np.any(stop, axis=1) & ~finite[rows, k]
    found = np.any(stop, axis=1) & ~bad
    k = np.where(found, k, 1)
    lo, hi = X[rows, k - 1], X[rows, k]
    flo, fhi = V[rows, k - 1], V[rows, k]
    with np.errstate(all="ignore"):
        x = np.where(found, hi - fhi * (hi - lo) / (fhi - flo), 0.0)
    x = np.where(np.isfinite(x) & (x >= lo) & (x <= hi), x, 0.5 * (lo + hi))
    conv = ~found
    for _ in range(maxit):
        with np.errstate(all="ignore"):
            f = F(x)
            d = dF(x)
        done = (np.abs(f) <= ftol) | (hi - lo <= 4.0 * _EPS * np.abs(hi))
        conv |= done
        if conv.all():
            break
        pos = f > 0
        lo = np.where(pos, x, lo)
        hi = np.where(pos, hi, x)
        with np.errstate(all="ignore"):
            xn = x - f / d
        ok = np.isfinite(xn) & (xn > lo) & (xn < hi)
        xn = np.where(ok, xn, 0.5 * (lo + hi))
        x = np.where(conv, x, xn)
    failed = bad | (found & ~conv)
    return np.where(found, x, np.inf), failed


@dataclass(frozen=True)
class _Return:
    dgamma: np.ndarray  # plastic multiplier increment (0 where elastic)
    plastic: np.ndarray  # bool
    floored: np.ndarray  # bool: landed on the residual floor
    slope: np.ndarray  # dS/dalpha at the new alpha (0 where elastic or floored)
    tangent: np.ndarray  # d sigma / d eps: E (elastic), E S'/(E + S') (plastic), 0 (floored)
    failed: np.ndarray


def _return_1d(q, E, alpha0, sy, H, res, tol, ftol):
    """1D return mapping ``|sigma| = q - E dgamma = S(alpha0 + dgamma)``, vectorised.

    ``q`` (m,) trial stress magnitude, ``E`` modulus (scalar or (m,)), ``alpha0`` (m,),
    ``sy`` (scalar or (m,)), ``S(a) = max(sy + H(a), res)``. A point yields when
    ``q > S(alpha0) + tol``. ``dgamma`` is the *first* root of
    ``g(x) = q - E x - S(alpha0 + x)`` on ``(0, (q - res)/E]``: ``g = min(g_slope, g_floor)``
    with ``g_slope = q - E x - sy - H(alpha0 + x)`` and ``g_floor = q - E x - res``, so the
    first root is the smaller of their first roots. At that root ``E + S' >= 0``, and the
    tangent ``E S'/(E + S')`` is finite.
    """
    m = q.shape[0]
    E = np.broadcast_to(np.asarray(E, dtype=float), (m,))
    sy = np.broadcast_to(np.asarray(sy, dtype=float), (m,))
    S0 = np.maximum(sy + H.value(alpha0), res)
    plastic = q > S0 + tol
    dgamma = np.zeros(m)
    floored = np.zeros(m, dtype=bool)
    slope = np.zeros(m)
    failed = ~(np.isfinite(q) & np.isfinite(S0))
    plastic &= ~failed
    ip = np.flatnonzero(plastic)
    if ip.size:
        qi, Ei, ai, syi = q[ip], E[ip], alpha0[ip], sy[ip]
        x_floor = (qi - res) / Ei
        if isinstance(H, Quadratic):
            C = qi - syi - H.value(ai)
            x_slope = _first_positive_root(-H.b1, -(Ei + H.slope(ai)), C)
            fail = ~np.isfinite(C)
        else:

            def g(x):
                return _col(qi, x) - _col(Ei, x) * x - _col(syi, x) - H.value(_col(ai, x) + x)

            def dg(x):
                return -_col(Ei, x) - H.slope(_col(ai, x) + x)

            x_slope, fail = _first_root(g, dg, x_floor, np.maximum(_ROOT_RTOL * qi, ftol))
        on_floor = ~(x_slope < x_floor)
        x = np.where(on_floor, x_floor, x_slope)
        dgamma[ip] = x
        floored[ip] = on_floor
        slope[ip] = np.where(on_floor, 0.0, H.slope(ai + x))
        failed[ip] |= fail
    with np.errstate(divide="ignore", invalid="ignore"):
        tangent = np.where(~plastic, E, np.where(floored, 0.0, E * slope / (E + slope)))
    return _Return(dgamma, plastic, floored, slope, tangent, failed)


def _exhaustion(alpha0, sy, H, x_max, ftol):
    """First ``x`` in ``[0, x_max]`` where ``sy + H(alpha0 + x) <= 0`` (capacity exhausted).

    Returns ``(x_star, exhausted, dx_dsy, failed)``: ``exhausted`` where such an ``x`` exists
    (then ``x_star <= x_max``), ``dx_dsy = d x_star / d sy = -1 / H'(alpha0 + x_star)`` where
    the strength crosses zero inside the increment (0 where it was already <= 0 at ``alpha0``).
    """
    m = alpha0.shape[0]
    sy = np.broadcast_to(np.asarray(sy, dtype=float), (m,))
    R0 = sy + H.value(alpha0)
    already = R0 <= 0
    if isinstance(H, Quadratic):
        with np.errstate(invalid="ignore"):
            x = _first_positive_root(H.b1, H.slope(alpha0), np.where(already, 1.0, R0))
        failed = ~np.isfinite(R0)
    else:

        def F(x):
            return _col(sy, x) + H.value(_col(alpha0, x) + x)

        def dF(x):
            return H.slope(_col(alpha0, x) + x)

        x, failed = _first_root(F, dF, np.where(already, 0.0, x_max), np.full(m, ftol))
        failed &= ~already
    x = np.where(already, 0.0, x)
    end = sy + H.value(alpha0 + x_max)
    exhausted = already | (x <= x_max) | (end <= 0)
    x = np.where(exhausted, np.minimum(x, x_max), 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        dx = np.where(already | ~exhausted, 0.0, -1.0 / H.slope(alpha0 + x))
    dx = np.where(np.isfinite(dx), dx, 0.0)
    return x, exhausted, dx, failed


# --------------------------------------------------------------------------------------------
# branch codes and diagnostics
# --------------------------------------------------------------------------------------------
class NormalBranch(enum.IntEnum):
    """Branch of the normal law at each point (``LawInfo.normal``)."""

    OPEN = 0  # unilateral point with trial stress <= 0
    COMP_ELASTIC = 1
    COMP_PLASTIC = 2  # on sigma_c + H_c(alpha_c)
    COMP_FLOOR = 3  # on the compression residual
    TENS_ELASTIC = 4  # intact bond
    TENS_PLASTIC = 5
    TENS_FLOOR = 6  # on a positive tension residual
    TENS_BREAK = 7  # tensile capacity exhausted in this evaluation: broken and open


class TangentialBranch(enum.IntEnum):
    """Branch of the tangential law at each point (``LawInfo.tangential``)."""

    OPEN = 0
    STICK = 1  # intact bond, elastic
    SLIP = 2  # intact bond, on eta (c + sigma_n) + H_t(alpha_s)
    SLIP_FLOOR = 3  # intact bond, on a positive shear residual
    BREAK_STICK = 4  # shear capacity exhausted in this evaluation, rest elastic on Coulomb
    BREAK_SLIP = 5  # shear capacity exhausted in this evaluation, rest slipping on Coulomb
    BREAK_OPEN = 6  # shear capacity exhausted while in tension: broken and open
    COULOMB_STICK = 7  # broken or unbonded, closed, elastic
    COULOMB_SLIP = 8  # broken or unbonded, closed, |tau| = mu_broken sigma_n


class _Codes:
    """Plain-int copies of an IntEnum's members (enum attribute access is slow in hot code)."""

    def __init__(self, enum_cls):
        for m in enum_cls:
            setattr(self, m.name, int(m))


_NB, _TB = _Codes(NormalBranch), _Codes(TangentialBranch)
# the compiled kernel's copies of the codes and flags
assert all(getattr(_jit, f"NB_{m.name}") == int(m) for m in NormalBranch)
assert all(getattr(_jit, f"TB_{m.name}") == int(m) for m in TangentialBranch)
assert (_jit.F_CLOSED, _jit.F_SLIP, _jit.F_YIELD_N, _jit.F_BONDED, _jit.F_BROKEN) == (
    FLAG_CLOSED, FLAG_SLIP, FLAG_YIELD_N, FLAG_BONDED, FLAG_BROKEN)


@dataclass(frozen=True)
class LawInfo:
    """Per-point diagnostics of one evaluation (all (n,)): branch codes and ``G`` floor."""

    normal: np.ndarray  # int8, NormalBranch
    tangential: np.ndarray  # int8, TangentialBranch
    G_floored: np.ndarray  # bool: G(F_N) on its floor G_min (False for a constant G)
    G: np.ndarray  # shear modulus used [Pa]


# --------------------------------------------------------------------------------------------
# the law
# --------------------------------------------------------------------------------------------
#: readings of the apex of the Coulomb envelope in tension (``ElastoPlastic.apex``)
APEX_READINGS = ("break", "slip")

#: The paper's parameter sets (2.1, 2.2) in SI, ``b`` and ``c`` read in MPa (DESIGN 1.6, 1.7)
PAPER_SETS: dict[str, dict] = {
    "micro": dict(
        E_n=3.6e9,
        l_n=2.0e-4,
        l_t=5.0e-3,
        sigma_c=1.13e6,
        H_c=(0.0, -1.216e9, 0.0),
        sigma_t=1.17e6,
        H_t=(1.5e9, -2.0e9, 0.0),
        G=1.0e9,
        H_s=(1.5e9, -2.8e9, 0.0),
        c=1.0e6,
        eta=0.7,
    ),
    "macro": dict(
        E_n=1788e9,
        l_n=2.5e-4,
        l_t=5.8e-3,
        sigma_c=1.13e6,
        H_c=(0.0, -5.95841e10, 0.0),
        sigma_t=1.17e6,
        H_t=(3.60151e10, -9.8e10, 0.0),
        G=490e9,
        H_s=(3.60151e10, -1.372e10, 0.0),
        c=1.0e6,
        eta=0.7,
    ),
}


@dataclass(frozen=True, kw_only=True)
class ElastoPlastic(ContactLaw):
    """The paper's elasto-plastic contact law with bonds (DESIGN 1.3-1.5); see module docs.

    Parameters (SI): ``E_n`` [Pa] normal modulus; ``l_n``, ``l_t`` [m] interface lengths;
    ``compression``, ``tension`` the normal :class:`YieldBranch` es; ``shear_H`` the
    tangential :class:`Hardening` ``H_t(alpha_s)`` and ``shear_residual`` [Pa] >= 0 its floor;
    ``c`` [Pa] cohesion and ``eta`` [-] in ``r(sigma_n) = eta (c + sigma_n)``; ``G`` [Pa]
    constant, or a :class:`ShearModulusFN`; ``mu_broken`` [-] friction coefficient of broken
    and unbonded contacts (default ``eta``). ``apex``: what an intact bond in tension does
    where its shear strength ``eta (c + sigma_n) + H_t`` is exhausted (``sigma_n <= -c`` for
    ``H_t = 0``): ``"break"`` (default; docs/law.md 6) breaks and opens it, whatever its slip;
    ``"slip"`` keeps it, its shear strength floored at ``shear_residual`` (a bond that slips
    freely), until the tension branch's capacity is exhausted; a slipping bond in
    compression still breaks when its shear capacity is exhausted.

    History (each (n,) float): ``eps_t``, ``eps_t_p``, ``eps_n_p``, ``alpha_c``, ``alpha_tn``,
    ``alpha_s`` (accumulated tangential plastic slip; ``H_t`` acts only while bonded),
    ``bonded`` (1: the point was bonded at the start, never changes), ``broken`` (1: its
    bond broke). A point is an *intact bond* when ``bonded == 1 and broken == 0``.
    """

    # softening (H < 0) makes a displacement-controlled Newton able to converge to the
    # unstable, softened branch from a poor start: the stepper then uses its tangent
    # predictor (orchestration/stepping.py)
    can_soften = True
    # unbonded points never yield in tension: eps_n_p >= 0, open at any positive gap
    apart_is_open = True

    E_n: float
    l_n: float = 1.0
    l_t: float = 1.0
    compression: YieldBranch
    tension: YieldBranch
    shear_H: Hardening = field(default_factory=Quadratic)
    shear_residual: float = 0.0
    c: float = 0.0
    eta: float = 0.0
    G: float | ShearModulusFN
    mu_broken: float | None = None
    apex: str = "break"

    state_fields = (
        "eps_t",
        "eps_t_p",
        "eps_n_p",
        "alpha_c",
        "alpha_tn",
        "alpha_s",
        "bonded",
        "broken",
    )

    def __post_init__(self):
        for name in ("E_n", "l_n", "l_t"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"ElastoPlastic.{name} must be finite and > 0, got {v}")
        for name in ("compression", "tension"):
            if not isinstance(getattr(self, name), YieldBranch):
                raise TypeError(f"ElastoPlastic.{name} must be a YieldBranch")
        _check_hardening(self.shear_H, "ElastoPlastic.shear_H")
        for name in ("shear_residual", "c", "eta"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"ElastoPlastic.{name} must be finite and >= 0, got {v}")
        if isinstance(self.G, ShearModulusFN):
            pass
        elif not (np.isfinite(self.G) and self.G > 0):
            raise ValueError(f"ElastoPlastic.G must be > 0 or a ShearModulusFN, got {self.G!r}")
        if self.apex not in APEX_READINGS:
            raise ValueError(f"ElastoPlastic.apex must be one of {APEX_READINGS}, "
                             f"got {self.apex!r}")
        if self.mu_broken is None:
            object.__setattr__(self, "mu_broken", float(self.eta))
        if not (np.isfinite(self.mu_broken) and self.mu_broken >= 0):
            raise ValueError(f"ElastoPlastic.mu_broken must be >= 0, got {self.mu_broken}")

    # ---------------------------------------------------------------------------- constructors
    @classmethod
    def from_paper(
        cls,
        set: str = "micro",  # the brief's and the paper's word; shadows the builtin locally
        *,
        compression_residual: float = 0.0,
        tension_residual: float = 0.0,
        **overrides,
    ) -> ElastoPlastic:
        """The paper's ``"micro"`` (2.1, two disks) or ``"macro"`` (2.2, 1250 disks) set.

        SI, with ``b1, b2, b3`` and ``c`` read in MPa (DESIGN 1.6, 1.7). The paper gives no
        residual strength (its compression ``H`` falls linearly to zero); pass
        ``compression_residual`` (e.g. ``0.5 * 1.13e6``, the experiment's ~50%) to add one.
        ``overrides`` replace any field (e.g. ``G=ShearModulusFN(...)``, ``mu_broken=0.5``).
        """
        if set not in PAPER_SETS:
            raise ValueError(f"unknown paper set {set!r}; choose one of {sorted(PAPER_SETS)}")
        p = PAPER_SETS[set]
        law = cls(
            E_n=p["E_n"],
            l_n=p["l_n"],
            l_t=p["l_t"],
            compression=YieldBranch(p["sigma_c"], Quadratic(*p["H_c"]), compression_residual),
            tension=YieldBranch(p["sigma_t"], Quadratic(*p["H_t"]), tension_residual),
            shear_H=Quadratic(*p["H_s"]),
            G=p["G"],
            c=p["c"],
            eta=p["eta"],
        )
        return dataclasses.replace(law, **overrides) if overrides else law

    # ---------------------------------------------------------------------------- helpers
    @property
    def depends_on_force(self) -> bool:
        """True when ``G`` depends on the normal force (``update`` then needs ``area``)."""
        return isinstance(self.G, ShearModulusFN)

    def linear_moduli(self) -> tuple[float, float] | None:
        """``(E_n, G)``: an intact bond in its elastic range (the shortcut of
        :meth:`_elastic_bonds`) has ``D = diag(E_n, G)``; None when G depends on the force."""
        return None if self.depends_on_force else (float(self.E_n), float(self.G))

    @property
    def _stress_scale(self) -> float:
        return max(self.compression.sigma_y, self.tension.sigma_y, self.eta * self.c, 1.0)

    def _shear_modulus(self, sigma_n, area):
        n = sigma_n.shape[0]
        if not self.depends_on_force:
            return np.full(n, float(self.G)), np.zeros(n), np.zeros(n, dtype=bool)
        F = sigma_n * area
        fn = self.G
        return fn.value(F), fn.slope(F) * area, fn.floored(F)

    def _area(self, area, n):
        if not self.depends_on_force:
            return None
        if area is None:
            raise ValueError(
                "ElastoPlastic.update: this law's shear modulus depends on the normal force "
                "(G = ShearModulusFN); pass area=(n,) tributary areas [m^2]"
            )
        a = np.broadcast_to(np.asarray(area, dtype=float), (n,))
        if not np.all(np.isfinite(a) & (a > 0)):
            raise ValueError("ElastoPlastic.update: area must be finite and > 0")
        return a

    # ---------------------------------------------------------------------------- the kernel
    def update(self, eps_n, eps_t, state_old, area=None) -> LawResult:
        """Stresses, trial history and consistent tangent (see :meth:`evaluate`)."""
        return self.evaluate(eps_n, eps_t, state_old, area=area)[0]

    def evaluate(self, eps_n, eps_t, state_old, area=None) -> tuple[LawResult, LawInfo]:
        """:meth:`update` plus per-point diagnostics (:class:`LawInfo`).

        ``eps_n``, ``eps_t`` (n,); ``state_old`` dict of (n,) arrays with all
        :attr:`state_fields`; ``area`` (n,) or scalar [m^2], required (ValueError otherwise)
        only when ``G`` is a :class:`ShearModulusFN` (``F_N = sigma_n area``), ignored
        otherwise. Returns ``LawResult(sigma_n (n,), tau (n,), D (n,2,2), state, flags (n,),
        failed (n,))``: ``D[:,0,0] = dsigma_n/deps_n``, ``D[:,0,1] = 0``,
        ``D[:,1,0] = dtau/deps_n``, ``D[:,1,1] = dtau/deps_t``.
        """
        eps_n = np.atleast_1d(np.asarray(eps_n, dtype=float))
        eps_t = np.atleast_1d(np.asarray(eps_t, dtype=float))
        if eps_n.ndim != 1 or eps_t.shape != eps_n.shape:
            raise ValueError(f"eps_n, eps_t must be (n,) arrays, got {eps_n.shape}, {eps_t.shape}")
        n = eps_n.shape[0]
        missing = [k for k in self.state_fields if k not in state_old]
        if missing:
            raise ValueError(f"state_old lacks {missing}; use law.initial_state(n, bonded)")
        old = {k: np.asarray(state_old[k], dtype=float) for k in self.state_fields}
        for k, v in old.items():
            if v.shape != (n,):
                old[k] = np.broadcast_to(v, (n,))
        A = self._area(area, n)
        if self._jit_params is not None and _jit.ENABLED and _jit.AVAILABLE:
            return self._compiled(eps_n, eps_t, old, state_old)
        sig_tr = self.E_n * (eps_n - old["eps_n_p"])  # the trial normal stress
        easy = self._elastic_bonds(eps_n, eps_t, old, sig_tr)
        if easy is None or not easy.any():
            return self._kernel(eps_n, eps_t, old, state_old, A)
        return self._merge_elastic(eps_n, eps_t, old, state_old, A, easy, sig_tr)

    @functools.cached_property
    def _jit_params(self):
        """The parameters of the compiled kernel (:mod:`.elastoplastic_jit`), or None when
        it does not apply: a hardening function other than :class:`Quadratic` (exactly that
        class) or a force-dependent ``G``."""
        branches = (self.compression.H, self.tension.H, self.shear_H)
        if self.depends_on_force or any(type(h) is not Quadratic for h in branches):
            return None
        cb, tb, hs = self.compression, self.tension, self.shear_H
        return np.array([
            self.E_n, float(self.G), self.eta, self.c, self.mu_broken,
            _YIELD_RTOL * self._stress_scale,
            cb.sigma_y, cb.H.b1, cb.H.b2, cb.H.b3, cb.residual,
            tb.sigma_y, tb.H.b1, tb.H.b2, tb.H.b3, tb.residual,
            hs.b1, hs.b2, hs.b3, self.shear_residual], dtype=float)

    def _compiled(self, eps_n, eps_t, old, state_old):
        """:meth:`_kernel` compiled (:func:`.elastoplastic_jit.kernel`): the same results
        bit for bit, in one loop over the points."""
        n = eps_n.shape[0]

        def arr(k):
            return np.ascontiguousarray(old[k], dtype=float)

        sigma_n, tau, D = np.empty(n), np.empty(n), np.empty((n, 2, 2))
        out = {k: np.empty(n) for k in ("eps_t_p", "eps_n_p", "alpha_c", "alpha_tn",
                                         "alpha_s", "broken")}
        flags = np.empty(n, dtype=np.uint8)
        failed = np.empty(n, dtype=bool)
        nb, tb = np.empty(n, dtype=np.int8), np.empty(n, dtype=np.int8)
        bonded = arr("bonded")
        _jit.kernel(np.ascontiguousarray(eps_n), np.ascontiguousarray(eps_t),
                    arr("eps_n_p"), arr("eps_t_p"), arr("alpha_c"), arr("alpha_tn"),
                    arr("alpha_s"), bonded, arr("broken"), self._jit_params,
                    self.apex == "break", sigma_n, tau, D, out["eps_t_p"], out["eps_n_p"],
                    out["alpha_c"], out["alpha_tn"], out["alpha_s"], out["broken"], flags,
                    failed, nb, tb)
        state = {}
        for k, v in state_old.items():  # the numpy kernel's keys, in its order
            if k in out:
                state[k] = out[k]
            elif k == "eps_t":
                state[k] = eps_t.copy()
            elif k == "bonded":
                state[k] = bonded.copy() if bonded is old["bonded"] else bonded
            else:
                state[k] = np.array(np.broadcast_to(np.asarray(v, dtype=float), (n,)))
        info = LawInfo(nb, tb, np.zeros(n, dtype=bool), np.full(n, float(self.G)))
        return LawResult(sigma_n, tau, D, state, flags, failed), info

    def _elastic_bonds(self, eps_n, eps_t, old, sig_tr=None):
        """Which points are intact bonds whose trial state is elastic in both directions
        and far from a break (the bulk of a bonded assembly): their answer is the elastic
        one, ``sigma_n = E_n (eps_n - eps_n_p)``, ``tau = G (eps_t - eps_t_p)``, ``D =
        diag(E_n, G)``, the history unchanged, exactly as :meth:`_kernel` gives it (the same
        operations). None when ``G`` depends on the normal force (no such shortcut)."""
        if self.depends_on_force:
            return None
        scale = self._stress_scale
        tol = _YIELD_RTOL * scale
        intact = (old["bonded"] > 0.5) & (old["broken"] < 0.5)
        if sig_tr is None:
            sig_tr = self.E_n * (eps_n - old["eps_n_p"])
        comp = sig_tr > 0
        cb, tb = self.compression, self.tension
        S_c = np.maximum(cb.sigma_y + cb.H.value(old["alpha_c"]), cb.residual)
        S_t = np.maximum(tb.sigma_y + tb.H.value(old["alpha_tn"]), tb.residual)
        S_n = np.where(comp, S_c, S_t)
        with np.errstate(invalid="ignore"):
            normal_ok = np.isfinite(S_n) & (np.abs(sig_tr) <= S_n + tol)
            # shear: stick, with a capacity left (eta (c + sigma_n) + H_t > 0: no break)
            R_s = self.eta * (self.c + sig_tr) + self.shear_H.value(old["alpha_s"])
            S_s = np.maximum(R_s, self.shear_residual)
            q_t = float(self.G) * np.abs(eps_t - old["eps_t_p"])
            shear_ok = np.isfinite(S_s) & (R_s > 0) & (q_t <= S_s + tol)
        return intact & normal_ok & shear_ok & np.isfinite(eps_n) & np.isfinite(eps_t)

    def _merge_elastic(self, eps_n, eps_t, old, state_old, A, easy, sig_tr):
        """:meth:`_kernel` on the points not ``easy``, the elastic answer on the others
        (``sig_tr`` the trial normal stress of every point, as the kernel forms it)."""
        n = eps_n.shape[0]
        hard = np.flatnonzero(~easy)
        E, G = self.E_n, float(self.G)
        e_tr = eps_t - old["eps_t_p"]
        # tau as the kernel forms it (sign times G |e|): the same bits
        sigma_n = sig_tr.copy()
        tau = np.where(e_tr < 0, -1.0, 1.0) * (G * np.abs(e_tr))
        D = np.zeros((n, 2, 2))
        D[:, 0, 0] = E
        D[:, 1, 1] = G
        state = {k: np.array(np.broadcast_to(np.asarray(v, dtype=float), (n,)))
                 for k, v in state_old.items()}
        state["eps_t"] = eps_t.copy()
        flags = np.full(n, FLAG_CLOSED | FLAG_BONDED, dtype=np.uint8)
        failed = np.zeros(n, dtype=bool)
        nb = np.where(sig_tr > 0, _NB.COMP_ELASTIC, _NB.TENS_ELASTIC).astype(np.int8)
        tb = np.full(n, _TB.STICK, dtype=np.int8)
        G_fl = np.zeros(n, dtype=bool)
        Gv = np.full(n, G)
        if hard.size:
            sub = {k: v[hard] for k, v in old.items()}
            rh, ih = self._kernel(eps_n[hard], eps_t[hard], sub, sub,
                                  None if A is None else A[hard])
            sigma_n[hard], tau[hard], D[hard] = rh.sigma_n, rh.tau, rh.D
            for k, v in rh.state.items():
                state[k][hard] = v
            flags[hard], failed[hard] = rh.flags, rh.failed
            nb[hard], tb[hard], G_fl[hard], Gv[hard] = ih.normal, ih.tangential, ih.G_floored, ih.G
        return LawResult(sigma_n, tau, D, state, flags, failed), LawInfo(nb, tb, G_fl, Gv)

    def _kernel(self, eps_n, eps_t, old, state_old, A):
        """The return mappings of every point (see :meth:`evaluate`); ``old`` the history
        fields as (n,) arrays, ``A`` the areas or None."""
        n = eps_n.shape[0]
        E = self.E_n
        scale = self._stress_scale
        tol = _YIELD_RTOL * scale
        ftol = _ROOT_RTOL * scale
        eta, mu = self.eta, self.mu_broken

        epsnp0, etp0 = old["eps_n_p"], old["eps_t_p"]
        intact0 = (old["bonded"] > 0.5) & (old["broken"] < 0.5)
        broken = old["broken"].copy()
        failed = ~(np.isfinite(eps_n) & np.isfinite(eps_t))

        # ---------------- normal law --------------------------------------------------------
        sig_tr = E * (eps_n - epsnp0)
        sigma_n = np.zeros(n)
        Dnn = np.zeros(n)
        epsnp = epsnp0.copy()
        a_c = old["alpha_c"].copy()
        a_tn = old["alpha_tn"].copy()
        dg_n = np.zeros(n)
        nb = np.full(n, _NB.OPEN, dtype=np.int8)

        ic = np.flatnonzero(sig_tr > 0)
        if ic.size:
            br = self.compression
            r = _return_1d(sig_tr[ic], E, a_c[ic], br.sigma_y, br.H, br.residual, tol, ftol)
            sigma_n[ic] = sig_tr[ic] - E * r.dgamma
            epsnp[ic] += r.dgamma
            a_c[ic] += r.dgamma
            dg_n[ic] = r.dgamma
            Dnn[ic] = r.tangent
            nb[ic] = np.where(
                ~r.plastic, _NB.COMP_ELASTIC, np.where(r.floored, _NB.COMP_FLOOR, _NB.COMP_PLASTIC)
            )
            failed[ic] |= r.failed

        it = np.flatnonzero(intact0 & ~(sig_tr > 0))
        if it.size:
            br = self.tension
            q = -sig_tr[it]
            r = _return_1d(q, E, a_tn[it], br.sigma_y, br.H, br.residual, tol, ftol)
            xs, exh, _, xfail = _exhaustion(a_tn[it], br.sigma_y, br.H, r.dgamma, ftol)
            brk = r.plastic & exh
            dg = np.where(brk, xs, r.dgamma)
            sigma_n[it] = np.where(brk, 0.0, -(q - E * r.dgamma))
            epsnp[it] -= dg
            a_tn[it] += dg
            dg_n[it] = dg
            Dnn[it] = np.where(brk, 0.0, r.tangent)
            nb[it] = np.where(
                brk,
                _NB.TENS_BREAK,
                np.where(
                    ~r.plastic,
                    _NB.TENS_ELASTIC,
                    np.where(r.floored, _NB.TENS_FLOOR, _NB.TENS_PLASTIC),
                ),
            )
            broken[it[brk]] = 1.0
            failed[it] |= r.failed | (r.plastic & xfail)

        # ---------------- tangential law (sees the new sigma_n) -----------------------------
        closed = (nb != _NB.OPEN) & (nb != _NB.TENS_BREAK)
        intact = intact0 & (broken < 0.5)
        G, dG, G_fl = self._shear_modulus(sigma_n, A)
        e_tr = eps_t - etp0
        s = np.where(e_tr < 0, -1.0, 1.0)
        ae = np.abs(e_tr)
        qt = G * ae

        tau = np.zeros(n)
        Dtt = np.zeros(n)
        Dtn = np.zeros(n)
        etp = eps_t.copy()  # open points: elastic slip released
        a_s = old["alpha_s"].copy()
        dg_t = np.zeros(n)
        tb = np.full(n, _TB.OPEN, dtype=np.int8)

        ib = np.flatnonzero(closed & intact)
        if ib.size:
            sn, Gi, dGi, si, aei, Dn = sigma_n[ib], G[ib], dG[ib], s[ib], ae[ib], Dnn[ib]
            rr = eta * (self.c + sn)
            r = _return_1d(qt[ib], Gi, a_s[ib], rr, self.shear_H, self.shear_residual, tol, ftol)
            xs, exh, dxdr, xfail = _exhaustion(a_s[ib], rr, self.shear_H, r.dgamma, ftol)
            # a bond breaks when its shear capacity is exhausted by slip, and also when a
            # pull takes sigma_n below -c (eta (c + sigma_n) + H_t <= 0: the failure
            # criterion cuts off tension there) whatever the shear: otherwise a pure pull
            # breaks bonds on the round-off of tau (found by cases/hard/bond_break_many)
            if self.apex == "break":
                brk = exh & (r.plastic | (sn < 0))
            else:  # "slip": in tension the floored strength holds; the tension branch breaks
                brk = exh & r.plastic & (sn > 0)
            dg = r.dgamma
            Sp = r.slope
            with np.errstate(divide="ignore", invalid="ignore"):
                dtn_slip = (eta * Gi + Sp * dGi * (aei - dg)) / (Gi + Sp)
            t_b = si * (qt[ib] - Gi * dg)
            etp_b = etp0[ib] + si * dg
            Dtt_b = r.tangent
            Dtn_b = si * Dn * np.where(~r.plastic, dGi * aei, np.where(r.floored, 0.0, dtn_slip))
            code = np.where(~r.plastic, _TB.STICK, np.where(r.floored, _TB.SLIP_FLOOR, _TB.SLIP))
            dgt = dg.copy()
            # broken in this evaluation: the rest of the increment on the broken contact
            rem = np.maximum(aei - xs, 0.0)
            Yb = mu * sn
            qrem = Gi * rem
            bstick = qrem <= Yb + tol
            bopen = brk & ~(sn > 0)
            bs = brk & ~bopen & bstick
            bl = brk & ~bopen & ~bstick
            t_b = np.where(bs, si * qrem, np.where(bl, si * Yb, t_b))
            etp_b = np.where(bs, etp0[ib] + si * xs, etp_b)
            with np.errstate(divide="ignore", invalid="ignore"):
                etp_b = np.where(bl, eps_t[ib] - si * Yb / Gi, etp_b)
            Dtt_b = np.where(bs, Gi, np.where(bl, 0.0, Dtt_b))
            Dtn_b = np.where(
                bs, si * Dn * (dGi * rem - Gi * eta * dxdr), np.where(bl, si * mu * Dn, Dtn_b)
            )
            dgt = np.where(bs, xs, np.where(bl, aei - Yb / np.where(bl, Gi, 1.0), dgt))
            dgt = np.where(bopen, xs, dgt)
            code = np.where(
                bs,
                _TB.BREAK_STICK,
                np.where(bl, _TB.BREAK_SLIP, np.where(bopen, _TB.BREAK_OPEN, code)),
            )
            # a bond broken in shear while in tension cannot hold its tension: open
            t_b = np.where(bopen, 0.0, t_b)
            etp_b = np.where(bopen, eps_t[ib], etp_b)
            Dtt_b = np.where(bopen, 0.0, Dtt_b)
            Dtn_b = np.where(bopen, 0.0, Dtn_b)
            tau[ib], etp[ib], Dtt[ib], Dtn[ib], dg_t[ib], tb[ib] = (
                t_b,
                etp_b,
                Dtt_b,
                Dtn_b,
                dgt,
                code,
            )
            a_s[ib] += dgt
            broken[ib[brk]] = 1.0
            io = ib[bopen]
            sigma_n[io] = 0.0
            Dnn[io] = 0.0
            closed[io] = False
            failed[ib] |= r.failed | (r.plastic & xfail)

        iu = np.flatnonzero(closed & ~intact0)
        if iu.size:
            sn, Gi, si, aei, Dn = sigma_n[iu], G[iu], s[iu], ae[iu], Dnn[iu]
            Y = mu * sn
            slip = qt[iu] > Y + tol
            tau[iu] = np.where(slip, si * Y, si * qt[iu])
            etp[iu] = np.where(slip, eps_t[iu] - si * Y / Gi, etp0[iu])
            Dtt[iu] = np.where(slip, 0.0, Gi)
            Dtn[iu] = si * Dn * np.where(slip, mu, dG[iu] * aei)
            dg_t[iu] = np.where(slip, aei - Y / Gi, 0.0)
            a_s[iu] += dg_t[iu]
            tb[iu] = np.where(slip, _TB.COULOMB_SLIP, _TB.COULOMB_STICK)

        # ---------------- assemble ------------------------------------------------------------
        D = np.zeros((n, 2, 2))
        D[:, 0, 0] = Dnn
        D[:, 1, 0] = Dtn
        D[:, 1, 1] = Dtt
        state = {k: np.array(v, dtype=float) for k, v in state_old.items()}
        state.update(
            eps_t=eps_t.copy(),
            eps_t_p=etp,
            eps_n_p=epsnp,
            alpha_c=a_c,
            alpha_tn=a_tn,
            alpha_s=a_s,
            broken=broken,
        )
        state["bonded"] = old["bonded"].copy()
        intact_new = intact0 & (broken < 0.5)
        flags = (
            np.where(closed, FLAG_CLOSED, 0)
            | np.where(closed & (dg_t > 0), FLAG_SLIP, 0)
            | np.where(dg_n > 0, FLAG_YIELD_N, 0)
            | np.where(intact_new, FLAG_BONDED, 0)
            | np.where(broken > 0.5, FLAG_BROKEN, 0)
        ).astype(np.uint8)
        bad = ~(np.isfinite(sigma_n) & np.isfinite(tau) & np.all(np.isfinite(D), axis=(1, 2)))
        failed |= bad
        if failed.any():  # never hand NaN to the assembly: the caller cuts the step back
            for a in (sigma_n, tau):
                a[failed] = 0.0
            D[failed] = 0.0
        info = LawInfo(nb, tb, G_fl & closed, G)
        return LawResult(sigma_n, tau, D, state, flags, failed), info


# --------------------------------------------------------------------------------------------
# paths and configuration
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PathResult:
    """A single point driven through a strain history (N steps; arrays have leading N)."""

    eps_n: np.ndarray  # (N,)
    eps_t: np.ndarray  # (N,)
    sigma_n: np.ndarray  # (N,)
    tau: np.ndarray  # (N,)
    D: np.ndarray  # (N, 2, 2)
    flags: np.ndarray  # (N,) uint8
    failed: np.ndarray  # (N,) bool
    state: dict[str, np.ndarray]  # each (N,): the committed history after each step


def drive_path(law, eps_n_history, eps_t_history=None, *, bonded=True, area=None, state=None):
    """Drive one contact point through a history of total strains, committing every step.

    ``eps_n_history`` (N,), ``eps_t_history`` (N,) (default 0); ``bonded`` the initial bond
    (ignored if ``state`` gives the initial history as a dict of (1,) arrays); ``area`` [m^2]
    passed to ``law.update`` when given. Works with any :class:`ContactLaw`.
    """
    en = np.asarray(eps_n_history, dtype=float).ravel()
    et = np.zeros_like(en) if eps_t_history is None else np.asarray(eps_t_history, float).ravel()
    if et.shape != en.shape:
        raise ValueError("eps_n_history and eps_t_history must have the same length")
    st = law.initial_state(1, np.array([bool(bonded)])) if state is None else state
    kw = {} if area is None else {"area": np.atleast_1d(np.asarray(area, dtype=float))}
    N = en.shape[0]
    sig, tau, D = np.zeros(N), np.zeros(N), np.zeros((N, 2, 2))
    flags, failed = np.zeros(N, np.uint8), np.zeros(N, bool)
    hist = {k: np.zeros(N) for k in st}
    for k in range(N):
        out = law.update(en[k : k + 1], et[k : k + 1], st, **kw)
        st = out.state
        sig[k], tau[k], D[k] = out.sigma_n[0], out.tau[0], out.D[0]
        flags[k], failed[k] = out.flags[0], out.failed[0]
        for name, v in st.items():
            hist[name][k] = v[0]
    return PathResult(en, et, sig, tau, D, flags, failed, hist)


def uniaxial_path_normal(law, eps_history, *, bonded=True, area=None) -> PathResult:
    """The normal law along a history of normal strains ``eps_history`` (N,) at ``eps_t = 0``.

    E.g. ``uniaxial_path_normal(ElastoPlastic.from_paper("micro"), np.linspace(0, 1e-3, 200))
    .sigma_n`` is the micro model's compression curve.
    """
    return drive_path(law, eps_history, None, bonded=bonded, area=area)


def law_from_config(spec) -> ElastoPlastic:
    """Build the law from a validated ``[laws.<name>]`` table of ``type = "elastoplastic"``.

    ``spec`` is duck-typed (attributes as in ``docs/case_reference.md``): ``E_n, l_n, l_t,
    G | G_FN(R, m, G_min, F_reg), compression/tension(sigma_y, b1, b2, b3, residual),
    shear(b1, b2, b3, residual), c, eta, mu_broken``.
    """

    def branch(b):
        return YieldBranch(b.sigma_y, Quadratic(b.b1, b.b2, b.b3), b.residual)

    gfn = getattr(spec, "G_FN", None)
    G = ShearModulusFN(gfn.R, gfn.m, gfn.G_min, gfn.F_reg) if gfn is not None else spec.G
    return ElastoPlastic(
        E_n=spec.E_n,
        l_n=spec.l_n,
        l_t=spec.l_t,
        compression=branch(spec.compression),
        tension=branch(spec.tension),
        shear_H=Quadratic(spec.shear.b1, spec.shear.b2, spec.shear.b3),
        shear_residual=spec.shear.residual,
        c=spec.c,
        eta=spec.eta,
        G=G,
        mu_broken=getattr(spec, "mu_broken", None),
        apex=getattr(spec, "apex", "break"),
    )
