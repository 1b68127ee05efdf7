"""Full Newton on a consistent tangent, with line search; sees only callbacks.

``fun(u, tangent)`` returns ``(R, K, info)``: the residual (n,), the tangent (sparse (n, n)
or None when ``tangent=False``) and a dict that may carry ``failed`` (a local return mapping
failed: the step must be cut back) and ``changes`` (contact-state changes, for logging).

Convergence (all on the free unknowns):

* residual: ``|R| <= max(rtol * ref, atol)``, ``ref`` the larger of the caller's reference
  force norm and the current force scale ``info["force_scale"]`` (the norm of the reaction
  forces at the iterate); without a force scale, the first residual of the step. (The first
  residual is a poor scale with stiff penalties: a prescribed jump makes it orders of
  magnitude larger than the forces in the converged state.)
* energy: ``|du . R| <= etol * |du_0 . R_0|``, the energy norm of the first correction.

Both must hold. The line search is a backtracking on ``|R|`` (it does not need a positive
definite tangent, so it works on softening branches), used only when the full step does not
reduce the residual.
"""

from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from fem_contact.errors import SingularTangentError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class NewtonOptions:
    max_iterations: int = 25
    rtol: float = 1e-8
    atol: float = 1e-10
    etol: float = 1e-16
    line_search: bool = True
    ls_max: int = 8
    ls_beta: float = 1e-4
    linear_solver: str = "superlu"


@dataclass
class NewtonResult:
    u: np.ndarray
    converged: bool
    iterations: int
    reason: str
    rows: list[dict] = field(default_factory=list)
    info: dict = field(default_factory=dict)


def linear_solve(K, b, method: str = "superlu"):
    """Solve K x = b with a sparse direct solver; raise SingularTangentError if singular."""
    if b.size == 0:
        return b.copy()
    K = sp.csc_matrix(K)
    with warnings.catch_warnings():
        warnings.simplefilter("error", spla.MatrixRankWarning)
        try:
            if method == "umfpack":
                x = spla.spsolve(K, b, use_umfpack=True)
            else:
                x = spla.splu(K).solve(b)
        except (RuntimeError, spla.MatrixRankWarning) as exc:
            raise SingularTangentError(f"singular tangent ({exc})") from exc
    if not np.all(np.isfinite(x)):
        raise SingularTangentError("singular tangent (non-finite solution)")
    return x


def newton(fun, u0, opts: NewtonOptions, *, ref_norm: float = 0.0) -> NewtonResult:
    """Solve R(u) = 0 from u0. Never raises on non-convergence: see ``result.reason``."""
    u = np.array(u0, dtype=float)
    R, K, info = fun(u, True)
    rows: list[dict] = []
    e0 = None
    ref = max(ref_norm, float(np.linalg.norm(R)))
    for it in range(opts.max_iterations + 1):
        rn = float(np.linalg.norm(R))
        if "force_scale" in info:
            ref = max(ref_norm, float(info["force_scale"]))
        if info.get("failed", False):
            return NewtonResult(u, False, it, "local return mapping failed", rows, info)
        if not np.isfinite(rn):
            return NewtonResult(u, False, it, "non-finite residual", rows, info)
        if it == opts.max_iterations:
            break
        du = -linear_solve(K, R, opts.linear_solver)
        energy = abs(float(du @ R))
        if e0 is None:
            e0 = max(energy, 1e-300)
        # convergence test on the state *before* applying du (du only measures it)
        res_ok = rn <= max(opts.rtol * ref, opts.atol)
        en_ok = energy <= opts.etol * e0
        row = {"iteration": it, "residual": rn, "ref": ref, "energy": energy, "alpha": 0.0,
               "changes": info.get("changes", 0)}
        if (res_ok and (en_ok or rn <= opts.atol)) or rn == 0.0:
            rows.append(row)
            return NewtonResult(u, True, it, "converged", rows, info)
        alpha = 1.0
        u_new = u + du
        R_new, K_new, info_new = fun(u_new, True)
        rn_new = float(np.linalg.norm(R_new))
        if opts.line_search and not (rn_new <= (1.0 - opts.ls_beta) * rn) and rn > 0:
            best = (rn_new, alpha, u_new, R_new, K_new, info_new)
            for _ in range(opts.ls_max):
                alpha *= 0.5
                u_try = u + alpha * du
                R_try, K_try, info_try = fun(u_try, True)
                rn_try = float(np.linalg.norm(R_try))
                if np.isfinite(rn_try) and rn_try < best[0]:
                    best = (rn_try, alpha, u_try, R_try, K_try, info_try)
                if rn_try <= (1.0 - opts.ls_beta * alpha) * rn:
                    break
            rn_new, alpha, u_new, R_new, K_new, info_new = best
        row["alpha"] = alpha
        rows.append(row)
        u, R, K, info = u_new, R_new, K_new, info_new
    return NewtonResult(u, False, opts.max_iterations, "no convergence in "
                        f"{opts.max_iterations} iterations (|R| = {np.linalg.norm(R):.3e})",
                        rows, info)
