"""Meshing of the bodies' shapes with gmsh (the only module that imports gmsh).

Two shapes are offered, both in the body's LOCAL frame:

* :func:`disk_mesh`: a disk centred at the origin. Its boundary is split at the ends of the
  named :class:`Arc` s, so that each arc is its own physical curve group; the part of the
  boundary covered by no arc is the group ``"rest"``; every boundary curve is also in the
  group ``"surface"``. The surface is the physical group ``"domain"``.
* :func:`block_mesh`: a rectangle with its lower-left corner at the origin, with physical
  curves ``"bottom"``, ``"right"``, ``"top"``, ``"left"`` and ``"surface"`` (all four).

Both return the path of a gmsh MSH 4.1 (ASCII) file in ``cache_dir``, read with
:func:`fem_contact.model.mesh_io.load_mesh`. The file name is a hash of every parameter and of
:data:`FORMAT_VERSION`, so the same shape is meshed once and then reused; files are written to
a temporary name and moved into place with :func:`os.replace` (atomic, safe with concurrent
processes). Meshing is deterministic: fixed 2D algorithm (Frontal-Delaunay), fixed seed, one
thread, and the element size is given only by a background field (size ``h`` everywhere,
lowered around each :class:`Refine` point by a Distance + Threshold field, all combined with
Min). gmsh's terminal output is switched off; its messages go to this module's logger.

``order=2`` gives 6-node triangles whose boundary midside nodes lie on the true geometry
(on the circle for a disk).
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import re
import threading
import uuid
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from fem_contact.errors import MeshError

logger = logging.getLogger(__name__)

#: Bumped whenever the meshing recipe changes, so stale cache files are not reused.
FORMAT_VERSION = 1

#: gmsh 2D algorithm: 6 = Frontal-Delaunay (good quality, deterministic on one thread).
_ALGORITHM_2D = 6
_RANDOM_SEED = 1
#: Largest angle (degrees) of one built-in circle arc (gmsh needs < 180).
_MAX_ARC_DEG = 120.0
#: Arc ends closer than this (degrees) are one break point.
_ANGLE_TOL_DEG = 1e-9
_RESERVED_NAMES = frozenset({"surface", "rest", "domain"})
_NAME_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.\-]*$")

_GMSH_LOCK = threading.Lock()


@dataclass(frozen=True)
class Refine:
    """Local refinement of a body's mesh (Distance + Threshold field).

    ``point`` is in the body's LOCAL frame. Within ``radius`` of it the element size is ``h``;
    over the next ``growth`` it grows linearly to the body's ``h`` (its largest size).
    """

    point: tuple[float, float]
    h: float
    radius: float = 0.0
    growth: float = 0.0


@dataclass(frozen=True)
class Arc:
    """A named part of a disk's boundary, from ``start`` to ``end`` counter-clockwise.

    Angles are in degrees from +x, counter-clockwise; the arc may wrap over 360
    (``start=330, end=30`` or ``start=330, end=390`` are the same 60 degree arc).
    ``end - start == 360`` is the whole circle.
    """

    name: str
    start: float
    end: float


# --------------------------------------------------------------------------- validation


def _positive(value, what: str) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise MeshError(f"must be a number, got {value!r}", key=what) from None
    if not math.isfinite(x) or x <= 0.0:
        raise MeshError(f"must be a positive finite number, got {value!r}", key=what)
    return x


def _nonnegative(value, what: str) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise MeshError(f"must be a number, got {value!r}", key=what) from None
    if not math.isfinite(x) or x < 0.0:
        raise MeshError(f"must be a non-negative finite number, got {value!r}", key=what)
    return x


def _check_order(order) -> int:
    if order not in (1, 2) or isinstance(order, bool):
        raise MeshError(f"mesh order must be 1 or 2, got {order!r}", key="order")
    return int(order)


def _normalise_refine(refine: Sequence[Refine], h_max: float) -> list[dict]:
    out = []
    for i, r in enumerate(refine):
        key = f"refine[{i}]"
        if not isinstance(r, Refine):
            raise MeshError(f"must be a Refine, got {type(r).__name__}", key=key)
        try:
            px, py = (float(c) for c in r.point)
        except (TypeError, ValueError):
            raise MeshError(f"point must be (x, y), got {r.point!r}", key=key) from None
        if not (math.isfinite(px) and math.isfinite(py)):
            raise MeshError(f"point must be finite, got {r.point!r}", key=key)
        h = _positive(r.h, f"{key}.h")
        if h > h_max:
            raise MeshError(
                f"refinement size h={h:g} is larger than the body's h={h_max:g}", key=f"{key}.h"
            )
        out.append(
            {
                "point": [px, py],
                "h": h,
                "radius": _nonnegative(r.radius, f"{key}.radius"),
                "growth": _nonnegative(r.growth, f"{key}.growth"),
            }
        )
    return out


def _normalise_arcs(arcs: Sequence[Arc]) -> list[dict]:
    out = []
    seen = set()
    for i, a in enumerate(arcs):
        key = f"arcs[{i}]"
        if not isinstance(a, Arc):
            raise MeshError(f"must be an Arc, got {type(a).__name__}", key=key)
        if not isinstance(a.name, str) or not _NAME_RE.match(a.name):
            raise MeshError(
                f"arc name {a.name!r} must be a non-empty word (letters, digits, _ . -)",
                key=f"{key}.name",
            )
        if a.name in _RESERVED_NAMES:
            raise MeshError(f"arc name {a.name!r} is reserved", key=f"{key}.name")
        if a.name in seen:
            raise MeshError(f"duplicate arc name {a.name!r}", key=f"{key}.name")
        seen.add(a.name)
        try:
            start, end = float(a.start), float(a.end)
        except (TypeError, ValueError):
            raise MeshError("start and end must be numbers (degrees)", key=key) from None
        if not (math.isfinite(start) and math.isfinite(end)):
            raise MeshError("start and end must be finite", key=key)
        span = end - start
        if abs(span - 360.0) <= _ANGLE_TOL_DEG:
            length = 360.0
        else:
            length = span % 360.0
            if length <= _ANGLE_TOL_DEG or 360.0 - length <= _ANGLE_TOL_DEG:
                raise MeshError(f"arc {a.name!r} has zero length ({start} to {end})", key=key)
        out.append({"name": a.name, "start": start % 360.0, "length": length})
    return out


# --------------------------------------------------------------------------- cache


def _cache_path(kind: str, params: dict, cache_dir) -> Path:
    record = {"kind": kind, "format": FORMAT_VERSION, **params}
    text = json.dumps(record, sort_keys=True, separators=(",", ":"))
    digest = hashlib.sha256(text.encode()).hexdigest()[:20]
    try:
        directory = Path(cache_dir)
        directory.mkdir(parents=True, exist_ok=True)
    except (TypeError, OSError) as exc:
        raise MeshError(f"cannot create mesh cache directory: {exc}", key=str(cache_dir)) from exc
    return directory / f"{kind}-o{params['order']}-{digest}.msh"


def _cached_or_build(kind: str, params: dict, cache_dir, build) -> Path:
    target = _cache_path(kind, params, cache_dir)
    if target.is_file():
        logger.debug("mesh cache hit: %s", target)
        return target
    tmp = target.with_name(f".{target.stem}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp.msh")
    try:
        _run_gmsh(build, params, tmp, target)
        os.replace(tmp, target)
    finally:
        if tmp.exists():
            try:
                tmp.unlink()
            except OSError:
                pass
    logger.info("meshed %s %s -> %s", kind, _short(params), target)
    return target


def _short(params: dict) -> str:
    return ", ".join(f"{k}={v}" for k, v in params.items() if v not in ([], ()))


# --------------------------------------------------------------------------- gmsh session


def _forward_gmsh_log(gmsh) -> None:
    try:
        messages = gmsh.logger.get()
        gmsh.logger.stop()
    except Exception:  # pragma: no cover - logger unavailable
        return
    for msg in messages:
        if msg.startswith("Error"):
            logger.error("gmsh: %s", msg)
        elif msg.startswith("Warning"):
            logger.warning("gmsh: %s", msg)
        else:
            logger.debug("gmsh: %s", msg)


def _run_gmsh(build, params: dict, tmp: Path, target: Path) -> None:
    """Run ``build(gmsh, params)`` in a fresh gmsh model and write the mesh to ``tmp``."""
    try:
        import gmsh
    except ImportError as exc:  # pragma: no cover - dependency missing
        raise MeshError(f"gmsh is not installed: {exc}", key=str(target)) from exc

    with _GMSH_LOCK:
        owner = not gmsh.isInitialized()
        if owner:
            gmsh.initialize(readConfigFiles=False, interruptible=False)
        model_name = f"fem_contact_{uuid.uuid4().hex[:8]}"
        previous_model = None
        try:
            gmsh.option.setNumber("General.Terminal", 0)
            gmsh.option.setNumber("General.Verbosity", 4)
            gmsh.option.setNumber("General.NumThreads", 1)
            gmsh.logger.start()
            if not owner:
                try:
                    previous_model = gmsh.model.getCurrent()
                except Exception:
                    previous_model = None
            gmsh.model.add(model_name)
            _set_mesh_options(gmsh, params)
            build(gmsh, params)
            gmsh.model.mesh.generate(2)
            if params["order"] == 2:
                gmsh.model.mesh.setOrder(2)
            _log_quality(gmsh)
            gmsh.option.setNumber("Mesh.MshFileVersion", 4.1)
            gmsh.option.setNumber("Mesh.Binary", 0)
            gmsh.option.setNumber("Mesh.SaveAll", 0)
            gmsh.write(str(tmp))
        except MeshError:
            raise
        except Exception as exc:
            detail = ""
            try:
                detail = gmsh.logger.getLastError()
            except Exception:
                pass
            raise MeshError(
                f"gmsh failed to mesh ({exc}{'; ' + detail if detail else ''})", key=str(target)
            ) from exc
        finally:
            _forward_gmsh_log(gmsh)
            if owner:
                gmsh.finalize()
            else:
                try:
                    gmsh.model.setCurrent(model_name)
                    gmsh.model.remove()
                    if previous_model:
                        gmsh.model.setCurrent(previous_model)
                except Exception:  # pragma: no cover
                    pass


def _set_mesh_options(gmsh, params: dict) -> None:
    opt = gmsh.option.setNumber
    opt("Mesh.Algorithm", _ALGORITHM_2D)
    opt("Mesh.RandomSeed", _RANDOM_SEED)
    opt("Mesh.RandomFactor", 1e-9)
    # element size only from the background field
    opt("Mesh.MeshSizeFromPoints", 0)
    opt("Mesh.MeshSizeFromCurvature", 0)
    opt("Mesh.MeshSizeExtendFromBoundary", 0)
    opt("Mesh.MeshSizeMax", params["h"])
    opt("Mesh.ElementOrder", 1)
    opt("Mesh.SecondOrderLinear", 0)  # P2 boundary nodes on the curved geometry
    opt("Mesh.HighOrderOptimize", 0)
    opt("Mesh.Smoothing", 1)
    opt("Mesh.RecombineAll", 0)


def _log_quality(gmsh) -> None:
    try:
        types, tags, _ = gmsh.model.mesh.getElements(2)
        if not tags:
            return
        import numpy as np

        q = np.concatenate(
            [np.asarray(gmsh.model.mesh.getElementQualities(t, "minSICN")) for t in tags]
        )
        logger.debug("mesh: %d triangles, min SICN quality %.3f", q.size, float(q.min()))
    except Exception:  # pragma: no cover - diagnostics only
        pass


def _size_field(gmsh, h_max: float, refine: list[dict], point_tags: list[int]) -> None:
    f = gmsh.model.mesh.field
    fields = []
    const = f.add("MathEval")
    f.setString(const, "F", repr(h_max))
    fields.append(const)
    for r, ptag in zip(refine, point_tags, strict=True):
        d = f.add("Distance")
        f.setNumbers(d, "PointsList", [ptag])
        t = f.add("Threshold")
        f.setNumber(t, "InField", d)
        f.setNumber(t, "SizeMin", r["h"])
        f.setNumber(t, "SizeMax", h_max)
        f.setNumber(t, "DistMin", r["radius"])
        # a zero growth is a (numerically) sharp step
        f.setNumber(t, "DistMax", r["radius"] + max(r["growth"], 1e-12 * h_max))
        fields.append(t)
    m = f.add("Min")
    f.setNumbers(m, "FieldsList", fields)
    f.setAsBackgroundMesh(m)


def _refine_points(gmsh, refine: list[dict], existing: dict[tuple[float, float], int], tol):
    """Point tags for the refine centres (reusing a geometry point at the same place)."""
    tags = []
    for r in refine:
        px, py = r["point"]
        tag = None
        for (x, y), t in existing.items():
            if math.hypot(x - px, y - py) <= tol:
                tag = t
                break
        if tag is None:
            tag = gmsh.model.geo.addPoint(px, py, 0.0)
        tags.append(tag)
    return tags


# --------------------------------------------------------------------------- disk


def _disk_pieces(arcs: list[dict]) -> list[tuple[float, float, tuple[str, ...]]]:
    """Split the circle into pieces ``(a0, a1, names)`` (degrees, a1 > a0, < 180 each)."""
    breaks = []
    for a in arcs:
        for ang in (a["start"], (a["start"] + a["length"]) % 360.0):
            ang = 0.0 if 360.0 - ang <= _ANGLE_TOL_DEG else ang
            if all(min(abs(ang - b), 360.0 - abs(ang - b)) > _ANGLE_TOL_DEG for b in breaks):
                breaks.append(ang)
    breaks.sort()
    if not breaks:
        breaks = [0.0]
    pieces = []
    n = len(breaks)
    for i in range(n):
        a0 = breaks[i]
        a1 = breaks[i + 1] if i + 1 < n else breaks[0] + 360.0
        if a1 <= a0:
            a1 += 360.0
        mid = 0.5 * (a0 + a1)
        names = tuple(a["name"] for a in arcs if (mid - a["start"]) % 360.0 < a["length"])
        k = max(1, math.ceil((a1 - a0) / _MAX_ARC_DEG - 1e-12))
        for j in range(k):
            pieces.append((a0 + (a1 - a0) * j / k, a0 + (a1 - a0) * (j + 1) / k, names))
    return pieces


def _build_disk(gmsh, params: dict) -> None:
    geo = gmsh.model.geo
    radius = params["radius"]
    pieces = _disk_pieces(params["arcs"])
    centre = geo.addPoint(0.0, 0.0, 0.0)
    points: list[int] = []
    coords: dict[tuple[float, float], int] = {}
    for a0, _, _ in pieces:
        th = math.radians(a0)
        xy = (radius * math.cos(th), radius * math.sin(th))
        tag = geo.addPoint(xy[0], xy[1], 0.0)
        points.append(tag)
        coords[xy] = tag
    curves = []
    for i in range(len(pieces)):
        curves.append(geo.addCircleArc(points[i], centre, points[(i + 1) % len(points)]))
    loop = geo.addCurveLoop(curves)
    surf = geo.addPlaneSurface([loop])
    ptags = _refine_points(gmsh, params["refine"], coords, 1e-9 * radius)
    geo.synchronize()

    groups: dict[str, list[int]] = {a["name"]: [] for a in params["arcs"]}
    rest = []
    for curve, (_, _, names) in zip(curves, pieces, strict=True):
        for name in names:
            groups[name].append(curve)
        if not names:
            rest.append(curve)
    tag = 1
    for a in params["arcs"]:
        gmsh.model.addPhysicalGroup(1, groups[a["name"]], tag, name=a["name"])
        tag += 1
    if rest:
        gmsh.model.addPhysicalGroup(1, rest, tag, name="rest")
        tag += 1
    gmsh.model.addPhysicalGroup(1, curves, tag, name="surface")
    gmsh.model.addPhysicalGroup(2, [surf], 1, name="domain")
    for a in params["arcs"]:
        length = math.radians(a["length"]) * radius
        if length < params["h"]:
            logger.warning(
                "arc %r (%.3g long) is shorter than the element size %.3g",
                a["name"],
                length,
                params["h"],
            )
    _size_field(gmsh, params["h"], params["refine"], ptags)


def disk_mesh(
    radius: float,
    h: float,
    *,
    arcs: Sequence[Arc] = (),
    refine: Sequence[Refine] = (),
    order: int = 1,
    cache_dir,
) -> Path:
    """Mesh a disk of ``radius`` centred at the origin with element size ``h``.

    Physical curve groups: one per :class:`Arc` (by its name), ``"rest"`` (boundary covered by
    no arc, if any) and ``"surface"`` (the whole boundary); surface group ``"domain"``.
    Returns the path of the (cached) MSH file. Raises :class:`MeshError` on bad parameters or
    if gmsh fails.
    """
    r = _positive(radius, "radius")
    hh = _positive(h, "h")
    params = {
        "radius": r,
        "h": hh,
        "arcs": _normalise_arcs(arcs),
        "refine": _normalise_refine(refine, hh),
        "order": _check_order(order),
    }
    return _cached_or_build("disk", params, cache_dir, _build_disk)


# --------------------------------------------------------------------------- block


def _build_block(gmsh, params: dict) -> None:
    geo = gmsh.model.geo
    w, hgt = params["width"], params["height"]
    corners = [(0.0, 0.0), (w, 0.0), (w, hgt), (0.0, hgt)]
    pts = [geo.addPoint(x, y, 0.0) for x, y in corners]
    coords = dict(zip(corners, pts, strict=True))
    lines = [geo.addLine(pts[i], pts[(i + 1) % 4]) for i in range(4)]
    loop = geo.addCurveLoop(lines)
    surf = geo.addPlaneSurface([loop])
    ptags = _refine_points(gmsh, params["refine"], coords, 1e-9 * max(w, hgt))
    geo.synchronize()
    for tag, (name, line) in enumerate(
        zip(("bottom", "right", "top", "left"), lines, strict=True), start=1
    ):
        gmsh.model.addPhysicalGroup(1, [line], tag, name=name)
    gmsh.model.addPhysicalGroup(1, lines, 5, name="surface")
    gmsh.model.addPhysicalGroup(2, [surf], 1, name="domain")
    _size_field(gmsh, params["h"], params["refine"], ptags)


def block_mesh(
    width: float,
    height: float,
    h: float,
    *,
    refine: Sequence[Refine] = (),
    order: int = 1,
    cache_dir,
) -> Path:
    """Mesh the rectangle ``[0, width] x [0, height]`` with element size ``h``.

    Physical curve groups ``"bottom"`` (y = 0), ``"right"`` (x = width), ``"top"``
    (y = height), ``"left"`` (x = 0) and ``"surface"`` (all four); surface group ``"domain"``.
    Returns the path of the (cached) MSH file.
    """
    hh = _positive(h, "h")
    params = {
        "width": _positive(width, "width"),
        "height": _positive(height, "height"),
        "h": hh,
        "refine": _normalise_refine(refine, hh),
        "order": _check_order(order),
    }
    return _cached_or_build("block", params, cache_dir, _build_block)
