"""Quasi-static load stepping: increments, cut-back, growth, commit after convergence.

The pseudo-time runs from 0 to ``end_time``. Each step sets the prescribed DOFs to their
values at the new time, solves for the free DOFs by Newton, and on convergence commits the
contact history (never before). A failed step is retried from the last converged state
with half the increment, up to ``max_cutbacks`` times in a row; an easy step (at most
``easy_iterations`` Newton iterations) lets the next one grow by ``growth``. Steps never
jump over a breakpoint of the amplitudes (load reversals are hit exactly).
"""

from __future__ import annotations

import logging
import time as _time
from dataclasses import dataclass, field

import numpy as np

from fem_contact.errors import SingularTangentError
from fem_contact.kernels.newton import DirectSolver, NewtonOptions, newton

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class StepOptions:
    end_time: float = 1.0
    dt0: float = 0.1
    dt_min: float = 1e-6
    dt_max: float = 0.1
    growth: float = 1.5
    easy_iterations: int = 4
    max_cutbacks: int = 10
    breakpoints: tuple[float, ...] = ()
    predictor: bool = False  # secant extrapolation; measured slower on Hertz (27 vs 22 it.)


@dataclass
class RunResult:
    status: str  # "completed" | "failed"
    message: str
    steps: int = 0
    iterations: int = 0
    cutbacks: int = 0
    time: float = 0.0
    U: np.ndarray | None = None
    wall: float = 0.0
    step_iterations: list[int] = field(default_factory=list)


class Stepper:
    """Drive a scene through a loading programme.

    ``prescribed``: list of :class:`fem_contact.model.scene.Prescribed`;
    ``observer``: object with optional ``on_newton(step, attempt, t, row)`` and
    ``on_step(step, t, U, R, result)`` methods (output, progress).
    """

    def __init__(self, scene, prescribed, newton_opts: NewtonOptions, step_opts: StepOptions,
                 observer=None, loads=()):
        self.scene = scene
        self.prescribed = prescribed
        self.loads = list(loads)  # Prescribed-like (dofs, ref, amplitude): external forces
        self.nopts = newton_opts
        self.sopts = step_opts
        self.observer = observer
        n = scene.n_dofs
        fixed = np.zeros(n, dtype=bool)
        for p in prescribed:
            fixed[p.dofs] = True
        self.fixed = np.nonzero(fixed)[0]
        self.free = np.nonzero(~fixed)[0]
        self.solver = DirectSolver(newton_opts.linear_solver)

    def prescribed_values(self, t: float) -> np.ndarray:
        Ud = np.zeros(self.scene.n_dofs)
        for p in self.prescribed:
            f = 1.0 if p.amplitude is None else float(p.amplitude(t))
            Ud[p.dofs] = p.ref * f
        return Ud[self.fixed]

    def external_forces(self, t: float) -> np.ndarray:
        """External nodal forces at time t (force-controlled DOFs), (n_dofs,)."""
        F = np.zeros(self.scene.n_dofs)
        for p in self.loads:
            f = 1.0 if p.amplitude is None else float(p.amplitude(t))
            np.add.at(F, p.dofs, p.ref * f)
        return F

    def _fun(self, Ud, F=None):
        scene, free, fixed = self.scene, self.free, self.fixed
        U = np.zeros(scene.n_dofs)
        U[fixed] = Ud
        Ff = np.zeros(len(free)) if F is None else F[free]
        f_scale = float(np.linalg.norm(Ff))

        def fun(uf, tangent=True):
            U[free] = uf
            R, K, info = scene.residual(U, tangent=tangent)
            react = float(np.linalg.norm(R[fixed])) if len(fixed) else 0.0
            info["force_scale"] = max(react, f_scale)
            Kff = K[free][:, free] if tangent else None
            return R[free] - Ff, Kff, info

        return fun

    def run(self, U0=None) -> RunResult:
        s = self.sopts
        scene = self.scene
        U = np.zeros(scene.n_dofs) if U0 is None else U0.copy()
        t, dt = 0.0, s.dt0
        step, total_it, cutbacks, consecutive = 0, 0, 0, 0
        ref = 0.0
        dU_last, dt_last = None, None  # last converged increment (secant predictor)
        t0 = _time.perf_counter()
        res = RunResult("completed", "completed")
        eps_t = 1e-12 * s.end_time
        while t < s.end_time - eps_t:
            t_new = min(t + dt, s.end_time)
            nxt = [b for b in s.breakpoints if t + eps_t < b < t_new - eps_t]
            nxt_was_break = any(abs(t - b) <= eps_t for b in s.breakpoints)
            if nxt:
                t_new = nxt[0]
            if s.end_time - t_new < 1e-3 * dt:
                t_new = s.end_time
            scene.begin_step(U)
            Ud = self.prescribed_values(t_new)
            fun = self._fun(Ud, self.external_forces(t_new))
            attempt = cutbacks
            u_start = U[self.free]
            if s.predictor and dU_last is not None and not nxt_was_break:
                u_start = u_start + dU_last[self.free] * ((t_new - t) / dt_last)
            try:
                nr = newton(fun, u_start, self.nopts, ref_norm=ref, solver=self.solver)
            except SingularTangentError as exc:
                nr = None
                reason = str(exc)
            else:
                reason = nr.reason
            if self.observer is not None and nr is not None and hasattr(self.observer, "on_newton"):
                for row in nr.rows:
                    self.observer.on_newton(step + 1, attempt, t_new, row)
            total_it += nr.iterations if nr is not None else 0
            if nr is None or not nr.converged:
                consecutive += 1
                cutbacks += 1
                log.info("step %d at t=%.6g failed (%s); cutting back", step + 1, t_new, reason)
                if consecutive > s.max_cutbacks or dt * 0.5 < s.dt_min:
                    res.status = "failed"
                    why = (f"after {consecutive - 1} cut-backs in a row"
                           if consecutive > s.max_cutbacks
                           else f"the step would fall below loading.min_step ({s.dt_min:.3g})")
                    res.message = (f"no convergence at t={t_new:.6g} (dt={dt:.3g}, {why}; "
                                   f"{cutbacks} cut-backs in all): {reason}")
                    break
                dt *= 0.5
                continue
            # converged: final evaluation at the converged point, then commit
            U_prev = U.copy()
            U[self.fixed] = Ud
            U[self.free] = nr.u
            dU_last, dt_last = U - U_prev, t_new - t
            R, _, _ = scene.residual(U, tangent=False)
            scene.commit()
            step += 1
            consecutive = 0
            t = t_new
            ref = max(ref, float(np.linalg.norm(R[self.fixed])) if len(self.fixed) else 0.0)
            res.step_iterations.append(nr.iterations)
            if self.observer is not None and hasattr(self.observer, "on_step"):
                self.observer.on_step(step, t, U, R, nr)
            if nr.iterations <= s.easy_iterations:
                dt = min(dt * s.growth, s.dt_max)
        res.steps, res.iterations, res.cutbacks = step, total_it, cutbacks
        res.time, res.U, res.wall = t, U, _time.perf_counter() - t0
        return res
