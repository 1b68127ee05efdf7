"""Scene.TangentPattern: the tangent assembled through the reused sparsity pattern equals
the direct assembly (COO -> CSR, T^T K_c T) to round-off; it is built for new contact pairs
and reused while they stay."""

from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given, settings
from hypothesis import strategies as st

from fem_contact.interfaces.bench_specimen import specimen_overrides
from fem_contact.interfaces.config import load_case
from fem_contact.orchestration.build import build

MACRO = Path(__file__).resolve().parents[1] / "cases" / "tuff_macro_compression.toml"


def _direct(sc, U):
    Uc = sc.contact_U(U)
    rows, cols, vals = [], [], []
    for iface in sc.interfaces:
        ev = iface.evaluate(Uc)
        rows.append(ev.K_rows)
        cols.append(ev.K_cols)
        vals.append(ev.K_vals)
    nc = len(Uc)
    Kc = sp.coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                       shape=(nc, nc)).tocsr()
    if sc.T is not None:
        Kc = sc.TT @ Kc @ sc.T
    K = sc.K_bodies + Kc
    if sc.stabilisation is not None:
        k, idx, _ = sc.stabilisation
        K = K + sp.csr_matrix((k, (idx, idx)), shape=K.shape)
    return K


@pytest.mark.parametrize("model", ["rigid", "condensed"])
def test_pattern_tangent_equals_direct_assembly(model):
    case = load_case(MACRO, specimen_overrides(3, 6) + [f'bodies.specimen.model="{model}"'])
    sc = build(case).scene
    rng = np.random.default_rng(1)
    for _ in range(3):  # generic points: bonds yield and soften at a few 1e-10 m
        U = 3e-10 * rng.standard_normal(sc.n_dofs)
        _, K, _ = sc.residual(U)
        Kd = _direct(sc, U)
        scale = abs(Kd).max()
        assert scale > 0
        assert abs(K - Kd).max() <= 1e-13 * scale
    assert sc.pattern_builds == 1  # bonded pairs: one pattern for every iteration


def test_pattern_is_built_again_when_the_pairs_change():
    # a contact mesh with window nodes outside the bonds (at the case's 6.67e-5 every window
    # node is bonded, and no pair changes)
    case = load_case(MACRO, specimen_overrides(2, 3) + ['bodies.specimen.model="rigid"',
                                                         "bodies.specimen.h_contact=4.0e-5"])
    sc = build(case).scene
    U = np.zeros(sc.n_dofs)
    builds = []
    for step in range(4):
        if step == 2:  # the unbonded slave nodes leave the contact pairs
            sc.interfaces[0].search_distance = 0.0
        _, K, _ = sc.residual(U)
        builds.append(sc.pattern_builds)
        assert abs(K - _direct(sc, U)).max() <= 1e-13 * abs(K).max()
    # built, reused, built again for the new pairs, reused
    assert builds == [1, 1, 2, 2]


def test_free_and_fixed_blocks_are_gathered_on_the_pattern():
    """The stepper's K_ff and K_fd (stepping._Blocks): found once per pattern, gathered for
    each tangent; exactly the sliced blocks, for tangents of one pattern and of another."""
    from fem_contact.orchestration.stepping import _Blocks

    case = load_case(MACRO, specimen_overrides(3, 6) + ['bodies.specimen.model="condensed"'])
    sc = build(case).scene
    rng = np.random.default_rng(2)
    fixed = np.sort(rng.choice(sc.n_dofs, 40, replace=False))
    free = np.setdiff1d(np.arange(sc.n_dofs), fixed)
    blocks = _Blocks(free, fixed)
    mats = [sc.residual(3e-10 * rng.standard_normal(sc.n_dofs))[1] for _ in range(2)]
    mats.append(sp.random(sc.n_dofs, sc.n_dofs, density=1e-3, format="csr", random_state=3))
    maps = []
    for K in mats:
        Kff, Kfd = blocks.split(K)
        maps.append(blocks._maps)
        for got, want in ((Kff, K[free][:, free]), (Kfd, K[free][:, fixed])):
            assert got.shape == want.shape and got.nnz == want.nnz
            assert abs(got - want).max() == 0.0
    assert maps[0] is maps[1] and maps[2] is not maps[1]  # one pattern, then another


@pytest.mark.parametrize("model", ["rigid", "condensed"])
def test_tangent_in_parts_is_the_tangent(model):
    """``residual(parts=True)``: the bodies' stiffness (the scene's own object) and the
    contacts' part on the entries contact reaches; their sum is the tangent bit for bit, and
    the stepper's blocks of the parts (a SplitMatrix and K_fd) are the tangent's blocks.
    With stabilising springs the tangent stays whole (they are not the bodies')."""
    from fem_contact.kernels.newton import SplitMatrix
    from fem_contact.orchestration.stepping import _Blocks

    case = load_case(MACRO, specimen_overrides(3, 6) + [f'bodies.specimen.model="{model}"'])
    sc = build(case).scene
    rng = np.random.default_rng(4)
    fixed = np.sort(rng.choice(sc.n_dofs, 12, replace=False))
    free = np.setdiff1d(np.arange(sc.n_dofs), fixed)
    whole, parts = _Blocks(free, fixed), _Blocks(free, fixed)
    for _ in range(2):
        U = 3e-10 * rng.standard_normal(sc.n_dofs)
        R, K, _ = sc.residual(U)
        Rp, P, _ = sc.residual(U, parts=True)
        assert isinstance(P, SplitMatrix) and P.bodies is sc.K_bodies
        np.testing.assert_array_equal(R, Rp)
        assert P.rest.nnz < K.nnz or model == "rigid"
        assert (P.tocsr() != K).nnz == 0
        Kff, Kfd = whole.split(K)
        Sff, Sfd = parts.split(P)
        assert isinstance(Sff, SplitMatrix)
        assert (Sff.tocsr() != Kff).nnz == 0 and (Sfd != Kfd).nnz == 0
        x = rng.standard_normal(len(free))
        np.testing.assert_allclose(Sff @ x, Kff @ x, rtol=0, atol=1e-12 * abs(Kff @ x).max())
    sc.stabilisation = (np.ones(3), np.arange(3), np.zeros(sc.n_dofs))
    sc._K_base = None
    assert sp.issparse(sc.residual(U, parts=True)[1])


@pytest.mark.parametrize("model", ["rigid", "condensed"])
def test_blocks_of_the_tangent_in_parts_are_the_gathered_blocks(model):
    """TangentPattern.contact_blocks (what the stepper's split of a tangent in parts takes,
    SplitMatrix.rest_blocks): bit for bit the blocks gathered from the whole contact part,
    for an elastic state (every bond on its linear tangent), a few and many bonds off it,
    with one split of the unknowns and then another; its scratch is left clean."""
    from fem_contact.orchestration.stepping import _Blocks

    case = load_case(MACRO, specimen_overrides(6, 12) + [f'bodies.specimen.model="{model}"'])
    sc = build(case).scene
    sc.begin_step(np.zeros(sc.n_dofs))
    rng = np.random.default_rng(7)

    def bits(A, B):  # (K_fd comes by columns: compared by rows, its values as they are)
        A, B = A.tocsr(), B.tocsr()
        return (A.shape == B.shape and np.array_equal(A.indptr, B.indptr)
                and np.array_equal(A.indices, B.indices)
                and np.array_equal(A.data.view(np.uint64), B.data.view(np.uint64)))

    seen_formed = set()
    for n_fixed in (4, 30):
        fixed = np.sort(rng.choice(sc.n_dofs, n_fixed, replace=False))
        free = np.setdiff1d(np.arange(sc.n_dofs), fixed)
        for amp in (0.0, 5e-11, 3e-10):
            U = amp * rng.standard_normal(sc.n_dofs)
            _, P, _ = sc.residual(U, parts=True)
            got = P.rest_blocks(free, fixed)
            pat = sc._pattern
            evs = [i.last for i in sc.interfaces if i.last is not None and len(i.last.K_rows)]
            pairs = [ev.K_pairs for ev in evs]
            if any(p is not None for p in pairs):
                _, corr = pat._formed([ev.K_vals for ev in evs], pairs)
                seen_formed.add("few" if corr is not None and len(corr) else "many"
                                if corr is None else "none")
            want = _Blocks(free, fixed).split(P.rest)  # gathered from the whole rest
            assert all(bits(g, w) for g, w in zip(got, want, strict=True))
            assert not pat._part["acc"].any() and not pat._part["seen"].any()
            # K_fd's product (the stepper's q): the CSR product's bits
            x = rng.standard_normal(n_fixed)
            assert np.array_equal((got[1] @ x).view(np.uint64), (want[1] @ x).view(np.uint64))
            # every pair's values given (an evaluation without the linear bonds apart)
            vals = [i.evaluate(sc.contact_U(U)).K_vals for i in sc.interfaces
                    if i.last is not None and len(i.last.K_rows)]
            got = pat.contact_blocks(vals, None, None, free, fixed)
            want = _Blocks(free, fixed).split(pat.contact_matrix(vals))
            assert all(bits(g, w) for g, w in zip(got, want, strict=True))
    assert {"few", "many"} <= seen_formed  # both branches of the formed pairs were taken


@pytest.mark.parametrize("model", ["rigid", "condensed", "full"])
def test_bodies_stiffness_applied_per_template(model):
    """The residual's ``K_bodies U``: condensed disk groups apply their template's dense
    condensed stiffness copy by copy (one matrix product per template), the other bodies
    the sparse product; the same forces to round-off."""
    case = load_case(MACRO, specimen_overrides(3, 6) + [f'bodies.specimen.model="{model}"'])
    sc = build(case).scene
    U = np.random.default_rng(5).standard_normal(sc.n_dofs)
    want = sc.K_bodies @ U
    got = sc._bodies_apply(U)
    fast, K_rest = sc._apply
    assert len(fast) == (model == "condensed")
    assert (K_rest is None) == (model == "condensed")
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-14 * np.abs(want).max(initial=1.0))


@pytest.mark.parametrize("model", ["rigid", "condensed"])
def test_linear_bonds_are_not_formed_again(model):
    """Bonds whose law answers its linear tangent (D = diag(E_n, G): intact and elastic)
    keep their constant tangent values (formed once per set of bonds, with
    element_vectors' formula); an evaluation forms only the others' (yielding, broken,
    unbonded pairs). The tangent is the direct assembly's of every pair, at a point where
    some bonds yield and at rest, where none does."""
    case = load_case(MACRO, specimen_overrides(3, 6) + [f'bodies.specimen.model="{model}"'])
    sc = build(case).scene
    iface = sc.interfaces[0]
    rng = np.random.default_rng(6)
    for U in (np.zeros(sc.n_dofs), 3e-10 * rng.standard_normal(sc.n_dofs)):
        _, K, _ = sc.residual(U)
        ev = iface.last
        m, nt = len(ev.pair_slave), len(iface._tied_pairs().idx)
        assert ev.K_lin is iface._tied_pairs().lin and len(ev.K_lin) == 36 * nt
        assert len(ev.K_vals) == 36 * len(ev.K_pairs)
        assert set(range(nt, m)) <= set(ev.K_pairs.tolist())  # unbonded pairs: always
        formed = len(ev.K_pairs) - (m - nt)
        if not U.any():
            assert formed == 0
        else:
            assert 0 < formed < nt  # some bonds yield, most do not
        Kd = _direct(sc, U)
        assert abs(K - Kd).max() <= 1e-13 * abs(Kd).max()
    for_all = iface.evaluate(sc.contact_U(U))
    assert for_all.K_pairs is None and len(for_all.K_vals) == 36 * m  # the default: all


def test_a_repeated_evaluation_answers_as_a_new_one():
    """Scene.residual(..., reuse=True) at the U just evaluated: the same R, tangent and
    info as evaluating again (changes 0), counted as repeated; another U, another tangent
    form, or a step boundary in between (begin_step, commit) evaluate again."""
    case = load_case(MACRO, specimen_overrides(3, 6) + ['bodies.specimen.model="rigid"'])
    sc = build(case).scene
    rng = np.random.default_rng(7)
    U = 3e-8 * rng.standard_normal(sc.n_dofs)  # bonds yielding and slipping
    R0, K0, i0 = sc.residual(U, tangent=True)
    assert i0["plastic"] > 0
    n = dict(sc.counts)
    R1, K1, i1 = sc.residual(U, tangent=False, reuse=True)
    R2, K2, i2 = sc.residual(U, tangent=True, reuse=True)
    assert sc.counts["residuals"] == n["residuals"] and sc.counts["repeated"] == n["repeated"] + 2
    assert K1 is None and K2 is K0
    R3, K3, i3 = sc.residual(U, tangent=True)  # a new evaluation
    assert np.array_equal(R1, R3) and np.array_equal(R2, R3)
    assert abs(K2 - K3).max() == 0.0
    assert i1 == i2 == i3 and i3["changes"] == 0
    R1[:] = 0.0  # an answer is the caller's: changing it changes no later one
    assert np.array_equal(sc.residual(U, tangent=False, reuse=True)[0], R3)
    counted = sc.counts["residuals"]
    sc.residual(U, tangent=True, parts=True, reuse=True)  # another form of the tangent
    sc.residual(U + 1e-12, tangent=False, reuse=True)  # another U
    assert sc.counts["residuals"] == counted + 2
    sc.residual(U, tangent=False)
    sc.commit()  # the history the last evaluation read has changed
    sc.residual(U, tangent=False, reuse=True)
    sc.begin_step(U)
    sc.residual(U, tangent=False, reuse=True)
    assert sc.counts["residuals"] == counted + 5


@pytest.mark.parametrize("model", ["rigid", "condensed"])
def test_few_formed_pairs_are_scattered_onto_the_linear_tangent(model):
    """Few bonds off their linear tangent (fewer than LIN_COLUMNS_MAX of the values): their
    differences from the linear values are scattered column by column onto the constant
    part plus the linear values' entries (dense_jit.add_columns, no product with ``M``);
    many: ``M`` on all values. Both are the direct assembly to round-off, and so is the
    same tangent after the linear values' entries were kept for another one."""
    from fem_contact.model import scene as scene_mod

    class Counting:  # M, counting its products
        def __init__(self, A):
            self.A, self.products = A, 0

        def __matmul__(self, x):
            self.products += 1
            return self.A @ x

        @property
        def shape(self):
            return self.A.shape

    case = load_case(MACRO, specimen_overrides(6, 12) + [f'bodies.specimen.model="{model}"'])
    sc = build(case).scene
    iface = sc.interfaces[0]
    nt = len(iface._tied_pairs().idx)
    rng = np.random.default_rng(2)
    seen = set()
    for k, amp in enumerate((3e-11, 3e-10, 3e-11)):
        U = amp * rng.standard_normal(sc.n_dofs)
        if k == 1:  # the pattern and the linear values' product made: count from here
            M = sc._pattern.M = Counting(sc._pattern.M)
        _, K, _ = sc.residual(U)
        ev = iface.last
        frac = len(ev.K_pairs) / (nt + sum(len(i.last.pair_slave) for i in sc.interfaces[1:]))
        few = frac <= scene_mod.LIN_COLUMNS_MAX
        seen.add(few)
        if k:
            assert M.products == (0 if few else 1)  # M on all values only when many
            M.products = 0
        Kd = _direct(sc, U)
        assert abs(K - Kd).max() <= 1e-13 * abs(Kd).max()
    assert seen == {True, False}  # both ways were taken


@pytest.mark.parametrize("model", ["rigid", "condensed"])
def test_a_tangent_made_after_the_residual_is_the_evaluations_tangent(model):
    """Scene.tangent after a residual-only evaluation at the same U forms the tangent from
    that evaluation (no second law evaluation: ``counts["residuals"]`` unchanged): the same
    bits as residual(U, tangent=True), in parts too; at another U than the last evaluation
    it evaluates again."""
    from fem_contact.kernels.newton import SplitMatrix

    case = load_case(MACRO, specimen_overrides(6, 12) + [f'bodies.specimen.model="{model}"'])
    sc = build(case).scene
    sc.begin_step(np.zeros(sc.n_dofs))  # the open unbonded nodes are not searched (a run's)
    rng = np.random.default_rng(4)

    def same(A, B):
        if isinstance(A, SplitMatrix):
            return same(A.bodies, B.bodies) and same(A.rest, B.rest)
        A, B = A.tocsr(), B.tocsr()
        return (np.array_equal(A.indptr, B.indptr) and np.array_equal(A.indices, B.indices)
                and np.array_equal(A.data.view(np.uint64), B.data.view(np.uint64)))

    for parts in (False, True):
        for amp in (0.0, 3e-11, 3e-10):  # elastic, a few and many bonds off their linear D
            U = amp * rng.standard_normal(sc.n_dofs)
            _, K_full, _ = sc.residual(U, tangent=True, parts=parts)
            K_full = K_full.copy() if not isinstance(K_full, SplitMatrix) else SplitMatrix(
                K_full.bodies, K_full.rest.copy())
            R, _, _ = sc.residual(U, tangent=False, parts=parts)
            n = sc.counts["residuals"]
            K_after = sc.tangent(U, parts=parts)
            assert sc.counts["residuals"] == n  # made from the evaluation
            assert same(K_after, K_full)
    U2 = 1e-10 * rng.standard_normal(sc.n_dofs)
    sc.residual(U2, tangent=False)
    n = sc.counts["residuals"]
    sc.tangent(U2 + 1e-12)  # not the last evaluation's U: evaluated again
    assert sc.counts["residuals"] == n + 1


@pytest.mark.parametrize("model", ["rigid", "condensed"])
def test_few_formed_pairs_of_the_tangent_in_parts_are_their_columns_product(model):
    """The contact part of the tangent in parts with few bonds off their linear tangent:
    ``M lin`` plus ``M``'s formed columns times their differences, scattered column by
    column (dense_jit.add_columns) into a vector then added: the same bits as scipy's
    product with those columns' matrix, ``M_lin + M[:, col] @ corr``."""
    case = load_case(MACRO, specimen_overrides(6, 12) + [f'bodies.specimen.model="{model}"'])
    sc = build(case).scene
    U = 5e-11 * np.random.default_rng(2).standard_normal(sc.n_dofs)  # a few bonds yield
    _, K, _ = sc.residual(U, parts=True)
    rest = K.rest if hasattr(K, "rest") else None  # (the contact part: made when asked for)
    evs = [i.last for i in sc.interfaces if i.last is not None and len(i.last.K_rows)]
    vals = [ev.K_vals for ev in evs]
    pairs = [ev.K_pairs for ev in evs]
    lins = [ev.K_lin for ev in evs]
    pat = sc._pattern
    col, corr = pat._formed(vals, pairs)
    assert corr is not None and 0 < len(col)  # few: scattered
    ref = pat._lin[3] + pat._M_csc[:, col] @ corr
    got = pat._contact_values(vals, pairs, lins)
    assert np.array_equal(got, ref)
    if rest is not None:
        assert np.array_equal(rest.data, ref)


def _numpy_pattern(n, T, rows, cols, base):
    """TangentPattern's arrays by numpy alone (one np.unique of all the keys, sparse
    products expanded by index arithmetic, M by scipy's COO -> CSR): the reference for the
    compiled build (dense_jit.product_entries, unique_entries, rows_order)."""
    r, c = np.concatenate(rows), np.concatenate(cols)
    nv = len(r)
    if T is None:
        a, b, coef, src = r, c, np.ones(nv), np.arange(nv)
    else:
        Tc = sp.csr_matrix(T)
        Tc.sum_duplicates()
        nnz = np.diff(Tc.indptr)
        na, nb_ = nnz[r], nnz[c]
        cnt = na * nb_
        src = np.repeat(np.arange(nv), cnt)
        p = np.arange(int(cnt.sum())) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        ia = Tc.indptr[r[src]] + p // nb_[src]
        ib = Tc.indptr[c[src]] + p % nb_[src]
        a, b, coef = Tc.indices[ia], Tc.indices[ib], Tc.data[ia] * Tc.data[ib]
    keys = np.asarray(a, dtype=np.int64) * n + b
    nb = 0
    if base is not None:
        Bc = sp.csr_matrix(base)
        Bc.sum_duplicates()
        nb = Bc.nnz
        brow = np.repeat(np.arange(n, dtype=np.int64), np.diff(Bc.indptr))
        keys = np.concatenate([brow * n + Bc.indices, keys])
    ukeys, pos = np.unique(keys, return_inverse=True)
    pos = pos.ravel()
    hit, prow = np.unique(pos[nb:], return_inverse=True)
    M = sp.csr_matrix((coef, (prow.ravel(), src)), shape=(len(hit), nv))
    base_data = (np.bincount(pos[:nb], weights=Bc.data, minlength=len(ukeys)) if nb
                 else np.zeros(len(ukeys)))
    return {"indices": ukeys % n, "indptr": np.concatenate(
                [[0], np.cumsum(np.bincount(ukeys // n, minlength=n))]),
            "hit": hit, "base_data": base_data, "c_indices": (ukeys % n)[hit],
            "c_indptr": np.concatenate(
                [[0], np.cumsum(np.bincount(ukeys[hit] // n, minlength=n))]),
            "M.indptr": M.indptr, "M.indices": M.indices, "M.data": M.data}


@pytest.mark.parametrize("model", ["rigid", "condensed"])
def test_the_compiled_pattern_build_is_numpys(model):
    """The pattern's index arrays, the constant part's values on it and M are the numpy
    formulation's, entry for entry (so that a tangent's bits do not depend on how its
    pattern was built), with the rigid disks' T and with the condensed disks' identity;
    also for a pattern without a constant part and a random T with empty rows."""
    from fem_contact.model.scene import TangentPattern

    case = load_case(MACRO, specimen_overrides(6, 12) + [f'bodies.specimen.model="{model}"'])
    sc = build(case).scene
    sc.residual(1e-10 * np.random.default_rng(3).standard_normal(sc.n_dofs))
    pat = sc._pattern
    rng = np.random.default_rng(4)
    Tr = sp.random(pat.n * 2, pat.n, density=3.0 / pat.n, random_state=5, format="csr")
    nr = Tr.shape[0]
    cases = [(pat.n, sc.T, pat.rows, pat.cols, pat.base),
             (pat.n, sc.T, pat.rows, pat.cols, None),
             (pat.n, Tr, [rng.integers(0, nr, 500), rng.integers(0, nr, 70)],
              [rng.integers(0, nr, 500), rng.integers(0, nr, 70)], None)]
    for n, T, rows, cols, base in cases:
        got = TangentPattern(n, T, rows, cols, base)
        ref = _numpy_pattern(n, T, rows, cols, base)
        assert len(ref["hit"]) > 0
        for key, want in ref.items():
            obj, _, attr = key.rpartition(".")
            have = getattr(got.M if obj else got, attr)
            assert np.array_equal(have, want), key


@settings(max_examples=60, deadline=None)
@given(n=st.integers(1, 12), data=st.data())
def test_pattern_kernels_are_numpys_on_any_entries(n, data):
    """The compiled pattern kernels on arbitrary small inputs (repeated entries, empty rows,
    no entries at all): ``unique_entries`` is ``np.unique`` of the row-major keys with its
    inverse, ``rows_order`` numpy's stable argsort with the rows' pointer, and
    ``product_entries`` the products of T's rows pair after pair."""
    from fem_contact.kernels import dense_jit

    ints = st.lists(st.integers(0, n - 1), max_size=40)
    a = np.array(data.draw(ints), dtype=np.int64)
    b = np.array(data.draw(st.lists(st.integers(0, n - 1), min_size=len(a),
                                    max_size=len(a))), dtype=np.int64)
    indptr, indices, pos = dense_jit.unique_entries(a, b, n)
    keys, inv = np.unique(a * n + b, return_inverse=True)
    assert np.array_equal(indices, keys % n) and np.array_equal(pos, inv.ravel())
    assert np.array_equal(indptr, np.concatenate([[0], np.cumsum(
        np.bincount(keys // n, minlength=n))]))
    order, start = dense_jit.rows_order(a, n)
    assert np.array_equal(order, np.argsort(a, kind="stable"))
    assert np.array_equal(start, np.concatenate([[0], np.cumsum(np.bincount(a, minlength=n))]))
    # T: n rows of 0-3 distinct columns among m, its values drawn too
    m = data.draw(st.integers(1, 6))
    rows = [sorted(set(data.draw(st.lists(st.integers(0, m - 1), max_size=3))))
            for _ in range(n)]
    Tp = np.concatenate([[0], np.cumsum([len(r) for r in rows])]).astype(np.int64)
    Ti = np.array([j for r in rows for j in r], dtype=np.int64)
    Tx = np.array(data.draw(st.lists(st.floats(-2, 2), min_size=len(Ti), max_size=len(Ti))))
    ea, eb, coef, src = dense_jit.product_entries(a, b, Tp, Ti, Tx)
    want = [(Ti[p], Ti[q], Tx[p] * Tx[q], k) for k in range(len(a))
            for p in range(Tp[a[k]], Tp[a[k] + 1]) for q in range(Tp[b[k]], Tp[b[k] + 1])]
    got = list(zip(ea.tolist(), eb.tolist(), coef.tolist(), src.tolist(), strict=True))
    assert got == [(int(x), int(y), float(v), k) for x, y, v, k in want]
