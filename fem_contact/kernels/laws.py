"""Contact constitutive laws: pure kernels vectorised over contact points.

Every law has one signature (DESIGN 2)::

    result = law.update(eps_n, eps_t, state_old, area=None)

* ``eps_n`` (n,): normal contact strain, compression positive,
  ``eps_n = -(g_N - g_0) / l_n``;
* ``eps_t`` (n,): total tangential strain ``eps_t = eps_t_old + delta_slip / l_t``
  (the contact element accumulates the slip increment onto the committed ``state_old["eps_t"]``);
* ``state_old``: dict of (n,) arrays, the *committed* history; never mutated;
* ``area`` (n,) or None: each point's tributary area [m^2], for laws that depend on the
  normal *force* (the paper's ``G(F_N)``); the contact element always passes it.

It returns a :class:`LawResult` holding the stresses, the trial history (to be committed by
the stepper only after the global step converged), the consistent algorithmic tangent

    D[:, 0, 0] = d sigma_n / d eps_n    D[:, 0, 1] = d sigma_n / d eps_t
    D[:, 1, 0] = d tau     / d eps_n    D[:, 1, 1] = d tau     / d eps_t

(``Shape: (n, 2, 2)``, unsymmetric in general), state flags, and a ``failed`` mask for
points whose local return mapping did not converge (the caller cuts the step back).

Plain penalty laws use ``l_n = l_t = 1 m``, so that ``E_n`` and ``E_t`` are penalty
stiffnesses in Pa/m (pressure per metre of penetration or slip).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

# state flags, a bit field per contact point
FLAG_CLOSED = np.uint8(1)  # carries normal stress (compression, or tension in a bond)
FLAG_SLIP = np.uint8(2)  # tangential plastic flow (slip) in this step
FLAG_YIELD_N = np.uint8(4)  # normal plastic flow in this step
FLAG_BONDED = np.uint8(8)  # an intact bond
FLAG_BROKEN = np.uint8(16)  # a bond that broke (now unilateral frictional contact)

FLAG_NAMES = {
    "closed": FLAG_CLOSED,
    "slip": FLAG_SLIP,
    "yield_n": FLAG_YIELD_N,
    "bonded": FLAG_BONDED,
    "broken": FLAG_BROKEN,
}


@dataclass(frozen=True)
class LawResult:
    """Output of :meth:`ContactLaw.update`; all arrays have leading dimension n."""

    sigma_n: np.ndarray  # (n,) normal stress, compression positive [Pa]
    tau: np.ndarray  # (n,) tangential stress [Pa]
    D: np.ndarray  # (n, 2, 2) consistent tangent
    state: dict[str, np.ndarray]  # trial history
    flags: np.ndarray  # (n,) uint8 bit field of FLAG_*
    failed: np.ndarray  # (n,) bool: local return mapping failed


class ContactLaw(ABC):
    """Base class of contact laws. Subclasses are frozen dataclasses of parameters."""

    #: interface lengths turning gap and slip [m] into strains [-]
    l_n: float = 1.0
    l_t: float = 1.0
    #: names of the (n,) float arrays in the history dict; "eps_t" is always present
    state_fields: tuple[str, ...] = ("eps_t", "eps_t_p")
    #: an unbonded point at a positive gap (eps_n < 0) is open whatever its history: no
    #: stress, no tangent (ContactInterface skips the search of unbonded nodes that cannot
    #: reach their master in a step); False for a law with adhesion
    apart_is_open: bool = False

    def initial_state(self, n: int, bonded: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """History of ``n`` virgin contact points. ``bonded`` (n,) bool marks bonds."""
        state = {name: np.zeros(n) for name in self.state_fields}
        if "bonded" in state:
            state["bonded"] = (
                np.zeros(n) if bonded is None else np.asarray(bonded, dtype=float).copy()
            )
        return state

    @property
    def is_bonding(self) -> bool:
        """True when the law can carry tension through bonds."""
        return "bonded" in self.state_fields

    def linear_moduli(self) -> tuple[float, float] | None:
        """``(E_n, E_t)`` where an intact bond answers linearly, ``D = diag(E_n, E_t)``
        (a bonded assembly's bulk: its tangent is constant there), or None."""
        return None

    @abstractmethod
    def update(self, eps_n, eps_t, state_old: dict[str, np.ndarray], area=None) -> LawResult:
        """Stresses, trial history and consistent tangent; see the module docstring."""


def _unilateral(E_n, eps_n, eps_t, state_old):
    """The unilateral linear normal part shared by the penalty laws.

    Returns (eps_n, eps_t, closed, sigma_n, D with D[:, 0, 0] set, a copy of the state with
    the new total eps_t).
    """
    eps_n = np.asarray(eps_n, dtype=float)
    eps_t = np.asarray(eps_t, dtype=float)
    closed = eps_n > 0.0
    sigma_n = np.where(closed, E_n * eps_n, 0.0)
    D = np.zeros((eps_n.shape[0], 2, 2))
    D[:, 0, 0] = np.where(closed, E_n, 0.0)
    state = {k: v.copy() for k, v in state_old.items()}
    state["eps_t"] = eps_t.copy()
    return eps_n, eps_t, closed, sigma_n, D, state


@dataclass(frozen=True)
class FrictionlessPenalty(ContactLaw):
    """Unilateral linear penalty: ``sigma_n = E_n <eps_n>``, ``tau = 0``.

    With ``l_n = 1`` the stiffness ``E_n`` is the penalty in Pa/m.
    """

    apart_is_open = True

    E_n: float
    l_n: float = 1.0
    l_t: float = 1.0

    def update(self, eps_n, eps_t, state_old, area=None):
        eps_n, eps_t, closed, sigma_n, D, state = _unilateral(self.E_n, eps_n, eps_t, state_old)
        state["eps_t_p"] = eps_t.copy()
        flags = np.where(closed, FLAG_CLOSED, np.uint8(0)).astype(np.uint8)
        n = eps_n.shape[0]
        return LawResult(sigma_n, np.zeros(n), D, state, flags, np.zeros(n, dtype=bool))


@dataclass(frozen=True)
class CoulombPenalty(ContactLaw):
    """Unilateral penalty with Coulomb friction and a stick/slip return mapping.

    ``sigma_n = E_n <eps_n>``; trial ``tau = E_t (eps_t - eps_t_p)``; slip when
    ``|tau_trial| > mu sigma_n``, then ``tau = mu sigma_n sign(tau_trial)`` and the tangent has
    the unsymmetric coupling ``d tau / d eps_n = mu E_n sign(tau_trial)``.
    """

    apart_is_open = True

    E_n: float
    E_t: float
    mu: float
    l_n: float = 1.0
    l_t: float = 1.0

    def update(self, eps_n, eps_t, state_old, area=None):
        eps_n, eps_t, closed, sigma_n, D, state = _unilateral(self.E_n, eps_n, eps_t, state_old)
        n = eps_n.shape[0]
        tau_trial = self.E_t * (eps_t - state_old["eps_t_p"])
        limit = self.mu * sigma_n
        slip = closed & (np.abs(tau_trial) > limit)
        sgn = np.sign(tau_trial)
        tau = np.where(slip, limit * sgn, tau_trial)
        tau = np.where(closed, tau, 0.0)
        eps_t_p = np.where(slip, eps_t - tau / self.E_t, state_old["eps_t_p"])
        eps_t_p = np.where(closed, eps_t_p, eps_t)  # open: elastic slip released
        D[:, 1, 1] = np.where(closed & ~slip, self.E_t, 0.0)
        D[:, 1, 0] = np.where(slip, self.mu * self.E_n * sgn, 0.0)
        state["eps_t_p"] = eps_t_p
        flags = np.where(closed, FLAG_CLOSED, np.uint8(0)) | np.where(slip, FLAG_SLIP, np.uint8(0))
        return LawResult(sigma_n, tau, D, state, flags.astype(np.uint8), np.zeros(n, dtype=bool))


@dataclass(frozen=True)
class TiedPenalty(ContactLaw):
    """Glue: bonded points are a bilateral linear penalty, the others unilateral.

    Bonded (``state["bonded"] == 1``): ``sigma_n = E_n eps_n``, ``tau = E_t eps_t`` in both
    signs and without limit, for bodies glued together or to a platen that must pull them.
    Unbonded points: frictionless unilateral penalty. With ``l_n = l_t = 1`` the
    stiffnesses are penalties in Pa/m.
    """

    apart_is_open = True

    E_n: float
    E_t: float
    l_n: float = 1.0
    l_t: float = 1.0
    state_fields: tuple[str, ...] = ("eps_t", "eps_t_p", "bonded")

    def linear_moduli(self) -> tuple[float, float]:
        return float(self.E_n), float(self.E_t)

    def update(self, eps_n, eps_t, state_old, area=None):
        eps_n = np.asarray(eps_n, dtype=float)
        eps_t = np.asarray(eps_t, dtype=float)
        n = eps_n.shape[0]
        b = state_old["bonded"] > 0
        closed = b | (eps_n > 0.0)
        D = np.zeros((n, 2, 2))
        D[:, 0, 0] = np.where(closed, self.E_n, 0.0)
        D[:, 1, 1] = np.where(b, self.E_t, 0.0)
        state = {k: v.copy() for k, v in state_old.items()}
        state["eps_t"] = eps_t.copy()
        state["eps_t_p"] = np.where(b, 0.0, eps_t)
        sigma = np.where(closed, self.E_n * eps_n, 0.0)
        tau = np.where(b, self.E_t * eps_t, 0.0)
        flags = (np.where(closed, FLAG_CLOSED, np.uint8(0))
                 | np.where(b, FLAG_BONDED, np.uint8(0))).astype(np.uint8)
        return LawResult(sigma, tau, D, state, flags, np.zeros(n, dtype=bool))
