"""The two-level linear solver of condensed disk assemblies (kernels/two_level.py): the
same solution as the direct solve, to round-off, in a handful of iterations; its fallback;
a free rigid mode is a singular tangent; which runs use it."""

import numpy as np
import pytest
import scipy.sparse as sp

from fem_contact.errors import SingularTangentError
from fem_contact.interfaces.bench_specimen import (
    MACRO,
    elastic_state,
    specimen_overrides,
)
from fem_contact.interfaces.config import load_case
from fem_contact.kernels import krylov, two_level
from fem_contact.kernels.newton import DirectSolver
from fem_contact.kernels.two_level import TwoLevelSolver
from fem_contact.orchestration.stepping import make_solver


def _system(model="condensed", nx=4, ny=8, extra=()):
    case = load_case(MACRO, specimen_overrides(nx, ny) + [f'bodies.specimen.model="{model}"',
                                                          *extra])
    sc, free, U, _ = elastic_state(case)
    U1 = 1.01 * U  # a further 1 % of the prescribed motion: the load step's first system
    U1[free] = U[free]
    R, K, _ = sc.residual(U1)
    assert np.linalg.norm(R[free]) > 1e-3 * np.linalg.norm(R)
    return sc, free, K[free][:, free].tocsr(), -R[free]


@pytest.fixture(scope="module")
def condensed():
    return _system()


def _eta(K, x, b):
    return np.linalg.norm(K @ x - b) / (np.linalg.norm(abs(K) @ np.abs(x)) + np.linalg.norm(b))


def test_same_solution_as_the_direct_solve(condensed):
    sc, free, K, b = condensed
    space = sc.coarse_space(free)
    # three rigid modes per disk, no other coarse unknown (the platens are prescribed)
    assert space.P.shape == (len(free), 3 * 32)
    assert sum(idx.size for idx, _ in space.blocks) == len(free)
    s = TwoLevelSolver(space)
    B = np.column_stack([b, np.ones_like(b)])  # two right-hand sides (the bordered Newton)
    X = s.solve(K, B)
    x = s.solve(K, b)
    xd = DirectSolver("auto").solve(K.tocsc(), B)
    assert s.n_fallbacks == 0
    assert max(s.iterations) <= 8  # measured: 5 (the residual falls ~1e-3 per iteration)
    for j in range(2):
        assert _eta(K, X[:, j], B[:, j]) < 1e-15
        assert np.abs(X[:, j] - xd[:, j]).max() <= 1e-7 * np.abs(xd[:, j]).max()
    np.testing.assert_allclose(x, X[:, 0], rtol=0, atol=1e-9 * np.abs(x).max())
    assert s.n_factorisations == 1 and s.n_reuses == 1  # the coarse matrix of the same K


def test_the_smoother_is_needed(condensed, monkeypatch):
    """Without the disks' own stiffness (coarse level alone) the iteration does not reach
    round-off, and the direct fallback gives the answer."""
    sc, free, K, b = condensed
    s = TwoLevelSolver(sc.coarse_space(free))
    monkeypatch.setattr(s, "_smooth", lambda r: np.zeros_like(r))
    x = s.solve(K, b)
    assert s.n_fallbacks == 1
    assert _eta(K, x, b) < 1e-15


def test_gmres_converges_where_the_cycle_alone_diverges(condensed):
    """A smoother that overshoots (scaled by 2.5) makes the cycle alone, as a Richardson
    iteration, grow the residual (measured: x1.5 per iteration, as softening bond nodes
    past the tension peak did on 1250 disks); GMRES minimises the true residual and still
    solves the system in a few iterations, without the direct fallback."""
    sc, free, K, b = condensed
    s = TwoLevelSolver(sc.coarse_space(free))
    smooth = s._smooth
    s._smooth = lambda r: 2.5 * smooth(r)
    Kc, Ac, KP = s._prepare(K)
    x, r, res = np.zeros_like(b), b.copy(), []
    for _ in range(6):
        x += s._cycle(Kc, Ac, KP, r)[0]
        r = b - K @ x
        res.append(np.linalg.norm(r))
    assert res[-1] > 2.0 * res[2] > 0  # diverges
    x = s.solve(K, b)
    assert s.n_fallbacks == 0 and max(s.iterations) <= 8  # measured: 5
    assert _eta(K, x, b) < 1e-15


def test_a_drifting_gmres_residual_is_restarted_not_solved_directly(condensed, monkeypatch):
    """The cycle's ``K z`` carries an error of 1e-6 of its size (as the round-off of large
    preconditioned vectors would past the compression peak): GMRES's own residual
    reaches ETA_STOP while the true one stalls (measured: backward error 1e-10 after 4
    iterations; 1e-13 at an error of 1e-9). Restarted from the true residual, the solve
    reaches round-off without the direct fallback (measured: one restart, 8 iterations,
    8e-17); without restarts it falls back."""
    sc, free, K, b = condensed
    rng = np.random.default_rng(0)
    s = TwoLevelSolver(sc.coarse_space(free))
    cycle = s._cycle

    def drifting(K_, Ac, KP, v):
        z, Kz = cycle(K_, Ac, KP, v)
        return z, Kz * (1.0 + 1e-6 * rng.standard_normal(Kz.shape))

    s._cycle = drifting
    x = s.solve(K, b)
    assert s.n_fallbacks == 0 and s.n_restarts >= 1
    assert _eta(K, x, b) <= two_level.ETA_ACCEPT
    monkeypatch.setattr(two_level, "MAX_RESTARTS", 0)
    x = s.solve(K, b)
    assert s.n_fallbacks == 1
    assert _eta(K, x, b) < 1e-15  # the direct answer


def test_the_disks_stiffness_is_split_off(condensed):
    """K = S + K_c: S, the smoothed copies' own stiffness (one dense block per template),
    is the bodies' stiffness on those unknowns exactly; K_c keeps a few of K's entries, so
    that K P = K_c P (S P = 0) and a product with K is a dense product per template and a
    small sparse one; the answer is the unsplit solver's to round-off. A copy whose block
    differs from its template's leaves K unsplit."""
    sc, free, K, b = condensed
    space = sc.coarse_space(free)
    s = TwoLevelSolver(space)
    assert s._S is not None
    Kb = sc.K_bodies[free][:, free].tocsr()
    assert (s._S - Kb).count_nonzero() == 0  # every free unknown is a smoothed copy's here
    Kc, _, _ = s._prepare(K)
    assert Kc.nnz < 0.2 * K.nnz
    whole = TwoLevelSolver(two_level.CoarseSpace(space.P, space.blocks))  # not split
    assert whole._S is None
    B = np.column_stack([b, np.ones_like(b)])
    X, Xw = s.solve(K, B), whole.solve(K, B)
    assert s.n_fallbacks == whole.n_fallbacks == 0
    for j in range(2):
        assert _eta(K, X[:, j], B[:, j]) < 1e-15
        # both at a backward error < 1e-15: the forward error is the conditioning's (the
        # direct solve's test allows 1e-7; measured 1.1e-9 on the unit load)
        assert np.abs(X[:, j] - Xw[:, j]).max() <= 1e-7 * np.abs(Xw[:, j]).max()
    # one copy's stiffness changed: the copies are no longer one block
    idx = space.stiffness[0][0]
    g = free[idx[1, 0]]
    orig = sc.K_bodies
    try:
        sc.K_bodies = (orig + sp.csr_matrix(([1.0], ([g], [g])), shape=orig.shape)).tocsr()
        assert sc.coarse_space(free).stiffness == []
    finally:
        sc.K_bodies = orig


def test_a_tangent_in_parts_is_solved_as_the_whole(condensed):
    """The stepper hands over K_ff as a SplitMatrix (bodies + rest): the answer is the one
    of the whole matrix; a bodies' part with stiffness outside the smoothed copies (here a
    diagonal moved from the rest to it) is taken into K_c once, not lost."""
    from fem_contact.kernels.newton import SplitMatrix

    sc, free, K, b = condensed
    space = sc.coarse_space(free)
    Kb = sc.K_bodies[free][:, free].tocsr()
    rest = (K - Kb).tocsr()
    s_whole, s_parts = TwoLevelSolver(space), TwoLevelSolver(space)
    x = s_whole.solve(K, b)
    xp = s_parts.solve(SplitMatrix(Kb, rest), b)
    assert s_parts.n_fallbacks == 0
    assert _eta(K, xp, b) < 1e-15
    assert np.abs(xp - x).max() <= 1e-9 * np.abs(x).max()
    extra = sp.diags(np.full(K.shape[0], 1e-3 * abs(K.diagonal()).max())).tocsr()
    s_moved = TwoLevelSolver(space)
    xm = s_moved.solve(SplitMatrix((Kb + extra).tocsr(), (rest - extra).tocsr()), b)
    assert s_moved._bodies[1] is not None  # the moved diagonal: outside S
    assert _eta(K, xm, b) < 1e-15
    assert np.abs(xm - x).max() <= 1e-9 * np.abs(x).max()


def test_a_free_rigid_mode_is_singular(condensed):
    """The disks' stiffness alone (no contacts, no platens): every disk floats; the coarse
    matrix is singular and says so, as the direct solve would."""
    sc, free, _, b = condensed
    Kb = sc.K_bodies[free][:, free].tocsr()
    with pytest.raises(SingularTangentError):
        TwoLevelSolver(sc.coarse_space(free)).solve(Kb, b)


def test_soft_grains_still_give_the_direct_answer():
    """Grains 1000 x softer than the macro case's (their compliance ~ their contacts'):
    the splitting is weaker, more iterations; the answer is the direct one either way."""
    sc, free, K, b = _system(extra=["materials.grain.E=3.6e11"])
    s = TwoLevelSolver(sc.coarse_space(free))
    x = s.solve(K, b)
    assert _eta(K, x, b) < 1e-13
    xd = DirectSolver("auto").solve(K.tocsc(), b)
    assert np.abs(x - xd).max() <= 1e-6 * np.abs(xd).max()


def test_auto_chooses_by_the_bodies(condensed):
    sc, free, _, _ = condensed
    assert make_solver("auto", sc, free).method == "two_level"
    assert make_solver("direct", sc, free).method == "auto"  # DirectSolver's SuperLU + ND
    rsc, rfree, _, _ = _system("rigid")
    assert make_solver("auto", rsc, rfree).method == "auto"
    assert rsc.coarse_space(rfree) is None
    with pytest.raises(ValueError, match="condensed"):
        make_solver("two_level", rsc, rfree)


def test_two_level_on_a_case_without_condensed_disks_names_the_key():
    from fem_contact.errors import CaseError
    from fem_contact.orchestration.build import build

    case = load_case(MACRO, specimen_overrides(2, 2) + ['solver.linear_solver="two_level"'])
    with pytest.raises(CaseError) as exc:
        build(case)
    assert exc.value.key == "solver.linear_solver"


def test_constants_are_ordered():
    assert 0 < krylov.ETA_STOP < two_level.ETA_ACCEPT < 1e-10


def test_coarse_products_are_scipys_to_round_off():
    """``_CoarseProducts``: ``K P`` and ``P^T K P`` from the values of K by the maps made
    for its pattern equal scipy's sparse products (to round-off: the sums run in another
    order), with an entry that cancels kept as an explicit zero; the maps answer only K's
    own pattern."""
    rng = np.random.default_rng(4)
    n, m = 60, 14
    P = sp.random(n, m, density=0.15, random_state=5, format="csr")
    P = (P + sp.csr_matrix((np.ones(m), (np.arange(m), np.arange(m))), shape=(n, m))).tocsr()
    K = sp.random(n, n, density=0.08, random_state=6, format="csr")
    K.data = rng.standard_normal(K.nnz) * 10.0 ** rng.integers(-3, 4, K.nnz)
    maps = two_level._CoarseProducts(K, P)
    for scale in (1.0, -3.7):
        K2 = K.copy()
        K2.data *= scale
        KP, Ac = maps(K2)
        KP0, Ac0 = (K2 @ P).tocsr(), (P.T @ (K2 @ P)).tocsc()
        assert KP.format == "csr" and Ac.format == "csc"
        assert abs(KP - KP0).max() <= 1e-14 * abs(KP0).max()
        assert abs(Ac - Ac0).max() <= 1e-14 * abs(Ac0).max()
        assert KP.nnz >= KP0.nnz and Ac.nnz >= Ac0.nnz
    assert maps.matches(K) and not maps.matches(sp.random(n, n, density=0.08, random_state=7,
                                                          format="csr"))


def test_condensed_solve_reuses_its_coarse_products(condensed):
    """A second tangent of the same pattern takes the coarse products' maps made for the
    first (no new maps), and the same tangent again takes its coarse solve as it was."""
    sc, free, K, b = condensed
    solver = TwoLevelSolver(sc.coarse_space(free))
    S = solver._S
    Kc = (K - S).tocsr()
    K = (S + Kc).tocsr()
    solver.solve(K, b)
    maps, cs = solver._products, solver._coarse_solve
    K2 = (S + Kc * (1.0 + 1e-9)).tocsr()  # the contacts' part changed, its pattern not
    x2 = solver.solve(K2, b)
    assert solver._products is maps and solver._coarse_solve is not cs
    cs2 = solver._coarse_solve
    x3 = solver.solve(K2, b)
    assert solver._coarse_solve is cs2 and solver.n_reuses >= 1
    assert np.array_equal(x2, x3)
    assert _eta(K2, x2, b) < 1e-13


def _scene_like_rests(K, Kb, changes, seed=0):
    """Rests ``K - Kb`` as the scene makes them: one pair of index arrays shared by all,
    new values at ``changes[k]`` entries (random ones) for tangent k."""
    rest = (K - Kb).tocsr()
    rest.sort_indices()
    rng = np.random.default_rng(seed)
    out, data = [], rest.data.copy()
    for n in changes:
        data = data.copy()
        e = rng.choice(len(data), n, replace=False)
        data[e] *= 1.0 + rng.uniform(0.01, 0.5, n)
        R = sp.csr_matrix((data, rest.indices, rest.indptr), shape=rest.shape, copy=False)
        R.has_canonical_format = True
        out.append(R)
    return out


def test_a_changed_contact_part_is_refreshed_where_it_changed(condensed):
    """Tangents in parts whose rest shares its index arrays with the last one (as the
    scene's do) get K_c, its coarse products, |K_c| and its diagonal made in place where
    their bits changed: the same bits as a solver that forms them anew for each; the same
    K again reuses; a change of more than CHANGED_MAX of the entries forms them anew."""
    from fem_contact.kernels.newton import SplitMatrix

    sc, free, K, b = condensed
    space = sc.coarse_space(free)
    Kb = sc.K_bodies[free][:, free].tocsr()
    nnz = (K - Kb).tocsr().nnz
    many = int(0.5 * nnz)
    rests = _scene_like_rests(K, Kb, [0, 3, 40, 0, many, 7])
    s = TwoLevelSolver(space)
    for k, R in enumerate(rests):
        x = s.solve(SplitMatrix(Kb, R), b)
        fresh = TwoLevelSolver(space)
        xf = fresh.solve(SplitMatrix(Kb, R.copy()), b)
        for a, f in [(s._K, fresh._K), (s._KP, fresh._KP), (s._Ac, fresh._Ac),
                     (s._absKc, fresh._absKc)]:
            assert np.array_equal(a.data.view(np.uint64), f.data.view(np.uint64)), k
            assert np.array_equal(a.indices, f.indices) and np.array_equal(a.indptr, f.indptr)
        assert np.array_equal(s._dc, R.diagonal())
        Kk = (Kb + R).tocsr()
        assert _eta(Kk, x, b) < 1e-15
        assert np.abs(x - xf).max() <= 1e-9 * np.abs(xf).max()
    # 0 changes: reused (the first, the fourth); 3, 40, 7: refreshed; half: anew
    assert s.n_refreshed == 3
    assert s.n_factorisations == 5 and s.n_reuses == 1
    # a K_c whose pattern is not the last one's (other index arrays) is formed anew
    other = rests[-1].copy()
    s.solve(SplitMatrix(Kb, other), b)
    assert s.n_refreshed == 3 and s.n_reuses == 2  # a copy: the same bits, reused
    other.data[5] *= 2.0
    s.solve(SplitMatrix(Kb, other), b)
    assert s.n_refreshed == 3 and s.n_factorisations == 6


def test_a_failed_preparation_keeps_nothing(condensed, monkeypatch):
    """A coarse factorisation that fails after K_c was made in place leaves no K_c behind:
    the same tangent again is prepared (and fails) again, not answered with the factors of
    the tangent before."""
    from fem_contact.kernels.newton import SplitMatrix

    sc, free, K, b = condensed
    Kb = sc.K_bodies[free][:, free].tocsr()
    first, second = _scene_like_rests(K, Kb, [0, 5])
    s = TwoLevelSolver(sc.coarse_space(free))
    s.solve(SplitMatrix(Kb, first), b)
    calls = []

    def failing(A):
        calls.append(A)
        raise SingularTangentError("singular tangent (test)")

    monkeypatch.setattr(s._coarse, "factors", failing)
    for _ in range(2):
        with pytest.raises(SingularTangentError):
            s.solve(SplitMatrix(Kb, second), b)
    assert len(calls) == 2 and s._K is None
    monkeypatch.undo()
    x = s.solve(SplitMatrix(Kb, second), b)
    assert _eta((Kb + second).tocsr(), x, b) < 1e-15


def test_apply_copies_in_place_is_the_gathered_product():
    """``apply_copies`` where the copies' ranges cover the vector (the products written into
    the result) gives the bits of the copies gathered and multiplied one template at a
    time; where they do not, the unknowns outside every copy are 0."""
    rng = np.random.default_rng(8)
    d1, d2 = 6, 4
    A1, A2 = rng.standard_normal((d1, d1)), rng.standard_normal((d2, d2))
    idx1 = np.arange(5 * d1).reshape(5, d1)
    idx2 = 5 * d1 + np.arange(3 * d2).reshape(3, d2)
    v = rng.standard_normal(5 * d1 + 3 * d2)
    blocks = [(idx2, A2), (idx1, A1)]
    ranges = [two_level.copies_range(i) for i, _ in blocks]
    got = two_level.apply_copies(blocks, v, ranges)
    want = np.concatenate([(v[idx1] @ A1.T).ravel(), (v[idx2] @ A2.T).ravel()])
    assert got.tobytes() == want.tobytes()
    assert two_level.apply_copies(blocks, v).tobytes() == want.tobytes()  # gather, scatter
    w = np.concatenate([v, rng.standard_normal(3)])  # three unknowns outside the copies
    got = two_level.apply_copies(blocks, w, ranges)
    assert got[:len(v)].tobytes() == want.tobytes() and np.all(got[len(v):] == 0.0)


def test_bordered_system_in_one_run(condensed):
    """``solve_bordered``: the path following's bordered system [K q; c^T d] [x; t] = [f; h]
    in one GMRES run equals the direct solve of it to round-off, the border given in its
    own units (q a load rate in N, c a control's coefficients, h in m), in about as many
    iterations as one column of K alone; it declines (None) a zero border."""
    sc, free, K, b = condensed
    n = K.shape[0]
    rng = np.random.default_rng(3)
    q = 1e-3 * np.abs(b).max() * rng.standard_normal(n)
    c = np.zeros(n)
    c[rng.choice(n, 20, replace=False)] = 1.0 / 20  # a mean displacement
    d, f, h = 0.3, b, 2.5e-11
    solver = TwoLevelSolver(sc.coarse_space(free))
    solver.solve(K, f)
    its_one = solver.iterations[-1]
    x, t = solver.solve_bordered(K, q, c, d, f, h)
    A = sp.bmat([[K, q[:, None]], [c[None, :], np.array([[d]])]]).tocsc()
    ref = sp.linalg.spsolve(A, np.append(f, h))
    assert abs(t - ref[-1]) <= 1e-9 * abs(ref[-1])
    assert np.abs(x - ref[:-1]).max() <= 1e-9 * np.abs(ref[:-1]).max()
    assert abs(float(c @ x) + d * t - h) <= 1e-9 * abs(h)
    assert solver.iterations[-1] <= its_one + 3, (solver.iterations[-1], its_one)
    assert solver.n_bordered == 1 and solver.n_bordered_fallbacks == 0
    assert solver.solve_bordered(K, np.zeros(n), c, d, f, h) is None


def test_inexact_solves_stop_at_the_tolerance_asked(condensed):
    """``solve(..., atol=)`` and ``solve_bordered(..., atol=(a_f, a_h))`` (an inexact
    Newton's tolerances): GMRES stops in fewer iterations than to round-off once the true
    residual of each row block is within them; the answers stay within what that residual
    allows, and a tolerance of 0 is the exact solve bit for bit."""
    sc, free, K, b = condensed
    n = K.shape[0]
    solver = TwoLevelSolver(sc.coarse_space(free))
    x0 = solver.solve(K, b)
    its_exact = solver.iterations[-1]
    nb = float(np.linalg.norm(b))
    for rel in (1e-4, 1e-7):
        x = solver.solve(K, b, atol=rel * nb)
        assert np.linalg.norm(K @ x - b) <= rel * nb
        assert solver.iterations[-1] < its_exact, (rel, solver.iterations[-1], its_exact)
    assert np.array_equal(solver.solve(K, b, atol=0.0), x0)
    # the bordered system: each block within its own tolerance
    rng = np.random.default_rng(3)
    q = 1e-3 * np.abs(b).max() * rng.standard_normal(n)
    c = np.zeros(n)
    c[rng.choice(n, 20, replace=False)] = 1.0 / 20
    d, h = 0.3, 2.5e-11
    x0, t0 = solver.solve_bordered(K, q, c, d, b, h)
    its_exact = solver.iterations[-1]
    a_f, a_h = 1e-6 * nb, 1e-6 * h
    x, t = solver.solve_bordered(K, q, c, d, b, h, atol=(a_f, a_h))
    assert np.linalg.norm(K @ x + q * t - b) <= a_f
    assert abs(float(c @ x) + d * t - h) <= a_h
    assert solver.iterations[-1] < its_exact
    assert solver.n_bordered_fallbacks == 0 and solver.n_fallbacks == 0


def test_gmres_stops_at_an_absolute_tolerance():
    """``krylov.refined`` with ``atol``: met once the true residual is within it (GMRES
    stops at half of it), else as before at the backward error; on a diagonal system
    with a Jacobi preconditioner one iteration is exact."""
    rng = np.random.default_rng(0)
    A = sp.diags(rng.uniform(1.0, 10.0, 50)) + 0.05 * sp.random(50, 50, 0.2, random_state=1)
    A = A.tocsr()
    dinv = 1.0 / A.diagonal()
    b = rng.standard_normal(50)

    def apply(v):
        z = dinv * v
        return z, A @ z

    def scale(x):
        return float(np.linalg.norm(abs(A) @ np.abs(x)))

    x, eta, k, used, met = krylov.refined(apply, lambda x: A @ x, scale, b, 30, 2, 1e-13)
    assert met and eta <= 1e-13
    xa, eta_a, ka, used_a, met_a = krylov.refined(apply, lambda x: A @ x, scale, b, 30, 2,
                                                  1e-13, atol=1e-3 * np.linalg.norm(b))
    assert met_a and np.linalg.norm(A @ xa - b) <= 1e-3 * np.linalg.norm(b)
    assert ka < k and eta_a > 1e-13
    # an unreachable tolerance within the budget: not met
    *_, met_b = krylov.refined(apply, lambda x: A @ x, scale, b, 1, 0, 1e-16, atol=1e-300)
    assert not met_b


def test_newton_asks_an_inexact_solver_for_its_own_tolerances():
    """newton._linear_tol: None for a direct solver; for an inexact one the smaller of
    LINEAR_FORCING times the residual tolerance and sqrt(etol) times the first residual
    (what the energy test asks of the residual)."""
    from fem_contact.kernels import newton as nw

    opts = nw.NewtonOptions(etol=1e-16)
    assert nw._linear_tol(DirectSolver("auto"), opts, 1.0, 1.0) is None

    class Inexact:
        inexact = True

    assert nw._linear_tol(Inexact(), opts, 1e-5, 1.0) == pytest.approx(1e-8)
    assert nw._linear_tol(Inexact(), opts, 1e-5, 1e5) == pytest.approx(1e-7)


def _cycles_counted(monkeypatch):
    count = [0]
    inner = TwoLevelSolver._cycle

    def counted(self, *args):
        count[0] += 1
        return inner(self, *args)

    monkeypatch.setattr(TwoLevelSolver, "_cycle", counted)
    return count


def test_path_following_with_the_bordered_solve_is_the_direct_path(tmp_path, monkeypatch):
    """The macro case on 3 x 6 condensed disks, 15 path steps of indirect control: the
    two-level solver (its bordered systems in one GMRES run each, every Newton iteration)
    traces the direct solver's path: solved to round-off, the same steps and Newton
    iterations, the stresses to 1e-9 of the largest; as an inexact Newton's linear solver
    (``TwoLevelSolver.inexact``, as runs use it) the same steps and stresses to 1e-9 in
    fewer two-level cycles (measured 1.8e-11; the whole 1250-disk compression: the same
    286 steps, 938 instead of 934 Newton iterations, 6079 instead of 6969 cycles, the
    curve the same to 5e-11 of its peak)."""
    from fem_contact.interfaces.output import read_history
    from fem_contact.interfaces.runner import run_case

    answered = []
    inner = TwoLevelSolver.solve_bordered

    def counted(self, *args, **kwargs):
        out = inner(self, *args, **kwargs)
        answered.append(out is not None)
        return out

    monkeypatch.setattr(TwoLevelSolver, "solve_bordered", counted)
    cycles = _cycles_counted(monkeypatch)
    hist, used = {}, {}
    for method, inexact in (("auto", False), ("auto", True), ("direct", False)):
        monkeypatch.setattr(TwoLevelSolver, "inexact", inexact)
        case = load_case(MACRO, specimen_overrides(3, 6) + [
            'bodies.specimen.model="condensed"', "solver.path.max_steps=15",
            "output.vtk=false", f'solver.linear_solver="{method}"'])
        out = tmp_path / f"{method}-{inexact}"
        answered.clear()
        c0 = cycles[0]
        summary, _ = run_case(case, out, overwrite=True, log_file=False, checkpoint=False)
        assert summary["steps"] == 15, summary["message"]
        hist[method, inexact] = (read_history(out / "history.csv"),
                                 summary["newton_iterations"])
        used[method, inexact] = (list(answered), cycles[0] - c0)
    b, it_b = hist["direct", False]
    sb = np.asarray(b["specimen.stress"])
    assert np.abs(sb).max() > 0.0
    for inexact in (False, True):
        a, it_a = hist["auto", inexact]
        ans, _ = used["auto", inexact]
        assert len(ans) == it_a and all(ans), (len(ans), it_a)
        sa = np.asarray(a["specimen.stress"])
        assert np.abs(sa - sb).max() <= 1e-9 * np.abs(sb).max()
    assert hist["auto", False][1] == it_b
    assert used["auto", True][1] < used["auto", False][1], used
    assert used["direct", False][1] == 0


def test_bench_two_level_table_has_the_bordered_row():
    """``fem-contact bench two_level``'s table (4 x 8 disks here): one and two right-hand
    sides with K split and not, and the bordered system in one run, whose answer is the two
    columns' to round-off at a backward error of round-off."""
    from fem_contact.interfaces import bench_specimen as bs

    text = bs.bench_two_level(nx=4, ny=8, repeat=2)
    rows = [line.split("|")[1:-1] for line in text.splitlines() if line.startswith("| split")]
    assert len(rows) == 4, text
    bordered = [r for r in rows if r[0].strip() == "split, bordered"]
    assert len(bordered) == 1, text
    cells = [c.strip() for c in bordered[0]]
    assert float(cells[5]) < 1e-13 and float(cells[6]) < 1e-8 and cells[7] == "0", text
    # the inexact row: fewer iterations, the answer near the exact one
    inexact = [[c.strip() for c in r] for r in rows if "inexact" in r[0]]
    assert len(inexact) == 1, text
    assert int(inexact[0][4]) < int(cells[4]) and float(inexact[0][6]) < 1e-5, text
