"""Disk assemblies (``fem_contact.model.assembly``, ``orchestration.build._make_assembly``).

1. ``condensed`` is the ``full`` FE model to round-off for linear (tied) bodies: platen
   forces, every contact point's force and the whole displacement field (interior nodes
   recovered from the boundary by the condensation), on a small jittered lattice.
2. ``rigid`` is the limit of stiff grains: |fy_full - fy_rigid| / |fy_rigid| falls by at least
   5 per decade of E and is below 2 % at E = 3.6e14 Pa; condensed = full at every E.
3. The paper's macro law on a 4 x 8 lattice of rigid disks between glued platens: the
   elastic slope equals the series/parallel spring estimate from the built bonds' areas;
   the compressive and tensile peaks equal the 1D law's peak x (nx bonds' area) / (W t).
4. The contact search pairs a slave node only with master segments of its own group (pair
   of disks): slaves on disk i, segments on disk j of pair (i, j).
5. The rigid node map ``T``: a small rotation of one disk moves its nodes by
   theta e_z x (X - X_c) and nothing else; ``T^T`` of nodal forces is their force and
   moment resultants about each disk's centre.
6. Bad input names its key.

Meshes go to one module-scoped cache (``FEM_CONTACT_MESH_CACHE``), so gmsh runs once per
template disk.

The precise checks of 3 found that bond frames taken from the mesh (the area-weighted
mean of the master segment normals under a bond) were tilted off the line of centres of a
perfect lattice (vertical bonds by 1.6e-4 rad, horizontal ones by 7.7e-3 rad): disks
rotated under axial load, the slope was 1.14e-6 low and the peaks 1.6e-4 / 4.1e-4 low.
Assembly bonds now take the line of centres (platen bonds the platen's normal).

Past the peak: a perfect lattice has every bond of a column at its peak together and the
path bifurcates there; in tension displacement control cannot cross the first (brittle)
break. Only the way up and the peak are tested (docs/assemblies.md).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fem_contact.errors import CaseError
from fem_contact.interfaces.cli import main
from fem_contact.interfaces.config import load_case
from fem_contact.interfaces.output import read_history
from fem_contact.interfaces.runner import run_case
from fem_contact.kernels.elastoplastic import drive_path
from fem_contact.model import contact as contact_mod
from fem_contact.model.packing import strength_scatter
from fem_contact.orchestration.build import build, make_law

REPO = Path(__file__).resolve().parents[1]
DATA = Path(__file__).resolve().parent / "data" / "assembly"
LATTICE = DATA / "tied_lattice.toml"  # 2 x 3 jittered disks, tied law, glued platens
MACRO = REPO / "cases" / "tuff_macro_compression.toml"


def precise(cond: bool, msg: str) -> None:
    """The precise check (found the bond-frame tilt: bond normals from the mesh's segment
    normals were 0.44 deg off the line of centres; now given by the line of centres)."""
    assert cond, msg


@pytest.fixture(scope="module", autouse=True)
def mesh_cache(tmp_path_factory):
    mp = pytest.MonkeyPatch()
    d = tmp_path_factory.mktemp("mesh_cache")
    mp.setenv("FEM_CONTACT_MESH_CACHE", str(d))
    yield d
    mp.undo()


def run_specimen(case, out: Path) -> dict:
    """Run ``case`` into ``out`` (it must complete): summary, history and the platens'
    final forces (bottom fx, fy, top fx, fy)."""
    summary, code = run_case(case, out, overwrite=True, log_file=False, checkpoint=False)
    assert code == 0, summary["message"]
    h = read_history(out / "history.csv")
    f = np.array([h[c][-1] for c in ("bottom.fx", "bottom.fy", "top.fx", "top.fy")])
    return {"summary": summary, "history": h, "forces": f, "out": out}


def _vtu(out: Path, what: str):
    import meshio

    files = sorted((out / "vtk").glob(f"{what}_*.vtu"))
    assert files, f"no {what}_*.vtu in {out / 'vtk'}"
    return meshio.read(files[-1])


# ------------------------------------------------------------------ 1, 2: tied lattice
E_GRAIN = (3.6e11, 3.6e12, 3.6e13, 3.6e14)


@pytest.fixture(scope="module")
def lattice(tmp_path_factory):
    """``lattice(model, E)`` -> result dict of one run of the tied lattice (cached)."""
    cache = {}
    root = tmp_path_factory.mktemp("lattice")

    def run(model: str, E: float):
        key = (model, E)
        if key not in cache:
            case = load_case(LATTICE, [f'bodies.specimen.model="{model}"',
                                       f"materials.grain.E={E!r}", "output.plots=false"])
            cache[key] = run_specimen(case, root / f"{model}_{E:.0e}")
        return cache[key]

    return run


def assert_same_platen_forces(full: dict, cond: dict, dof_ratio: float) -> None:
    """Two runs of run_specimen (full, condensed): the models really differ in their
    unknowns (the condensed one keeps only the contact nodes), the load step did
    something (contacts closed, x and y loaded), and the platen forces agree to 1e-9."""
    assert cond["summary"]["dofs"] < dof_ratio * full["summary"]["dofs"]
    for r in (full, cond):
        assert r["summary"]["steps"] == 1
        assert r["history"]["specimen.contacts.closed"][-1] > 0
    f_full, f_cond = full["forces"], cond["forces"]
    scale = np.abs(f_full).max()
    assert scale > 0 and abs(f_full[1]) > 0 and abs(f_full[0]) > 0  # x and y loaded
    np.testing.assert_allclose(f_cond, f_full, rtol=0, atol=1e-9 * scale)


def assert_same_fields(full: dict, cond: dict) -> np.ndarray:
    """Two runs of run_specimen (full, condensed), their last VTK files: every contact
    point at the same place with the same force (to 1e-9 of the largest), and the whole
    displacement field the same, the condensed model's interior recovered (to 1e-9).
    Returns the full model's displacements (n_nodes, 2)."""
    ca, cb = _vtu(full["out"], "contacts"), _vtu(cond["out"], "contacts")
    assert len(ca.points) == len(cb.points) > 0
    np.testing.assert_allclose(cb.points, ca.points, rtol=0, atol=1e-12 * 5e-4)
    fa, fb = ca.point_data["force"], cb.point_data["force"]
    fmax = np.abs(fa).max()
    assert fmax > 0
    np.testing.assert_allclose(fb, fa, rtol=0, atol=1e-9 * fmax)
    ba, bb = _vtu(full["out"], "bodies"), _vtu(cond["out"], "bodies")
    assert ba.points.shape == bb.points.shape
    np.testing.assert_array_equal(bb.points, ba.points)
    ua = ba.point_data["displacement"][:, :2]
    ub = bb.point_data["displacement"][:, :2]
    umax = np.abs(ua).max()
    assert umax > 0
    assert np.abs(ua - ub).max() <= 1e-9 * umax, np.abs(ua - ub).max() / umax
    return ua


def test_condensed_equals_full_for_linear_bodies(lattice):
    full, cond = lattice("full", E_GRAIN[0]), lattice("condensed", E_GRAIN[0])
    assert_same_platen_forces(full, cond, 0.5)
    # not a rigid motion of each disk: the grains deform (E = 3.6e11 Pa grains are
    # about as compliant as the glued bonds), so the interior recovery is exercised
    ua = assert_same_fields(full, cond)
    umax = np.abs(ua).max()
    n_disks = 6
    u3 = ua.reshape(n_disks, -1, 2)
    x3 = _vtu(full["out"], "bodies").points.reshape(n_disks, -1, 3)[:, :, :2]
    for k in range(n_disks):  # least-squares rigid fit leaves a clear residual
        X = x3[k] - x3[k].mean(axis=0)
        A = np.zeros((2 * len(X), 3))
        A[0::2, 0], A[1::2, 1] = 1.0, 1.0
        A[0::2, 2], A[1::2, 2] = -X[:, 1], X[:, 0]
        coef, *_ = np.linalg.lstsq(A, u3[k].reshape(-1), rcond=None)
        resid = np.abs(A @ coef - u3[k].reshape(-1)).max()
        assert resid > 1e-3 * umax


def test_rigid_is_the_limit_of_stiff_grains(lattice):
    rigid = lattice("rigid", E_GRAIN[0])["forces"]
    rel = []
    for E in E_GRAIN:
        f_full = lattice("full", E)["forces"]
        f_cond = lattice("condensed", E)["forces"]
        scale = np.abs(f_full).max()
        np.testing.assert_allclose(f_cond, f_full, rtol=0, atol=1e-8 * scale,
                                   err_msg=f"condensed != full at E = {E:g}")
        # rigid grains have no E: the same answer whatever E is
        np.testing.assert_allclose(lattice("rigid", E)["forces"], rigid, rtol=1e-12,
                                   atol=1e-14 * np.abs(rigid).max())
        rel.append(abs(f_full[3] - rigid[3]) / abs(rigid[3]))
    rel = np.array(rel)
    # measured: 0.273, 0.0363, 0.00375, 0.000376 (ratios 7.5, 9.7, 10)
    assert np.all(rel > 0)
    ratios = rel[:-1] / rel[1:]
    assert np.all(ratios >= 5.0), (rel, ratios)
    assert rel[-1] < 0.02, rel
    # full grains are softer than rigid ones: the platen force is lower
    for E in E_GRAIN:
        assert abs(lattice("full", E)["forces"][3]) < abs(rigid[3])


# ------------------------------------------------------------------ 3: macro law, 4 x 8
NX, NY = 4, 8


def _macro_sets(R=5.0e-4):
    W, H = 2 * R * NX, 2 * R * NY
    return [f"bodies.specimen.nx={NX}", f"bodies.specimen.ny={NY}",
            "bodies.specimen.contact.bond_scatter=0.0",
            f"platens.bottom.point=[{W / 2!r}, 0.0]", f"platens.top.point=[{W / 2!r}, {H!r}]",
            f"platens.bottom.length={1.25 * W!r}", f"platens.top.length={1.25 * W!r}",
            f"specimen.area={W * 1.0e-3!r}", f"specimen.length={H!r}", "output.vtk=false",
            "output.plots=false"]


def _bond_areas(iface, disk_of_slave=None):
    """{bond: bonded area}: A_bond = sum of the bonded slave nodes' weights of that bond
    (bonds keyed by ``bond_id``, or by the slave's disk for a platen contact)."""
    key = iface.bond_id if disk_of_slave is None else disk_of_slave
    m = iface.bonded
    return {int(b): float(iface.weights[m & (key == b)].sum()) for b in np.unique(key[m])}


def _law_peak(law, sign):
    """Largest |sigma_n| of the 1D law along a monotonic path of sign ``sign`` (+1
    compression, -1 tension), to 5e-7: a coarse path, then the step where it peaks again
    at 2000 x finer resolution (same history up to it)."""
    s_max = max(law.compression.sigma_y, law.tension.sigma_y, law.c)
    eps = sign * np.linspace(0.0, 3.0 * s_max / law.E_n, 3001)
    p = drive_path(law, eps)
    k = int(np.argmax(sign * p.sigma_n))
    assert 0 < k < len(eps) - 1, "the 1D law has no interior peak on the path"
    fine = np.concatenate([eps[:k], np.linspace(eps[k - 1], eps[k + 1], 4001)[1:]])
    q = drive_path(law, fine)
    return float(np.max(sign * q.sigma_n))


@pytest.fixture(scope="module")
def macro():
    """The built 4 x 8 model and the spring estimates from its bonds."""
    case = load_case(MACRO, _macro_sets())
    b = case.bodies["specimen"]
    R = b.radius
    built = build(case)
    sc = built.scene
    group = sc.bodies[sc.body_index("specimen")]
    off = int(sc.node_offset[sc.body_index("specimen")])
    pairs_if = built.contacts["specimen.contacts"][0]
    tuff = case.laws[b.contact.law]
    glue = case.laws[case.contacts["base"].law]
    A_pair = _bond_areas(pairs_if)
    plat = {}
    for name in ("base", "cap"):
        it = built.contacts[name][0]
        plat[name] = _bond_areas(it, (it.slaves - off) // group.n_local)
    assert len(A_pair) == len(pairs_if.pairs) == (NX - 1) * NY + NX * (NY - 1)
    assert sorted(plat["base"]) == list(range(NX))
    assert sorted(plat["cap"]) == list(range(NX * (NY - 1), NX * NY))
    K, A_vert = 0.0, []
    for col in range(NX):
        c = 0.0
        for p, (i, j) in enumerate(pairs_if.pairs):
            if j - i == NX and i % NX == col:  # disk-disk bonds of this column
                c += tuff.l_n / (tuff.E_n * A_pair[p])
                A_vert.append(A_pair[p])
        top = col + NX * (NY - 1)  # the disk of this column in the top row
        c += 1.0 / (glue.E_n * plat["base"][col]) + 1.0 / (glue.E_n * plat["cap"][top])
        K += 1.0 / c
    A_vert = np.array(A_vert)
    assert len(A_vert) == NX * (NY - 1)
    # a perfect lattice: every disk-disk bond along the load has the same area, about
    # 2 lambda R t (bond_scatter = 0)
    assert np.ptp(A_vert) <= 1e-12 * A_vert.mean()
    assert A_vert.mean() == pytest.approx(2 * 0.2 * R * case.model.thickness, rel=0.02)
    W, t = 2 * R * NX, case.model.thickness
    assert case.specimen.area == pytest.approx(W * t, rel=1e-12)
    law = make_law(tuff, f"laws.{b.contact.law}")
    return {"case": case, "built": built, "K": K, "A": float(A_vert.mean()), "law": law,
            "spec": tuff, "slope": K * case.specimen.length / case.specimen.area,
            "area_ratio": NX * float(A_vert.mean()) / (W * t)}


# displacement control in two ramps: to 0.995 of the ideal peak displacement in 10 steps,
# then 1e-4 of it per step (60 steps to 1.001): the load-step resolution of the peak
RESOLUTION = 1e-4
RAMP = "loading.amplitudes.ramp=[[0.0, 0.0], [0.1, 0.995], [0.7, 1.001]]"


def _run_macro(macro, tmp_path_factory, sign):
    """sign -1: compression (top platen down), +1: tension. The top platen reaches the
    displacement at which the ideal column's disk-disk bonds reach the 1D peak at a = 1."""
    peak_1d = _law_peak(macro["law"], -sign)
    u_peak = peak_1d * macro["A"] * NX / macro["K"]
    sets = [*_macro_sets(), f"platens.top.uy={sign * u_peak!r}", RAMP, "loading.steps=70",
            f"specimen.sign={1 if sign > 0 else -1}"]
    drop = []
    if sign < 0:  # compression: past the peak by the case's indirect control (auto)
        sets += ['solver.path.method="auto"', "solver.path.step=2e-12",
                 "solver.max_cutbacks=2"]
    else:  # tension: brittle (c < sigma_t), nothing continuous to control
        drop = ["solver.path"]
        sets += ["loading.min_step=1e-3"]  # cut back to 1e-5 of the peak, not 1e-8
    case = load_case(MACRO, sets, drop=drop)
    out = tmp_path_factory.mktemp("macro_t" if sign > 0 else "macro_c") / "out"
    summary, code = run_case(case, out, overwrite=True, log_file=False, checkpoint=False)
    h = read_history(out / "history.csv")
    return {"summary": summary, "code": code, "history": h, "peak_1d": peak_1d,
            "expected": peak_1d * macro["area_ratio"]}


@pytest.fixture(scope="module")
def macro_compression(macro, tmp_path_factory):
    return _run_macro(macro, tmp_path_factory, -1)


@pytest.fixture(scope="module")
def macro_tension(macro, tmp_path_factory):
    return _run_macro(macro, tmp_path_factory, +1)


def test_macro_elastic_slope_is_the_spring_estimate(macro, macro_compression):
    h = macro_compression["history"]
    e, s = h["specimen.strain"], h["specimen.stress"]
    elastic = (h["specimen.contacts.yield_n"] == 0) & (np.arange(len(s)) < np.argmax(s))
    assert elastic.sum() >= 5
    slopes = s[elastic] / e[elastic]
    # linear: every elastic step on one line through the origin
    assert np.ptp(slopes) <= 1e-8 * slopes.mean()
    rel = slopes[0] / macro["slope"] - 1.0
    assert abs(rel) < 1e-4, rel  # the estimate is right to first order
    precise(abs(rel) <= 1e-6, f"elastic slope / spring estimate - 1 = {rel:.3g}")


def _check_peak(run, what):
    h = run["history"]
    s = h["specimen.stress"]
    i = int(np.argmax(s))
    deficit = 1.0 - s[i] / run["expected"]
    # bound: the ideal lattice reaches the peak exactly at a = 1 and its stress there is the
    # expected value; the steps around it are RESOLUTION of that displacement apart, and
    # the stress rises elastically (slope = expected / 1) up to it, so the largest stress
    # recorded is at most RESOLUTION below the expected peak, and never above it
    assert -1e-6 <= deficit <= 2e-3, (what, deficit)  # the right peak, to first order
    return i, deficit


def test_macro_compression_peak(macro, macro_compression):
    spec = macro["spec"]
    assert macro_compression["peak_1d"] == pytest.approx(spec.compression.sigma_y, rel=1e-6)
    h = macro_compression["history"]
    i, deficit = _check_peak(macro_compression, "compression")
    assert h["specimen.contacts.yield_n"][i] > 0  # the peak is where the bonds yield
    # a perfect lattice has every bond of a column at its peak together: past it the path
    # bifurcates (which bond localises, disk rotations) and is not traced; only the peak is
    # checked here (docs/assemblies.md: post-peak of the macro specimen)
    precise(deficit <= RESOLUTION + 1e-6,
               f"compression peak {deficit:.3g} below the ideal (resolution {RESOLUTION:g})")


def test_macro_tension_peak(macro, macro_tension):
    spec = macro["spec"]
    # the paper's macro set: c < sigma_t, so the bond breaks at the apex sigma_n = -c
    assert spec.c < spec.tension.sigma_y
    assert macro_tension["peak_1d"] == pytest.approx(spec.c, rel=1e-6)
    h = macro_tension["history"]
    i, deficit = _check_peak(macro_tension, "tension")
    assert h["specimen.contacts.broken"][i] == 0  # the peak is the intact state
    precise(deficit <= RESOLUTION + 1e-6,
               f"tension peak {deficit:.3g} below the ideal (resolution {RESOLUTION:g})")


TENSION = REPO / "cases" / "tuff_macro_tension.toml"


def test_macro_tension_case_is_traced_past_the_peak_to_half_of_it(tmp_path):
    """The shipped tension case (its law reads the apex as "slip", with its path following)
    on 4 x 8 disks with its bond scatter: the bonds carry their tension past -c up to
    sigma_t and yield on the tension branch, and the run is traced from the start to below
    half of its peak. The peak is the tension branch's: the same, to 1e-9, as with c raised
    above sigma_t (no apex on the way). (The apex read as "break": test_macro_tension_peak.)"""
    sets = [x for x in _macro_sets() if "bond_scatter" not in x]
    sets.append(f"platens.top.uy={1.6e-8 * NY / 50 * 1.5!r}")
    runs = {}
    for c in (1.0e6, 1.3e6):
        case = load_case(TENSION, [*sets, f"laws.tuff.c={c!r}"])
        law = case.laws["tuff"]
        assert law.apex == "slip" and law.shear.residual > 0 and case.solver.path is not None
        runs[c] = run_specimen(case, tmp_path / f"c{c:.1e}")
    shipped = load_case(TENSION).laws["tuff"]
    assert shipped.c == 1.0e6 < shipped.tension.sigma_y  # the paper's c is below sigma_t
    r = runs[1.0e6]
    s, h = r["summary"], r["history"]
    stress = np.asarray(h["specimen.stress"])
    assert s["path_following_from_step"] == 1
    assert "fell below 0.5 of its peak" in s["message"]
    assert stress[-1] < 0.5 * stress.max()
    assert h["specimen.contacts.yield_n"].max() > 0  # the tension branch, not the apex
    assert s["specimen"]["peak_stress"] == pytest.approx(
        runs[1.3e6]["summary"]["specimen"]["peak_stress"], rel=1e-9)


# ------------------------------------------------------------------ 4: contact groups
def _rigid_motion(sc, group, q):
    """Unknowns U of a rigid motion q (N, 3) of every disk, for any body model."""
    U = np.zeros(sc.n_dofs)
    base = int(sc.body_offset[sc.body_index("specimen")])
    if group.model == "rigid":
        U[base:base + 3 * group.n_copies] = q.reshape(-1)
        return U
    Xl = group.X.reshape(group.n_copies, -1, 2) - group.centres[:, None, :]
    u = np.stack([q[:, None, 0] - q[:, None, 2] * Xl[..., 1],
                  q[:, None, 1] + q[:, None, 2] * Xl[..., 0]], axis=2)
    U[base:base + group.n_dofs] = u.reshape(-1)
    return U


def _point_segment_distance(x, a, b):
    d = b - a
    xi = np.clip(np.einsum("ij,ij->i", x - a, d) / np.einsum("ij,ij->i", d, d), 0.0, 1.0)
    return np.linalg.norm(a + xi[:, None] * d - x, axis=1)


@pytest.mark.parametrize("model", ["rigid", "condensed"])
def test_contact_search_stays_in_its_group(model, monkeypatch):
    # every unbonded node searched, also those apart at the step start (the search is tested)
    monkeypatch.setattr(contact_mod, "APART_MARGIN", np.inf)
    # hex packing with the widest window (30 deg): a node at a window's edge is as close
    # to the next neighbour as to its own pair's partner
    sets = ['bodies.specimen.packing="hex"', "bodies.specimen.window=30.0",
            "bodies.specimen.nx=3", "bodies.specimen.ny=3", f'bodies.specimen.model="{model}"',
            'laws.slick={type = "frictionless", E_n = 1e14}',
            'bodies.specimen.contact={law = "slick", algorithm = "one_pass"}']
    case = load_case(LATTICE, sets, drop=["contacts"])
    built = build(case)
    sc = built.scene
    group = sc.bodies[sc.body_index("specimen")]
    off = int(sc.node_offset[sc.body_index("specimen")])
    iface = built.contacts["specimen.contacts"][0]
    assert len(iface.pairs) == 16  # 3 x 3 hex: 6 in rows + 10 between rows
    R = case.bodies["specimen"].radius
    rng = np.random.default_rng(1)
    tempting = 0
    for amp in (0.0, 0.02, 0.05, 0.1):  # random rigid motions: translations amp R, rotations amp
        q = np.zeros((group.n_copies, 3))
        q[:, :2] = amp * R * rng.standard_normal((group.n_copies, 2))
        q[:, 2] = amp * rng.standard_normal(group.n_copies)
        U = _rigid_motion(sc, group, q)
        sc.begin_step(U)
        sc.residual(U)
        ev = iface.last
        ps, pg = ev.pair_slave, ev.pair_seg
        assert len(ps) > 0.4 * len(iface.slaves)
        np.testing.assert_array_equal(iface.slave_group[ps], iface.seg_group[pg])
        pr = iface.pairs[iface.slave_group[ps]]
        disk_s = (iface.slaves[ps] - off) // group.n_local
        disk_m = (iface.segments[pg] - off) // group.n_local
        np.testing.assert_array_equal(disk_s, pr[:, 0])
        np.testing.assert_array_equal(disk_m[:, 0], pr[:, 1])
        np.testing.assert_array_equal(disk_m[:, 1], pr[:, 1])
        # the scenario can catch a search that ignores the groups: some evaluated slaves
        # are nearer to a segment of another group than to the one they are paired with
        Uc = sc.contact_U(U)
        x = sc.X + Uc[sc.dofs]
        xs = x[iface.slaves[ps]]
        own = _point_segment_distance(xs, x[iface.segments[pg, 0]], x[iface.segments[pg, 1]])
        seg_a, seg_b = x[iface.segments[:, 0]], x[iface.segments[:, 1]]
        for k in np.nonzero(own > 0)[0]:
            other = iface.seg_group != iface.slave_group[ps[k]]
            d = _point_segment_distance(np.repeat(xs[k:k + 1], other.sum(), 0), seg_a[other],
                                        seg_b[other])
            tempting += bool(d.min() < own[k])
    assert tempting > 0


def _hex_lattice(law):
    """3 x 3 rigid disks in a hex packing with the widest window (30 deg), their contacts
    one-pass with ``law`` (TOML) and unbonded: (case, scene, disk group, interface)."""
    sets = ['bodies.specimen.packing="hex"', "bodies.specimen.window=30.0",
            "bodies.specimen.nx=3", "bodies.specimen.ny=3", 'bodies.specimen.model="rigid"',
            f"laws.slick={law}",
            'bodies.specimen.contact={law = "slick", algorithm = "one_pass"}']
    case = load_case(LATTICE, sets, drop=["contacts"])
    sc = build(case).scene
    group = sc.bodies[sc.body_index("specimen")]
    iface = next(i for i in sc.interfaces if i.name == "specimen.contacts")
    return case, sc, group, iface


def test_group_candidates_search_as_the_tree(monkeypatch):
    """Where the contact groups are small, a slave node's candidates are all the segments
    of its group (no KD-tree): the same pairs and forces as the tree's k nearest."""
    monkeypatch.setattr(contact_mod, "APART_MARGIN", np.inf)  # every unbonded node searched
    case, sc, group, iface = _hex_lattice('{type = "frictionless", E_n = 1e14}')
    assert iface._group_segments is not None
    R = case.bodies["specimen"].radius
    rng = np.random.default_rng(3)
    q = np.zeros((group.n_copies, 3))
    q[:, :2] = 0.05 * R * rng.standard_normal((group.n_copies, 2))
    q[:, 2] = 0.05 * rng.standard_normal(group.n_copies)
    U = _rigid_motion(sc, group, q)
    Uc = sc.contact_U(U)
    out = []
    for table in (iface._group_segments, None):
        iface._group_segments = table
        iface.begin_step(Uc)
        ev = iface.evaluate(Uc)
        out.append((ev.pair_slave, ev.pair_seg, np.bincount(ev.rows, ev.res, len(Uc))))
    assert len(out[0][0]) > 0.4 * len(iface.slaves)
    np.testing.assert_array_equal(out[0][0], out[1][0])
    np.testing.assert_array_equal(out[0][1], out[1][1])
    np.testing.assert_allclose(out[0][2], out[1][2], rtol=0, atol=1e-12 * np.abs(out[1][2]).max())


def test_unbonded_nodes_apart_at_the_step_start_are_not_searched(monkeypatch):
    """An unbonded node whose gap at the step start exceeds APART_MARGIN x the largest
    motion of a contact node since cannot touch: it is skipped, and the residual, the
    tangent and the state flags are those of searching every node (the skipped ones are
    open pairs there, or no pair); a larger motion, or a law that may hold an unbonded
    point apart, skips none."""
    case, sc, group, iface = _hex_lattice('{type = "coulomb", E_n = 1e14, E_t = 1e13, mu = 0.3}')
    R = case.bodies["specimen"].radius
    rng = np.random.default_rng(5)

    def motion(amp):
        q = np.zeros((group.n_copies, 3))
        q[:, :2] = amp * R * rng.standard_normal((group.n_copies, 2))
        q[:, 2] = amp * rng.standard_normal(group.n_copies)
        return _rigid_motion(sc, group, q)

    U0 = motion(0.002)  # some contacts closed, most nodes apart
    margin0 = contact_mod.APART_MARGIN
    for amp, expect_skips in ((1e-5, True), (0.02, False)):
        U = U0 + motion(amp)
        out = {}
        for margin in (margin0, np.inf):
            monkeypatch.setattr(contact_mod, "APART_MARGIN", margin)
            sc.begin_step(U0)
            Rr, K, info = sc.residual(U)
            K = K.tocsr().copy()  # the scene's tangents share their pattern's index arrays
            K.eliminate_zeros()
            out[margin] = (Rr, K, iface._last_flags.copy(), iface.skipped, iface.last)
        (Ra, Ka, fa, skipped, ev_a), (Rb, Kb, fb, none, ev_b) = out.values()
        assert np.array_equal(Ra, Rb) and np.array_equal(fa, fb)
        assert none == 0 and (skipped > 0) == expect_skips
        assert abs(Ka - Kb).max() == 0.0 and Ka.nnz == Kb.nnz
        assert np.count_nonzero(ev_b.law.sigma_n > 0) > 0  # some contacts carry load
        gone = np.setdiff1d(ev_b.pair_slave, ev_a.pair_slave)
        assert len(gone) == (skipped > 0) * len(gone)
        if expect_skips:
            assert len(gone) > 0  # skipped nodes that the full search makes open pairs
            assert np.all(ev_b.law.sigma_n[np.isin(ev_b.pair_slave, gone)] == 0.0)
    monkeypatch.setattr(type(iface.law), "apart_is_open", False)
    sc.begin_step(U0)
    sc.residual(U0 + motion(1e-5))
    assert iface.skipped == 0


# ------------------------------------------------------------------ 4b: bond quadrature
def _bond_moments(iface, centre_of, tangent_of, key):
    """{bond: (sum w, sum w s, sum w s^2)} of the bonded slaves, ``s`` their distance along
    the bond's tangent from its centre (``centre_of(bond)``, ``tangent_of(bond)``)."""
    out = {}
    X = iface.X[iface.slaves]
    for b in np.unique(key[iface.bonded]):
        sel = iface.bonded & (key == b)
        s_ = (X[sel] - centre_of(b)) @ tangent_of(b)
        w = iface.weights[sel]
        out[int(b)] = (w.sum(), (w * s_).sum(), (w * s_ ** 2).sum())
    return out


@pytest.mark.parametrize("h_contact", [4.0e-5, 5.0e-5])
def test_bonds_integrate_exactly_to_their_second_moment(h_contact):
    """Every disk-disk and disk-platen bond of the macro lattice (bond scatter on, a contact
    mesh whose nodes fall inside the bond and one with nodes on its edges) has the area
    2 lambda t, first moment 0 and second moment (2 lambda)^3 t / 12 about its centre: its
    elastic force and moment under any rigid relative motion are the continuous bond's.
    The tributary weights cut at the bond's edge hold the area only: second moments
    -3 % .. +15 % off for these meshes, and the macro peak moved by ~1 % between contact
    meshes (docs/assemblies.md, "Bond quadrature")."""
    case = load_case(MACRO, [*_macro_sets(), "bodies.specimen.contact.bond_scatter=0.05",
                             f"bodies.specimen.h_contact={h_contact!r}"])
    b = case.bodies["specimen"]
    R, t = b.radius, case.model.thickness
    built = build(case)
    sc = built.scene
    group = sc.bodies[sc.body_index("specimen")]
    C = group.centres
    it = built.contacts["specimen.contacts"][0]
    # the bond sizes' scatter as the build draws it (orchestration.build._make_assembly)
    lam = 0.2 * R * strength_scatter(len(it.pairs), 0.05, b.seed + 1)
    e = C[it.pairs[:, 1]] - C[it.pairs[:, 0]]
    d = np.linalg.norm(e, axis=1)
    cpt = C[it.pairs[:, 0]] + R * e / d[:, None]
    tang = np.stack([-e[:, 1], e[:, 0]], axis=1) / d[:, None]
    mom = _bond_moments(it, lambda k: cpt[k], lambda k: tang[k], it.bond_id)
    assert len(mom) == len(it.pairs)
    for k, (m0, m1, m2) in mom.items():
        A, L = 2 * lam[k] * t, 2 * lam[k]
        assert m0 == pytest.approx(A, rel=1e-12)
        assert abs(m1) <= 1e-12 * A * lam[k]
        assert m2 == pytest.approx(L ** 3 * t / 12.0, rel=1e-10)
    # the tributary weights (bond.weights = "tributary") do not hold the second moment
    trib = build(load_case(MACRO, [*_macro_sets(), "bodies.specimen.contact.bond_scatter=0.05",
                                   f"bodies.specimen.h_contact={h_contact!r}",
                                   'bodies.specimen.contact.bond.weights="tributary"']))
    it_t = trib.contacts["specimen.contacts"][0]
    m2_t = _bond_moments(it_t, lambda k: cpt[k], lambda k: tang[k], it_t.bond_id)
    dev = [m2_t[k][2] / ((2 * lam[k]) ** 3 * t / 12.0) - 1 for k in m2_t]
    assert np.max(np.abs(dev)) > 0.05, (min(dev), max(dev))  # measured: -3 .. +15 %
    # (nor is their area exact where the nodes' tributary lengths are not centred on them:
    # measured 2.2 % off for a few of these bonds)
    off = int(sc.node_offset[sc.body_index("specimen")])
    for name, ny in (("base", -1.0), ("cap", 1.0)):
        ip = built.contacts[name][0]
        disk = (ip.slaves - off) // group.n_local
        mom = _bond_moments(ip, lambda k, ny=ny: C[k] + np.array([0.0, ny * R]),
                            lambda k: np.array([1.0, 0.0]), disk)
        assert len(mom) == NX
        for m0, m1, m2 in mom.values():
            A, L = 2 * 0.2 * R * t, 2 * 0.2 * R
            assert m0 == pytest.approx(A, rel=1e-12)
            assert abs(m1) <= 1e-12 * A * L
            assert m2 == pytest.approx(L ** 3 * t / 12.0, rel=1e-10)


def test_bond_weights_fall_back_where_the_nodes_cannot_hold_the_moments():
    """_moment_weights: nodes that can hold all three moments with positive weights get
    them; else area and centroid (two nodes; three bunched at the ends); a bond that cannot
    have even these with positive weights (every node on one side) keeps its own."""
    from fem_contact.model.assembly import _moment_weights

    t, lam = 1.0e-3, 1.0e-4
    s = np.array([-0.9e-4, -0.3e-4, 0.35e-4, 0.95e-4,    # bond 0: four nodes
                  -0.6e-4, 0.5e-4,                       # bond 1: two
                  -0.99e-4, -0.98e-4, 0.9e-4,            # bond 2: three, bunched
                  -0.9e-4, -0.5e-4, -0.1e-4])            # bond 3: all on one side
    bond = np.repeat([0, 1, 2, 3], [4, 2, 3, 3])
    X = np.stack([s, np.zeros_like(s)], axis=1)
    cen, tan = np.zeros((len(s), 2)), np.tile([1.0, 0.0], (len(s), 1))
    w0 = np.full(len(s), 0.5e-4 * t)
    lam_r = np.full(len(s), lam)
    w = _moment_weights(X, cen, tan, w0, np.ones(len(s), bool), bond, t, lam_r)
    A, I = 2 * lam * t, (2 * lam) ** 3 * t / 12

    def moments(k):
        b = bond == k
        return np.array([w[b].sum(), (w[b] * s[b]).sum(), (w[b] * s[b] ** 2).sum()])

    def held(m, second=True):
        return (abs(m[0] / A - 1) <= 1e-12 and abs(m[1]) <= 1e-12 * A * lam
                and (not second or abs(m[2] / I - 1) <= 1e-10))

    assert np.all(w[bond < 3] > 0)
    assert held(moments(0))
    for k in (1, 2):
        assert held(moments(k), second=False)
    assert abs(moments(2)[2] / I - 1) > 0.1  # the second moment not held
    assert np.array_equal(w[bond == 3], w0[bond == 3])
    # an unbonded node keeps its weight and counts in no moment (bond 0's other three,
    # -0.3, 0.35 and 0.95 of lambda, hold area and centroid)
    bonded = np.ones(len(s), bool)
    bonded[0] = False
    w = _moment_weights(X, cen, tan, w0, bonded, bond, t, lam_r)
    assert w[0] == w0[0]
    b = (bond == 0) & bonded
    assert held([w[b].sum(), (w[b] * s[b]).sum(), (w[b] * s[b] ** 2).sum()], second=False)


# ------------------------------------------------------------------ 5: rigid node map
def test_rigid_node_map():
    built = build(load_case(LATTICE, ['bodies.specimen.model="rigid"']))
    sc = built.scene
    i_b = sc.body_index("specimen")
    group = sc.bodies[i_b]
    assert group.model == "rigid" and group.n_dofs == 3 * group.n_copies
    T = sc.T
    assert T is not None and T.shape == (2 * len(sc.X), sc.n_dofs)
    base, off, n = int(sc.body_offset[i_b]), int(sc.node_offset[i_b]), group.n_local
    N = group.n_copies
    theta = 1e-4
    for k in range(N):
        q = np.zeros(sc.n_dofs)
        q[base + 3 * k + 2] = theta
        Uc = (T @ q).reshape(-1, 2)
        nodes = off + k * n + np.arange(n)
        Xc = group.centres[k]
        rel = sc.X[nodes] - Xc
        np.testing.assert_allclose(Uc[nodes], theta * np.column_stack([-rel[:, 1], rel[:, 0]]),
                                   rtol=0, atol=1e-12 * theta * group.template.radius)
        rest = np.ones(len(sc.X), dtype=bool)
        rest[nodes] = False
        assert not np.any(Uc[rest])  # other disks and the platens' end nodes do not move
        # the output's displacement of every template node of that disk is the same motion
        ud = group.template_displacements(q[base:base + group.n_dofs])
        relt = group.template.body.X
        np.testing.assert_allclose(ud[k], theta * np.column_stack([-relt[:, 1], relt[:, 0]]),
                                   rtol=0, atol=1e-12 * theta * group.template.radius)
        assert not np.any(np.delete(ud, k, axis=0))
        # a translation moves every node of the disk by it
        q[:] = 0.0
        q[base + 3 * k: base + 3 * k + 2] = (2e-6, -1e-6)
        Uc = (T @ q).reshape(-1, 2)
        np.testing.assert_allclose(Uc[nodes], np.tile([2e-6, -1e-6], (n, 1)), rtol=1e-14)
    # T^T: resultant force and moment about each centre
    rng = np.random.default_rng(7)
    f = rng.standard_normal((len(sc.X), 2))
    g = T.T @ f.reshape(-1)
    for k in range(N):
        nodes = off + k * n + np.arange(n)
        rel = sc.X[nodes] - group.centres[k]
        fk = f[nodes]
        want = [fk[:, 0].sum(), fk[:, 1].sum(), (rel[:, 0] * fk[:, 1] - rel[:, 1] * fk[:, 0]).sum()]
        np.testing.assert_allclose(g[base + 3 * k: base + 3 * k + 3], want, rtol=1e-12,
                                   atol=1e-12 * n * group.template.radius)
    # unit x forces on the nodes of one disk: n in x, nothing in y, moment -sum(Y - Y_c)
    k = N - 1
    nodes = off + k * n + np.arange(n)
    f = np.zeros((len(sc.X), 2))
    f[nodes, 0] = 1.0
    g = T.T @ f.reshape(-1)
    rel = sc.X[nodes] - group.centres[k]
    np.testing.assert_allclose(g[base + 3 * k: base + 3 * k + 3], [n, 0.0, -rel[:, 1].sum()],
                               rtol=1e-12, atol=1e-12 * n * group.template.radius)
    assert not np.any(np.delete(g, np.arange(base + 3 * k, base + 3 * k + 3)))
    # the platens' two end nodes share the platen's DOFs: a force on each adds up
    for p in sc.platens:
        f = np.zeros((len(sc.X), 2))
        f[sc.platen_node[p.name]] = [[1.0, 2.0], [3.0, 4.0]]
        g = T.T @ f.reshape(-1)
        np.testing.assert_allclose(g[sc.platen_dofs(p.name)], [4.0, 6.0])


# ------------------------------------------------------------------ 6: bad input
BLOCK = ('bodies.block={type = "block", material = "grain", width = 2.0e-3, height = 1.0e-3, '
         'origin = [0.0, -1.0e-3], h = 2.5e-4}')


@pytest.mark.parametrize("sets, key, words", [
    (["bodies.specimen.window=45.5"], "bodies.specimen.window", "45"),
    (['bodies.specimen.packing="hex"', "bodies.specimen.window=30.5"],
     "bodies.specimen.window", "30"),
    (["bodies.specimen.jitter=1.25e-4"], "bodies.specimen.jitter",
     "quarter of the radius (0.000125 m)"),
    (['bodies.specimen.dirichlet=[{boundary = "bottom", ux = 0.0, uy = 0.0}]'],
     "bodies.specimen.dirichlet", "platens"),
    ([BLOCK, 'contacts.base.master="block.top"'], "contacts.base.master", "platen"),
    ([BLOCK, 'contacts.base.slave="block.bottom"', 'contacts.base.master="specimen.bottom"'],
     "contacts.base.master", "slave"),
], ids=["window_square", "window_hex", "jitter", "dirichlet", "master_body", "assembly_master"])
def test_bad_input_names_the_key(sets, key, words):
    with pytest.raises(CaseError) as exc:
        load_case(LATTICE, sets)
    assert exc.value.key == key, str(exc.value)
    assert words in str(exc.value)


def test_moment_weights_are_refused_where_a_bond_has_tributary_weights():
    """``bond.weights = "moments"`` is for assemblies' bonds: on the micro case's FE disks
    it is an error naming the key, not silently the tributary weights."""
    case = load_case(REPO / "cases" / "tuff_micro_tension.toml",
                     ['contacts.bond.bond.weights="moments"'])
    with pytest.raises(CaseError) as exc:
        build(case)
    assert exc.value.key == "contacts.bond.bond.weights", str(exc.value)
    assert "assemblies" in str(exc.value)


def test_limits_themselves_are_accepted():
    load_case(LATTICE, ["bodies.specimen.window=45.0"])
    load_case(LATTICE, ['bodies.specimen.packing="hex"', "bodies.specimen.window=30.0"])
    # just below R/4 the jitter is allowed; then the bond tolerance (< 4 jitter) is at fault
    with pytest.raises(CaseError) as exc:
        load_case(LATTICE, ["bodies.specimen.jitter=1.2e-4"])
    assert exc.value.key == "bodies.specimen.contact.bond.tolerance"


def test_bonded_platen_contact_must_touch(tmp_path, capsys):
    sets = ["platens.bottom.point=[1.0e-3, -1.0e-4]"]  # 0.1 mm below the bottom row
    case = load_case(LATTICE, sets)  # geometry is only known when built
    with pytest.raises(CaseError) as exc:
        build(case)
    assert exc.value.key == "contacts.base.bond", str(exc.value)
    assert "bottom" in str(exc.value)
    # through the CLI: exit 2, one line naming the key
    capsys.readouterr()
    rc = main(["run", str(LATTICE), "--set", sets[0], "--out", str(tmp_path / "out"),
               "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "contacts.base.bond" in err
    assert "Traceback" not in err
    summary = tmp_path / "out" / "summary.json"
    if summary.exists():  # if a summary is written, it says the run did not complete
        assert json.loads(summary.read_text())["status"] != "completed"


# ------------------------------------------------------------------ compiled bonds
def test_the_bonds_compiled_pass_is_the_numpy_evaluation_bit_for_bit():
    """6 x 12 rigid disks of the macro specimen: the bonds evaluated in one compiled pass
    (``ContactInterface._bonds_fused``: the law, its trial history written in place, the
    residual vectors) give the residual, the tangent, the state flags and every trial
    history field of the numpy evaluation (``FEM_CONTACT_JIT=0``) bit for bit: at an
    elastic state, at random motions that make bonds yield, soften and break (every branch),
    after committing such a history, and with breakage frozen."""
    from fem_contact.interfaces.bench_specimen import MACRO, elastic_state, specimen_overrides
    from fem_contact.kernels import elastoplastic_jit as jit

    case = load_case(MACRO, specimen_overrides(6, 12) + ["output.vtk=false"])
    sc, free, U_el, _ = elastic_state(case)
    spec = [i for i in sc.interfaces if i.name == "specimen.contacts"][0]
    assert spec._fused(spec.law)
    # every slave node bonded: the compiled passes write the trial history they make
    # without a copy of the committed one to overwrite (ContactInterface.evaluate)
    assert all(not len(i._tied_pairs().free) for i in sc.interfaces)
    rng = np.random.default_rng(3)

    def evaluate(U, compiled):
        prev = jit.ENABLED
        try:
            jit.ENABLED = compiled
            R, K, info = sc.residual(U)
        finally:
            jit.ENABLED = prev
        K = K.tocsr().copy()
        return (R, K, info["changes"], info["signature"],
                [i._last_flags.copy() for i in sc.interfaces],
                [{k: v.copy() for k, v in i._trial_state.items()} for i in sc.interfaces],
                [(i.last.law.sigma_n.copy(), i.last.law.D.copy(), i.last.res.copy(),
                  i.last.kin.g.copy(), i.last.kin.s.copy()) for i in sc.interfaces])

    def same(a, b):
        (Ra, Ka, ca, sa, fa, ta, la), (Rb, Kb, cb, sb, fb, tb, lb) = a, b
        assert Ra.view(np.uint64).tolist() == Rb.view(np.uint64).tolist()
        assert np.array_equal(Ka.indptr, Kb.indptr) and np.array_equal(Ka.indices, Kb.indices)
        assert np.array_equal(Ka.data.view(np.uint64), Kb.data.view(np.uint64))
        assert (ca, sa) == (cb, sb)
        for x, y in zip(fa, fb, strict=True):
            assert np.array_equal(x, y)
        for x, y in zip(ta, tb, strict=True):
            assert list(x) == list(y)
            for k in x:
                assert np.array_equal(x[k].view(np.uint64), y[k].view(np.uint64)), k
        for x, y in zip(la, lb, strict=True):
            for u, v in zip(x, y, strict=True):
                assert np.array_equal(u.view(np.uint64), v.view(np.uint64))

    kinds = set()
    for amp, commit, frozen in ((0.0, False, False), (1e-10, True, False), (3e-10, False, True),
                                (2e-9, True, False), (2e-9, False, False)):
        U = U_el.copy()
        U[free] += amp * rng.standard_normal(len(free))
        sc.freeze_breakage(frozen)
        flags0 = sc.last_flags()
        broke0 = [i.broke_in_step.copy() for i in sc.interfaces]
        a = evaluate(U, False)
        sc.set_last_flags(flags0)  # the second counts its changes from the same flags
        for i, bb in zip(sc.interfaces, broke0, strict=True):
            i.broke_in_step[:] = bb
        b = evaluate(U, True)
        same(a, b)
        kinds |= set(np.unique(spec.last.law.flags).tolist())
        if commit:
            sc.commit()
            sc.begin_step(U)
    sc.freeze_breakage(False)
    # the branches were there: yielding in the normal direction, slip, broken bonds
    from fem_contact.kernels.laws import FLAG_BROKEN, FLAG_SLIP, FLAG_YIELD_N

    flags = np.bitwise_or.reduce(np.array(sorted(kinds), dtype=np.uint8))
    assert flags & FLAG_YIELD_N and flags & FLAG_SLIP and flags & FLAG_BROKEN


def test_bench_residual_table_times_compiled_and_numpy():
    """`fem-contact bench residual` on 6 x 12 rigid disks: both evaluations timed, the
    compiled one counted in the contact time; the tangent pattern's build timed, with
    fewer distinct entries than contact values (the rigid disks' T sums them)."""
    from fem_contact.interfaces.bench_specimen import bench_residual

    text = bench_residual(("rigid",), 6, 12, repeat=3)
    first, second = text.split("\n\n")
    rows = [r.strip("|").split("|") for r in first.splitlines()[2:]]
    assert len(rows) == 4  # elastic and generic, with and without the tangent
    for r in rows:
        assert float(r[5]) > 0 and float(r[9]) > 0 and float(r[10]) > 0
    (build,) = [r.strip("|").split("|") for r in second.splitlines()[2:]]  # the pattern's
    assert build[0].strip() == "rigid" and int(build[2]) > int(build[3]) > 0
    assert float(build[4]) > 0


def test_bench_specimen_alternates_rounds_and_takes_medians():
    """`fem-contact bench specimen --repeat 2` on 4 x 8 rigid disks: two rounds of the
    shipped compression in subprocesses, the wall time and the share outside the solve
    their medians (of every round's own summary), the same path in both rounds (the runs
    are deterministic); a --case that is not shipped is bad input naming the option."""
    import statistics

    from fem_contact.errors import CaseError
    from fem_contact.interfaces import bench_specimen as bs

    (row,) = bs.bench_specimen(("tuff_macro_compression",), ("rigid",), vtk=False, repeat=2,
                               size=(4, 8))
    assert row["runs"] == 2 and row["status"] == "completed" and row["same_path"]
    assert row["dofs"] == 3 * 32 + 4  # 32 disks and the platens' prescribed motion
    assert row["wall"] == statistics.median(row["walls"]) and all(w > 0 for w in row["walls"])
    assert row["outside"] == statistics.median(row["outsides"])
    assert all(0.0 < o < 1.0 for o in row["outsides"])
    assert 0.0 < row["split"]["linear_solve"] < row["wall"]
    (line,) = bs.specimen_table([row]).splitlines()[2:]
    cells = [c.strip() for c in line.strip("|").split("|")]
    assert cells[:5] == ["tuff_macro_compression", "rigid", "100", "completed", "2"]
    assert cells[-1] == "yes"
    with pytest.raises(CaseError, match="--case.*'no_such_case'"):
        bs.bench_specimen(("no_such_case",), ("rigid",))
    with pytest.raises(CaseError, match="--case.*'no_such_case'"):
        bs.bench_contact_mesh("no_such_case")


def test_bench_with_a_case_that_is_not_shipped_is_bad_input(capsys):
    """`fem-contact bench specimen|contact_mesh --case NAME` with no cases/NAME.toml: exit 2
    and one line naming the option (it was a traceback of the subprocess' error)."""
    from fem_contact.interfaces.cli import main

    for name in ("specimen", "contact_mesh"):
        assert main(["bench", name, "--case", "no_such_case", "--quick"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "--case" in err[0] and "no_such_case" in err[0]


def test_bench_snapshot_stores_the_condensed_displacements():
    """`fem-contact bench snapshot` on 6 x 12 disks: a row per model, file and threshold;
    at the shipped threshold the condensed disks' bodies file stores its padded
    displacements (a larger file than at 0.9, where they were compressed); the rigid
    disks' bodies file (no padded float field that fills it) is the same size at both."""
    from fem_contact.interfaces import vtu
    from fem_contact.interfaces.bench_specimen import bench_snapshot

    text = bench_snapshot(("rigid", "condensed"), 6, 12, repeat=1,
                          thresholds=(0.9, vtu.INCOMPRESSIBLE))
    rows = [r.strip("|").split("|") for r in text.splitlines()[2:]]
    assert len(rows) == 8
    size = {(r[0].strip(), r[1].strip(), float(r[3])): float(r[6]) for r in rows}
    assert all(float(r[4]) > 0 and float(r[5]) > 0 for r in rows)
    th = float(f"{vtu.INCOMPRESSIBLE:.2f}")
    assert size["condensed", "bodies", th] > 1.1 * size["condensed", "bodies", 0.9]
    assert size["rigid", "bodies", th] == pytest.approx(size["rigid", "bodies", 0.9], rel=0.02)


def test_the_glue_compiled_pass_is_the_tied_law_bit_for_bit():
    """``elastoplastic_jit.tied`` (the glued platens' bonds in one pass) against
    ``TiedPenalty.update`` and ``nts.element_vectors``' residual on random pairs, bonded and
    not, in tension and compression: every output bit for bit."""
    from fem_contact.kernels import elastoplastic_jit as jit
    from fem_contact.kernels import nts
    from fem_contact.kernels.laws import TiedPenalty

    if not jit.AVAILABLE:
        pytest.skip("numba not installed")
    rng = np.random.default_rng(5)
    m = 400
    law = TiedPenalty(E_n=7.152e15, E_t=8.448e13, l_n=1.0, l_t=1.0)
    pdofs = rng.integers(0, 3 * m, size=(m, 6))  # DOFs shared by pairs, as in a scene
    U = 1e-9 * rng.standard_normal(3 * m)
    dg, ds = rng.standard_normal((m, 6)), rng.standard_normal((m, 6))
    w = rng.uniform(1e-7, 1e-6, m)
    idx = np.sort(rng.choice(2 * m, m, replace=False))
    bonded = (rng.random(2 * m) < 0.5).astype(float)
    st = {"eps_t": rng.standard_normal(2 * m), "eps_t_p": rng.standard_normal(2 * m),
          "bonded": bonded}
    t_eps_t, t_etp = st["eps_t"].copy(), st["eps_t_p"].copy()
    gd, sd, sig, tau = np.empty(m), np.empty(m), np.empty(m), np.empty(m)
    D, res = np.empty((m, 2, 2)), np.empty((m, 6))
    flags, lin = np.empty(m, dtype=np.uint8), np.empty(m, dtype=bool)
    rc = np.zeros(3 * m)
    jit.tied(U, pdofs, law.l_n, law.l_t, idx, bonded, law.E_n, law.E_t, w, dg, ds, gd, sd,
             sig, tau, D, flags, lin, res, t_eps_t, t_etp, True, rc)

    u6 = U[pdofs]
    gd0, sd0 = jit.dot_rows(dg, u6), jit.dot_rows(ds, u6)
    out = law.update(-gd0 / law.l_n, sd0 / law.l_t, {k: v[idx] for k, v in st.items()})
    z = np.zeros(m)
    kin = nts.Kinematics(z, z, sd0, np.zeros((m, 2)), np.zeros((m, 2)), z, dg, ds, None, None,
                         fixed=np.ones(m, dtype=bool))
    res0 = nts.element_vectors(kin, out.sigma_n, out.tau, out.D, w, law.l_n, law.l_t,
                               tangent=False)[0]
    E, G = law.linear_moduli()
    lin0 = (out.D[:, 0, 0] == E) & (out.D[:, 1, 1] == G) & (out.D[:, 0, 1] == 0) & (
        out.D[:, 1, 0] == 0)

    def bits(a):
        return np.ascontiguousarray(a, dtype=float).view(np.uint64).tolist()

    assert bits(gd) == bits(gd0) and bits(sd) == bits(sd0)
    assert bits(sig) == bits(out.sigma_n) and bits(tau) == bits(out.tau)
    assert bits(D) == bits(out.D) and bits(res) == bits(res0)
    rc0 = np.zeros(3 * m)
    np.add.at(rc0, pdofs.reshape(-1), res0.reshape(-1))  # the scene's scatter
    assert bits(rc) == bits(rc0)
    assert flags.tolist() == out.flags.tolist() and lin.tolist() == lin0.tolist()
    assert bits(t_eps_t[idx]) == bits(out.state["eps_t"])
    assert bits(t_etp[idx]) == bits(out.state["eps_t_p"])
    assert 0 < lin.sum() < m and (sig > 0).any() and (sig < 0).any() and (sig == 0).any()


def test_contact_mesh_bench_measures_against_the_finest():
    """``bench contact_mesh``'s measures on synthetic curves: the post-peak strains where
    the stress first falls below each fraction of its peak (NaN where it does not), the
    ascending branch's deviation, and the table's row against the finest mesh."""
    from fem_contact.interfaces import bench_specimen as bs

    eps = np.linspace(0.0, 2.0, 201)
    sig = np.where(eps <= 1.0, eps, 2.0 - eps)  # peak 1 at 1, then down to 0
    post = bs.post_peak_strains(eps, sig, (0.855, 0.505))
    assert post[0] == pytest.approx(1.15, abs=1e-9) and post[1] == pytest.approx(1.50, abs=1e-9)
    assert np.isnan(bs.post_peak_strains(eps[:120], sig[:120], (0.5,))[0])
    assert bs.ascending_deviation(eps, sig, eps, sig) == 0.0
    assert bs.ascending_deviation(eps, 1.01 * sig, eps, sig) == pytest.approx(0.0095, rel=1e-2)
    row = {"h": 4e-5, "nodes": {"base": 150, "specimen.contacts": 15750}, "status": "completed",
           "wall": 30.0, "steps": 300, "iterations": 1000, "peak": 0.2019e6,
           "peak_dev": 3e-4, "eps_peak_dev": 5e-4, "branch_dev": 0.0, "post": post,
           "post_dev": 0.1}
    line = bs.contact_mesh_table([row]).splitlines()[-1]
    assert "| 4e-05 | 15750 | completed | 30.0 | 300 | 1000 | 0.20190 | +0.03% |" in line
