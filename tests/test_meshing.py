"""Meshing (gmsh) and mesh I/O (meshio -> skfem): fem_contact.model.meshing / mesh_io."""

from __future__ import annotations

import os
from pathlib import Path

import meshio
import numpy as np
import pytest
import skfem
from skfem import Basis, ElementTriP1, ElementTriP2, Functional, asm

from fem_contact.errors import MeshError
from fem_contact.model import meshing
from fem_contact.model.mesh_io import (
    load_mesh,
    oriented_facets,
    require_boundaries,
    translated,
)
from fem_contact.model.meshing import Arc, Refine, block_mesh, disk_mesh

EXAMPLE = Path(__file__).resolve().parents[1] / "meshes" / "example_square.inp"

R = 1.0
H = 0.1
ARCS = (Arc("top", 60.0, 120.0), Arc("wrap", 330.0, 30.0), Arc("inner", 90.0, 100.0))


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("mesh_cache")


@pytest.fixture(scope="module", params=[1, 2], ids=["P1", "P2"])
def disk(request, cache):
    return load_mesh(disk_mesh(R, H, arcs=ARCS, order=request.param, cache_dir=cache))


@pytest.fixture(scope="module", params=[1, 2], ids=["P1", "P2"])
def block(request, cache):
    return load_mesh(block_mesh(2.0, 0.5, 0.1, order=request.param, cache_dir=cache))


# --------------------------------------------------------------------------- helpers


def signed_areas(mesh):
    p, t = mesh.p, mesh.t
    a, b, c = p[:, t[0]], p[:, t[1]], p[:, t[2]]
    return 0.5 * ((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]))


def min_angle_deg(mesh):
    p, t = mesh.p, mesh.t
    out = np.inf
    for i in range(3):
        a, b, c = p[:, t[i]], p[:, t[(i + 1) % 3]], p[:, t[(i + 2) % 3]]
        u, v = b - a, c - a
        cos = (u * v).sum(0) / np.hypot(*u) / np.hypot(*v)
        out = min(out, np.degrees(np.arccos(np.clip(cos, -1, 1))).min())
    return out


def facet_nodes(mesh, name):
    """All nodes (vertices, and midside nodes for P2) of a named boundary."""
    rows = oriented_facets(mesh, mesh.boundaries[name])
    return mesh.p[:, rows.ravel()]


def area(mesh):
    elem = ElementTriP2() if isinstance(mesh, skfem.MeshTri2) else ElementTriP1()

    @Functional
    def one(w):
        return 1.0 + 0.0 * w.x[0]

    return asm(one, Basis(mesh, elem))


def in_arc(angle_deg, start, end, tol=1e-6):
    length = (end - start) % 360.0
    return ((angle_deg - start + tol) % 360.0) <= length + 2 * tol


def edge_lengths(mesh):
    p, f = mesh.p, mesh.facets
    return np.hypot(*(p[:, f[1]] - p[:, f[0]])), 0.5 * (p[:, f[0]] + p[:, f[1]])


# --------------------------------------------------------------------------- caching


def test_cache_reuses_file_without_remeshing(tmp_path, monkeypatch):
    path = disk_mesh(R, 0.2, arcs=ARCS, cache_dir=tmp_path / "new" / "dir")
    assert path.is_file() and path.parent == tmp_path / "new" / "dir"
    mtime = path.stat().st_mtime_ns

    def no_gmsh(*args, **kwargs):
        raise AssertionError("re-meshed a cached shape")

    monkeypatch.setattr(meshing, "_run_gmsh", no_gmsh)
    again = disk_mesh(R, 0.2, arcs=ARCS, cache_dir=tmp_path / "new" / "dir")
    assert again == path
    assert path.stat().st_mtime_ns == mtime
    # no temporary files left behind
    assert [p.name for p in path.parent.iterdir()] == [path.name]
    # a different parameter is a different file (and must mesh)
    with pytest.raises(AssertionError, match="re-meshed"):
        disk_mesh(R, 0.2, arcs=ARCS, order=2, cache_dir=tmp_path / "new" / "dir")
    with pytest.raises(AssertionError, match="re-meshed"):
        disk_mesh(R, 0.2, arcs=ARCS[:1], cache_dir=tmp_path / "new" / "dir")


def test_meshing_is_deterministic(tmp_path):
    kw = dict(arcs=ARCS, refine=(Refine((0.0, -R), 0.02, 0.05, 0.3),))
    a = load_mesh(disk_mesh(R, 0.15, cache_dir=tmp_path / "a", **kw))
    b = load_mesh(disk_mesh(R, 0.15, cache_dir=tmp_path / "b", **kw))
    assert np.array_equal(a.p, b.p) and np.array_equal(a.t, b.t)
    for name in a.boundaries:
        assert np.array_equal(a.boundaries[name], b.boundaries[name])


def test_meshing_prints_nothing(tmp_path, capfd):
    load_mesh(disk_mesh(R, 0.2, arcs=ARCS, order=2, cache_dir=tmp_path))
    load_mesh(block_mesh(1.0, 1.0, 0.2, cache_dir=tmp_path))
    out, err = capfd.readouterr()
    assert out == "" and err == ""


def test_gmsh_session_of_caller_is_kept(tmp_path):
    import gmsh

    gmsh.initialize(readConfigFiles=False, interruptible=False)
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.model.add("users_model")
        disk_mesh(R, 0.3, cache_dir=tmp_path)
        assert gmsh.isInitialized()
        assert gmsh.model.getCurrent() == "users_model"
    finally:
        gmsh.finalize()


# --------------------------------------------------------------------------- geometry


def test_disk_arcs_are_on_the_right_curve(disk):
    b = disk.boundaries
    assert set(b) == {"top", "wrap", "inner", "rest", "surface"}
    for arc in ARCS:
        xy = facet_nodes(disk, arc.name)
        assert np.allclose(np.hypot(*xy), R, atol=1e-12)
        ang = np.degrees(np.arctan2(xy[1], xy[0])) % 360.0
        assert np.all(in_arc(ang, arc.start, arc.end)), arc.name
        # the facets cover the arc: chord lengths add up to (nearly) the arc length
        rows = oriented_facets(disk, b[arc.name])
        chord = np.hypot(*(disk.p[:, rows[:, -1]] - disk.p[:, rows[:, 0]])).sum()
        arc_len = np.radians((arc.end - arc.start) % 360.0) * R
        assert chord == pytest.approx(arc_len, rel=2e-3)
    # overlapping arcs: "inner" lies inside "top"
    assert set(b["inner"]) <= set(b["top"])
    # "rest" is the complement of the arcs; "surface" is the whole boundary
    named = set(b["top"]) | set(b["wrap"])
    assert not named & set(b["rest"])
    assert named | set(b["rest"]) == set(b["surface"])
    assert np.array_equal(np.sort(b["surface"]), np.sort(disk.boundary_facets()))
    rest = np.degrees(np.arctan2(*facet_nodes(disk, "rest")[::-1])) % 360.0
    assert np.all(in_arc(rest, 30.0, 60.0) | in_arc(rest, 120.0, 330.0))


def test_disk_p2_midside_nodes_on_the_circle(disk):
    rows = oriented_facets(disk, disk.boundaries["surface"])
    if isinstance(disk, skfem.MeshTri2):
        assert rows.shape[1] == 3
        nv = disk.t.max() + 1
        assert np.all(rows[:, 1] >= nv)  # midside nodes come after the vertices
        mid = disk.p[:, rows[:, 1]]
        assert np.allclose(np.hypot(*mid), R, atol=1e-12)
        # and not at the chord midpoint
        chord_mid = 0.5 * (disk.p[:, rows[:, 0]] + disk.p[:, rows[:, 2]])
        assert np.all(np.hypot(*chord_mid) < R - 1e-4)
    else:
        assert rows.shape[1] == 2


def test_triangles_ccw_and_facets_oriented_outward(disk, block):
    for mesh in (disk, block):
        assert np.all(signed_areas(mesh) > 0)
        rows = oriented_facets(mesh, mesh.boundaries["surface"])
        t = mesh.p[:, rows[:, -1]] - mesh.p[:, rows[:, 0]]
        n = np.array([t[1], -t[0]])  # right-hand normal = outward
        mid = 0.5 * (mesh.p[:, rows[:, -1]] + mesh.p[:, rows[:, 0]])
        centre = mesh.p.mean(axis=1, keepdims=True)
        assert np.all((n * (mid - centre)).sum(axis=0) > 0)


def test_block_sides(block):
    w, hgt = 2.0, 0.5
    b = block.boundaries
    assert {"bottom", "right", "top", "left", "surface"} <= set(b)
    checks = {"bottom": (1, 0.0), "right": (0, w), "top": (1, hgt), "left": (0, 0.0)}
    for name, (axis, value) in checks.items():
        xy = facet_nodes(block, name)
        assert np.allclose(xy[axis], value, atol=1e-12), name
        length = np.hypot(
            *(block.p[:, block.facets[1, b[name]]] - block.p[:, block.facets[0, b[name]]])
        ).sum()
        assert length == pytest.approx(w if axis == 1 else hgt, rel=1e-12), name
    sides = np.concatenate([b[n] for n in checks])
    assert len(set(sides)) == len(sides)
    assert np.array_equal(np.sort(sides), np.sort(b["surface"]))
    assert np.array_equal(np.sort(b["surface"]), np.sort(block.boundary_facets()))


def test_mesh_quality(disk, block):
    assert min_angle_deg(disk) > 25.0
    assert min_angle_deg(block) > 25.0


def test_disk_area_p2_much_closer_than_p1(cache):
    exact = np.pi * R**2
    p1 = load_mesh(disk_mesh(R, 0.2, cache_dir=cache, order=1))
    p2 = load_mesh(disk_mesh(R, 0.2, cache_dir=cache, order=2))
    assert isinstance(p1, skfem.MeshTri1) and not isinstance(p1, skfem.MeshTri2)
    assert isinstance(p2, skfem.MeshTri2)
    e1, e2 = abs(area(p1) - exact), abs(area(p2) - exact)
    assert e1 < 0.01 * exact  # polygon inscribed in the circle
    assert area(p1) < exact
    assert e2 < 1e-3 * e1


def test_grading_near_and_far(cache):
    point, h_fine = (0.0, -R), 0.01
    mesh = load_mesh(
        disk_mesh(R, H, refine=(Refine(point, h_fine, radius=0.05, growth=0.5),), cache_dir=cache)
    )
    length, mid = edge_lengths(mesh)
    dist = np.hypot(mid[0] - point[0], mid[1] - point[1])
    near, far = length[dist < 0.05], length[dist > 0.6]
    assert near.size > 10 and far.size > 10
    assert 0.6 * h_fine < near.mean() < 1.5 * h_fine
    assert 0.7 * H < far.mean() < 1.3 * H
    # the refinement also refines the boundary there
    b_len = edge_lengths(mesh)[0][mesh.boundaries["surface"]]
    b_mid = edge_lengths(mesh)[1][:, mesh.boundaries["surface"]]
    b_near = b_len[np.hypot(b_mid[0] - point[0], b_mid[1] - point[1]) < 0.05]
    assert b_near.size >= 5 and b_near.max() < 1.5 * h_fine


# --------------------------------------------------------------------------- copies


def test_translated_copies_share_the_cached_mesh(cache):
    path = disk_mesh(R, H, arcs=ARCS, order=2, cache_dir=cache)
    assert disk_mesh(R, H, arcs=ARCS, order=2, cache_dir=cache) == path
    base = load_mesh(path)
    assert load_mesh(path) is base  # one mesh per file
    p0 = base.p.copy()
    moved = translated(base, (3.0, -2.0))
    assert type(moved) is type(base)
    assert np.allclose(moved.p, p0 + np.array([[3.0], [-2.0]]))
    assert np.array_equal(base.p, p0)  # the original is untouched
    assert np.array_equal(moved.t, base.t)
    assert moved.boundaries.keys() == base.boundaries.keys()
    for name in base.boundaries:
        assert np.array_equal(moved.boundaries[name], base.boundaries[name])
    xy = facet_nodes(moved, "top") - np.array([[3.0], [-2.0]])
    assert np.allclose(np.hypot(*xy), R)
    assert area(moved) == pytest.approx(area(base), rel=1e-12)
    with pytest.raises(MeshError):
        translated(base, (1.0, 2.0, 3.0))


# --------------------------------------------------------------------------- other files


def test_shipped_example_mesh():
    mesh = load_mesh(EXAMPLE)
    assert isinstance(mesh, skfem.MeshTri1)
    assert mesh.p.shape == (2, 25)  # unused node dropped, z stripped
    assert mesh.t.shape == (3, 32)
    assert np.all(signed_areas(mesh) > 0)  # half were written clockwise
    assert area(mesh) == pytest.approx(1.0)
    checks = {"bottom": (1, 0.0), "right": (0, 1.0), "top": (1, 1.0), "left": (0, 0.0)}
    for name, (axis, value) in checks.items():
        assert len(mesh.boundaries[name]) == 4
        assert np.allclose(facet_nodes(mesh, name)[axis], value), name
    assert len(mesh.boundaries["surface"]) == 16
    require_boundaries(mesh, ["top", "bottom"], EXAMPLE)


def test_integer_tags_and_field_data_names(tmp_path):
    """A format without cell sets: tags on line cells (gmsh MSH 2.2, names in field_data)."""
    src = meshio.read(EXAMPLE)
    lines = src.cells_dict["line"]
    tri = src.cells_dict["triangle"]
    tags = np.repeat([1, 2, 3, 4], 4)
    cells = [("triangle", tri), ("line", lines), ("line", lines)]  # "surface" repeated
    cell_data = {
        "gmsh:physical": [np.full(len(tri), 1), tags, np.full(len(lines), 5)],
        "gmsh:geometrical": [np.full(len(tri), 1), tags, np.full(len(lines), 5)],
    }
    field = {
        "bottom": np.array([1, 1]),
        "right": np.array([2, 1]),
        "top": np.array([3, 1]),
        "left": np.array([4, 1]),
        "surface": np.array([5, 1]),
        "domain": np.array([1, 2]),
    }
    path = tmp_path / "square22.msh"
    meshio.Mesh(src.points, cells, cell_data=cell_data, field_data=field).write(
        path, file_format="gmsh22", binary=False
    )
    mesh = load_mesh(path)
    assert set(mesh.boundaries) == {"bottom", "right", "top", "left", "surface"}
    assert np.allclose(facet_nodes(mesh, "top")[1], 1.0)
    assert len(mesh.boundaries["surface"]) == 16
    # unnamed tags (e.g. VTU, which keeps cell data but no names) are named by number
    vtu = tmp_path / "square.vtu"
    meshio.Mesh(
        src.points,
        [("triangle", tri), ("line", lines)],
        cell_data={"boundary": [np.zeros(len(tri), int), tags]},
    ).write(vtu)
    mesh = load_mesh(vtu)
    assert set(mesh.boundaries) == {"1", "2", "3", "4"}
    assert np.allclose(facet_nodes(mesh, "3")[1], 1.0)


def test_skfem_written_file_round_trips(tmp_path, disk):
    from skfem.io.meshio import to_file

    path = tmp_path / "disk.vtu"
    to_file(disk, path)
    back = load_mesh(path)
    assert type(back) is type(disk)
    assert np.allclose(back.p, disk.p)
    for name in ("top", "wrap", "surface"):
        a = np.sort(disk.facets[:, disk.boundaries[name]], axis=0)
        b = np.sort(back.facets[:, back.boundaries[name]], axis=0)
        assert np.array_equal(a[:, np.lexsort(a)], b[:, np.lexsort(b)])


def test_clockwise_p2_file_is_reoriented(tmp_path, cache):
    src = meshio.read(disk_mesh(R, 0.2, arcs=ARCS, order=2, cache_dir=cache))
    tri6 = src.cells_dict["triangle6"]
    cw = tri6[:, [0, 2, 1, 5, 4, 3]]  # same triangles, clockwise, midsides permuted to match
    lines = np.concatenate([b.data for b in src.cells if b.type == "line3"])
    path = tmp_path / "cw.vtu"
    meshio.Mesh(src.points, [("triangle6", cw), ("line3", lines)]).write(path)
    mesh = load_mesh(path)
    assert isinstance(mesh, skfem.MeshTri2)
    assert np.all(signed_areas(mesh) > 0)
    assert area(mesh) == pytest.approx(np.pi * R**2, rel=1e-5)
    # each facet's midside node is that facet's own (close to its chord midpoint)
    f = mesh.facets
    chord_mid = 0.5 * (mesh.p[:, f[0]] + mesh.p[:, f[1]])
    mid = mesh.p[:, mesh.dofs.facet_dofs[0]]
    length = np.hypot(*(mesh.p[:, f[1]] - mesh.p[:, f[0]]))
    assert np.all(np.hypot(*(mid - chord_mid)) < 0.05 * length)


def test_order_conversion(cache):
    p2_file = disk_mesh(R, 0.2, arcs=ARCS, order=2, cache_dir=cache)
    p2 = load_mesh(p2_file)
    as_p1 = load_mesh(p2_file, order=1)
    assert type(as_p1) is skfem.MeshTri1
    assert as_p1.p.shape[1] == p2.t.max() + 1
    assert np.allclose(as_p1.p, p2.p[:, : as_p1.p.shape[1]])
    assert len(as_p1.boundaries["top"]) == len(p2.boundaries["top"])
    as_p2 = load_mesh(disk_mesh(R, 0.2, cache_dir=cache), order=2)
    assert isinstance(as_p2, skfem.MeshTri2)
    rows = oriented_facets(as_p2, as_p2.boundaries["surface"])
    mid = as_p2.p[:, rows[:, 1]]
    assert np.allclose(mid, 0.5 * (as_p2.p[:, rows[:, 0]] + as_p2.p[:, rows[:, 2]]))


# --------------------------------------------------------------------------- errors


def test_missing_file():
    with pytest.raises(MeshError, match="not found") as exc:
        load_mesh("/nonexistent/dir/mesh.msh")
    assert exc.value.key == "/nonexistent/dir/mesh.msh"


@pytest.mark.parametrize(
    "name, content",
    [
        ("junk.msh", "this is not a mesh\n"),
        ("junk.vtu", "<xml>no</xml>"),
        ("empty.msh", ""),
        ("mesh.unknownext", "1 2 3\n"),
    ],
)
def test_foreign_content(tmp_path, capfd, name, content):
    path = tmp_path / name
    path.write_text(content)
    with pytest.raises(MeshError, match="cannot read") as exc:
        load_mesh(path)
    assert exc.value.key == str(path)
    assert str(path) in str(exc.value)
    out, err = capfd.readouterr()
    assert out == "" and err == ""  # meshio's own printing is swallowed


def test_no_triangles(tmp_path):
    path = tmp_path / "quads.vtu"
    pts = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    meshio.Mesh(pts, [("quad", np.array([[0, 1, 2, 3]]))]).write(path)
    with pytest.raises(MeshError, match="no triangles") as exc:
        load_mesh(path)
    assert exc.value.key == str(path)


def test_not_planar(tmp_path):
    path = tmp_path / "bent.vtu"
    pts = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.5]])
    meshio.Mesh(pts, [("triangle", np.array([[0, 1, 2]]))]).write(path)
    with pytest.raises(MeshError, match="not planar"):
        load_mesh(path)


def test_boundary_cells_not_matching_triangles(tmp_path):
    src = meshio.read(EXAMPLE)
    tri = src.cells_dict["triangle"]
    edges = {tuple(sorted(e)) for t in tri for e in ((t[0], t[1]), (t[1], t[2]), (t[0], t[2]))}
    bad = np.array([[1, 5]])  # the other diagonal of the first square cell
    assert (1, 5) not in edges
    path = tmp_path / "bad.inp"
    meshio.Mesh(
        src.points,
        [("triangle", tri), ("line", bad)],
        cell_sets={"oops": [np.array([], int), np.array([0])]},
    ).write(path)
    with pytest.raises(MeshError, match="'oops'.*not edges") as exc:
        load_mesh(path)
    assert exc.value.key == str(path)


def test_required_boundary_missing():
    mesh = load_mesh(EXAMPLE)
    with pytest.raises(MeshError, match="'contact'.*has: bottom") as exc:
        require_boundaries(mesh, ["top", "contact"], EXAMPLE)
    assert exc.value.key == str(EXAMPLE)
    assert str(EXAMPLE) in str(exc.value)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(arcs=(Arc("a", 10.0, 10.0),)), "zero length"),
        (dict(arcs=(Arc("surface", 0.0, 90.0),)), "reserved"),
        (dict(arcs=(Arc("a", 0.0, 90.0), Arc("a", 90.0, 180.0))), "duplicate"),
        (dict(arcs=(Arc("has space", 0.0, 90.0),)), "arc name"),
        (dict(refine=(Refine((0.0, 0.0), 0.5, 0.1, 0.1),)), "larger than"),
        (dict(refine=(Refine((0.0, 0.0), 0.01, -1.0, 0.1),)), "non-negative"),
        (dict(order=3), "order"),
    ],
)
def test_bad_mesh_parameters(tmp_path, kwargs, match):
    with pytest.raises(MeshError, match=match):
        disk_mesh(R, 0.2, cache_dir=tmp_path, **kwargs)
    assert not any(tmp_path.iterdir())


def test_bad_size(tmp_path):
    with pytest.raises(MeshError, match="positive"):
        disk_mesh(-1.0, 0.2, cache_dir=tmp_path)
    with pytest.raises(MeshError, match="positive"):
        block_mesh(1.0, 1.0, 0.0, cache_dir=tmp_path)


def test_full_circle_arc_and_wrapping_forms(tmp_path):
    full = load_mesh(disk_mesh(R, 0.3, arcs=(Arc("all", 45.0, 405.0),), cache_dir=tmp_path))
    assert "rest" not in full.boundaries
    assert np.array_equal(full.boundaries["all"], full.boundaries["surface"])
    # 330 -> 30 and 330 -> 390 are the same arc (same cache file)
    a = disk_mesh(R, 0.3, arcs=(Arc("w", 330.0, 30.0),), cache_dir=tmp_path)
    b = disk_mesh(R, 0.3, arcs=(Arc("w", 330.0, 390.0),), cache_dir=tmp_path)
    assert a == b
    assert os.path.getsize(a) > 0
