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
    # stop an attempt that stagnates (e.g. a cycling active set): from iteration
    # stall_after on, when the last stall_window residuals are no better than half the
    # best one before them, so that the stepper cuts back instead of iterating on
    stall_after: int = 10
    stall_window: int = 5
    linear_solver: str = "auto"


@dataclass
class NewtonResult:
    u: np.ndarray
    converged: bool
    iterations: int
    reason: str
    rows: list[dict] = field(default_factory=list)
    info: dict = field(default_factory=dict)


def _nested_dissection(K):
    """METIS nested-dissection ordering of the symmetrised graph of K, or None."""
    try:
        import pymetis
    except ImportError:  # pragma: no cover - pymetis is a dependency; fall back anyway
        return None
    A = (abs(K) + abs(K.T)).tocsr()
    A.setdiag(0)
    A.eliminate_zeros()
    perm, _ = pymetis.nested_dissection(pymetis.CSRAdjacency(A.indptr, A.indices))
    return np.asarray(perm, dtype=np.int64)


class DirectSolver:
    """Sparse direct solves of the Newton systems, ordering kept between calls.

    ``method``: ``"auto"`` (SuperLU on a METIS nested-dissection ordering, computed once for
    a given number of unknowns and reused: contact changes perturb the graph only a little),
    ``"superlu"`` (SuperLU with its own COLAMD ordering), ``"umfpack"`` (scikit-umfpack, if
    installed). Measured on the Hertz tangent (8k DOFs): COLAMD 90 ms per factorisation,
    nested dissection 41 ms (ordering 46 ms once); ``fem-contact bench solvers``.
    """

    def __init__(self, method: str = "auto"):
        self.method = "superlu" if method == "superlu" else method
        self._perm = None

    def solve(self, K, b):
        if b.size == 0:
            return b.copy()
        K = sp.csc_matrix(K)
        with warnings.catch_warnings():
            warnings.simplefilter("error", spla.MatrixRankWarning)
            try:
                if self.method == "umfpack":
                    x = spla.spsolve(K, b, use_umfpack=True)
                elif self.method == "auto":
                    if self._perm is None or len(self._perm) != K.shape[0]:
                        self._perm = _nested_dissection(K)
                    p = self._perm
                    if p is None:
                        x = spla.splu(K).solve(b)
                    else:
                        lu = spla.splu(K[p][:, p].tocsc(), permc_spec="NATURAL",
                                       diag_pivot_thresh=0.01)
                        x = np.empty_like(b)
                        x[p] = lu.solve(b[p])
                else:
                    x = spla.splu(K).solve(b)
            except (RuntimeError, spla.MatrixRankWarning) as exc:
                raise SingularTangentError(f"singular tangent ({exc})") from exc
        if not np.all(np.isfinite(x)):
            raise SingularTangentError("singular tangent (non-finite solution)")
        return x


def newton(fun, u0, opts: NewtonOptions, *, ref_norm: float = 0.0,
           solver: DirectSolver | None = None) -> NewtonResult:
    """Solve R(u) = 0 from u0. Never raises on non-convergence: see ``result.reason``.

    ``solver`` is reused across calls (its ordering is kept); default: a new one.
    """
    solver = solver or DirectSolver(opts.linear_solver)
    u = np.array(u0, dtype=float)
    R, K, info = fun(u, True)
    rows: list[dict] = []
    e0 = None
    e_last = None  # energy norm |du . R| of the last correction
    ref = max(ref_norm, float(np.linalg.norm(R)))
    for it in range(opts.max_iterations + 1):
        rn = float(np.linalg.norm(R))
        if "force_scale" in info:
            ref = max(ref_norm, float(info["force_scale"]))
        if info.get("failed", False):
            return NewtonResult(u, False, it, "local return mapping failed", rows, info)
        if not np.isfinite(rn):
            return NewtonResult(u, False, it, "non-finite residual", rows, info)
        res_ok = rn <= max(opts.rtol * ref, opts.atol)
        # converged on the residual and on the energy norm of the last correction: no
        # further factorisation is needed to find out
        if (res_ok and e_last is not None and e_last <= opts.etol * e0) or rn == 0.0 or (
                res_ok and rn <= opts.atol):
            rows.append({"iteration": it, "residual": rn, "ref": ref, "energy": e_last or 0.0,
                         "alpha": 0.0, "changes": info.get("changes", 0)})
            return NewtonResult(u, True, it, "converged", rows, info)
        hist = [r["residual"] for r in rows] + [rn]
        w = opts.stall_window
        if it >= opts.stall_after and len(hist) > w and min(hist[-w:]) > 0.5 * min(hist[:-w]):
            rows.append({"iteration": it, "residual": rn, "ref": ref, "energy": e_last or 0.0,
                         "alpha": 0.0, "changes": info.get("changes", 0)})
            return NewtonResult(u, False, it, f"stagnated: no residual decrease in {w} "
                                f"iterations (|R| = {rn:.3e}; contact states changing: "
                                f"{info.get('changes', 0)})", rows, info)
        if it == opts.max_iterations:
            rows.append({"iteration": it, "residual": rn, "ref": ref, "energy": e_last or 0.0,
                         "alpha": 0.0, "changes": info.get("changes", 0)})
            break
        du = -solver.solve(K, R)
        energy = abs(float(du @ R))
        if e0 is None:
            e0 = max(energy, 1e-300)
        if res_ok and energy <= opts.etol * e0:
            rows.append({"iteration": it, "residual": rn, "ref": ref, "energy": energy,
                         "alpha": 0.0, "changes": info.get("changes", 0)})
            return NewtonResult(u, True, it, "converged", rows, info)
        e_last = energy
        row = {"iteration": it, "residual": rn, "ref": ref, "energy": energy, "alpha": 0.0,
               "changes": info.get("changes", 0)}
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
