"""Mesh files -> scikit-fem meshes (the only module that imports meshio).

:func:`load_mesh` reads any file meshio reads and returns a :class:`skfem.MeshTri`
(3-node triangles) or :class:`skfem.MeshTri2` (6-node, isoparametric, curved boundaries).

Representation (the contract other modules rely on):

* ``mesh.p``: ``(2, n_nodes)`` node coordinates, z dropped, no unused nodes. For P2 the
  nodes are the vertices first, then one node per facet: the midside node of facet ``f`` is
  ``mesh.dofs.facet_dofs[0, f]`` (= ``n_vertices + f``).
* ``mesh.t``: ``(3, n_elements)`` vertex indices, counter-clockwise (positive area), also for
  P2 (whose full 6-node connectivity is ``mesh.dofs.element_dofs``).
* ``mesh.boundaries``: ``dict`` name -> sorted ``int64`` array of facet indices (columns of
  ``mesh.facets``), one entry per named group of line cells in the file. A line cell may be
  in several groups (e.g. a disk's ``"top"`` and ``"surface"``).
  :func:`oriented_facets` turns facet indices into node chains oriented counter-clockwise
  around the body (body on the left).

Boundary names come, in this order of preference, from: named cell sets of line cells (gmsh
MSH 4 physical groups, and any format whose reader gives cell sets); integer cell data on
line cells (``gmsh:physical`` or another integer array, e.g. ``medit:ref``, ``boundary``)
with names from ``field_data`` (``name -> [tag, dim]``, gmsh's convention) or, unnamed, the
tag as a string; and scikit-fem's own ``skfem:b:NAME`` cell data (files written by
``skfem.io.to_file``).

Meshes read are memoised on (file, modification time, size, order): the same file gives the
same mesh object, which must therefore be treated as immutable (every skfem operation returns
a new mesh anyway). Use :func:`translated` to place copies.
"""

from __future__ import annotations

import contextlib
import io
import logging
import re
import threading
from collections import OrderedDict
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import skfem

from fem_contact.errors import MeshError

logger = logging.getLogger(__name__)

_TRI_TYPES = ("triangle", "triangle6")
_LINE_TYPES = ("line", "line3")
#: Integer cell-data keys tried (in this order) for line-cell tags, after gmsh:physical.
_TAG_KEYS = (
    "gmsh:physical",
    "medit:ref",
    "boundary",
    "boundaries",
    "tag",
    "tags",
    "cell_tags",
    "CellEntityIds",
    "ref",
)
_IGNORED_KEYS = ("gmsh:geometrical",)

_MEMO: OrderedDict = OrderedDict()
_MEMO_SIZE = 32
_MEMO_LOCK = threading.Lock()


# --------------------------------------------------------------------------- reading


def _read_meshio(path: Path):
    """``meshio.read`` without its terminal output and ``sys.exit`` on failure."""
    import meshio

    out = io.StringIO()
    try:
        with contextlib.redirect_stderr(out), contextlib.redirect_stdout(out):
            m = meshio.read(str(path))
    except SystemExit:
        # meshio prints and exits when a reader for the deduced format fails
        text = " ".join(out.getvalue().split())
        # meshio's console wraps at 80 columns, inside a long path too: put the path back
        text = re.sub(r"\s*".join(map(re.escape, str(path))), lambda _: str(path), text)
        raise MeshError(
            f"cannot read mesh file (not a valid file of its format{': ' + text if text else ''})",
            key=str(path),
        ) from None
    except Exception as exc:
        msg = " ".join(str(exc).split())
        if not msg:  # e.g. a bare AssertionError from the reader of the deduced format
            msg = (f"not a valid {path.suffix or 'mesh'} file (the reader meshio picked for "
                   f"{path.suffix or 'it'} failed: {type(exc).__name__})")
        raise MeshError(f"cannot read mesh file: {msg}", key=str(path)) from exc
    captured = out.getvalue().strip()
    if captured:
        logger.warning("meshio reading %s: %s", path, " ".join(captured.split()))
    return m


def load_mesh(path, order: int | None = None):
    """Read a mesh file into a :class:`skfem.MeshTri` (P1) or :class:`skfem.MeshTri2` (P2).

    ``order=None`` keeps the file's order; ``order=1`` drops midside nodes of a quadratic
    file; ``order=2`` makes a linear file quadratic (straight sides). Raises
    :class:`MeshError` (key = the file) if the file is missing or unreadable, has no
    triangles, is not planar, or its boundary cells do not match the triangles.
    """
    path = Path(path)
    if order not in (None, 1, 2) or isinstance(order, bool):
        raise MeshError(f"mesh order must be 1, 2 or None, got {order!r}", key=str(path))
    if not path.exists():
        raise MeshError("mesh file not found", key=str(path))
    if not path.is_file():
        raise MeshError("mesh path is not a file", key=str(path))
    st = path.stat()
    memo_key = (str(path.resolve()), st.st_mtime_ns, st.st_size, order)
    with _MEMO_LOCK:
        if memo_key in _MEMO:
            _MEMO.move_to_end(memo_key)
            return _MEMO[memo_key]
    mesh = _convert(_read_meshio(path), path, order)
    with _MEMO_LOCK:
        _MEMO[memo_key] = mesh
        while len(_MEMO) > _MEMO_SIZE:
            _MEMO.popitem(last=False)
    logger.debug(
        "loaded %s: %s, %d nodes, %d elements, boundaries %s",
        path,
        type(mesh).__name__,
        mesh.p.shape[1],
        mesh.t.shape[1],
        sorted(mesh.boundaries or {}),
    )
    return mesh


def _triangles(m, path: Path) -> tuple[np.ndarray, str]:
    kinds = {b.type for b in m.cells if b.type in _TRI_TYPES and len(b.data)}
    if not kinds:
        found = sorted({b.type for b in m.cells}) or ["nothing"]
        raise MeshError(f"mesh has no triangles (cells: {', '.join(found)})", key=str(path))
    if len(kinds) > 1:
        raise MeshError("mesh mixes 3-node and 6-node triangles", key=str(path))
    kind = kinds.pop()
    tri = np.concatenate([np.asarray(b.data, dtype=np.int64) for b in m.cells if b.type == kind])
    return tri, kind


def _named_line_groups(m, tri_kind: str) -> dict[str, np.ndarray]:
    """``name -> (k, 2)`` vertex pairs (file numbering) of the named line cells."""
    blocks = list(m.cells)
    groups: dict[str, list[np.ndarray]] = {}

    def add(name, arr):
        if len(arr):
            groups.setdefault(str(name), []).append(np.asarray(arr, dtype=np.int64)[:, :2])

    # 1. named cell sets
    for name, per_block in (m.cell_sets or {}).items():
        if str(name).startswith("gmsh:"):
            continue
        for block, idx in zip(blocks, per_block, strict=False):
            if block.type in _LINE_TYPES and idx is not None and len(idx):
                add(name, np.asarray(block.data)[np.asarray(idx, dtype=np.int64)])

    # 2. integer tags on line cells, names from field_data
    if not groups and m.cell_data:
        keys = [k for k in _TAG_KEYS if k in m.cell_data]
        keys += [
            k
            for k in m.cell_data
            if k not in keys and k not in _IGNORED_KEYS and not str(k).startswith("skfem:")
        ]
        for key in keys:
            data = m.cell_data[key]
            tagged = [
                (block, np.asarray(d))
                for block, d in zip(blocks, data, strict=False)
                if block.type in _LINE_TYPES
                and np.asarray(d).ndim == 1
                and np.asarray(d).dtype.kind in "iu"
            ]
            if not tagged:
                continue
            names = {}
            for fname, fval in (m.field_data or {}).items():
                fval = np.atleast_1d(np.asarray(fval))
                if fval.size >= 1 and (fval.size < 2 or int(fval[1]) == 1):
                    names.setdefault(int(fval[0]), str(fname))
            for block, d in tagged:
                cells = np.asarray(block.data)
                for tag in np.unique(d):
                    add(names.get(int(tag), str(int(tag))), cells[d == tag])
            break

    # 3. scikit-fem's own encoding: bit k of the cell's int marks its local facet k
    local = ((0, 1), (1, 2), (0, 2))
    for key, data in (m.cell_data or {}).items():
        parts = str(key).split(":")
        if len(parts) != 3 or parts[0] != "skfem" or parts[1] != "b":
            continue
        for block, d in zip(blocks, data, strict=False):
            if block.type != tri_kind:
                continue
            d = np.asarray(d).astype(np.int64)
            cells = np.asarray(block.data)
            for k, (i, j) in enumerate(local):
                sel = (d >> k) & 1 == 1
                add(parts[2], np.stack([cells[sel, i], cells[sel, j]], axis=1))

    return {name: np.concatenate(v) for name, v in groups.items()}


def _convert(m, path: Path, order: int | None):
    tri, kind = _triangles(m, path)
    pts = np.asarray(m.points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] < 2:
        raise MeshError("mesh points are not 2D or 3D coordinates", key=str(path))
    if tri.min() < 0 or tri.max() >= len(pts):
        raise MeshError("triangles refer to missing nodes", key=str(path))
    used_xy = pts[np.unique(tri), :2]
    extent = float(np.ptp(used_xy, axis=0).max()) if len(used_xy) else 0.0
    if pts.shape[1] > 2:
        z = pts[np.unique(tri), 2]
        if np.ptp(z) > 1e-9 * max(extent, 1e-300):
            raise MeshError("mesh is not planar (z varies); only 2D meshes", key=str(path))
    lines = _named_line_groups(m, kind)

    if kind == "triangle6" and order == 1:
        tri = tri[:, :3]
    quadratic = tri.shape[1] == 6

    # orient counter-clockwise
    a, b, c = (pts[tri[:, i], :2] for i in range(3))
    area2 = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    scale = max(extent, 1e-300) ** 2
    if np.any(np.abs(area2) <= 1e-14 * scale):
        n_bad = int(np.sum(np.abs(area2) <= 1e-14 * scale))
        raise MeshError(f"mesh has {n_bad} degenerate (zero-area) triangles", key=str(path))
    flip = area2 < 0
    if np.any(flip):
        logger.debug("%s: reoriented %d clockwise triangles", path, int(flip.sum()))
        tri = tri.copy()
        tri[flip, 1], tri[flip, 2] = tri[flip, 2].copy(), tri[flip, 1].copy()
        if quadratic:  # midsides (01, 12, 20) -> (02, 21, 10)
            tri[flip, 3], tri[flip, 5] = tri[flip, 5].copy(), tri[flip, 3].copy()

    # vertex numbering: sorted unique vertex ids (what MeshTri2 does internally too)
    verts = np.unique(tri[:, :3])
    new_of_old = np.full(len(pts), -1, dtype=np.int64)
    new_of_old[verts] = np.arange(len(verts))
    t3 = np.ascontiguousarray(new_of_old[tri[:, :3]].T)
    if quadratic:
        mids = np.unique(tri[:, 3:])
        if np.intersect1d(mids, verts).size:
            raise MeshError("6-node triangles share a midside node with a vertex", key=str(path))
        mid_of_old = np.full(len(pts), -1, dtype=np.int64)
        mid_of_old[mids] = len(verts) + np.arange(len(mids))
        doflocs = np.ascontiguousarray(np.vstack([pts[verts, :2], pts[mids, :2]]).T)
        t6 = np.ascontiguousarray(np.vstack([t3, mid_of_old[tri[:, 3:]].T]))
        mesh = skfem.MeshTri2(doflocs, t6)
        # conforming iff file midside nodes <-> skfem facets is one-to-one
        pairs = np.unique(np.stack([t6[3:].ravel(), mesh.dofs.element_dofs[3:].ravel()]), axis=1)
        if not (pairs.shape[1] == len(mids) == mesh.nfacets):
            raise MeshError(
                "6-node triangles are not conforming (midside nodes do not match edges)",
                key=str(path),
            )
    else:
        mesh = skfem.MeshTri1(np.ascontiguousarray(pts[verts, :2].T), t3, sort_t=False)
        if order == 2:
            mesh = skfem.MeshTri2.from_mesh(mesh)

    boundaries = _facet_groups(mesh, lines, new_of_old, path)
    mesh = mesh.with_boundaries(boundaries) if boundaries else mesh
    if not boundaries:
        logger.warning("%s: no named boundaries found in the file", path)
    return mesh


def _facet_groups(mesh, lines: dict[str, np.ndarray], new_of_old, path: Path):
    facets = mesh.facets  # (2, nf), sorted columns, lexicographic order
    nv = int(mesh.t.max()) + 1
    keys = facets[0].astype(np.int64) * nv + facets[1]
    out = {}
    for name, pairs in lines.items():
        inside = (pairs >= 0) & (pairs < len(new_of_old))
        ij = np.where(inside, new_of_old[np.where(inside, pairs, 0)], -1)
        bad = np.any(ij < 0, axis=1)
        lo, hi = np.minimum(ij[:, 0], ij[:, 1]), np.maximum(ij[:, 0], ij[:, 1])
        k = lo * nv + hi
        pos = np.searchsorted(keys, k)
        pos_c = np.minimum(pos, len(keys) - 1)
        bad |= keys[pos_c] != k
        if np.any(bad):
            raise MeshError(
                f"boundary {name!r}: {int(bad.sum())} of its {len(k)} line cells are not "
                "edges of the triangles",
                key=str(path),
            )
        out[name] = np.unique(pos_c).astype(np.int64)
    return out


# --------------------------------------------------------------------------- helpers


def require_boundaries(mesh, names: Iterable[str], path=None) -> None:
    """Raise :class:`MeshError` (key = ``path``) unless every name is a non-empty boundary."""
    have = mesh.boundaries or {}
    missing = [n for n in names if n not in have or len(have[n]) == 0]
    if missing:
        avail = ", ".join(sorted(have)) or "none"
        raise MeshError(
            f"mesh lacks boundar{'y' if len(missing) == 1 else 'ies'} "
            f"{', '.join(repr(n) for n in missing)} (has: {avail})",
            key=None if path is None else str(path),
        )


def translated(mesh, offset):
    """A copy of ``mesh`` moved by ``offset = (dx, dy)``, with the same boundaries.

    The topology (facets) is shared with the original, so placing many copies of one
    cached mesh is cheap.
    """
    off = np.asarray(offset, dtype=np.float64).reshape(-1)
    if off.shape != (2,) or not np.all(np.isfinite(off)):
        raise MeshError(f"offset must be a finite (dx, dy), got {offset!r}", key="offset")
    out = mesh.translated(off)
    for attr in ("_facets", "_t2f", "_f2t"):
        if attr in mesh.__dict__ and attr not in out.__dict__:
            setattr(out, attr, mesh.__dict__[attr])
    return out


def oriented_facets(mesh, facets) -> np.ndarray:
    """Node indices of ``facets``, oriented counter-clockwise around the body.

    Returns ``(n, 2)`` rows ``(start, end)`` for P1 and ``(n, 3)`` rows
    ``(start, midside, end)`` for P2, such that the element lies on the left, i.e. the
    outward normal is the right-hand normal of ``end - start``. An interior facet is oriented
    as seen from its first element (``mesh.f2t[0]``).
    """
    f = np.asarray(facets, dtype=np.int64).reshape(-1)
    e = mesh.f2t[0, f]
    t = mesh.t[:, e]  # (3, n), CCW
    a, b = mesh.facets[0, f], mesh.facets[1, f]
    # (a, b) is CCW in the element iff b follows a in its cyclic vertex order
    nxt = np.where(t[0] == a, t[1], np.where(t[1] == a, t[2], t[0]))
    forward = nxt == b
    start = np.where(forward, a, b)
    end = np.where(forward, b, a)
    if isinstance(mesh, skfem.MeshTri2):
        mid = mesh.dofs.facet_dofs[0, f]
        return np.stack([start, mid, end], axis=1).astype(np.int64)
    return np.stack([start, end], axis=1).astype(np.int64)
