"""Random polydisperse packings (``model.packing.random_packing``) and assemblies of several
size classes (``model.assembly.DiskGroup`` with one template per class).

1. The generator: seeded (same seed, same packing; another seed, another), no overlaps,
   the touching pairs (``Packing.contacts``) one connected network, every disk touching
   two disks or sides, the rectangle respected (bottom row on the floor, disks on both
   side walls, the top rough but within 2 r_min of the top), the class fractions kept.
2. Several classes in one group: condensed = full to round-off for linear (tied) grains
   on a small polydisperse assembly (platen forces, every contact point's force, the whole
   displacement field), as tests/test_assembly.py does for equal disks; the rigid node map
   moves a rotated disk's nodes by theta e_z x (X - X_c) and nothing else whatever its
   class; the table, K and bonds per class (bond area 2 radius_factor min(R_i, R_j) t).
3. Bad input names its key.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from test_assembly import (  # the tied lattice's run, VTK reader and mesh cache (autouse)
    assert_same_fields,
    assert_same_platen_forces,
    mesh_cache,  # noqa: F401
    run_specimen,
)

from fem_contact.errors import CaseError
from fem_contact.interfaces.config import load_case
from fem_contact.model.packing import class_sequence, random_packing
from fem_contact.orchestration.build import build

DATA = Path(__file__).resolve().parent / "data" / "assembly"
LATTICE = DATA / "tied_lattice.toml"  # glued platens, tied law; turned into a random one

RADII = (3.0e-4, 4.0e-4, 5.0e-4)


# ------------------------------------------------------------------ 1: the generator
def _touch_graph(p, tol):
    pairs = p.contacts(tol)
    A = sp.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(p.n, p.n))
    return pairs, connected_components(A, directed=False)[0]


@pytest.fixture(scope="module")
def specimen():
    """About 300 disks of three classes in 10 mm x 20 mm, off the origin."""
    return random_packing(10e-3, 20e-3, RADII, seed=1, origin=(1e-3, -2e-3))


def test_seeded_and_deterministic(specimen):
    again = random_packing(10e-3, 20e-3, RADII, seed=1, origin=(1e-3, -2e-3))
    assert np.array_equal(again.centres, specimen.centres)
    assert np.array_equal(again.radii, specimen.radii)
    assert np.array_equal(again.classes, specimen.classes)
    other = random_packing(10e-3, 20e-3, RADII, seed=2, origin=(1e-3, -2e-3))
    assert other.n != specimen.n or not np.array_equal(other.centres, specimen.centres)
    assert not np.array_equal(other.classes[:50], specimen.classes[:50])


def test_touching_without_overlap_and_connected(specimen):
    p = specimen
    assert 250 < p.n < 400
    r_min = min(RADII)
    near = p.contacts(0.5 * r_min)
    assert p.gaps(near).min() >= -1e-9 * r_min  # no overlaps
    tol = 1e-9 * r_min
    pairs, n_comp = _touch_graph(p, tol)
    assert n_comp == 1  # the bond network is connected
    # neighbours exactly touch: the gaps of the touching pairs are round-off, and the next
    # pairs are clearly open (touching is not a matter of the tolerance)
    assert np.abs(p.gaps(pairs)).max() < 1e-12 * r_min
    deg = np.bincount(pairs.ravel(), minlength=p.n)
    x0, y0 = 1e-3, -2e-3
    c, r = p.centres, p.radii
    sides = (np.isclose(c[:, 1] - r, y0, rtol=0, atol=tol).astype(int)
             + np.isclose(c[:, 0] - r, x0, rtol=0, atol=tol)
             + np.isclose(c[:, 0] + r, x0 + 10e-3, rtol=0, atol=tol))
    assert np.all(deg + sides >= 2)  # each disk held by two disks or sides
    z = 2 * len(pairs) / p.n
    assert 3.4 < z < 4.5, z  # measured 3.73 (docs/assemblies.md)
    phi = np.pi * np.sum(r**2) / (10e-3 * 20e-3)
    assert 0.77 < phi < 0.85, phi  # measured 0.795


def test_rectangle_floor_sides_and_rough_top(specimen):
    p = specimen
    x0, y0, x1, y1 = 1e-3, -2e-3, 11e-3, 18e-3
    c, r = p.centres, p.radii
    eps = 1e-12 * max(RADII)
    assert np.all(c[:, 0] - r >= x0 - eps) and np.all(c[:, 0] + r <= x1 + eps)
    assert np.all(c[:, 1] - r >= y0 - eps) and np.all(c[:, 1] + r <= y1 + eps)
    tol = 1e-9 * min(RADII)
    floor = np.abs(c[:, 1] - r - y0) < tol
    # the bottom row rests on the floor: a dense row across the width
    assert 2 * r[floor].sum() > 0.8 * (x1 - x0)
    for side in (np.abs(c[:, 0] - r - x0) < tol, np.abs(c[:, 0] + r - x1) < tol):
        assert side.sum() >= 10  # 20 mm high: a good set of disks on each wall
    # the top is rough: deposition ends when not even a smallest disk fits on the highest
    top = (c[:, 1] + r).max()
    assert y1 - 2 * min(RADII) < top <= y1 + eps


def test_class_fractions_are_kept():
    f = (0.5, 0.3, 0.2)
    p = random_packing(12e-3, 12e-3, RADII, f, seed=5)
    counts = np.bincount(p.classes, minlength=3)
    assert np.array_equal(np.asarray(RADII)[p.classes], p.radii)
    assert np.abs(counts / p.n - f).max() < 0.03, counts / p.n
    # the seeded sequence itself: every block of 20 holds the fractions exactly
    seq = class_sequence(f, 200, seed=3)
    for b in seq.reshape(-1, 20):
        assert np.bincount(b, minlength=3).tolist() == [10, 6, 4]
    # a zero fraction leaves its class out
    q = random_packing(6e-3, 6e-3, RADII, (1.0, 0.0, 1.0), seed=1)
    assert 1 not in q.classes


def test_generator_rejects_bad_input():
    with pytest.raises(ValueError, match="distinct"):
        random_packing(5e-3, 5e-3, [3e-4, 3e-4])
    with pytest.raises(ValueError, match="fractions"):
        random_packing(5e-3, 5e-3, [3e-4, 4e-4], [1.0])
    with pytest.raises(ValueError, match="wide"):
        random_packing(5e-4, 5e-3, [3e-4, 4e-4])


# ------------------------------------------------------------------ 2: several classes
RADII_SMALL = (3.0e-4, 5.0e-4)
W, H, SEED = 3.0e-3, 3.0e-3, 3  # 12 disks, 6 of each class, 14 of 18 pairs unequal


def _random_sets(model, extra=()):
    """The tied lattice case turned into a small polydisperse random specimen (12 disks of
    two sizes): the top platen at the highest disk's top, glued to every disk of the rough
    top (a cap of varying thickness: bond tolerance = the smallest radius)."""
    p = random_packing(W, H, RADII_SMALL, seed=SEED)
    top = float((p.centres[:, 1] + p.radii).max())
    sets = ['bodies.specimen.packing="random"', f"bodies.specimen.radii={list(RADII_SMALL)!r}",
            f"bodies.specimen.width={W!r}", f"bodies.specimen.height={H!r}",
            f"bodies.specimen.seed={SEED}", f'bodies.specimen.model="{model}"',
            "bodies.specimen.window=20.0",
            f"platens.bottom.point=[{W / 2!r}, 0.0]", f"platens.top.point=[{W / 2!r}, {top!r}]",
            f"platens.bottom.length={1.25 * W!r}", f"platens.top.length={1.25 * W!r}",
            f"contacts.cap.bond.tolerance={RADII_SMALL[0]!r}",
            "contacts.base.bond.tolerance=1e-9", *extra]
    drop = ["bodies.specimen.nx", "bodies.specimen.ny", "bodies.specimen.radius",
            "bodies.specimen.jitter"]
    return sets, drop, p


@pytest.fixture(scope="module")
def random_runs(tmp_path_factory):
    cache = {}
    root = tmp_path_factory.mktemp("random")

    def run(model):
        if model not in cache:
            sets, drop, _ = _random_sets(model)
            case = load_case(LATTICE, [*sets, "output.plots=false"], drop=drop)
            cache[model] = run_specimen(case, root / model)
        return cache[model]

    return run


def test_condensed_equals_full_for_several_classes(random_runs):
    full, cond = random_runs("full"), random_runs("condensed")
    assert_same_platen_forces(full, cond, 0.6)
    ua = assert_same_fields(full, cond)
    # the output has every FE node of every copy, each with its class's mesh
    built = build(load_case(LATTICE, *_random_sets("full")[:2]))
    g = built.scene.bodies[0]
    assert g.n_classes == 2 and set(g.classes) == {0, 1}
    n_out = sum(g.templates[k].body.n_nodes for k in g.classes)
    assert len(ua) == n_out == g.n_output_nodes


def test_centres_of_condensed_copies_are_their_recovered_nodes():
    """DiskGroup.centre_displacements of condensed copies of several classes (the force
    chains' points): the displacement of each template's node nearest its centre, as the
    whole interior recovery gives it, from that node's two DOFs only."""
    sets, drop, _ = _random_sets("condensed")
    g = build(load_case(LATTICE, sets, drop=drop)).scene.bodies[0]
    assert g.n_classes == 2
    u = np.random.default_rng(3).standard_normal(g.n_dofs)
    want = np.zeros((g.n_copies, 2))
    for k, tk in enumerate(g.templates):
        ic = int(np.argmin(np.linalg.norm(tk.body.X, axis=1)))
        ck, ud = g._class_displacements(u, k)  # every FE node of the class's copies
        want[ck] = ud[:, ic]
    np.testing.assert_allclose(g.centre_displacements(u), want, rtol=0,
                               atol=1e-13 * np.abs(want).max())


def test_resolved_case_file_loads_again(random_runs):
    # the output folder's case.toml (defaults written out, jitter = 0 among them) is a
    # valid case: the same packing again
    out = random_runs("full")["out"]
    b = load_case(out / "case.toml").bodies["specimen"]
    assert b.packing == "random" and b.jitter == 0.0 and b.nx is None
    assert b.radii == RADII_SMALL and (b.width, b.height, b.seed) == (W, H, SEED)


@pytest.fixture(scope="module")
def rigid_built():
    sets, drop, p = _random_sets("rigid")
    return build(load_case(LATTICE, sets, drop=drop)), p


def test_group_tables_per_class(rigid_built):
    built, p = rigid_built
    sc = built.scene
    g = sc.bodies[sc.body_index("specimen")]
    assert g.n_copies == p.n and np.array_equal(g.classes, p.classes)
    assert g.n_local is None and g.n_classes == 2
    np.testing.assert_array_equal(g.radii, p.radii)
    # table node of each retained template node of each copy sits at centre + template X
    for k, tk in enumerate(g.templates):
        ck = np.nonzero(g.classes == k)[0]
        loc = g.locals[k]
        nodes = g.table_nodes(ck[:, None], loc[None, :])
        assert np.all(nodes >= 0)
        np.testing.assert_allclose(g.X[nodes], g.centres[ck][:, None] + tk.body.X[loc][None],
                                   rtol=0, atol=1e-15)
        np.testing.assert_array_equal(g.node_copy[nodes], np.broadcast_to(ck[:, None],
                                                                          nodes.shape))
        assert tk.window == pytest.approx(np.deg2rad(20.0))
        assert len(tk.retained_ring) == len(tk.ring)  # random: the whole ring can touch
    # a node is a slave of at most one pair (the windows never overlap)
    it = built.contacts["specimen.contacts"][0]
    assert len(np.unique(it.slaves)) == len(it.slaves)
    # bonds: 2 radius_factor min(R_i, R_j) t, the smaller disk sets the bond
    b = load_case(LATTICE, *_random_sets("rigid")[:2]).bodies["specimen"]
    P = len(it.pairs)
    A = np.bincount(it.slave_group[it.bonded], weights=it.weights[it.bonded], minlength=P)
    Ri, Rj = p.radii[it.pairs[:, 0]], p.radii[it.pairs[:, 1]]
    want = 2 * b.contact.bond.radius_factor * np.minimum(Ri, Rj) * 1.0e-3
    closed = p.gaps(it.pairs) <= b.contact.bond.tolerance
    assert closed.sum() >= p.n - 1 and (Ri[closed] != Rj[closed]).sum() >= 10
    np.testing.assert_allclose(A[closed], want[closed], rtol=0.02)
    assert not A[~closed].any()


def test_full_stiffness_is_block_diagonal_per_class():
    sets, drop, p = _random_sets("full")
    built = build(load_case(LATTICE, sets, drop=drop))
    g = built.scene.bodies[0]
    K = g.K.tocsr()
    for c in range(g.n_copies):
        tk = g.templates[g.classes[c]]
        d0, n = 2 * g.copy_offset[c], tk.body.n_dofs
        blk = K[d0:d0 + n][:, d0:d0 + n]
        assert abs(blk - tk.body.K).max() == 0.0
        assert K[d0:d0 + n].nnz == tk.body.K.nnz  # nothing outside the block


def test_rigid_node_map_several_classes(rigid_built):
    built, _ = rigid_built
    sc = built.scene
    i_b = sc.body_index("specimen")
    g = sc.bodies[i_b]
    T = sc.T
    base, off = int(sc.body_offset[i_b]), int(sc.node_offset[i_b])
    theta = 1e-4
    for k in range(g.n_copies):
        n = int(g.n_local_class[g.classes[k]])
        nodes = off + g.copy_offset[k] + np.arange(n)
        q = np.zeros(sc.n_dofs)
        q[base + 3 * k + 2] = theta
        Uc = (T @ q).reshape(-1, 2)
        rel = sc.X[nodes] - g.centres[k]
        np.testing.assert_allclose(Uc[nodes], theta * np.column_stack([-rel[:, 1], rel[:, 0]]),
                                   rtol=0, atol=1e-12 * theta * g.radii[k])
        rest = np.ones(len(sc.X), dtype=bool)
        rest[nodes] = False
        assert not np.any(Uc[rest])
        # output: every FE node of the copy (its class's mesh) moves the same way, the
        # padding rows carry the centre's displacement (0 for a rotation)
        ud = g.template_displacements(q[base:base + g.n_dofs])
        Xt = g.templates[g.classes[k]].body.X
        np.testing.assert_allclose(ud[k, :len(Xt)], theta * np.column_stack([-Xt[:, 1],
                                                                             Xt[:, 0]]),
                                   rtol=0, atol=1e-12 * theta * g.radii[k])
        assert not np.any(ud[k, len(Xt):]) and not np.any(np.delete(ud, k, axis=0))
    # T^T: force and moment resultants about each centre
    rng = np.random.default_rng(7)
    f = rng.standard_normal((len(sc.X), 2))
    gq = T.T @ f.reshape(-1)
    for k in range(g.n_copies):
        nodes = off + g.copy_offset[k] + np.arange(int(g.n_local_class[g.classes[k]]))
        rel = sc.X[nodes] - g.centres[k]
        fk = f[nodes]
        want = [fk[:, 0].sum(), fk[:, 1].sum(),
                (rel[:, 0] * fk[:, 1] - rel[:, 1] * fk[:, 0]).sum()]
        np.testing.assert_allclose(gq[base + 3 * k: base + 3 * k + 3], want, rtol=1e-12,
                                   atol=1e-12 * len(nodes) * g.radii[k])
    # the centres: the rigid unknowns
    u = rng.standard_normal(g.n_dofs)
    np.testing.assert_array_equal(g.centre_displacements(u), u.reshape(-1, 3)[:, :2])


def test_platen_boundaries_of_a_random_packing(rigid_built):
    built, p = rigid_built
    sc = built.scene
    off = int(sc.node_offset[0])
    g = sc.bodies[0]
    c, r = p.centres, p.radii
    for name, want in (("base", np.abs(c[:, 1] - r) < 1e-9 * r),
                       ("cap", c[:, 1] + r >= (c[:, 1] + r).max() - min(RADII_SMALL))):
        it = built.contacts[name][0]
        disks = np.unique(g.node_copy[it.slaves - off])
        assert np.array_equal(disks, np.nonzero(want)[0]), name
        bonded = np.unique(g.node_copy[it.slaves[it.bonded] - off])
        assert np.array_equal(bonded, disks), name  # the whole bottom row / the cap


# ------------------------------------------------------------------ 3: bad input
RANDOM = ['bodies.specimen.packing="random"', "bodies.specimen.radii=[3.0e-4, 5.0e-4]",
          "bodies.specimen.width=2.0e-3", "bodies.specimen.height=2.4e-3"]
LATTICE_KEYS = ["bodies.specimen.nx", "bodies.specimen.ny", "bodies.specimen.radius",
                "bodies.specimen.jitter"]


@pytest.mark.parametrize("sets, drop, key, words", [
    (RANDOM, ["bodies.specimen.ny", "bodies.specimen.radius", "bodies.specimen.jitter"],
     "bodies.specimen.nx", "does not apply"),
    (RANDOM, ["bodies.specimen.nx", "bodies.specimen.ny", "bodies.specimen.radius"],
     "bodies.specimen.jitter", "does not apply"),
    (RANDOM[:1] + RANDOM[2:], LATTICE_KEYS, "bodies.specimen.radii", "missing"),
    (RANDOM[:3], LATTICE_KEYS, "bodies.specimen.height", "missing"),
    ([*RANDOM, "bodies.specimen.fractions=[1.0]"], LATTICE_KEYS,
     "bodies.specimen.fractions", "1 fractions for 2 radii"),
    ([*RANDOM, "bodies.specimen.fractions=[0.0, 0.0]"], LATTICE_KEYS,
     "bodies.specimen.fractions", "all 0"),
    ([*RANDOM, "bodies.specimen.fractions=[1.0, -1.0]"], LATTICE_KEYS,
     "bodies.specimen.fractions[1]", "0"),
    (RANDOM[:1] + ["bodies.specimen.radii=[3.0e-4, 3.0e-4]"] + RANDOM[2:], LATTICE_KEYS,
     "bodies.specimen.radii", "repeat"),
    (RANDOM[:1] + ["bodies.specimen.radii=[]"] + RANDOM[2:], LATTICE_KEYS,
     "bodies.specimen.radii", "at least one"),
    ([*RANDOM, "bodies.specimen.width=1.5e-3"], LATTICE_KEYS, "bodies.specimen.width",
     "two of the largest"),
    ([*RANDOM, "bodies.specimen.window=22.1"], LATTICE_KEYS, "bodies.specimen.window",
     "22.02"),
    ([*RANDOM, "bodies.specimen.h=3.5e-4"], LATTICE_KEYS, "bodies.specimen.h",
     "smallest radius"),
    (["bodies.specimen.radii=[3.0e-4, 5.0e-4]"], [], "bodies.specimen.radii",
     "does not apply"),
    (["bodies.specimen.width=1.0e-3"], [], "bodies.specimen.width", "does not apply"),
    ([], ["bodies.specimen.radius"], "bodies.specimen.radius", "missing"),
], ids=["nx_in_random", "jitter_in_random", "no_radii", "no_height", "fraction_count",
        "fractions_zero", "fraction_negative", "radii_repeat", "radii_empty", "narrow",
        "window", "h", "radii_in_square", "width_in_square", "no_radius"])
def test_bad_input_names_the_key(sets, drop, key, words):
    with pytest.raises(CaseError) as exc:
        load_case(LATTICE, sets, drop=drop)
    assert exc.value.key == key, str(exc.value)
    assert words in str(exc.value)


def test_the_window_limit_itself_is_accepted():
    # r_min / (r_max + r_min) = 3 / 8: asin = 22.02 deg
    load_case(LATTICE, [*RANDOM, "bodies.specimen.window=22.0"], drop=LATTICE_KEYS)


# ------------------------------------------------------------------ past the peak
def test_random_specimen_is_traced_past_its_peak_to_half_of_it(shipped_run):
    """cases/random_specimen_softening.toml (the example's packing, apex = "slip", the
    macro cases' path following): from start to half the peak, on the post-peak branch.
    Measured (2026-12-17): 120 steps, 419 iterations, peak 0.0781 MPa at a strain of
    2.1e-6, stopped at 0.47 of it at a strain of 1.8e-6 (a snap-back); 181 bond nodes
    yielding in compression at the most, none broken."""
    from fem_contact.interfaces.output import read_history

    run = shipped_run(Path(__file__).resolve().parents[1] / "cases"
                      / "random_specimen_softening.toml").require_ok()
    s = run.summary
    assert s["status"] == "completed"
    sp_ = s["specimen"]
    assert sp_["final_over_peak"] < 0.5
    h = read_history(run.out / "history.csv")
    sig = np.asarray(h["specimen.stress"])
    eps = np.asarray(h["specimen.strain"])
    i = int(np.argmax(sig))
    assert 10 < i < len(sig) - 10  # a peak with a traced branch after it
    assert sig[i] == pytest.approx(sp_["peak_stress"])
    assert 0.05e6 < sig[i] < 0.2e6  # below the square lattice's 0.2 MPa (inclined bonds)
    assert eps[-1] < eps[i]  # snap-back: the strain falls on the post-peak branch
    assert np.asarray(h["specimen.contacts.yield_n"]).max() > 50
    assert s["path_following_from_step"] == 1
