"""The linear solvers of the Newton iterations (DirectSolver): accuracy, the singularity
check of every method, factorisation reuse, and the ``bench solvers`` table."""

import sys

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given, settings
from hypothesis import strategies as st

from fem_contact.errors import SingularTangentError
from fem_contact.kernels.newton import (
    LINEAR_SOLVERS,
    DirectSolver,
    LinearSolverUnavailable,
)

OPTIONAL = {"pardiso": "pypardiso", "umfpack": "scikits.umfpack"}


@pytest.fixture(params=LINEAR_SOLVERS)
def method(request):
    if request.param in OPTIONAL:
        pytest.importorskip(OPTIONAL[request.param])
    return request.param


def _spd(n=120, seed=0):
    A = sp.random(n, n, density=0.03, random_state=seed)
    return (A @ A.T + sp.identity(n)).tocsr()


def _nonsymmetric(n=120, seed=1):
    A = sp.random(n, n, density=0.05, random_state=seed)
    return (A + 4.0 * sp.identity(n)).tocsr()


def _free_bar(n=40):
    """A free-free bar of springs: the rigid translation is a free mode (K @ 1 = 0)."""
    d = 2.0 * np.ones(n)
    d[[0, -1]] = 1.0
    return sp.diags([-np.ones(n - 1), d, -np.ones(n - 1)], [-1, 0, 1], format="csr")


def _rel_residual(K, x, b):
    return np.linalg.norm(K @ x - b) / np.linalg.norm(b)


@pytest.mark.parametrize("make", [_spd, _nonsymmetric], ids=["spd", "nonsymmetric"])
def test_solves_to_round_off(method, make):
    K = make()
    rng = np.random.default_rng(2)
    b = rng.normal(size=K.shape[0])
    B = rng.normal(size=(K.shape[0], 2))  # two right-hand sides (the bordered Newton)
    s = DirectSolver(method)
    x = s.solve(K, b)
    X = s.solve(K, B)
    assert _rel_residual(K, x, b) < 1e-10
    assert X.shape == B.shape and _rel_residual(K, X, B) < 1e-10
    assert np.allclose(x, np.linalg.solve(K.toarray(), b), rtol=1e-10, atol=1e-12)


def _rigid_lattice_tangent(nx=4, ny=8):
    """The free-DOF tangent of the macro specimen on nx x ny rigid disks (u_x, u_y, theta
    per disk: rotation diagonals ~k R^2 against ~k for the translations)."""
    from fem_contact.interfaces.bench_specimen import specimen_system

    return specimen_system(nx, ny, "rigid")[0]


@pytest.mark.parametrize("method", ["auto", "superlu"])
def test_mixed_units_factorise_on_the_diagonal(method):
    """Rotations and translations in one tangent: the equilibrated factorisation keeps
    every pivot on the diagonal, so its fill is that of the ordering alone (unscaled,
    threshold pivoting leaves the diagonal: 3194 against 2316 entries on 4 x 8 disks, 4x
    the fill and 6x the time on the 1250-disk specimen)."""
    import scipy.sparse.linalg as spla

    K = _rigid_lattice_tangent()
    d = np.abs(K.diagonal())
    assert d.max() / d.min() > 1e6  # the premise: unknowns on different scales
    b = np.random.default_rng(3).normal(size=K.shape[0])
    s = DirectSolver(method)
    x = s.solve(K, b)
    assert _rel_residual(K, x, b) < 1e-9
    if method == "auto":
        p = s.ordering
        Kp = K[p][:, p].tocsc()
        unpivoted = spla.splu(Kp, permc_spec="NATURAL", diag_pivot_thresh=0.0)
        unscaled = spla.splu(Kp, permc_spec="NATURAL", diag_pivot_thresh=0.01)
        assert s.fill == unpivoted.L.nnz + unpivoted.U.nnz
        assert unscaled.L.nnz + unscaled.U.nnz > 1.2 * s.fill


@pytest.mark.parametrize("method", ["auto", "superlu"])
def test_stored_zeros_make_no_fill(method):
    """The scene's tangents keep the pattern's zero entries (a bond frame's zero
    components): the factorisation is that of the matrix without them (with them, SuperLU
    counts them as structure: 2.7 s against 0.75 s per factorisation on 6 x 12 full P2
    disks)."""
    K = sp.csr_matrix(_rigid_lattice_tangent())
    rng = np.random.default_rng(4)
    n = K.shape[0]
    # stored zeros: every entry of a dense band around the diagonal not in K
    r, c = np.nonzero(np.abs(np.subtract.outer(np.arange(n), np.arange(n))) <= 12)
    Z = sp.csr_matrix((np.full(len(r), 1e-300), (r, c)), shape=K.shape)
    Kz = (K + Z).tocsr()
    Kz.data[np.isin(np.arange(Kz.nnz), np.flatnonzero(Kz.data == 1e-300))] = 0.0
    assert Kz.nnz > K.nnz and abs(Kz - K).max() == 0.0
    b = rng.normal(size=n)
    clean, zeros = DirectSolver(method), DirectSolver(method)
    x = clean.solve(K, b)
    xz = zeros.solve(Kz, b)
    assert zeros.fill == clean.fill
    np.testing.assert_allclose(xz, x, rtol=1e-12, atol=1e-12 * np.abs(x).max())


def test_free_rigid_mode_is_singular(method):
    K = _free_bar()
    b = np.random.default_rng(3).normal(size=K.shape[0])
    with pytest.raises(SingularTangentError):
        DirectSolver(method).solve(K, b)
    # also through a block of a larger, otherwise regular system (a floating body)
    Kb = sp.block_diag([_spd(), K], format="csr")
    with pytest.raises(SingularTangentError):
        DirectSolver(method).solve(Kb, np.ones(Kb.shape[0]))


@pytest.mark.parametrize("m", ["auto", "superlu", "pardiso"])
def test_free_rigid_mode_is_singular_under_balanced_forces(m):
    """A self-equilibrated load (b orthogonal to the rigid mode) has solutions; the solvers
    with pivots to look at still call the tangent singular (as SuperLU always did)."""
    if m in OPTIONAL:
        pytest.importorskip(OPTIONAL[m])
    K = _free_bar()
    b = np.random.default_rng(4).normal(size=K.shape[0])
    with pytest.raises(SingularTangentError):
        DirectSolver(m).solve(K, b - b.mean())


def test_reuse_for_an_identical_matrix(method):
    K = _nonsymmetric()
    b = np.random.default_rng(5).normal(size=K.shape[0])
    s = DirectSolver(method)
    x1 = s.solve(K, b)
    assert (s.n_factorisations, s.n_reuses) == (1, 0)
    x2 = s.solve(K.copy(), b)  # another object, the same arrays
    x3 = s.solve(K.tocsc(), b)  # another format of the same matrix
    assert (s.n_factorisations, s.n_reuses) == (1, 2)
    assert np.array_equal(x1, x2) and np.array_equal(x1, x3)
    b2 = np.random.default_rng(6).normal(size=K.shape[0])  # a new right-hand side only
    assert _rel_residual(K, s.solve(K, b2), b2) < 1e-10
    assert (s.n_factorisations, s.n_reuses) == (1, 3)


def test_no_reuse_after_a_one_ulp_change(method):
    K = _nonsymmetric()
    b = np.random.default_rng(7).normal(size=K.shape[0])
    s = DirectSolver(method)
    s.low_rank = False  # the reuse rule alone (updates: the tests below)
    s.solve(K, b)
    K2 = K.copy()
    K2.data[17] = np.nextafter(K2.data[17], np.inf)
    x2 = s.solve(K2, b)
    assert (s.n_factorisations, s.n_reuses) == (2, 0)
    fresh = DirectSolver(method).solve(K2, b)
    assert np.array_equal(x2, fresh)  # the factors of K2, not of K
    assert _rel_residual(K2, x2, b) < 1e-10


def test_changed_values_are_refactorised(method):
    """Back and forth between two matrices of one pattern, then a new pattern: every
    answer is that of its own matrix (pypardiso keeps one factorisation of its own)."""
    K1 = _nonsymmetric()
    K2 = K1.copy()
    K2.data *= np.random.default_rng(8).uniform(0.5, 2.0, K2.nnz)
    K3 = _nonsymmetric(seed=9)
    b = np.random.default_rng(10).normal(size=K1.shape[0])
    s = DirectSolver(method)
    s.low_rank = False  # every entry changed: no update would be taken anyway
    for K in (K1, K2, K1, K3, K2):
        assert _rel_residual(K, s.solve(K, b), b) < 1e-10
    assert (s.n_factorisations, s.n_reuses) == (5, 0)


def _changed(K, rows, seed=3):
    """K with its entries in the given rows and their columns scaled at random."""
    K2 = sp.lil_matrix(K, copy=True)
    rng = np.random.default_rng(seed)
    for i in rows:
        for j in K2.rows[i]:
            f = rng.uniform(0.5, 1.5)
            K2[i, j] = K2[i, j] * f
            K2[j, i] = K2[j, i] * f
    return K2.tocsr()


@pytest.mark.parametrize("m", ["auto", "superlu"])
@pytest.mark.parametrize("make", [_spd, _nonsymmetric], ids=["spd", "nonsymmetric"])
def test_a_low_rank_change_is_solved_by_an_update_to_round_off(m, make, monkeypatch):
    """A few rows and columns changed (a few contacts' states): the kept factors are
    updated, not made again, and the answer is that of a new factorisation to round-off,
    for one and two right-hand sides; the columns of K0^-1 are computed once each. (The
    columns' budget, tested below, is lifted: these factors are cheap.)"""
    import fem_contact.kernels.newton as nw

    monkeypatch.setattr(nw, "UPDATE_BUDGET", 1e9)
    K = make()
    rng = np.random.default_rng(4)
    B = rng.normal(size=(K.shape[0], 2))
    s = DirectSolver(m)
    s.solve(K, B[:, 0])
    for rows in ([3, 50], [3, 50, 77]):
        K2 = _changed(K, rows)
        X = s.solve(K2, B)
        fresh = DirectSolver(m).solve(K2, B)
        assert np.abs(X - fresh).max() <= 1e-12 * np.abs(fresh).max()
        assert _rel_residual(K2, X, B) < 1e-12
    assert (s.n_factorisations, s.n_updates, s.n_update_fallbacks) == (1, 2, 0)
    # the second change asked only for the columns of the unknowns not asked before
    r, c, _ = sp.find(K2 - K)
    assert s._cols.k == len(np.union1d(r, c))


@pytest.mark.parametrize("fmt", ["csr", "csc"])
def test_the_kept_matrices_are_not_the_callers(fmt, monkeypatch):
    """The kept factors' matrix and an update's matrix stay as they were solved when the
    caller changes its own matrix afterwards: a CSR matrix is converted (the solver's own
    copy, kept as it is), a CSC matrix of floats comes in shared (copied). Changed in
    place after each solve, the next update is still exact and needs no fallback."""
    import fem_contact.kernels.newton as nw

    monkeypatch.setattr(nw, "UPDATE_BUDGET", 1e9)
    K = _nonsymmetric()
    b = np.random.default_rng(5).normal(size=K.shape[0])
    s = DirectSolver("auto")
    A = K.asformat(fmt, copy=True)
    s.solve(A, b)
    A.data *= 3.0  # the caller reuses its matrix
    for rows in ([3, 50], [3, 50, 77]):
        K2 = _changed(K, rows)
        A2 = K2.asformat(fmt, copy=True)
        x = s.solve(A2, b)
        A2.data[:] = 0.0
        assert _rel_residual(K2, x, b) < 1e-12
    assert (s.n_factorisations, s.n_updates, s.n_update_fallbacks) == (1, 2, 0)


def test_csr_matrices_are_updated_by_rows_with_the_bits_of_csc(monkeypatch):
    """A canonical CSR tangent (the stepper's) is compared with the kept matrix and updated
    by rows, without a conversion to CSC: every answer is the CSC path's bit for bit (the
    changed entries are the same, ``update_entries`` orders them alike), through
    factorisations, updates, a change of pattern, a reuse, and a solver whose kept matrix
    is known only as CSC (after ``load_state_dict``), with the same counts."""
    import fem_contact.kernels.newton as nw

    monkeypatch.setattr(nw, "UPDATE_BUDGET", 1e9)
    K = _nonsymmetric()
    b = np.random.default_rng(7).normal(size=(K.shape[0], 2))
    grown = (K + sp.csr_matrix(([0.5], ([4], [90])), shape=K.shape)).tocsr()  # a new entry
    seq = [K, _changed(K, [3, 50]), _changed(K, [3, 50, 77]), grown, _changed(grown, [9]),
           K]
    by_rows, by_cols = DirectSolver("auto"), DirectSolver("auto")
    for A in seq:
        A = A.tocsr()
        A.sum_duplicates()
        assert A.has_canonical_format
        x_r = by_rows.solve(A.copy(), b)
        x_c = by_cols.solve(A.tocsc(), b)
        assert by_rows._K_rows is not None and by_cols._K_rows is None
        assert x_r.tobytes() == x_c.tobytes()
    counts = [(s.n_factorisations, s.n_updates, s.n_reuses, s.n_update_fallbacks)
              for s in (by_rows, by_cols)]
    assert counts[0] == counts[1] and counts[0][1] >= 3 and counts[0][2] >= 1
    # kept factors taken back from a state: known as CSC only; a CSR tangent is then
    # compared and updated by columns until the next factorisation
    again = DirectSolver("auto")
    again.keep_across_steps = by_rows.keep_across_steps = True
    st = by_rows.state_dict()
    again.ordering = by_rows.ordering
    again.load_state_dict(st)
    assert again._K_rows is None
    A = _changed(grown, [9, 30]).tocsr()
    assert again.solve(A, b).tobytes() == by_rows.solve(A, b).tobytes()


def test_an_update_whose_columns_cost_more_than_it_saves_factorises(monkeypatch):
    """The columns of K0^-1 an update needs may cost at most UPDATE_BUDGET factorisations
    (DirectSolver._factor_cost solves each) per matrix the updates answer: the micro
    compression's updates each needed 164 new columns (210 ms) against a 23 ms
    factorisation. Here a factorisation costs a few solves (a sparse 120 x 120 matrix),
    and an update of 68 unknowns is taken only with a budget that pays for their
    columns."""
    import fem_contact.kernels.newton as nw

    K = _nonsymmetric()
    b = np.ones(K.shape[0])
    s = DirectSolver("auto")
    s.solve(K, b)
    cost = s._factor_cost
    assert 1.0 <= cost < 20.0
    K2 = _changed(K, list(range(0, 120, 10)))
    r, c, _ = sp.find(K2 - K)
    need = len(np.union1d(r, c))
    assert need > cost
    x = s.solve(K2, b)
    assert (s.n_factorisations, s.n_updates) == (2, 0)
    assert np.array_equal(x, DirectSolver("auto").solve(K2, b))
    monkeypatch.setattr(nw, "UPDATE_BUDGET", need / cost)
    s = DirectSolver("auto")
    s.solve(K, b)
    s.solve(K2, b)
    assert (s.n_factorisations, s.n_updates) == (1, 1)


def test_columns_of_replaced_factors_are_not_used(monkeypatch):
    """A factorisation made in the middle of a step (an update refused) starts a new set
    of columns: those kept were columns of the previous factors' inverse (with them, the
    next update missed its residual check and factorised again)."""
    import fem_contact.kernels.newton as nw

    monkeypatch.setattr(nw, "UPDATE_BUDGET", 1e9)
    monkeypatch.setattr(nw, "UPDATE_MAX", 12)
    K = _nonsymmetric()
    rng = np.random.default_rng(5)
    B = rng.normal(size=(K.shape[0], 2))
    s = DirectSolver("auto")
    s.solve(K, B)
    s.solve(_changed(K, [3]), B)  # an update: columns of K^-1
    K3 = _changed(K, list(range(60, 100)))  # too many unknowns: factorised
    s.solve(K3, B)
    assert (s.n_factorisations, s.n_updates) == (2, 1)
    K4 = _changed(K3, [3, 50])
    X = s.solve(K4, B)
    assert (s.n_factorisations, s.n_updates, s.n_update_fallbacks) == (2, 2, 0)
    fresh = DirectSolver("auto").solve(K4, B)
    assert np.abs(X - fresh).max() <= 1e-12 * np.abs(fresh).max()


def test_an_update_is_refused_above_update_max(monkeypatch):
    import fem_contact.kernels.newton as nw

    K = _nonsymmetric()
    b = np.ones(K.shape[0])
    s = DirectSolver("auto")
    s.solve(K, b)
    monkeypatch.setattr(nw, "UPDATE_MAX", 3)
    x = s.solve(_changed(K, [3, 50]), b)  # more than 3 unknowns
    assert (s.n_factorisations, s.n_updates) == (2, 0)
    assert np.array_equal(x, DirectSolver("auto").solve(_changed(K, [3, 50]), b))


def test_an_update_that_misses_the_residual_check_factorises(monkeypatch):
    import fem_contact.kernels.newton as nw

    K = _nonsymmetric()
    b = np.ones(K.shape[0])
    s = DirectSolver("auto")
    s.solve(K, b)
    monkeypatch.setattr(nw, "UPDATE_RESIDUAL_MAX", 0.0)  # nothing passes
    K2 = _changed(K, [3])
    x = s.solve(K2, b)
    assert (s.n_factorisations, s.n_update_fallbacks) == (2, 1)
    assert np.array_equal(x, DirectSolver("auto").solve(K2, b))  # K2's own factors


def test_a_singular_change_is_caught_not_updated():
    """det K = det K0 det C: a change that makes K singular (an unknown losing all its
    stiffness, e.g. a disk whose last bond breaks) gives a singular capacitance matrix;
    the update is refused and the factorisation's own check names the singular tangent."""
    K = sp.lil_matrix(_spd())
    s = DirectSolver("auto")
    s.solve(K.tocsr(), np.ones(K.shape[0]))
    K[5, :] = 0.0
    K[:, 5] = 0.0
    with pytest.raises(SingularTangentError):
        s.solve(K.tocsr(), np.ones(K.shape[0]))
    assert s.n_updates == 0


def test_begin_step_updates_only_factors_made_after_it():
    """After begin_step a changed matrix is factorised (a step's solves depend on its own
    matrices: a run resumed at its start repeats them bit for bit); a matrix equal bit for
    bit to the kept one reuses it, and then may be updated."""
    K = _nonsymmetric()
    b = np.ones(K.shape[0])
    s = DirectSolver("auto")
    s.solve(K, b)
    s.begin_step()
    K2 = _changed(K, [3])
    x = s.solve(K2, b)
    assert (s.n_factorisations, s.n_updates) == (2, 0)
    assert np.array_equal(x, DirectSolver("auto").solve(K2, b))
    s.begin_step()
    s.solve(K2, b)  # the kept factors, matched bit for bit
    s.solve(_changed(K2, [50]), b)
    assert (s.n_factorisations, s.n_reuses, s.n_updates) == (2, 1, 1)


def test_ordering_reset_forgets_the_factorisation():
    K = _spd()
    b = np.ones(K.shape[0])
    s = DirectSolver("auto")
    s.solve(K, b)
    s.ordering = s.ordering  # as a resumed run restores it
    s.solve(K, b)
    assert (s.n_factorisations, s.n_reuses) == (2, 0)


def test_missing_optional_solver_says_what_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "pypardiso", None)  # import fails
    with pytest.raises(LinearSolverUnavailable, match=r"pip install fem_contact\[fast\]"):
        DirectSolver("pardiso")
    assert issubclass(LinearSolverUnavailable, ImportError)
    monkeypatch.setitem(sys.modules, "scikits.umfpack", None)
    with pytest.raises(ImportError, match="scikit-umfpack"):
        DirectSolver("umfpack")


def test_unknown_method():
    with pytest.raises(ValueError, match="unknown linear solver"):
        DirectSolver("mumps")


def test_bench_solvers_table(monkeypatch):
    from fem_contact.interfaces import bench

    K, b = bench.disk_assembly_system(9, block=3)
    assert K.shape == (27, 27) and np.allclose((K - K.T).toarray(), 0)
    assert np.linalg.eigvalsh(K.toarray()).min() > 0  # SPD
    rows = bench.bench_solvers([("tiny", K, b), ("tiny again", K, b)], repeat=2)
    by = {(r["system"], r["method"]): r for r in rows}
    assert by[("tiny", "auto")]["ratio"] == 1.0 and by[("tiny", "auto")]["residual"] < 1e-12
    missing = 0
    for m, mod in OPTIONAL.items():
        try:
            __import__(mod)
        except ImportError:  # one row for all systems
            missing += 1
            assert by[("(all)", m)]["note"].startswith("not installed")
            assert ("tiny", m) not in by
        else:
            assert by[("tiny", m)]["residual"] < 1e-12
    assert len(rows) == 2 * (len(LINEAR_SOLVERS) - missing) + missing
    assert "| tiny again |" in bench._table(rows)


def test_cli_has_bench_solvers():
    from fem_contact.interfaces.cli import _parser

    args = _parser().parse_args(["bench", "solvers", "--repeat", "1"])
    assert args.name == "solvers" and args.repeat == 1


def test_bench_updates_table():
    """`fem-contact bench updates` on 6 x 12 rigid disks: the updates are taken and agree
    with a new factorisation."""
    from fem_contact.interfaces.bench_specimen import bench_updates
    from fem_contact.interfaces.cli import _parser

    assert _parser().parse_args(["bench", "updates"]).name == "updates"
    text = bench_updates(6, 12, disks=(2,), repeat=1)
    row = text.splitlines()[-1].strip("|").split("|")
    assert int(row[0]) == 2 and int(row[1]) > 0  # disks moved, unknowns changed
    assert float(row[7]) > 0  # the update by rows (CSR matrices) timed
    assert float(row[8]) < 1e-10 and float(row[9]) < 1e-9  # difference, residual


_THREADS_SCRIPT = """
import hashlib, sys
import numpy as np, scipy.sparse as sp
from fem_contact.kernels.newton import DirectSolver
rng = np.random.default_rng(0)
n = 2000
A = sp.random(n, n, density=0.003, random_state=1)
K = (A @ A.T + 5.0 * sp.identity(n)).tocsr()
D = sp.lil_matrix((n, n))
rows = rng.choice(n, 190, replace=False)  # |S| = 190: BLAS would go multi-threaded
D[rows, rows] = 1.0
D[rows[:-1], rows[1:]] = 0.5
K2 = (K + D).tocsr()
s = DirectSolver("auto")
B = rng.standard_normal((n, 2))
s.solve(K, B)
x = s.solve(K2, B)
assert s.n_updates == 1, s.n_updates
print(hashlib.sha256(x.tobytes()).hexdigest())
"""


def test_an_update_does_not_depend_on_the_blas_thread_count():
    """The same update with OpenBLAS on 1 and on 2 threads gives the same bits. LAPACK's
    and SuperLU's BLAS calls split their work between threads above a size (here: the
    LU of the 190 x 190 capacitance matrix, Z's 190 columns solved at once, Z w), and the
    last bits depend on the split, which made a resumed run (a fresh process) differ from
    the uninterrupted one (tests/test_resume.py, the micro compression from step 14). The
    update's dense part is done by kernels/dense_jit.py, and Z by the compiled block solve
    (kernels/triangular_jit.py); with the BLAS calls this test fails."""
    import os
    import subprocess

    out = []
    for threads in ("1", "2"):
        env = dict(os.environ, OPENBLAS_NUM_THREADS=threads, OMP_NUM_THREADS=threads)
        p = subprocess.run([sys.executable, "-c", _THREADS_SCRIPT], env=env,
                           capture_output=True, text=True, timeout=120)
        assert p.returncode == 0, p.stderr
        out.append(p.stdout.strip())
    assert out[0] == out[1]


def test_update_products_are_scipys_bit_for_bit():
    """The low-rank update's products with D = (K - K0)[S, S] from its entries in CSR order
    (kernels/dense_jit.py coo_matmat, coo_matvec) give the bits of scipy's csr_matrix of
    those entries, whose products the updates used before (so that a run's path did not
    move); minus_rows_at on kept rows gives the bits of their gather summed row after
    row. Entries of mixed signs and magnitudes, rows with none, and -0.0 in x."""
    from fem_contact.kernels import dense_jit

    rng = np.random.default_rng(11)
    k, n = 37, 300
    m = 160
    flat = rng.choice(k * k - 3 * k, m, replace=False)  # the last 3 rows stay empty
    r, c = flat // k, flat % k
    v = rng.standard_normal(m) * 10.0 ** rng.integers(-8, 9, m)
    D = sp.csr_matrix((v, (r, c)), shape=(k, k))
    order = np.lexsort((c, r))
    ri, ci, dv = r[order], c[order], np.ascontiguousarray(v[order])
    M = rng.standard_normal((k, 5)) * 10.0 ** rng.integers(-6, 7, (k, 5))
    x = rng.standard_normal(k)
    x[::7] = -0.0
    P = dense_jit.coo_matmat(ri, ci, dv, M, k)
    assert P.tobytes() == (D @ M).tobytes()
    y = dense_jit.coo_matvec(ri, ci, dv, x, k)
    assert y.tobytes() == (D @ x).tobytes()
    assert not np.array_equal(P, 0.0 * P) and not np.array_equal(y, 0.0 * y)
    ZT = rng.standard_normal((50, n))
    rows = rng.permutation(50)[:k]
    w, yy = rng.standard_normal(k), rng.standard_normal(n)
    got = dense_jit.minus_rows_at(yy, ZT, rows, w)
    want = yy.copy()
    for j, r in enumerate(rows):  # the rows in order, as the updates always summed them
        want = want - w[j] * ZT[r]
    assert got.tobytes() == want.tobytes()


@settings(max_examples=60, deadline=None)
@given(n=st.integers(1, 9), data=st.data())
def test_update_kernels_are_the_numpy_formulation(n, data):
    """The low-rank update's compiled preparation and solve (kernels/dense_jit.py) give the
    bits of the numpy formulation they replaced, on arbitrary small matrices (no change,
    empty columns, -0.0, NaN): ``changed_entries`` is ``np.nonzero`` of ``K.data -
    K0.data`` with the entries' rows and columns; ``update_entries`` is ``np.union1d`` of
    them with the entries at their positions in CSR order (``np.lexsort``);
    ``capacitance`` is ``np.eye(k) + coo_matmat(...)`` of the kept rows' gather;
    ``update_solve`` is :func:`minus_rows_at` per column; ``residual_ratio`` (CSC) and
    ``residual_ratio_rows`` (CSR) are numpy's ``|K x - b| / |b|`` to round-off (inf for a
    NaN solution)."""
    from fem_contact.kernels import dense_jit

    flo = st.floats(-1e3, 1e3, allow_subnormal=False)
    mask = np.array(data.draw(st.lists(st.booleans(), min_size=n * n, max_size=n * n)))
    vals = np.array(data.draw(st.lists(flo, min_size=n * n, max_size=n * n)))
    K0 = sp.csc_matrix(np.where(mask.reshape(n, n), 1.0, 0.0))
    K0.data = vals[:K0.nnz].copy()
    K = K0.copy()
    change = np.array(data.draw(st.lists(st.sampled_from([0.0, -0.0, 1.0, -2.5, 1e-300,
                                                          np.nan]),
                                         min_size=K0.nnz, max_size=K0.nnz)), dtype=float)
    K.data = K.data + change
    r, c, dv = dense_jit.changed_entries(K.data, K0.data, K.indices, K.indptr)
    d = K.data - K0.data
    nz = np.nonzero(d)[0]
    cols = np.repeat(np.arange(n), np.diff(K.indptr))
    assert np.array_equal(r, K.indices[nz]) and np.array_equal(c, cols[nz])
    assert dv.tobytes() == d[nz].tobytes()
    S, ri, ci, dvo = dense_jit.update_entries(r, c, dv, n)
    S_want = np.union1d(r, c)
    ri_w, ci_w = np.searchsorted(S_want, r), np.searchsorted(S_want, c)
    order = np.lexsort((ci_w, ri_w))
    assert np.array_equal(S, S_want)
    assert np.array_equal(ri, ri_w[order]) and np.array_equal(ci, ci_w[order])
    assert dvo.tobytes() == dv[order].tobytes()
    k = len(S)
    if k == 0:
        return
    dvo = np.nan_to_num(dvo)  # a NaN's products only repeat it
    ZT = np.array(data.draw(st.lists(flo, min_size=(k + 2) * n, max_size=(k + 2) * n)))
    ZT = ZT.reshape(k + 2, n)
    rows = np.array(data.draw(st.permutations(range(k + 2))))[:k].astype(np.int64)
    C = dense_jit.capacitance(ri, ci, dvo, ZT, rows, S)
    C_want = np.eye(k) + dense_jit.coo_matmat(ri, ci, dvo, ZT[np.ix_(rows, S)].T.copy(), k)
    assert C.tobytes() == C_want.tobytes()
    lu, piv = dense_jit.lu_factor(C + 10.0 * np.eye(k))  # (regular)
    for nb in (1, 2, 3):
        y = np.array(data.draw(st.lists(flo, min_size=n * nb, max_size=n * nb)))
        y = y.reshape(n, nb)
        x = dense_jit.update_solve(y, S, ri, ci, dvo, lu, piv, ZT, rows)
        for j in range(nb):
            yj = np.ascontiguousarray(y[:, j])
            want = dense_jit.minus_rows_at(yj, ZT, rows, dense_jit.lu_solve(
                lu, piv, dense_jit.coo_matvec(ri, ci, dvo, yj[S], k)))
            assert x[:, j].tobytes() == want.tobytes()
        A = sp.csc_matrix(K0.toarray() + np.eye(n))
        ratio = dense_jit.residual_ratio(A.indptr, A.indices, A.data, x, y)
        rn = np.linalg.norm(A @ x - y, axis=0)
        bn = np.linalg.norm(y, axis=0)
        Ar = A.tocsr()
        ratio_r = dense_jit.residual_ratio_rows(Ar.indptr, Ar.indices, Ar.data, x, y)
        if np.all(np.isfinite(x)) and np.all(bn > 0):
            assert ratio == pytest.approx(np.max(rn / bn), rel=1e-12, abs=1e-300)
            assert ratio_r == pytest.approx(np.max(rn / bn), rel=1e-12, abs=1e-300)
        x[0, 0] = np.nan
        assert dense_jit.residual_ratio(A.indptr, A.indices, A.data, x, y) == np.inf
        assert dense_jit.residual_ratio_rows(Ar.indptr, Ar.indices, Ar.data, x, y) == np.inf


@pytest.mark.parametrize("ordered", [True, False], ids=["nested dissection", "colamd"])
@pytest.mark.parametrize("make", [_spd, _nonsymmetric], ids=["spd", "nonsymmetric"])
def test_block_solves_with_superlus_factors(make, ordered):
    """The compiled block solve (kernels/triangular_jit.py) answers with SuperLU's factors
    what SuperLU's own solve does, to round-off, through the ordering, the equilibration
    and SuperLU's two permutations, for blocks of right-hand sides and for unit columns
    (the low-rank updates' columns of K0^-1); each column's answer does not depend on the
    block it is solved in (bit for bit: the columns never mix), so neither do the updates."""
    from fem_contact.kernels.newton import _nested_dissection

    K = make(n=150, seed=3)
    # mixed units (the equilibration matters) and an unsymmetric permutation of pivots
    d = np.where(np.arange(K.shape[0]) % 3 == 2, 1e-3, 1.0)
    K = sp.diags(d) @ K @ sp.diags(d)
    s = DirectSolver("auto" if ordered else "superlu")
    if ordered:
        s._perm = _nested_dissection(sp.csc_matrix(K))
    solve = s._factorise(sp.csc_matrix(K))
    rng = np.random.default_rng(5)
    B = rng.standard_normal((K.shape[0], 7))
    X = solve.block(B)
    assert X.shape == B.shape
    assert np.abs(X - solve(B)).max() <= 1e-12 * np.abs(X).max()
    assert _rel_residual(K, X, B) < 1e-12
    for j in (0, 4):
        assert np.array_equal(solve.block(B[:, j:j + 1])[:, 0], X[:, j])
        assert np.array_equal(solve.block(np.ascontiguousarray(B[:, j])), X[:, j])
    E = np.zeros((K.shape[0], 3))
    E[[5, 60, 149], [0, 1, 2]] = 1.0
    Z = solve.block(E)
    assert np.abs(Z - solve(E)).max() <= 1e-12 * np.abs(Z).max()
    assert np.array_equal(solve.block(E[:, 1:2]), Z[:, 1:2])


def test_the_updates_columns_come_from_the_block_solve(monkeypatch):
    """An update's new columns of K0^-1 are solved as one block by the compiled solve (not
    SuperLU's column by column): the kept rows of Z^T equal the block solve's columns bit
    for bit."""
    import fem_contact.kernels.newton as nw

    monkeypatch.setattr(nw, "UPDATE_BUDGET", 1e9)
    K = _nonsymmetric()
    s = DirectSolver("auto")
    b = np.ones(K.shape[0])
    s.solve(K, b)
    calls = []
    block = s._factor.block
    s._factor.block = lambda E: calls.append(E.shape[1]) or block(E)
    K2 = _changed(K, [3, 50])
    s.solve(K2, b)
    assert s.n_updates == 1 and calls == [s._cols.k]
    E = np.zeros((K.shape[0], s._cols.k))
    S = np.flatnonzero(s._cols.where >= 0)
    E[S, s._cols.where[S]] = 1.0
    assert np.array_equal(s._cols.ZT[:s._cols.k], block(E).T)


def test_bench_triangular_table():
    """`fem-contact bench triangular` on 6 x 12 rigid disks: both solves give the same
    answers to round-off on every block."""
    from fem_contact.interfaces.bench_specimen import bench_triangular
    from fem_contact.interfaces.cli import _parser

    assert _parser().parse_args(["bench", "triangular"]).name == "triangular"
    text = bench_triangular(6, 12, columns=(1, 5), repeat=1)
    rows = [r.strip("|").split("|") for r in text.splitlines()[-3:]]
    assert [r[0].strip() for r in rows] == ["1 random", "5 random", "16 unit"]
    for r in rows:
        assert float(r[6]) < 1e-12 and float(r[7]) < 1e-10  # difference, residual
