"""Pictures of a result folder: ``fem-contact show`` and ``fem-contact plot``.

``show`` reads the ``bodies.pvd`` / ``contacts.pvd`` series that :mod:`.output` writes and
draws one step: the bodies on their deformed shape (displacement times ``scale``) coloured
by a field, the contact forces as segments through the contact points along the force, with
length and width by magnitude (a force-chain picture), and the contact states from the
``flags`` field (:mod:`fem_contact.kernels.laws`): intact bonds, broken bonds, slipping
points. Two renderers:

* ``matplotlib`` (the PNG default): ``tripcolor`` of the deformed triangles (P2 triangles
  are split into four), no OpenGL, the same picture on every machine;
* ``pyvista``: the interactive window where there is a display, or an off-screen PNG.

``plot`` draws the main curve of ``history.csv`` next to the Newton history of
``newton.csv`` (residual per iteration, log scale).

Bad requests (a folder that is not a result folder, no VTK series, a step or a field that
does not exist, an output name that is not a ``.png``) raise
:class:`~fem_contact.errors.CaseError` naming the folder, file or option: the CLI exits 2.
Files are written atomically. Nothing here prints.
"""

from __future__ import annotations

import difflib
import logging
import math
import os
import re
import sys
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fem_contact.errors import CaseError
from fem_contact.interfaces.output import (
    _atomic_write_bytes,
    _save_png,
    draw_curve,
    draw_newton,
    read_history,
)
from fem_contact.kernels.laws import FLAG_BONDED, FLAG_BROKEN, FLAG_CLOSED, FLAG_SLIP

log = logging.getLogger(__name__)

__all__ = [
    "Frame",
    "ResultFolder",
    "available_fields",
    "display_available",
    "field_values",
    "plot_results",
    "render_frame",
    "show_results",
]

DEFAULT_FIELD = "von_mises"
STRESS_COMPONENTS = ("xx", "yy", "xy", "zz")  # the order of output's "stress" field
#: units of the fields the runner writes (for the colour bar)
UNITS = {"displacement": "m", "stress": "Pa", "von_mises": "Pa"}
#: share of the view's size that the largest contact force segment spans
FORCE_LENGTH = 0.12
#: auto scale: the largest displacement is drawn as this share of the model's size
AUTO_DEFORMATION = 0.05


# --------------------------------------------------------------------------- reading


def _read_pvd(path: Path) -> list[tuple[int, float, Path]]:
    """(step, time, .vtu path) of each data set of a ``.pvd``, sorted by step."""
    try:
        root = ET.parse(path).getroot()
    except (ET.ParseError, OSError) as exc:
        raise CaseError(f"cannot read the series: {exc}", key=str(path)) from None
    entries = []
    for i, ds in enumerate(root.iter("DataSet")):
        name = ds.get("file")
        if not name:
            raise CaseError(f"data set {i} names no file", key=str(path))
        m = re.search(r"_(\d+)\.vtu$", name)
        step = int(m.group(1)) if m else i + 1
        try:
            t = float(ds.get("timestep", "nan"))
        except ValueError:
            t = math.nan
        entries.append((step, t, path.parent / name))
    return sorted(entries)


def _read_vtu(path: Path):
    """``meshio.read`` of a ``.vtu``, without meshio's terminal output and its ``sys.exit``
    on a file it cannot parse."""
    import contextlib
    import io

    import meshio

    if not path.is_file():
        raise CaseError("file named in the series is missing", key=str(path))
    sink = io.StringIO()
    try:
        with contextlib.redirect_stderr(sink), contextlib.redirect_stdout(sink):
            return meshio.read(path, file_format="vtu")
    except SystemExit:
        raise CaseError("cannot read: not a valid .vtu file", key=str(path)) from None
    except Exception as exc:  # meshio raises many kinds; all mean "not a readable .vtu"
        msg = " ".join(str(exc).split()) or type(exc).__name__
        raise CaseError(f"cannot read: {msg}", key=str(path)) from None


@dataclass
class Frame:
    """One step of a result folder, as read from its ``.vtu`` files.

    ``points`` (n, 2) are the reference coordinates; ``triangles`` (m, 3) index them (P2
    triangles split into four); ``point_data`` are the bodies' fields; ``contact_points``
    (k, 2) (current positions) and ``contact_data`` the contact points' fields (empty when
    the folder has no contacts series).
    """

    step: int
    time: float
    points: np.ndarray
    triangles: np.ndarray
    point_data: dict[str, np.ndarray]
    contact_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    contact_data: dict[str, np.ndarray] = field(default_factory=dict)
    case_name: str = ""


def _linear_triangles(mesh) -> np.ndarray:
    tris = []
    for block in mesh.cells:
        c = np.asarray(block.data, dtype=np.int64)
        if block.type == "triangle":
            tris.append(c)
        elif block.type == "triangle6":  # vertices 0 1 2, midsides 3 (0-1) 4 (1-2) 5 (2-0)
            tris += [c[:, [0, 3, 5]], c[:, [3, 1, 4]], c[:, [5, 4, 2]], c[:, [3, 4, 5]]]
    return np.concatenate(tris) if tris else np.zeros((0, 3), np.int64)


class ResultFolder:
    """A run's output folder (read only)."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        if not self.path.exists():
            raise CaseError("result folder not found", key=str(self.path))
        if not self.path.is_dir():
            raise CaseError("not a folder (give the output folder of a run)", key=str(self.path))
        self._series: dict[str, list[tuple[int, float, Path]]] = {}

    def series(self, name: str, required: bool = True) -> list[tuple[int, float, Path]]:
        if name not in self._series:
            pvd = self.path / f"{name}.pvd"
            if not pvd.is_file():
                if not required:
                    return []
                hint = (" (the run wrote no VTK: output.vtk = false, or no step converged)"
                        if (self.path / "summary.json").is_file() else
                        " (is this the output folder of a run?)")
                raise CaseError(f"no {name}.pvd in the result folder{hint}", key=str(pvd))
            times = self._history_times()
            self._series[name] = [(st, times.get(st, t), f) for st, t, f in _read_pvd(pvd)]
        return self._series[name]

    def _history_times(self) -> dict[int, float]:
        """Each converged step's load factor (pseudo-time) from ``history.csv``: the
        ``.pvd``'s time is the step number under path following (docs/outputs.md), where
        the load factor falls on a snap-back. Empty when there is no readable history (the
        ``.pvd``'s times then)."""
        path = self.path / "history.csv"
        if not path.is_file():
            return {}
        try:
            h = read_history(path)
            return {int(s): float(t) for s, t in zip(h["step"], h["time"], strict=True)}
        except (OSError, KeyError, ValueError, TypeError) as exc:
            log.warning("%s: %s; the steps' times are the series' own", path, exc)
            return {}

    @property
    def steps(self) -> list[int]:
        """The steps of the bodies series."""
        return [s for s, _, _ in self.series("bodies")]

    def _entry(self, step: int | None) -> tuple[int, float, Path]:
        entries = self.series("bodies")
        if not entries:
            raise CaseError("the series lists no step", key=str(self.path / "bodies.pvd"))
        if step is None:
            return entries[-1]
        if step < 0:  # -1: the last, -2: the one before ...
            if -step > len(entries):
                raise CaseError(f"step {step}: the series has {len(entries)} step(s)",
                                key="--step")
            return entries[step]
        for e in entries:
            if e[0] == step:
                return e
        raise CaseError(f"no step {step} in {self.path / 'bodies.pvd'}; steps: "
                        f"{_ranges([e[0] for e in entries])}", key="--step")

    def frame(self, step: int | None = None) -> Frame:
        """Step ``step`` (default: the last one written; negative: counted from the end)."""
        s, t, vtu = self._entry(step)
        mesh = _read_vtu(vtu)
        pts = np.asarray(mesh.points, dtype=float)[:, :2]
        tris = _linear_triangles(mesh)
        if len(tris) == 0:
            raise CaseError("no triangles in the bodies' grid", key=str(vtu))
        fr = Frame(s, t, pts, tris, {k: np.asarray(v) for k, v in mesh.point_data.items()},
                   case_name=self.case_name())
        for cs, _, cvtu in self.series("contacts", required=False):
            if cs == s:
                cm = _read_vtu(cvtu)
                fr.contact_points = np.asarray(cm.points, dtype=float)[:, :2]
                fr.contact_data = {k: np.asarray(v) for k, v in cm.point_data.items()}
                break
        return fr

    def summary(self) -> dict:
        import json

        p = self.path / "summary.json"
        try:
            return json.loads(p.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return {}

    def case_name(self) -> str:
        return str(self.summary().get("case") or self.path.name)

    def case(self) -> dict:
        """The resolved case the run stored (``case.toml``), or ``{}`` (none, or unreadable:
        the curve then comes from the history alone)."""
        from fem_contact.interfaces.config import read_toml

        p = self.path / "case.toml"
        if not p.is_file():
            return {}
        try:
            return read_toml(p)
        except CaseError as exc:
            log.warning("%s", exc)
            return {}

    def history(self) -> dict[str, np.ndarray]:
        return self._csv("history.csv")

    def newton(self) -> dict[str, np.ndarray]:
        return self._csv("newton.csv")

    def _csv(self, name: str) -> dict[str, np.ndarray]:
        p = self.path / name
        if not p.is_file():
            raise CaseError(f"no {name} in the result folder", key=str(p))
        try:
            return read_history(p)
        except (OSError, ValueError, UnicodeDecodeError) as exc:
            raise CaseError(f"cannot read: {exc}", key=str(p)) from None


def _ranges(steps: list[int]) -> str:
    """``[1, 2, 3, 5]`` -> ``"1-3, 5"``."""
    out, i = [], 0
    while i < len(steps):
        j = i
        while j + 1 < len(steps) and steps[j + 1] == steps[j] + 1:
            j += 1
        out.append(str(steps[i]) if i == j else f"{steps[i]}-{steps[j]}")
        i = j + 1
    return ", ".join(out)


# --------------------------------------------------------------------------- fields


def _components(name: str, a: np.ndarray) -> list[tuple[str, int | None]]:
    """(field name, column; None = the vector's magnitude) of one point-data array."""
    if a.ndim == 1:
        return [(name, None)]
    k = a.shape[1]
    if name == "stress" and k == 4:
        return [(f"stress_{c}", i) for i, c in enumerate(STRESS_COMPONENTS)]
    if k == 2 or (k == 3 and not np.any(a[:, 2])):  # a 2-vector (padded to 3 for VTK)
        return [(name, None), (f"{name}_x", 0), (f"{name}_y", 1)]
    if k == 3:
        return [(name, None), (f"{name}_x", 0), (f"{name}_y", 1), (f"{name}_z", 2)]
    return [(f"{name}_{i}", i) for i in range(k)]


def available_fields(point_data: dict[str, np.ndarray]) -> list[str]:
    """Field names ``--field`` accepts: scalar fields, vector magnitudes (``displacement``)
    and components (``displacement_x``), stress components (``stress_xx``, ``_yy``,
    ``_xy``, ``_zz``)."""
    return [n for k in sorted(point_data) for n, _ in _components(k, np.asarray(point_data[k]))]


def field_values(point_data: dict[str, np.ndarray], name: str) -> tuple[np.ndarray, str]:
    """(values (n,), label with unit) of field ``name`` (see :func:`available_fields`)."""
    for k in sorted(point_data):
        a = np.asarray(point_data[k], dtype=float)
        for n, col in _components(k, a):
            if n != name:
                continue
            unit = UNITS.get(k)
            suffix = f" [{unit}]" if unit else ""
            if a.ndim == 1:
                return a, f"{name}{suffix}"
            if col is None:
                return np.linalg.norm(a, axis=1), f"|{k}|{suffix}"
            return a[:, col], f"{name}{suffix}"
    avail = available_fields(point_data)
    close = difflib.get_close_matches(name, avail, n=1)
    hint = f"; did you mean {close[0]!r}?" if close else ""
    raise CaseError(f"unknown field {name!r}{hint} (available: {', '.join(avail)})",
                    key="--field")


# --------------------------------------------------------------------------- the picture


@dataclass
class _Scene2D:
    """What both renderers draw, computed once."""

    xy: np.ndarray  # deformed points (n, 2)
    triangles: np.ndarray
    values: np.ndarray
    label: str
    scale: float
    title: str
    cx: np.ndarray  # contact points, drawn (k, 2)
    force: np.ndarray  # (k, 2)
    flags: np.ndarray  # (k,) int
    box: tuple[float, float, float, float]  # xmin, xmax, ymin, ymax of the view


def _scale(frame: Frame, scale: float | str) -> float:
    if scale != "auto":
        return float(scale)
    u = frame.point_data.get("displacement")
    if u is None:
        return 1.0
    umax = float(np.max(np.linalg.norm(np.asarray(u, float)[:, :2], axis=1), initial=0.0))
    size = float(np.ptp(frame.points, axis=0).max()) if len(frame.points) else 0.0
    if umax <= 0.0 or size <= 0.0:
        return 1.0
    s = AUTO_DEFORMATION * size / umax
    return float(f"{s:.2g}")  # a round number for the title


def _prepare(frame: Frame, field_name: str, scale: float | str,
             region: tuple[float, float, float, float] | None) -> _Scene2D:
    values, label = field_values(frame.point_data, field_name)
    if field_name == DEFAULT_FIELD and len(values) and not np.isfinite(values).any():
        # rigid grains have no stress: colour the default picture by displacement instead
        values, label = field_values(frame.point_data, "displacement")
    s = _scale(frame, scale)
    if not math.isfinite(s):
        raise CaseError(f"must be a finite number or 'auto', got {scale!r}", key="--scale")
    u = frame.point_data.get("displacement")
    u = np.zeros_like(frame.points) if u is None else np.asarray(u, float)[:, :2]
    xy = frame.points + s * u
    cx = frame.contact_points
    force = np.asarray(frame.contact_data.get("force", np.zeros((len(cx), 2))), float)
    force = force[:, :2] if force.ndim == 2 else np.zeros((len(cx), 2))
    flags = np.nan_to_num(np.asarray(frame.contact_data.get("flags", np.zeros(len(cx))),
                                     float)).astype(np.int64)
    if len(cx) and s != 1.0:
        # contact points are written at their current position (scale 1): move each with
        # the displacement of the body node it sits on
        from scipy.spatial import cKDTree

        _, idx = cKDTree(frame.points + u).query(cx, k=1)
        cx = cx + (s - 1.0) * u[idx]
    if region is None:
        lo, hi = xy.min(axis=0), xy.max(axis=0)
        pad = 0.03 * float(max(hi - lo)) or 1.0
        box = (lo[0] - pad, hi[0] + pad, lo[1] - pad, hi[1] + pad)
    else:
        x0, x1, y0, y1 = (float(v) for v in region)
        if not all(math.isfinite(v) for v in region) or not (x1 > x0 and y1 > y0):
            raise CaseError(f"needs XMIN < XMAX and YMIN < YMAX, got {list(region)}",
                            key="--region")
        box = (x0, x1, y0, y1)
    deform = "" if s == 1.0 else f", deformation x {s:g}"
    title = f"{frame.case_name}: step {frame.step}, t = {frame.time:.4g}{deform}"
    return _Scene2D(xy, frame.triangles, values, label, s, title, cx, force, flags, box)


def _force_segments(sc: _Scene2D):
    """Segments through the contact points along the force, length and width by |f|."""
    mag = np.linalg.norm(sc.force, axis=1)
    x0, x1, y0, y1 = sc.box
    inside = (sc.cx[:, 0] >= x0) & (sc.cx[:, 0] <= x1) & (sc.cx[:, 1] >= y0) & (
        sc.cx[:, 1] <= y1) if len(sc.cx) else np.zeros(0, bool)
    sel = (mag > 0) & np.isfinite(mag) & inside
    if not sel.any():
        return np.zeros((0, 2, 2)), np.zeros(0), 0.0, math.inf
    fmax = float(mag[sel].max())
    rel = mag[sel] / fmax
    half = 0.5 * FORCE_LENGTH * max(x1 - x0, y1 - y0) * rel
    d = sc.force[sel] / mag[sel, None]
    c = sc.cx[sel]
    segs = np.stack([c - half[:, None] * d, c + half[:, None] * d], axis=1)
    if len(c) > 1:  # typical distance between neighbouring contact points (for the width)
        from scipy.spatial import cKDTree

        spacing = float(np.median(cKDTree(c).query(c, k=2)[0][:, 1]))
    else:
        spacing = math.inf
    return segs, rel, fmax, spacing


def _markers(sc: _Scene2D) -> list[tuple[str, np.ndarray, dict]]:
    """(label, points, matplotlib style) of the marked contact states."""
    f = sc.flags
    out = []
    bonded = (f & FLAG_BONDED) != 0
    broken = (f & FLAG_BROKEN) != 0
    slip = ((f & FLAG_SLIP) != 0) & ((f & FLAG_CLOSED) != 0)
    if bonded.any():
        out.append((f"intact bond ({int(bonded.sum())})", sc.cx[bonded],
                    {"marker": "o", "color": "tab:blue", "s": 14, "linewidths": 0}))
    if slip.any():
        out.append((f"slipping ({int(slip.sum())})", sc.cx[slip],
                    {"marker": "o", "facecolors": "none", "edgecolors": "tab:orange",
                     "s": 40, "linewidths": 1.2}))
    if broken.any():
        out.append((f"broken bond ({int(broken.sum())})", sc.cx[broken],
                    {"marker": "x", "color": "tab:red", "s": 36, "linewidths": 1.4}))
    return out


def _colour_range(v: np.ndarray) -> tuple[float, float]:
    """Colour limits; a field that is constant to round-off gets a small band around its
    value (not a colour scale of its round-off noise)."""
    if v.size == 0:
        return 0.0, 1.0
    lo, hi = float(v.min()), float(v.max())
    big = max(abs(lo), abs(hi))
    if hi - lo <= 1e-9 * big or hi <= lo:
        mid, half = 0.5 * (lo + hi), 1e-3 * big or 1.0
        return mid - half, mid + half
    return lo, hi


def _render_matplotlib(sc: _Scene2D, path: Path, size: tuple[int, int], edges: bool,
                       forces: bool, cmap: str) -> Path:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.collections import LineCollection
    from matplotlib.figure import Figure
    from matplotlib.tri import Triangulation

    w, h = size
    fig = Figure(figsize=(w / 100, h / 100), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ok = np.isfinite(sc.values)
    vals = np.where(ok, sc.values, 0.0)
    tri = Triangulation(sc.xy[:, 0], sc.xy[:, 1], sc.triangles)
    tri.set_mask(~ok[sc.triangles].all(axis=1))
    vmin, vmax = _colour_range(sc.values[ok])
    pc = ax.tripcolor(tri, vals, shading="gouraud", cmap=cmap, vmin=vmin, vmax=vmax)
    if edges:
        ax.triplot(tri, lw=0.15, color="k", alpha=0.35)
    cb = fig.colorbar(pc, ax=ax, label=sc.label, shrink=0.85)
    cb.formatter.set_useOffset(False)
    handles = []
    if forces and len(sc.cx):
        segs, rel, fmax, spacing = _force_segments(sc)
        if len(segs):
            # the widest segment: 4 pt, or less where contact points lie closer than that
            pt_per_m = 0.75 * w / (sc.box[1] - sc.box[0]) * 72.0 / 100.0
            wmax = float(np.clip(0.7 * spacing * pt_per_m, 0.8, 4.0))
            lc = LineCollection(segs, linewidths=wmax * (0.15 + 0.85 * rel), colors="k",
                                capstyle="butt",
                                label=f"contact force (max {fmax:.3g} N)")
            ax.add_collection(lc)
            handles.append(lc)
    for label, pts, style in _markers(sc):
        handles.append(ax.scatter(pts[:, 0], pts[:, 1], label=label, zorder=3, **style))
    if handles:
        fig.legend(handles=handles, loc="outside lower center", ncols=len(handles),
                   fontsize="small", frameon=False)
    x0, x1, y0, y1 = sc.box
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(sc.title, fontsize="medium")
    ax.ticklabel_format(style="sci", scilimits=(-3, 3))
    return _save_png(fig, path)


def display_available() -> bool:
    """Whether an interactive window can be opened (an X or Wayland display on Linux)."""
    if sys.platform.startswith(("win", "darwin")):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _render_pyvista(sc: _Scene2D, path: Path | None, size: tuple[int, int], edges: bool,
                    forces: bool, cmap: str) -> Path | None:
    """Off-screen PNG (``path``) or, with ``path=None``, an interactive window."""
    import pyvista as pv

    if path is not None:  # off screen: VTK's complaint about a missing X display is noise
        try:
            from vtkmodules.vtkCommonCore import vtkLogger

            vtkLogger.SetStderrVerbosity(vtkLogger.VERBOSITY_OFF)
        except ImportError:  # pragma: no cover (an older VTK)
            pass
    pts = np.column_stack([sc.xy, np.zeros(len(sc.xy))])
    cells = np.column_stack([np.full(len(sc.triangles), 3), sc.triangles]).ravel()
    grid = pv.UnstructuredGrid(cells, np.full(len(sc.triangles), pv.CellType.TRIANGLE), pts)
    grid.point_data[sc.label] = np.where(np.isfinite(sc.values), sc.values, np.nan)
    pl = pv.Plotter(off_screen=path is not None, window_size=list(size))
    pl.set_background("white")
    pl.add_mesh(grid, scalars=sc.label, cmap=cmap, show_edges=edges, edge_color="gray",
                clim=_colour_range(sc.values[np.isfinite(sc.values)]),
                nan_color="lightgray", scalar_bar_args={"title": sc.label, "color": "black"})
    if forces and len(sc.cx):
        segs, rel, _, _ = _force_segments(sc)
        # VTK draws one width per actor: three classes of force
        for lo, hi, lw in ((0.0, 1 / 3, 2.0), (1 / 3, 2 / 3, 4.0), (2 / 3, 2.0, 6.0)):
            sel = (rel >= lo) & (rel < hi)
            if sel.any():
                s3 = np.concatenate([segs[sel], np.zeros((int(sel.sum()), 2, 1))], axis=2)
                lines = pv.line_segments_from_points(s3.reshape(-1, 3))
                pl.add_mesh(lines, color="black", line_width=lw)
    colours = {"tab:blue": "blue", "tab:orange": "orange", "tab:red": "red"}
    for label, p2, style in _markers(sc):
        c = style.get("color") or style.get("edgecolors")
        cloud = pv.PolyData(np.column_stack([p2, np.full(len(p2), 1e-9)]))
        pl.add_mesh(cloud, color=colours.get(c, "black"), point_size=8,
                    render_points_as_spheres=True, label=label)
    pl.add_text(sc.title, font_size=10, color="black")
    pl.view_xy()
    x0, x1, y0, y1 = sc.box
    pl.camera.focal_point = (0.5 * (x0 + x1), 0.5 * (y0 + y1), 0.0)
    pl.camera.position = (0.5 * (x0 + x1), 0.5 * (y0 + y1), 10.0 * max(x1 - x0, y1 - y0))
    pl.camera.parallel_projection = True
    pl.camera.parallel_scale = 0.5 * max(y1 - y0, (x1 - x0) * size[1] / size[0])
    if path is None:
        pl.show()
        return None
    img = pl.screenshot(return_img=True)
    pl.close()
    from matplotlib.image import imsave

    _atomic_write_bytes(path, lambda fh: imsave(fh, img, format="png"))
    return path


def render_frame(frame: Frame, out: str | os.PathLike | None, *, field_name: str = DEFAULT_FIELD,
                 scale: float | str = 1.0, region=None, backend: str = "auto",
                 size: tuple[int, int] = (900, 700), edges: bool = False, forces: bool = True,
                 cmap: str = "viridis") -> Path | None:
    """Draw ``frame`` to the PNG ``out`` (or, with ``out=None`` and the pyvista backend, in
    a window). ``backend``: ``"auto"`` (matplotlib for a PNG, pyvista for a window),
    ``"matplotlib"`` or ``"pyvista"``."""
    if backend not in ("auto", "matplotlib", "pyvista"):
        raise CaseError(f"unknown backend {backend!r} (auto, matplotlib, pyvista)",
                        key="--backend")
    w, h = (int(v) for v in size)
    if not (50 <= w <= 8000 and 50 <= h <= 8000):
        raise CaseError(f"width and height must be 50..8000 pixels, got {w} x {h}",
                        key="--size")
    sc = _prepare(frame, field_name, scale, region)
    if out is None:
        if backend == "matplotlib":
            raise CaseError("the matplotlib backend draws PNG files only: give --out",
                            key="--backend")
        return _render_pyvista(sc, None, (w, h), edges, forces, cmap)
    out = Path(out)
    if out.suffix.lower() != ".png":
        raise CaseError(f"the picture is a PNG: the name must end in .png, got {out.name!r}",
                        key="--out")
    if not out.parent.is_dir():
        raise CaseError(f"folder {out.parent} does not exist", key="--out")
    if backend == "pyvista":
        return _render_pyvista(sc, out, (w, h), edges, forces, cmap)
    return _render_matplotlib(sc, out, (w, h), edges, forces, cmap)


def show_results(result_dir, *, step: int | None = None, field_name: str = DEFAULT_FIELD,
                 scale: float | str = 1.0, out=None, region=None, backend: str = "auto",
                 size: tuple[int, int] = (900, 700), edges: bool = False,
                 forces: bool = True) -> Path | None:
    """``fem-contact show``: render one step of a result folder.

    With ``out=None``: an interactive pyvista window if there is a display (returns
    ``None``), else the PNG ``RESULT_DIR/show_<field>_step<N>.png`` (returned).
    """
    folder = ResultFolder(result_dir)
    frame = folder.frame(step)
    field_values(frame.point_data, field_name)  # an unknown field: CaseError before drawing
    default_png = folder.path / f"show_{field_name}_step{frame.step}.png"
    if out is None and (backend == "matplotlib" or not display_available()):
        out = default_png
    kw = dict(field_name=field_name, scale=scale, region=region, size=size, edges=edges,
              forces=forces)
    if out is not None:
        return render_frame(frame, out, backend=backend, **kw)
    try:
        return render_frame(frame, None, backend=backend, **kw)
    except CaseError:
        raise
    except Exception as exc:  # a display that cannot be used after all: a PNG instead
        log.warning("cannot open a window (%s: %s); writing a PNG instead",
                    type(exc).__name__, exc)
        return render_frame(frame, default_png, backend="matplotlib", **kw)


# --------------------------------------------------------------------------- plot


def _main_curve(folder: ResultFolder, h: dict[str, np.ndarray], x: str | None,
                y: str | None) -> dict[str, Any]:
    """Columns, scales and labels of the main curve (see :func:`plot_results`)."""
    case = folder.case()
    curve = (case.get("output") or {}).get("curve") or {}
    if x or y:
        if not (x and y):
            raise CaseError("give both --x and --y", key="--x" if y else "--y")
        for k, c in (("--x", x), ("--y", y)):
            if c not in h:
                close = difflib.get_close_matches(c, list(h), n=1)
                hint = f"; did you mean {close[0]!r}?" if close else ""
                raise CaseError(f"no column {c!r} in history.csv{hint}", key=k)
        return {"x": x, "y": y, "xs": 1.0, "ys": 1.0, "xl": x, "yl": y}
    if "specimen.stress" in h and "specimen.strain" in h:
        if curve.get("x") == "specimen.strain" and curve.get("y") == "specimen.stress":
            return {"x": curve["x"], "y": curve["y"], "xs": curve.get("x_scale", 1.0),
                    "ys": curve.get("y_scale", 1.0), "xl": curve.get("xlabel") or curve["x"],
                    "yl": curve.get("ylabel") or curve["y"]}
        return {"x": "specimen.strain", "y": "specimen.stress", "xs": 1.0, "ys": 1e-6,
                "xl": "specimen strain", "yl": "specimen stress [MPa]"}
    if curve.get("x") in h and curve.get("y") in h:
        return {"x": curve["x"], "y": curve["y"], "xs": curve.get("x_scale", 1.0),
                "ys": curve.get("y_scale", 1.0), "xl": curve.get("xlabel") or curve["x"],
                "yl": curve.get("ylabel") or curve["y"]}
    # the first platen or boundary whose displacement changes: force against displacement
    groups = [c[:-3] for c in h if c.endswith(".ux") and f"{c[:-3]}.fy" in h]
    platens = set(case.get("platens") or {})
    groups.sort(key=lambda g: g not in platens)  # platens first, file order kept
    for g in groups:
        ranges = [float(np.ptp(h[f"{g}.u{c}"])) if len(h[f"{g}.u{c}"]) else 0.0 for c in "xy"]
        if max(ranges) > 0:
            c = "xy"[int(np.argmax(ranges))]
            ux, fx = f"{g}.u{c}", f"{g}.f{c}"
            # a support pushed in -y: draw -u and -f, so that the curve rises
            xs = -1.0 if np.nanmean(h[ux]) < 0 else 1.0
            ys = -1.0 if np.nanmean(h[fx]) < 0 else 1.0
            return {"x": ux, "y": fx, "xs": xs, "ys": ys, "peak": False,
                    "xl": f"{'-' if xs < 0 else ''}{ux} [m]",
                    "yl": f"{'-' if ys < 0 else ''}{fx} [N] (reaction)"}
    raise CaseError("history.csv has no curve to plot (no specimen columns, no "
                    "output.curve, no moving boundary); give --x and --y",
                    key=str(folder.path / "history.csv"))


def plot_results(result_dir, *, out=None, x: str | None = None,
                 y: str | None = None) -> Path:
    """``fem-contact plot``: the main curve and the Newton history in one PNG.

    The curve is ``specimen.stress`` against ``specimen.strain`` if the history has them,
    else the case's ``output.curve`` (from the ``case.toml`` the run stored), else the
    force against the displacement of the first platen or boundary that moves; ``x`` and
    ``y`` name the columns instead. Default ``out``: ``RESULT_DIR/plot.png``.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    folder = ResultFolder(result_dir)
    h = folder.history()
    spec = _main_curve(folder, h, x, y)
    out = folder.path / "plot.png" if out is None else Path(out)
    if out.suffix.lower() != ".png":
        raise CaseError(f"the picture is a PNG: the name must end in .png, got {out.name!r}",
                        key="--out")
    if not out.parent.is_dir():
        raise CaseError(f"folder {out.parent} does not exist", key="--out")
    newton_csv = folder.path / "newton.csv"
    fig = Figure(figsize=(12.0, 4.8), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    ax1, ax2 = fig.subplots(1, 2)
    draw_curve(ax1, np.asarray(h[spec["x"]], float) * spec["xs"],
               np.asarray(h[spec["y"]], float) * spec["ys"], xlabel=spec["xl"],
               ylabel=spec["yl"], title=folder.case_name(), marker_peak=spec.get("peak", True),
               what=f"plot {out.name}")
    if newton_csv.is_file():
        draw_newton(fig, ax2, folder.newton(), what=f"plot {out.name}")
    else:
        ax2.text(0.5, 0.5, "no newton.csv", ha="center", va="center", transform=ax2.transAxes)
        ax2.set_title("Newton convergence")
    return _save_png(fig, out)
