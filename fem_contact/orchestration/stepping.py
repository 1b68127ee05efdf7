"""Quasi-static load stepping: increments, cut-back, growth, path following, commit.

The pseudo-time (load factor) ``t`` runs from 0 to ``end_time``: the prescribed DOFs and
the external forces are functions of it (amplitudes). Two ways of stepping:

* **load / displacement control** (default): each step sets ``t`` and solves for the free
  DOFs by Newton. A failed step is retried from the last converged state with half the
  increment, up to ``max_cutbacks`` times in a row; an easy step (at most
  ``easy_iterations`` Newton iterations) lets the next one grow by ``growth``. Steps never
  jump over a breakpoint of the amplitudes (load reversals are hit exactly).
* **path following** (``StepOptions.path``): ``t`` becomes an unknown and a constraint picks
  the point on the equilibrium path: ``arc_length`` (the length of the step in the space of
  all displacements, free and prescribed, equals ``dl``: Crisfield's spherical constraint,
  consistently linearised) or ``indirect`` (a chosen combination of displacements, e.g. the
  opening of a crack, grows by ``dl`` per step: indirect displacement control, for
  localised failure). Either traces snap-back, where the prescribed displacement must
  decrease. ``auto`` starts in displacement control and switches to arc length from the
  last converged state when a step cannot be completed.

Under displacement control a softening structure may jump to a distant equilibrium in one
step (a snap-back, or a brittle drop of a contact law): the driving force falls by more
than ``jump_tolerance`` of its peak. Such a step is refined ``jump_refinements`` times; a
jump that persists is accepted and reported in ``RunResult.warnings`` (the curve after it
is not a quasi-static path but a dynamic event), never silently.

On convergence the contact history is committed (never before), and the observer's
``on_step`` is called; it may return a string to stop the run (e.g. the specimen stress
has fallen to a fraction of its peak).

Checkpoints: once a converged step is accepted and the next one is not begun (unless it
was the last), the observer's ``on_checkpoint(state)`` receives :meth:`Stepper.state_dict`,
everything the continuation depends on; ``Stepper.run(resume=state)`` on a stepper of a
scene built the same way continues from it and takes the steps the uninterrupted run
takes, bit for bit.
"""

from __future__ import annotations

import functools
import logging
import math
import time as _time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from fem_contact.errors import SingularTangentError
from fem_contact.kernels.newton import (
    LAZY,
    DirectSolver,
    LazyTangent,
    NewtonOptions,
    SplitMatrix,
    _same_memory,
    block_maps,
    newton,
    newton_path,
)
from fem_contact.kernels.two_level import TwoLevelSolver

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PathOptions:
    """Path following. ``control``: (n_dofs,) coefficients of the controlled combination of
    displacements (``indirect``), or a callable returning them at the start of each step;
    ``step``: first step length (m), default from ``dt0``."""

    method: str = "arc_length"  # "arc_length" | "indirect" | "auto"
    control: object = None  # (n_dofs,) array or callable () -> array
    step: float | None = None
    max_steps: int = 1000
    min_factor: float = 1e-4  # smallest step, as a fraction of the first
    # at most this many bonds may start to yield in the normal direction in one path step
    # (contacts that know their bonds: assemblies); a step that starts more is refined.
    # None: no limit
    max_new_yielding: int | None = None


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
    # first iterate of a step: "tangent" (the converged state's tangent response to the
    # load increment: the contacts see the increment the bodies pass on, not all of it),
    # "secant" (the last increment, scaled; measured slower on Hertz, 27 vs 22 it.), "none",
    # or "auto": tangent where a contact law can soften, otherwise none, and tangent when a
    # step has failed once. From u_n, a stiff softening contact on a soft body takes the
    # whole increment, yields, and Newton can converge to the unstable softened branch
    # (measured: a soft block jumps to 0.865 MPa at t = 0.633 where the stable answer is
    # 0.977 MPa elastic; the jump check does not see a 9 % drop). The tangent predictor
    # saves iterations but costs a factorisation (`fem-contact bench predictor`: tuff
    # compression 67 -> 39 iterations at 1.05 x the time, Hertz 23 -> 23 at 1.15 x), hence
    # not for laws that cannot soften.
    predictor: str = "auto"
    path: PathOptions | None = None
    jump_tolerance: float = 0.25  # fraction of the peak driving force; 0 disables
    jump_refinements: int = 3
    # a step about to fail (its last cut-back) whose last attempt cycled between two active
    # sets, or whose line search stalled, or which stagnated, one of its last iterates
    # meeting the residual tolerance: that iterate is accepted (newton._offer_iterate)
    cycle_accept: bool = True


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
    warnings: list[str] = field(default_factory=list)
    path_from_step: int | None = None  # first step taken by path following
    refinements: int = 0  # steps halved because the driving force jumped (not failures)
    freeze_retries: int = 0  # steps retried with bond breakage frozen (cycling remedy)
    kink_accepts: int = 0  # steps accepted at an active-set cycle (StepOptions.cycle_accept)


class _Sphere:
    """Spherical arc-length constraint |U - U_n| = L over all DOFs (free and prescribed).

    ``roots`` gives Crisfield's exact roots: with du = a + b dt the constraint is the
    quadratic A dt^2 + B dt + C = 0 (Newton picks the root of smaller residual). Complex
    roots (the correction left the sphere's reach) fall back to the linearised constraint.
    """

    def __init__(self, stepper, U_n, L, fstate):
        self.s, self.U_n, self.L, self.fstate = stepper, U_n, L, fstate

    def _parts(self, uf, tt):
        st = self.s
        dU_f = uf - self.U_n[st.free]
        dUd = st.prescribed_values(tt) - self.U_n[st.fixed]
        rate, _ = st._rates(tt, self.fstate["dir"])
        return dU_f, dUd, rate

    def __call__(self, uf, tt):
        dU_f, dUd, rate = self._parts(uf, tt)
        nrm = float(np.sqrt(dU_f @ dU_f + dUd @ dUd))
        if nrm == 0.0:
            return -self.L, np.zeros_like(dU_f), 0.0
        return nrm - self.L, dU_f / nrm, float(dUd @ rate) / nrm

    def roots(self, uf, tt, a, b):
        dU_f, dUd, rate = self._parts(uf, tt)
        w = dU_f + a
        A = float(b @ b + rate @ rate)
        B = 2.0 * float(w @ b + dUd @ rate)
        C = float(w @ w + dUd @ dUd) - self.L ** 2
        disc = B * B - 4 * A * C
        if A <= 0 or disc < 0:
            return None
        sq = np.sqrt(disc)
        return ((-B + sq) / (2 * A), (-B - sq) / (2 * A))


def make_solver(method: str, scene, free, low_rank: bool = True):
    """The linear solver of a run: :class:`TwoLevelSolver` for ``"two_level"``, and for
    ``"auto"`` when the smoothed unknowns of condensed disks are at least half of the free
    ones (measured faster at every size of the macro specimen: 98 disks 3 x, 1250 disks
    7 x; docs/linear_solvers.md); else :class:`DirectSolver` (``"auto"``: SuperLU on a
    nested-dissection ordering; ``"direct"`` names it whatever the bodies). ``low_rank``:
    a DirectSolver's SuperLU factors may be updated (DirectSolver._updated; not the
    two-level solver's coarse ones, see there)."""
    solver = _make_solver(method, scene, free)
    if isinstance(solver, DirectSolver):
        solver.low_rank = solver.low_rank and low_rank
    return solver


def _make_solver(method: str, scene, free):
    if method == "direct":
        return DirectSolver("auto")
    if method in ("auto", "two_level"):
        space = scene.coarse_space(free)
        smoothed = 0 if space is None else sum(idx.size for idx, _ in space.blocks)
        if method == "two_level" and space is None:
            raise ValueError("solver.linear_solver = 'two_level' needs condensed disks "
                             "(an assembly with model = 'condensed')")
        if space is not None and (method == "two_level" or 2 * smoothed >= len(free)):
            log.info("linear solver: two-level (%d coarse unknowns, %d smoothed of %d)",
                     space.P.shape[1], smoothed, len(free))
            return TwoLevelSolver(space)
        method = "auto"
    return DirectSolver(method)


@dataclass
class _Converged:
    """Stands for the Newton result of a step accepted after a failed refinement."""

    iterations: int
    converged: bool = True
    rows: list = field(default_factory=list)


class _Blocks:
    """``K[free][:, free]`` and ``K[free][:, fixed]`` of a CSR tangent. The scene's
    tangents share their index arrays while the contact pairs hold (Scene.TangentPattern),
    so the positions of the blocks' entries in ``K.data`` are found once per pattern and
    each tangent's blocks are a gather of its values: two sparse fancy-index passes per
    tangent were ~40 ms of the 1250 condensed disks' (65000 DOFs, 3.4 M entries)."""

    def __init__(self, free, fixed):
        self.free, self.fixed = free, fixed
        self._key = None  # (indptr, indices) of the pattern the maps are for
        self._maps = None
        self._bodies = None  # (bodies' stiffness, its K_ff, its K_fd) of a SplitMatrix

    def split(self, K):
        """(K_ff, K_fd) of the CSR matrix K; of a SplitMatrix, K_ff a SplitMatrix (the
        bodies' blocks formed once per run, the rest's as its maker offers them, or
        gathered as a CSR tangent's; K_fd then by columns where the maker's is)."""
        if isinstance(K, SplitMatrix):
            if self._bodies is None or self._bodies[0] is not K.bodies:
                self._bodies = (K.bodies, *_Blocks(self.free, self.fixed).split(K.bodies))
            Sff, Sfd = self._bodies[1:]
            blocks = K.rest_blocks(self.free, self.fixed)
            Rff, Rfd = blocks if blocks is not None else self.split(K.rest)
            return SplitMatrix(Sff, Rff), (Rfd + Sfd).tocsr() if Sfd.nnz else Rfd
        if not K.has_canonical_format:  # (not the scene's: its tangents are canonical)
            K = K.copy()
            K.sum_duplicates()
        key = self._key
        if key is None or not (_same_memory(key[0], K.indptr)
                               and _same_memory(key[1], K.indices)):
            self._maps = block_maps(K.indptr, K.indices, K.shape, self.free, self.fixed)
            self._key = (K.indptr, K.indices)
        out = []
        for pos, idx, ptr, shape in self._maps:
            # the index arrays are shared by every block made from the maps: canonical,
            # so that scipy never sorts them in place
            B = sp.csr_matrix((K.data[pos], idx, ptr), shape=shape, copy=False)
            B.has_canonical_format = True
            out.append(B)
        return tuple(out)


# _final_control_step's answer when its driving force jumped: a shorter path step first
_REFINE = object()


class Stepper:
    """Drive a scene through a loading programme.

    ``prescribed``: list of :class:`fem_contact.model.scene.Prescribed`;
    ``observer``: object with optional ``on_newton(step, attempt, t, row)``,
    ``on_step(step, t, U, R, result)`` and ``on_checkpoint(state)`` methods (output,
    progress, restart); ``on_step`` may return a message to stop the run there.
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
        # the free DOFs as a slice where they are the first ones (prescribed DOFs that are
        # platens', numbered last: the macro specimen's), so that each evaluation's scatter
        # of the free displacements and gather of their residual are copies of one block,
        # not fancy indexing (R[free] is then a view of the evaluation's own R)
        nf = len(self.free)
        self._free_ix = slice(0, nf) if nf and self.free[-1] == nf - 1 else self.free
        self.solver = make_solver(newton_opts.linear_solver, scene, self.free,
                                  newton_opts.low_rank)
        if hasattr(self.solver, "keep_across_steps"):
            # its kept factors go on from step to step where they are small enough to be
            # saved with the stepper's state (DirectSolver.begin_step, state_dict)
            self.solver.keep_across_steps = True
        self._blocks = _Blocks(self.free, self.fixed)
        # the tangent in parts (bodies' stiffness, the rest) for a solver that uses them
        self._parts = bool(getattr(self.solver, "takes_parts", False))
        self._kmax = None
        self._softening = any(getattr(i.law, "can_soften", False) for i in scene.interfaces)
        self._pv_memo: dict = {}  # t -> prescribed_values(t), the last few
        # each prescription's DOFs as positions in ``fixed`` (prescribed_values)
        self._pv_pos = [np.searchsorted(self.fixed, p.dofs) for p in prescribed]
        # the constant prescriptions' values, and the others grouped by their amplitude
        # (one call of each per t; the macro platens' four prescriptions share one), when
        # no DOF is prescribed twice (else one group each, in order: the last one holds)
        self._pv_const = np.zeros(len(self.fixed))
        groups: dict = {}
        all_pos = np.concatenate(self._pv_pos) if prescribed else np.zeros(0, np.int64)
        distinct = len(np.unique(all_pos)) == len(all_pos)
        for k, (p, pos) in enumerate(zip(prescribed, self._pv_pos, strict=True)):
            ref = np.broadcast_to(np.asarray(p.ref, dtype=float), pos.shape)
            if p.amplitude is None and distinct:
                self._pv_const[pos] = ref * 1.0
                continue
            amp = p.amplitude if p.amplitude is not None else (lambda t: 1.0)
            g = groups.setdefault(id(p.amplitude) if distinct else k, (amp, [], []))
            g[1].append(pos)
            g[2].append(ref)
        self._pv_groups = [(a, np.concatenate(ps), np.concatenate(rs))
                           for a, ps, rs in groups.values()]
        # no force-controlled DOFs (displacement control, the macro specimen's): the
        # external forces and their rate are this one zero vector, read-only, and nothing
        # is gathered from or subtracted of it (each evaluation's residual and tangent did,
        # on the 35004 unknowns of the condensed specimen)
        self._unloaded = not self.loads
        self._zero_F = np.zeros(n)
        self._zero_F.flags.writeable = False

    # ------------------------------------------------------------------ loading
    def prescribed_values(self, t: float) -> np.ndarray:
        """The prescribed DOFs' values at t (``self.fixed``'s order). The last few t are
        remembered (a path step asks for the same t ~5 times: its residual, the rates,
        the constraint; 18k calls in the 1250-disk rigid compression, 1.2 s)."""
        memo = self._pv_memo
        hit = memo.get(t)
        if hit is not None:
            return hit.copy()
        out = self._pv_const.copy()
        for amp, pos, ref in self._pv_groups:
            out[pos] = ref * float(amp(t))
        if len(memo) >= 8:
            memo.pop(next(iter(memo)))
        memo[t] = out.copy()
        return out

    def external_forces(self, t: float) -> np.ndarray:
        """External nodal forces at time t (force-controlled DOFs), (n_dofs,); without any,
        one shared read-only zero vector."""
        if self._unloaded:
            return self._zero_F
        F = np.zeros(self.scene.n_dofs)
        for p in self.loads:
            f = 1.0 if p.amplitude is None else float(p.amplitude(t))
            np.add.at(F, p.dofs, p.ref * f)
        return F

    def _rates(self, t: float, direction: float = 1.0):
        """d(prescribed values)/dt and d(external forces)/dt at t, one-sided in the direction
        of travel (the amplitudes are piecewise linear: exact within a piece)."""
        h = 1e-6 * self.sopts.end_time * (1.0 if direction >= 0 else -1.0)
        dUd = (self.prescribed_values(t + h) - self.prescribed_values(t)) / h
        if self._unloaded:
            return dUd, self._zero_F
        dF = (self.external_forces(t + h) - self.external_forces(t)) / h
        return dUd, dF

    def _load_rate_f(self, Kfd, dUd, dF):
        """``q = K_fd dUd - dF_f``: the free DOFs' residual rate (``K_fd dUd`` alone when
        nothing is force-controlled)."""
        q = Kfd @ dUd
        return q if self._unloaded else q - dF[self.free]

    def _fun(self, Ud, F=None):
        scene, free, fixed = self.scene, self.free, self.fixed
        U = np.zeros(scene.n_dofs)
        U[fixed] = Ud
        # no external forces (None, or the stepper's shared zero vector): nothing gathered
        # or subtracted per evaluation, as in _fun_path
        Ff = None if F is None or F is self._zero_F else F[free]
        f_scale = 0.0 if Ff is None else float(np.linalg.norm(Ff))

        ix = self._free_ix

        def fun(uf, tangent=True):
            U[ix] = uf
            R, K, info = scene.residual(U, tangent=tangent, parts=self._parts)
            react = float(np.linalg.norm(R[fixed])) if len(fixed) else 0.0
            info["force_scale"] = max(react, f_scale)
            info["noise_floor"] = self._noise_floor(U)
            Kff = self._blocks.split(K)[0] if tangent else None
            return (R[ix] if Ff is None else R[ix] - Ff), Kff, info

        return fun

    def _fun_path(self, constraint_scale):
        """R(u_f, t) and q = dR/dt for path following."""
        scene, free, fixed = self.scene, self.free, self.fixed
        U = np.zeros(scene.n_dofs)
        state = {"dir": 1.0}

        ix = self._free_ix

        def fun(uf, t, tangent=True):
            U[fixed] = self.prescribed_values(t)
            U[ix] = uf
            F = None if self._unloaded else self.external_forces(t)
            # LAZY (newton.newton_path): the residual now (the last evaluation's answer when
            # it was at this U: Scene.residual's reuse), the tangent when a solve needs it
            lazy = tangent == LAZY
            R, K, info = scene.residual(U, tangent=bool(tangent) and not lazy,
                                        parts=self._parts, reuse=lazy)
            react = float(np.linalg.norm(R[fixed])) if len(fixed) else 0.0
            info["force_scale"] = max(react, 0.0 if F is None
                                      else float(np.linalg.norm(F[free])))
            info["noise_floor"] = self._noise_floor(U)
            info["constraint_scale"] = constraint_scale()
            Rf = R[ix] if F is None else R[ix] - F[free]
            if not tangent:
                return Rf, None, None, info
            if lazy:
                return Rf, LazyTangent(
                    functools.partial(self._path_tangent, U.copy(), t, state["dir"])), None, info
            return (Rf, *self._path_blocks(K, t, state["dir"]), info)

        return fun, state

    def _path_blocks(self, K, t, direction):
        """``(K_ff, q)`` of the tangent K at load factor t, ``q = dR_f/dt``."""
        dUd, dF = self._rates(t, direction)
        Kff, Kfd = self._blocks.split(K)
        self._last_split = (Kff, Kfd)  # (for _next_predictor: Newton's last solve's K_fd)
        return Kff, self._load_rate_f(Kfd, dUd, dF)

    def _path_tangent(self, U, t, direction):
        """``(K_ff, q)`` at (U, t) for path following (the lazy half of ``_fun_path``'s fun:
        made from the residual's evaluation when that was the last one, Scene.tangent)."""
        return self._path_blocks(self.scene.tangent(U, parts=self._parts), t, direction)

    # a retried path step takes the first attempt's predictor (the same state: the same
    # predictor); off only to test that it changes nothing
    REUSE_PREDICTOR = True

    # the predictor's tangent is taken a hair along the last increment (this fraction of it)
    DIRECTIONAL_EPS = 1e-6

    # indirect path following: a step's predictor is solved with the tangent of the last
    # Newton solve of the step before, where it made one (_next_predictor); off only to
    # measure and test it against the tangent a hair along the last increment
    NEWTON_PREDICTOR = True

    # indirect path following: a step that converged at its predictor (no Newton
    # iteration, no contact state change) passes that predictor on to the next step, when
    # the prescribed rates are the same: the tangent it came from is the one the next step
    # would form anew (the same contact states). Off only to measure and test it.
    REPEAT_PREDICTOR = True

    def _next_predictor(self, nr, t):
        """``(step, v, None)``: the next path step's predictor ``K_ff v = -q`` at the converged
        state (U, t) just accepted (step ``step`` done), with the tangent of this step's last
        Newton solve (``nr.info["solved"]``, its ``K_fd`` from the split that made it), or
        None (Newton made no solve, or the tangent is not the last split). That tangent is
        the one a hair along the step's own increment that :meth:`_path_predictor_tangent`
        evaluates anew: the bonds that yielded in the step's last iterations are yielding
        in it, the others elastic. It is already formed and its factors made (measured on
        the 1250-disk rigid compression: the same 311 steps and the same history to
        3.9e-11 of the peak; 3623 -> 3400 residual evaluations). Solved here, before the
        step's checkpoint, which keeps it: a resumed run takes the same predictor. (The
        third entry: the contact flags at the next step's start, set when it is taken.)"""
        K = nr.info.get("solved")
        last = self._last_split
        if K is None or last is None or last[0] is not K:
            return None
        dUd, dF = self._rates(t, 1.0)
        q = self._load_rate_f(last[1], dUd, dF)
        try:
            v = self.solver.solve(K, -q)
        except SingularTangentError:
            return None  # the next step evaluates its predictor's tangent and says why
        return self._ctr["step"], v, None

    def _same_rates(self, dUd, dF, t) -> bool:
        """Whether the prescribed rates at t are ``(dUd, dF)`` (to 1e-9 of their size: the
        rates are difference quotients, the same to round-off within a linear piece)."""
        dUd1, dF1 = self._rates(t, 1.0)
        for a, b in ((dUd, dUd1), (dF, dF1)):
            scale = max(float(np.abs(a).max(initial=0.0)), float(np.abs(b).max(initial=0.0)))
            if scale > 0 and float(np.abs(a - b).max()) > 1e-9 * scale:
                return False
        return True

    def _path_predictor_tangent(self, U, t, fun, uf_n):
        """(K_ff, q) for the path predictor at the converged state (U, t), *in the direction
        of the last increment*: evaluated at ``U + eps dU_last``. At the converged state a
        contact that was yielding sits exactly on its yield surface, and a zero increment
        there is elastic: the elastic tangent makes every bond near its peak load in the
        predictor, and Newton then converges to a branch where all of them soften together
        (measured: six bonds in a column of 50 disks, no snap-back). A hair along the last
        increment, the yielding ones stay on their softening branch and the others elastic.
        """
        if self._last_inc is None:
            _, K0, q0, _ = fun(uf_n, t, True)
            return K0, q0
        R, K, _ = self.scene.residual(U + self.DIRECTIONAL_EPS * self._last_inc, tangent=True,
                                      parts=self._parts)
        return self._path_blocks(K, t, 1.0)

    def _tangent_increment(self, U, t, t_new):
        """Free-DOF increment of the linearised response at the converged state (U, t) to
        the load increment t -> t_new: K_ff du = -(K_fd dUd - dF_f).

        Starting Newton from u_n instead puts the whole prescribed increment into the
        elements next to the prescribed DOFs: a stiff contact on a soft body then sees
        several times its real strain increment, yields in the first iterate and Newton
        wanders between branches (measured: a softening block under displacement control
        stalls at 85 % of its strength that way; with this predictor it reaches the peak).
        """
        free, fixed = self.free, self.fixed
        _, K, _ = self.scene.residual(U, tangent=True, parts=self._parts)
        Kff, Kfd = self._blocks.split(K)
        rhs = np.zeros(len(free))
        if len(fixed):
            dUd = self.prescribed_values(t_new) - U[fixed]
            if np.any(dUd):
                rhs += Kfd @ dUd
        dF = self.external_forces(t_new) - self.external_forces(t)
        rhs -= dF[free]
        if not np.any(rhs):
            return np.zeros(len(free))
        return self.solver.solve(Kff, -rhs)

    def _noise_floor(self, U) -> float:
        """The residual that round-off alone leaves: a rigid motion u of a body of stiffness
        K gives |K u| ~ eps |K| |u|, not 0. When the forces are tiny (a body pushed against
        nothing but the stabilising springs) the relative tolerance falls below it; measured
        on the floating disk: |R| stagnates at 1.7e-9 N with eps |K| |u| = 1.3e-10 N."""
        if self._kmax is None:
            self._kmax = float(np.abs(self.scene.K_bodies.diagonal()).max(initial=0.0))
        hi, lo = float(U.max(initial=0.0)), float(U.min(initial=0.0))  # max |U|, no |U| made
        umax = max(hi, -lo) if hi == hi and lo == lo else math.nan
        return 100.0 * np.finfo(float).eps * self._kmax * umax

    def _driving_force(self, R, direction):
        """Reaction work-conjugate to the prescribed motion ``direction`` (a change of the
        prescribed values), for jump detection."""
        nrm = float(np.linalg.norm(direction))
        if not len(self.fixed) or nrm == 0.0 or R is None:
            return 0.0
        return float(R[self.fixed] @ direction) / nrm

    # ------------------------------------------------------------------ running
    def run(self, U0=None, *, resume=None) -> RunResult:
        """Step through the loading from U0 (default zero), or continue from ``resume``, a
        :meth:`state_dict` saved after a converged step (a checkpoint): the continuation
        is the one the saved run would have taken, bit for bit, given a scene and an
        observer restored to the same step (``Scene.load_state_dict``)."""
        s = self.sopts
        self._t_start = _time.perf_counter()
        self._res = RunResult("completed", "completed")
        self._ctr = {"step": 0, "it": 0, "cut": 0, "refine": 0, "freeze": 0, "kink": 0,
                     "ref": 0.0, "pmax": 0.0}
        self._frozen = False
        self._notified = (None, -1)  # (step, attempt) of the last Newton attempt notified
        self._solver_step = None  # the step whose start the solver was told (_begin_attempt)
        self._solver_state = None  # the solver's state_dict at the last step boundary
        self._last_inc = None  # last converged increment of all DOFs
        self._last_split = None  # (K_ff, K_fd) of the last tangent split for path following
        self._R_last = None
        self._boundary = None
        method = s.path.method if s.path is not None else None
        ctl, pth = None, None
        if resume is not None:
            U, t, mode, ctl, pth = self._restore(resume)
        else:
            U = np.zeros(self.scene.n_dofs) if U0 is None else U0.copy()
            t, mode = 0.0, "control" if method in (None, "auto") else "path"
        done = False
        if mode == "control":
            U, t, done = self._run_control(U, t, allow_switch=method == "auto", resume=ctl)
        if not done:
            if pth is None:
                self._res.path_from_step = self._ctr["step"] + 1
                auto = "indirect" if s.path.control is not None else "arc_length"
                pmethod = s.path.method if method != "auto" else auto
            else:
                pmethod = pth["method"]
            U, t = self._run_path(U, t, pmethod, resume=pth)
        res = self._res
        n = self.counters()
        res.steps, res.iterations, res.cutbacks = (n["steps"], n["newton_iterations"],
                                                   n["cutbacks"])
        res.refinements, res.freeze_retries = n["jump_refinements"], n["freeze_retries"]
        res.kink_accepts = self._ctr["kink"]
        res.time, res.U, res.wall = t, U, _time.perf_counter() - self._t_start
        return res

    # ------------------------------------------------------------------ checkpoints
    STATE_VERSION = 1

    def _checkpoint(self, U, t, mode, **local):
        """At a step boundary (a converged step, the next not begun): remember what the
        continuation depends on and hand it to the observer's ``on_checkpoint``.

        Within a step the stepper also keeps cut-back and refinement counts, a pending
        jump, the tangent-retry flag, the arc-length flip and the frozen breakage; all of
        them are reset when a step is accepted, so none is needed here."""
        self._boundary = (U, t, mode, local)
        # the linear solver's kept factors as they are now, before the next step's solves
        save = getattr(self.solver, "state_dict", None)
        self._solver_state = save() if save is not None else None
        if self.observer is not None and hasattr(self.observer, "on_checkpoint"):
            self.observer.on_checkpoint(self.state_dict())

    def state_dict(self) -> dict:
        """The stepper's state after the last converged step (copies; plain numbers,
        strings and numpy arrays): displacements, load factor, the stepping mode and its
        step size (``dt``; or the path following's ``dl``, ``dl0``, control orientation,
        step count), the counters and the last increment, reaction and peak driving force,
        the warnings so far, the scene's history (:meth:`Scene.state_dict`) and the linear
        solver's ordering (kept for the run: a new one would change round-off).
        :meth:`run` with ``resume=`` continues from it."""
        if self._boundary is None:
            raise RuntimeError("no converged step to save yet")
        U, t, mode, local = self._boundary
        res = self._res

        def arr(a):
            return None if a is None else np.array(a, copy=True)

        return {
            "version": self.STATE_VERSION,
            "mode": mode,
            "t": float(t),
            "U": arr(U),
            "counters": {k: (int(v) if k not in ("ref", "pmax") else float(v))
                         for k, v in self._ctr.items()},
            "last_inc": arr(self._last_inc),
            "R_last": arr(self._R_last),
            "warnings": list(res.warnings),
            "step_iterations": np.asarray(res.step_iterations, dtype=np.int64),
            "path_from_step": res.path_from_step,
            "local": {k: (float(v) if isinstance(v, (float, np.floating)) else v)
                      for k, v in local.items()},
            "scene": self.scene.state_dict(),
            "solver_ordering": arr(self.solver.ordering),
            "solver": self._solver_state,
        }

    def _restore(self, st):
        """Load a :meth:`state_dict`; returns (U, t, mode, control locals, path locals)."""
        if st.get("version") != self.STATE_VERSION:
            raise ValueError(f"saved stepper state of version {st.get('version')!r}, "
                             f"this code reads {self.STATE_VERSION}")
        U = np.array(st["U"], dtype=float, copy=True)
        if U.shape != (self.scene.n_dofs,):
            raise ValueError(f"saved displacements of {U.size} DOFs, the scene has "
                             f"{self.scene.n_dofs}")
        c = st["counters"]
        # a counter a checkpoint of an earlier version lacks starts at 0
        self._ctr = {k: (float(c.get(k, 0)) if k in ("ref", "pmax") else int(c.get(k, 0)))
                     for k in self._ctr}
        self._last_inc = None if st["last_inc"] is None else np.array(st["last_inc"], float)
        self._R_last = None if st["R_last"] is None else np.array(st["R_last"], float)
        self._res.warnings = list(st["warnings"])
        self._res.step_iterations = [int(i) for i in st["step_iterations"]]
        pfs = st["path_from_step"]
        self._res.path_from_step = None if pfs is None else int(pfs)
        self.scene.load_state_dict(st["scene"])
        if st["solver_ordering"] is not None:
            # DirectSolver keeps the ordering of the first factorisation of a run; the
            # continuation must factorise with the same one to round off the same way
            self.solver.ordering = st["solver_ordering"]
        load = getattr(self.solver, "load_state_dict", None)
        if load is not None:
            # the kept factors and columns the uninterrupted run went on with (None in a
            # checkpoint of an earlier version: then the first step factorises)
            load(st.get("solver"))
        self._solver_state = st.get("solver")
        t = float(st["t"])
        local = dict(st["local"])
        mode = st["mode"]
        self._boundary = (U, t, mode, local)
        if mode == "control":
            return U, t, mode, local, None
        if mode == "path":
            return U, t, mode, None, local
        raise ValueError(f"saved stepper state has an unknown mode {mode!r}")

    def _last_resort(self, nr):
        """A step about to fail: the converged result at the iterate within the residual
        tolerance that its last attempt offers (NewtonResult ``info["kink_accept"]``,
        newton._offer_iterate: the kink it cycled about, or where its line search stalled or
        it stagnated), or None."""
        accept = (nr.info.get("kink_accept") if nr is not None and self.sopts.cycle_accept
                  else None)
        if accept is None:
            return None
        kink = accept()
        self._ctr["kink"] += 1
        msg = (f"step {self._ctr['step'] + 1}: {kink.reason}, rather than failing the run "
               "(solver.cycle_accept)")
        log.warning(msg)
        self._res.warnings.append(msg)
        return kink

    def _begin_attempt(self, U):
        """The start of an attempt at a step from the converged state U: the scene's trial
        history goes; at a step's first attempt, the linear solver updates only factors
        made from then on (DirectSolver.begin_step: a run resumed at that step repeats it,
        retries included, bit for bit)."""
        self.scene.begin_step(U)
        if self._solver_step != self._ctr["step"]:
            self._solver_step = self._ctr["step"]
            begin = getattr(self.solver, "begin_step", None)
            if begin is not None:
                begin()

    def _notify_newton(self, nr, step, t):
        """The observer's ``on_newton(step, attempt, t, row)`` for each row of a Newton
        attempt at ``step``; ``attempt`` counts the attempts at that step before this one
        (every retry: a cut-back, a refinement, a retry with breakage frozen), so that
        each attempt's rows have a (step, attempt) of their own. An attempt that made no
        rows (its first tangent singular, ``nr`` None) is counted too: the next one's
        number skips it."""
        last_step, last = self._notified
        attempt = last + 1 if last_step == step else 0
        self._notified = (step, attempt)
        if nr is not None and self.observer is not None and hasattr(self.observer,
                                                                    "on_newton"):
            for row in nr.rows:
                self.observer.on_newton(step, attempt, row.get("t", t), row)

    def counters(self) -> dict | None:
        """The run's counts so far (also while it runs, e.g. when it raised), or None
        before :meth:`run` began: converged steps, Newton iterations, cut-backs (failed
        attempts, tried again smaller), refinements (converged attempts taken again
        smaller) and freeze retries (failed attempts taken again with breakage frozen)."""
        c = getattr(self, "_ctr", None)
        if c is None:
            return None
        return {"steps": c["step"], "newton_iterations": c["it"], "cutbacks": c["cut"],
                "jump_refinements": c["refine"], "freeze_retries": c["freeze"]}

    def _report_jump(self, t_j, dt_j, P_old, P_new, how, allow_switch, U) -> bool:
        """An accepted unstable jump: a warning in the result, or, under ``auto``, the
        switch to path following from the last converged state (True)."""
        msg = (f"t={t_j:.6g}: the driving force fell from {P_old:.4g} to {P_new:.4g} in one "
               f"step of {dt_j:.3g} ({how}): an unstable jump (snap-back or brittle "
               "failure); the curve across it is not a quasi-static path")
        if allow_switch:
            log.warning("%s; switching to path following", msg)
            self.scene.begin_step(U)  # discard the trial history of the jump
            return True
        log.warning(msg)
        self._res.warnings.append(msg)
        return False

    def _freeze_remedy(self, reason) -> bool:
        """Active-set cycling: retry the same step once with bond breakage frozen (a bond
        broken in one iteration stays broken). True when a retry is due."""
        if self._frozen or not reason.startswith("active-set cycling"):
            return False
        self._frozen = True
        self._ctr["freeze"] += 1
        self.scene.freeze_breakage(True)
        log.info("step %d: %s; retrying with bond breakage frozen", self._ctr["step"] + 1,
                 reason)
        return True

    def _accept(self, U, t, R, nr):
        """Commit a converged step, notify the observer; returns a stop message or None."""
        self.scene.commit()
        if self._frozen:
            self._frozen = False
            self.scene.freeze_breakage(False)
        c = self._ctr
        c["step"] += 1
        if len(self.fixed):
            c["ref"] = max(c["ref"], float(np.linalg.norm(R[self.fixed])))
        self._res.step_iterations.append(nr.iterations)
        stab = self.scene.stabilisation_force(U)
        if stab > 0 and c["ref"] > 0 and stab > 1e-3 * c["ref"]:
            log.info("step %d: stabilising springs carry %.2e of the reactions' norm",
                     c["step"], stab / c["ref"])
        if self.observer is not None and hasattr(self.observer, "on_step"):
            return self.observer.on_step(c["step"], t, U, R, nr)
        return None

    def _run_control(self, U, t, allow_switch=False, resume=None):
        """Load/displacement control from (U, t). Returns (U, t, done); ``done`` is False
        only when ``allow_switch`` and a step failed (continue with path following).
        ``resume``: the step size and last increment saved at a step boundary."""
        s, scene, c, res = self.sopts, self.scene, self._ctr, self._res
        dt = s.dt0
        consecutive, jumps = 0, 0
        pending = None  # the first jumped solution: accepted if refining it fails
        tangent_retry = False
        dU_last, dt_last = None, None
        if resume is not None:
            dt, dt_last = resume["dt"], resume["dt_last"]
            dU_last = self._last_inc
        eps_t = 1e-12 * s.end_time
        while t < s.end_time - eps_t:
            t_new = min(t + dt, s.end_time)
            nxt = [b for b in s.breakpoints if t + eps_t < b < t_new - eps_t]
            nxt_was_break = any(abs(t - b) <= eps_t for b in s.breakpoints)
            if nxt:
                t_new = nxt[0]
            if s.end_time - t_new < 1e-3 * dt:
                t_new = s.end_time
            self._begin_attempt(U)
            Ud = self.prescribed_values(t_new)
            fun = self._fun(Ud, self.external_forces(t_new))
            u_start = U[self.free]
            try:
                if s.predictor == "tangent" or (s.predictor == "auto"
                                                and (tangent_retry or self._softening)):
                    # the linearised response is the better start unless the contact set
                    # changes on the way (e.g. an open contact about to close: the predicted
                    # body runs through its obstacle, a penetration times a stiff penalty);
                    # the start with the smaller residual is taken (measured both ways:
                    # a softening block and a 1e19 Pa/m penalty sweep)
                    u_pred = u_start + self._tangent_increment(U, t, t_new)
                    r0 = float(np.linalg.norm(fun(u_start, tangent=False)[0]))
                    r1 = float(np.linalg.norm(fun(u_pred, tangent=False)[0]))
                    if np.isfinite(r1) and r1 < r0:
                        u_start = u_pred
                elif s.predictor == "secant" and dU_last is not None and not nxt_was_break:
                    u_start = u_start + dU_last[self.free] * ((t_new - t) / dt_last)
                nr = newton(fun, u_start, self.nopts, ref_norm=c["ref"], solver=self.solver)
            except SingularTangentError as exc:
                nr = None
                reason = str(exc)
            else:
                reason = nr.reason
            self._notify_newton(nr, c["step"] + 1, t_new)
            c["it"] += nr.iterations if nr is not None else 0
            U_try = None
            if nr is not None and nr.converged:
                U_try = U.copy()
                U_try[self.fixed] = Ud
                U_try[self.free] = nr.u
                R, _, _ = scene.residual(U_try, tangent=False, reuse=True)
                # a jump: the driving force falls by more than jump_tolerance of its peak
                # both measured along this step's prescribed motion
                direc = Ud - U[self.fixed]
                P_old = self._driving_force(self._R_last, direc)
                P_new = self._driving_force(R, direc)
                drop = abs(P_old) - abs(P_new)
                if (s.jump_tolerance > 0 and c["pmax"] > 0
                        and drop > s.jump_tolerance * c["pmax"]):
                    if jumps < s.jump_refinements and dt * 0.5 >= s.dt_min:
                        if pending is None:
                            pending = (t_new, U_try, dt, P_old, P_new)
                        jumps += 1
                        c["refine"] += 1
                        log.info("step %d at t=%.6g: driving force drops by %.0f%% of its "
                                 "peak in one step; refining", c["step"] + 1, t_new,
                                 100 * drop / c["pmax"])
                        dt *= 0.5
                        continue
                    if self._report_jump(t_new, t_new - t, P_old, P_new,
                                         f"refined {jumps} times", allow_switch, U):
                        return U, t, False
                jumps, pending = 0, None
            if U_try is None and pending is not None:
                # refining a jump does not converge (e.g. a brittle bond unzipping node by
                # node, each a local snap-back): the jump is the answer; take the first one
                t_j, U_try, dt, P_old, P_new = pending
                if self._report_jump(t_j, t_j - t, P_old, P_new,
                                     f"smaller steps do not converge: {reason}",
                                     allow_switch, U):
                    return U, t, False
                t_new = t_j
                scene.begin_step(U)
                R, _, _ = scene.residual(U_try, tangent=False)  # its trial history again
                nr = _Converged(nr.iterations if nr is not None else 0)
                jumps, pending, consecutive = 0, None, 0
            if U_try is None and self._freeze_remedy(reason):
                continue
            if U_try is None:
                consecutive += 1
                c["cut"] += 1
                retry = s.predictor == "auto" and not tangent_retry
                log.info("step %d at t=%.6g failed (%s); %s", c["step"] + 1, t_new, reason,
                         "retrying from the tangent predictor" if retry else "cutting back")
                last = consecutive > s.max_cutbacks or (not retry and dt * 0.5 < s.dt_min)
                kink = self._last_resort(nr) if last and not allow_switch else None
                if kink is not None:  # accepted at the kink it cycled about
                    nr = kink
                    U_try = U.copy()
                    U_try[self.fixed] = Ud
                    U_try[self.free] = nr.u
                    R, _, _ = scene.residual(U_try, tangent=False, reuse=True)
                elif last:
                    why = (f"after {consecutive - 1} cut-backs in a row"
                           if consecutive > s.max_cutbacks
                           else f"the step would fall below loading.min_step ({s.dt_min:.3g})")
                    if allow_switch:
                        log.warning("no convergence at t=%.6g (%s): switching to path "
                                    "following", t_new, why)
                        return U, t, False
                    res.status = "failed"
                    res.message = (f"no convergence at t={t_new:.6g} (dt={dt:.3g}, {why}; "
                                   f"{c['cut']} cut-backs in all): {reason}")
                    return U, t, True
                elif retry:  # the same step again, from the tangent predictor
                    tangent_retry = True
                    continue
                else:
                    dt *= 0.5
                    continue
            dU_last, dt_last = U_try - U, t_new - t
            self._last_inc = dU_last
            tangent_retry = False
            U = U_try
            consecutive = 0
            t = t_new
            self._R_last = R
            c["pmax"] = max(c["pmax"], abs(self._driving_force(R, dU_last[self.fixed])))
            stop = self._accept(U, t, R, nr)
            if stop:
                res.message = f"stopped at t={t:.6g}: {stop}"
                return U, t, True
            if nr.iterations <= s.easy_iterations:
                dt = min(dt * s.growth, s.dt_max)
            if t < s.end_time - eps_t:
                self._checkpoint(U, t, "control", dt=dt, dt_last=dt_last)
        return U, t, True

    def _run_path(self, U, t, method, resume=None):
        """Path following from the converged state (U, t); ``resume``: the step length,
        control orientation and counts saved at a step boundary."""
        s, scene, c, res = self.sopts, self.scene, self._ctr, self._res
        po = s.path or PathOptions()
        free, fixed = self.free, self.fixed
        if method == "indirect" and po.control is None:
            raise ValueError("indirect path control needs a control vector")
        dl = [None]  # current step length (m), set from the first tangent
        fun, fstate = self._fun_path(lambda: dl[0] if dl[0] else 1.0)
        dl0 = po.step
        consecutive = 0
        n_path = 0
        csign = None
        flipped, flip_sign = False, 1.0
        start_step = c["step"]
        pred = None  # (step, frozen), the predictor's v and the flags after its evaluation
        nxt = None  # (step, v, flags): the next step's predictor, solved at the end of the last
        jumps = 0  # refinements of this step for a jump of the driving force
        final_jumps = 0  # ... and of the last step to end_time (_final_control_step)
        if resume is not None:
            dl[0], dl0, csign = resume["dl"], resume["dl0"], resume["csign"]
            n_path, start_step = int(resume["n_path"]), int(resume["start_step"])
            if resume.get("pred_v") is not None:
                nxt = (int(resume["pred_step"]), np.array(resume["pred_v"], dtype=float), None)
        while t < s.end_time * (1 - 1e-12):
            if n_path >= po.max_steps:
                res.status = "failed"
                res.message = (f"reached solver.path.max_steps = {po.max_steps} at "
                               f"t={t:.6g} before the end of the loading")
                break
            self._begin_attempt(U)
            yield_before = scene.yielding_bonds() if po.max_new_yielding else None
            if method == "indirect":
                cvec = np.asarray(po.control() if callable(po.control) else po.control,
                                  dtype=float)
            uf_n = U[free].copy()
            # tangent predictor: K v = -q (du_f/dt), V = [v; dUd/dt]
            fstate["dir"] = 1.0
            key = (c["step"], self._frozen)
            if self.REUSE_PREDICTOR and pred is not None and pred[0] == key:
                # a retry of this step: the same converged state, history, last increment
                # and control, so the same predictor (1706 -> 1534 factorisations in the
                # 1250-disk rigid compression); the next evaluation counts its contact
                # changes against the predictor's, as in the first attempt
                v = pred[1]
                scene.set_last_flags(pred[2])
            elif (method == "indirect" and nxt is not None and nxt[0] == c["step"]
                  and not self._frozen):
                # solved with Newton's last tangent at the end of the step before; a retry
                # (REUSE_PREDICTOR or not) starts from the contact flags of the first
                # attempt's start, as from those after the predictor's evaluation above
                v = nxt[1]
                if nxt[2] is None:  # the first attempt
                    nxt = (nxt[0], v, scene.last_flags())
                else:
                    scene.set_last_flags(nxt[2])
                pred = (key, v, nxt[2])
            else:
                try:
                    if method == "indirect":
                        K0, q0 = self._path_predictor_tangent(U, t, fun, uf_n)
                    else:
                        _, K0, q0, _ = fun(uf_n, t, True)
                    v = self.solver.solve(K0, -q0)
                except SingularTangentError as exc:
                    res.status = "failed"
                    res.message = f"path following at t={t:.6g}: {exc}"
                    break
                pred = (key, v, scene.last_flags())
            dUd, dF_rate = self._rates(t, 1.0)
            V = np.zeros(scene.n_dofs)
            V[free], V[fixed] = v, dUd
            if method == "indirect":
                cv = float(cvec @ V)
                if dl[0] is None:
                    dl[0] = dl0 if dl0 else abs(cv) * s.dt0
                    if dl[0] == 0.0:
                        raise SingularTangentError(
                            "solver.path.control does not respond to the loading at the "
                            "start; give solver.path.step")
                if csign is None:
                    # the control is oriented by the way it first moved: it keeps growing
                    # in that direction, whatever the load factor does
                    ref_move = (float(cvec @ self._last_inc) if self._last_inc is not None
                                else cv)
                    csign = 1.0 if ref_move >= 0 else -1.0
                dt_pred = csign * dl[0] / (cv if abs(cv) > 1e-300 else 1e-300)
            else:
                nV = float(np.linalg.norm(V))
                if dl[0] is None:
                    dl[0] = dl0 if dl0 else (
                        float(np.linalg.norm(self._last_inc)) if self._last_inc is not None
                        else nV * s.dt0)
                sign = 1.0
                if self._last_inc is not None and float(V @ self._last_inc) < 0:
                    sign = -1.0
                dt_pred = flip_sign * sign * dl[0] / max(nV, 1e-300)
            if dl0 is None:
                dl0 = dl[0]
            step_len = dl[0]
            if abs(dt_pred) > s.dt_max:  # the load factor moves at most loading.max_step
                step_len *= s.dt_max / abs(dt_pred)
                dt_pred = np.copysign(s.dt_max, dt_pred)
                dl[0] = step_len  # cut-backs and growth act on the step actually taken
            if t + dt_pred >= s.end_time * (1 - 1e-12):
                # the last step ends exactly at end_time, under plain load control (beyond
                # end_time the amplitudes are constant: the path constraint would not
                # control the load factor there)
                done = self._final_control_step(U, t, final_jumps)
                if done is _REFINE:  # the driving force jumped in it: a shorter path step
                    final_jumps += 1
                    dl[0] *= 0.5
                    continue
                if done is not None:
                    U, t = done
                    break
                dl[0] *= 0.5
                consecutive += 1
                c["cut"] += 1
                if consecutive > s.max_cutbacks:
                    res.status = "failed"
                    res.message = (f"path following: the last step to end_time from t={t:.6g} "
                                   "does not converge")
                    break
                continue
            fstate["dir"] = 1.0 if dt_pred >= 0 else -1.0
            U_n = U.copy()

            if method == "indirect":
                # the control's parts and the step start's, gathered once per attempt (the
                # constraint is evaluated at every iterate and line-search trial)
                def constraint(uf, tt, _Uf=U_n[free], _Ud=U_n[fixed], _L=csign * step_len,
                               _cf=cvec[free], _cd=cvec[fixed]):
                    dU_f = uf - _Uf
                    dUd_ = self.prescribed_values(tt) - _Ud
                    g = float(_cf @ dU_f + _cd @ dUd_) - _L
                    rate, _ = self._rates(tt, fstate["dir"])
                    return g, _cf, float(_cd @ rate)
            else:
                constraint = _Sphere(self, U_n, step_len, fstate)

            try:
                nr = newton_path(fun, constraint, uf_n + v * dt_pred, t + dt_pred, self.nopts,
                                 ref_norm=c["ref"], solver=self.solver)
            except SingularTangentError as exc:
                nr = None
                reason = str(exc)
            else:
                reason = nr.reason
            t_new = nr.info.get("t", t) if nr is not None else t
            self._notify_newton(nr, c["step"] + 1, t_new)
            c["it"] += nr.iterations if nr is not None else 0
            if (nr is None or not nr.converged) and self._freeze_remedy(reason):
                continue
            if (nr is not None and not nr.converged
                    and (consecutive + 1 > s.max_cutbacks
                         or dl[0] * 0.5 < po.min_factor * dl0)):
                nr = self._last_resort(nr) or nr
                t_new = nr.info.get("t", t)
            if nr is None or not nr.converged:
                consecutive += 1
                c["cut"] += 1
                log.info("path step %d (dl=%.3g) failed (%s); cutting back", c["step"] + 1,
                         dl[0], reason)
                if consecutive > s.max_cutbacks or dl[0] * 0.5 < po.min_factor * dl0:
                    res.status = "failed"
                    res.message = (f"path following: no convergence from t={t:.6g} "
                                   f"(step length {dl[0]:.3g} m, {consecutive - 1} cut-backs "
                                   f"in a row): {reason}")
                    break
                dl[0] *= 0.5
                continue
            if (method == "arc_length" and t_new < t and self._last_inc is not None
                    and nr.info.get("plastic", 1) == 0):
                # the spherical constraint has a second root on the elastic unloading branch;
                # with t falling and no contact point yielding or slipping, the step has
                # turned back onto it instead of following the softening (snap-back) branch
                if not flipped:
                    flipped = True
                    flip_sign = -1.0
                    c["cut"] += 1
                    log.info("path step %d turned back onto elastic unloading; retrying "
                             "the other way", c["step"] + 1)
                    continue
                res.status = "failed"
                res.message = (f"arc length turned back onto elastic unloading at t={t:.6g} "
                               "(both directions); for localised softening use "
                               "solver.path.method = \"indirect\" with a control such as "
                               "<contact>.opening")
                break
            flipped, flip_sign = False, 1.0
            U_new = U.copy()
            U_new[fixed] = self.prescribed_values(t_new)
            U_new[free] = nr.u
            R, _, _ = scene.residual(U_new, tangent=False, reuse=True)
            if yield_before is not None:
                started = len(scene.yielding_bonds() - yield_before)
                if started > po.max_new_yielding and dl[0] * 0.5 >= po.min_factor * dl0:
                    # bonds in series near their peak: a step that takes several past it
                    # lands on the branch where they soften together (an equilibrium, not
                    # the stable one); refine until they start one at a time
                    c["refine"] += 1
                    log.info("path step %d (dl=%.3g): %d bonds started to yield; refining",
                             c["step"] + 1, dl[0], started)
                    dl[0] *= 0.5
                    continue
            # a jump: the driving force (the reaction conjugate to the prescribed motion) falls
            # by more than jump_tolerance of its peak in one path step, as under displacement
            # control: refined, then reported (the curve across it is not a traced path)
            P_old, P_new, jumped = self._jump(R, self._rates(t_new, 1.0)[0])
            if jumped:
                if jumps < s.jump_refinements and dl[0] * 0.5 >= po.min_factor * dl0:
                    jumps += 1
                    c["refine"] += 1
                    log.info("path step %d (dl=%.3g): the driving force drops by %.0f%% of "
                             "its peak in one step; refining", c["step"] + 1, dl[0],
                             100 * (P_old - P_new) / c["pmax"])
                    dl[0] *= 0.5
                    continue
                self._report_path_jump(f"path step {c['step'] + 1}", t_new, P_old, P_new,
                                       jumps)
            jumps = 0
            self._R_last = R
            c["pmax"] = max(c["pmax"], P_new)
            self._last_inc = U_new - U
            U, t = U_new, t_new
            consecutive = 0
            n_path += 1
            stop = self._accept(U, t, R, nr)
            if stop:
                res.message = f"stopped at t={t:.6g}: {stop}"
                break
            nxt = (self._next_predictor(nr, t)
                   if method == "indirect" and self.NEWTON_PREDICTOR else None)
            if (nxt is None and method == "indirect" and self.REPEAT_PREDICTOR
                    and nr.iterations == 0 and nr.rows and nr.rows[0]["changes"] == 0
                    and not key[1] and self._same_rates(dUd, dF_rate, t)):
                # (not from a step taken with bond breakage frozen: its tangent is not the
                # one the next, unfrozen step would form)
                nxt = (c["step"], v, None)
            if nr.iterations <= s.easy_iterations:
                # bounded by loading.max_step in the load factor (above), and here by a
                # generous multiple of the first step
                dl[0] = min(dl[0] * s.growth, 1e3 * dl0)
            if t < -s.end_time:
                res.status = "failed"
                res.message = f"path following ran back past t = {-s.end_time:g}"
                break
            if t < s.end_time * (1 - 1e-12):
                more = {} if nxt is None else {"pred_step": nxt[0], "pred_v": nxt[1]}
                self._checkpoint(U, t, "path", method=method, dl=dl[0], dl0=dl0, csign=csign,
                                 n_path=n_path, start_step=start_step, **more)
        log.info("path following: %d steps from step %d", n_path, start_step + 1)
        return U, t

    def _jump(self, R, direction):
        """``(P_old, P_new, jumped)``: the driving force along ``direction`` at the last
        accepted step and at R, and whether it fell by more than ``jump_tolerance`` of its
        peak (path following and its last step)."""
        P_new = abs(self._driving_force(R, direction))
        P_old = abs(self._driving_force(self._R_last, direction))
        c, s = self._ctr, self.sopts
        jumped = (s.jump_tolerance > 0 and c["pmax"] > 0 and self._R_last is not None
                  and P_old - P_new > s.jump_tolerance * c["pmax"])
        return P_old, P_new, jumped

    def _report_path_jump(self, where, t, P_old, P_new, refined):
        msg = (f"{where} (t={t:.6g}): the driving force fell from {P_old:.4g} to "
               f"{P_new:.4g} in one step (refined {refined} times): an unstable jump; the "
               "curve across it is not a traced path")
        log.warning(msg)
        self._res.warnings.append(msg)

    def _final_control_step(self, U, t, refined=0):
        """One load-controlled step from (U, t) to end_time; (U, t), None if it fails, or
        ``_REFINE`` when its driving force jumps (:meth:`_jump`) and it has been refined
        fewer than ``jump_refinements`` times (``refined``): then the path goes on with a
        shorter step first (after as many refinements, it is kept and reported)."""
        s, c = self.sopts, self._ctr
        t_new = s.end_time
        Ud = self.prescribed_values(t_new)
        fun = self._fun(Ud, self.external_forces(t_new))
        try:
            nr = newton(fun, U[self.free], self.nopts, ref_norm=c["ref"], solver=self.solver)
        except SingularTangentError:
            return None
        self._notify_newton(nr, c["step"] + 1, t_new)
        c["it"] += nr.iterations
        if not nr.converged:
            self.scene.begin_step(U)
            return None
        U_new = U.copy()
        U_new[self.fixed] = Ud
        U_new[self.free] = nr.u
        R, _, _ = self.scene.residual(U_new, tangent=False, reuse=True)
        P_old, P_new, jumped = self._jump(R, Ud - U[self.fixed])
        if jumped:
            if refined < s.jump_refinements:
                c["refine"] += 1
                log.info("the last step to end_time from t=%.6g: the driving force drops by "
                         "%.0f%% of its peak; a shorter path step first", t,
                         100 * (P_old - P_new) / c["pmax"])
                self.scene.begin_step(U)
                return _REFINE
            self._report_path_jump(f"step {c['step'] + 1}, the last to end_time", t_new,
                                   P_old, P_new, refined)
        self._last_inc = U_new - U
        stop = self._accept(U_new, t_new, R, nr)
        if stop:
            self._res.message = f"stopped at t={t_new:.6g}: {stop}"
        return U_new, t_new
