"""Result files of a run (DESIGN 3): ``summary.json``, ``history.csv``, ``newton.csv``,
``.pvd`` time series of ``.vtu`` files, and PNG plots.

Everything is written by one :class:`ResultWriter` that owns an output folder::

    with ResultWriter("results/run1", overwrite=True) as out:
        out.append_history({"step": 1, "load": 0.1, "force": 12.5})
        out.append_newton({"step": 1, "attempt": 1, "iteration": 0, "residual": 1.0})
        out.write_vtk("bodies", 1, 0.1, grid)  # vtk/bodies_000001.vtu + bodies.pvd
        out.write_summary({"status": "completed", "steps": 1})
        out.plot_curve(strain, stress, xlabel="strain", ylabel="stress [Pa]", title="specimen")

Guarantees that users and their scripts rely on:

* Every file lands inside the output folder; names with path separators, ``..`` or a
  leading dot are rejected with ``ValueError``.
* Every file (``summary.json``, ``case.toml``, ``history.csv``, ``newton.csv``, ``*.pvd``,
  ``*.vtu``, ``*.png``) is replaced atomically (a temporary file ``.NAME.*.tmp`` in the same
  folder, fsync, ``os.replace``): a reader, a kill or a crash sees the old file or the new
  one, never half of one. ``FEM_CONTACT_FSYNC=0`` in the environment skips the fsyncs
  (the test suite sets it): a killed run still leaves whole files (the rename is atomic),
  only a crash of the machine itself may then lose the files of the last steps.
* The CSV tables are rewritten that way at every row, so a crash keeps every row already
  appended, each complete. Floats are written with ``repr`` (shortest string that
  round-trips exactly), so a result read back is bit-identical to the one computed.
* ``checkpoint.npz`` (:meth:`ResultWriter.write_checkpoint`, :func:`read_checkpoint`): the
  state a run needs to continue after its last converged step, one file replaced
  atomically like the others, so that it always matches a complete step;
  ``ResultWriter(out_dir, resume=True)`` and :meth:`ResultWriter.resume_at` take over the
  folder of an interrupted run at that step.
* An I/O failure mid-run (disk full, permissions changed) raises :class:`OutputError`
  (``"disk full: ..."`` when it is one); files written before stay as they were. A bad
  output folder at start-up raises :class:`~fem_contact.errors.CaseError` with
  ``key="--out"`` (:func:`check_out_dir` checks one without touching it).

meshio (:meth:`VtkGrid.to_meshio`) and matplotlib (PNG, Agg canvas, no display and no
pyplot state) are imported only when first used.
"""

from __future__ import annotations

import csv
import datetime as _dt
import enum
import errno
import functools
import io
import json
import logging
import math
import os
import queue
import re
import secrets
import threading
import time
import zipfile
from collections.abc import Callable, Iterable, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import IO, Any
from xml.sax.saxutils import quoteattr

import numpy as np

from fem_contact.errors import CaseError, FemContactError
from fem_contact.interfaces.vtu import write_vtu

logger = logging.getLogger(__name__)

__all__ = [
    "OutputError",
    "ResultWriter",
    "VtkGrid",
    "check_out_dir",
    "draw_curve",
    "draw_newton",
    "merge_grids",
    "read_history",
    "render_curve",
    "render_newton",
]

SUMMARY = "summary.json"
HISTORY = "history.csv"
NEWTON = "newton.csv"
RUN_LOG = "run.log"
CASE = "case.toml"
CHECKPOINT = "checkpoint.npz"
VTK_DIR = "vtk"

# files a ResultWriter knows it wrote (removed by overwrite=True); everything else is kept
_KNOWN_FILES = (SUMMARY, HISTORY, NEWTON, RUN_LOG, CASE, CHECKPOINT)
_KNOWN_PATTERNS = ("*.png", "*.pvd", ".*.tmp")
_KNOWN_VTK_PATTERNS = ("*.vtu", ".*.tmp")

# a file or series name: no separators, no leading dot, no ".."
_NAME_RE = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.\-]*")

# meshio cell type -> nodes per cell (the ones a 2D/3D FE code may hand us)
NODES_PER_CELL = {
    "vertex": 1,
    "line": 2,
    "line3": 3,
    "triangle": 3,
    "triangle6": 6,
    "quad": 4,
    "quad8": 8,
    "quad9": 9,
    "tetra": 4,
    "tetra10": 10,
    "hexahedron": 8,
    "wedge": 6,
    "pyramid": 5,
}


class OutputError(FemContactError):
    """Writing a result file failed mid-run (disk full, permissions, ...).

    Files written before the failure are kept as they were; ``path`` is the file that could
    not be written.
    """

    def __init__(self, message: str, path: str | os.PathLike | None = None):
        self.path = Path(path) if path is not None else None
        super().__init__(message)


# --------------------------------------------------------------------------- atomic files


def _check_name(name: str, what: str = "name") -> str:
    if not isinstance(name, str) or not _NAME_RE.fullmatch(name) or ".." in name:
        raise ValueError(
            f"invalid {what} {name!r}: use letters, digits, '_', '-', '.', no path separators,"
            " no leading dot and no '..'"
        )
    return name


def _durable() -> bool:
    """False when ``FEM_CONTACT_FSYNC=0``: no fsync (read at every write)."""
    return os.environ.get("FEM_CONTACT_FSYNC", "1").strip() != "0"


def _fsync_dir(folder: Path) -> None:
    """Make a rename durable (best effort: not every platform can open a folder)."""
    if not _durable():
        return
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


#: errno values that mean "no room left" (a full disk, an exhausted quota)
_FULL = {errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC), errno.EFBIG}


def _write_failure(path: Path, exc: OSError) -> str:
    """The message of an :class:`OutputError`; says so plainly when the disk is full."""
    if exc.errno in _FULL:
        return f"disk full: cannot write {path} ({exc.strerror or exc})"
    return f"cannot write {path}: {exc.strerror or exc}"


def _output_error_for(path: Path, exc: OSError) -> OutputError:
    return OutputError(_write_failure(path, exc), path=path)


def _tmp_name(final: Path) -> Path:
    return final.with_name(f".{final.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")


@contextmanager
def _atomic_path(final: Path):
    """Yield a temporary path next to ``final``; on success fsync it and rename it onto
    ``final``. On any failure the temporary file is removed and ``final`` is untouched;
    an ``OSError`` becomes :class:`OutputError`."""
    tmp = _tmp_name(final)
    try:
        # create it ourselves (0o666 & ~umask, unlike mkstemp's 0o600)
        os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
        yield tmp
        if _durable():
            fd = os.open(tmp, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        os.replace(tmp, final)
    except BaseException as exc:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            logger.warning("could not remove temporary file %s", tmp)
        if isinstance(exc, OSError):
            raise OutputError(_write_failure(final, exc), path=final) from exc
        raise
    _fsync_dir(final.parent)
    logger.debug("wrote %s", final)


def _atomic_write_bytes(final: Path, write: Callable[[IO[bytes]], None]) -> None:
    with _atomic_path(final) as tmp, open(tmp, "wb") as fh:
        write(fh)


# --------------------------------------------------------------------------- JSON


def _jsonable(obj: Any, where: str = "summary") -> Any:
    """Plain JSON types from numpy scalars/arrays, Paths, dataclasses, enums, datetimes;
    non-finite floats become ``None`` (JSON ``null``)."""
    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if isinstance(obj, int):
        return int(obj)
    if isinstance(obj, float):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.generic):
        return _jsonable(obj.item(), where)
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist(), where)
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if isinstance(obj, enum.Enum):
        return _jsonable(obj.value, where)
    if isinstance(obj, (_dt.datetime, _dt.date)):
        return obj.isoformat()
    if is_dataclass(obj) and not isinstance(obj, type):
        obj = {f.name: getattr(obj, f.name) for f in fields(obj)}
    if isinstance(obj, Mapping):
        out: dict[str, Any] = {}
        for key, value in obj.items():
            skey = key if isinstance(key, str) else str(_jsonable(key, where))
            if skey in out:
                raise ValueError(f"{where}: two keys both read {skey!r}")
            out[skey] = _jsonable(value, f"{where}.{skey}")
        return out
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v, f"{where}[{i}]") for i, v in enumerate(obj)]
    if isinstance(obj, (set, frozenset)):
        return sorted((_jsonable(v, where) for v in obj), key=repr)
    raise TypeError(f"{where}: cannot write a {type(obj).__name__} to JSON")


# --------------------------------------------------------------------------- CSV


def _csv_cell(value: Any, column: str) -> str:
    """One CSV field; floats via ``repr`` (exact round trip), ``None`` -> empty."""
    if value is None:
        return ""
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, bool):
        return "1" if value else "0"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value)  # 'nan', 'inf', '-inf' for non-finite values
    if isinstance(value, str):
        return value
    if isinstance(value, enum.Enum):
        return _csv_cell(value.value, column)
    raise TypeError(f"column {column!r}: a CSV value must be a scalar, not {type(value).__name__}")


def _write_now(write: Callable[[], None], undo: Callable[[], None] | None = None) -> None:
    """``write()``; if it fails, ``undo()`` and raise."""
    try:
        write()
    except BaseException:
        if undo is not None:
            undo()
        raise


class _CsvLog:
    """A CSV table whose columns are fixed by its first row, replaced atomically on disk at
    every row (write then rename, like the other result files).

    The file's bytes are kept in memory; each :meth:`append` writes them, plus the new row, to
    a temporary file, fsyncs it and renames it onto the table. A crash or a kill at any
    moment leaves the previous table or the new one, every row complete; a failed write
    (disk full) leaves the file and this object as they were before the row. The cost of a
    row is a rewrite of the table (about 2 ms for 1 MB here), small next to a Newton
    iteration.
    """

    def __init__(self, path: Path, submit: Callable[..., None] | None = None):
        self.path = path
        self.columns: tuple[str, ...] | None = None
        self._data = bytearray()
        # ``submit(write, undo)``: the rewrite handed to the writer's background thread
        # (ResultWriter(background=True)), in order with its other files; None: now
        self._submit = submit or _write_now

    def append(self, row: Mapping[str, Any]) -> None:
        self.extend([row])

    def extend(self, rows: Iterable[Mapping[str, Any]]) -> None:
        """Append rows in one atomic rewrite; all are validated before anything is written
        (a bad row raises ``ValueError``/``TypeError`` and writes none of them)."""
        columns = self.columns
        lines: list[Sequence[str]] = []
        for row in rows:
            if not isinstance(row, Mapping) or not row:
                raise ValueError(f"{self.path.name}: a row must be a non-empty mapping")
            for key in row:
                if not isinstance(key, str) or not key:
                    raise ValueError(f"{self.path.name}: column names must be non-empty strings")
            if columns is None:
                columns = tuple(row)
                lines.append(columns)
            else:
                new = [k for k in row if k not in columns]
                if new:
                    raise ValueError(
                        f"{self.path.name}: new column(s) {new} after the header {list(columns)}"
                    )
            lines.append([_csv_cell(row.get(c), c) for c in columns])
        if not lines:
            return
        buf = io.StringIO()
        csv.writer(buf, lineterminator="\n").writerows(lines)
        added = buf.getvalue().encode("utf-8")
        # the table's bytes with these rows, written now or by the writer's background
        # thread (``submit``); a write that fails takes the table back to before these
        # rows (a background thread makes none of the later writes after a failure, so
        # the rows appended since are dropped too), as on disk
        old_len, old_columns = len(self._data), self.columns
        self._data += added
        self.columns = columns
        content = bytes(self._data)

        def undo() -> None:
            del self._data[old_len:]
            self.columns = old_columns

        def write() -> None:
            _atomic_write_bytes(self.path, lambda fh: fh.write(content))

        self._submit(write, undo)

    def close(self) -> None:
        """Nothing to do: every row is on disk (fsynced) when :meth:`append` returns, or,
        with ``submit``, when the writer's background thread has written it."""

    def reopen(self, last_step: int) -> list[int]:
        """Take over the table on disk, keeping the header and the rows whose ``step`` is
        at most ``last_step`` (the file is rewritten, atomically, if that drops rows);
        later appends continue it byte for byte. Returns the steps of the rows kept. A
        table without a ``step`` column raises :class:`CaseError`."""
        try:
            data = self.path.read_bytes()
        except FileNotFoundError:
            data = b""
        except OSError as exc:
            raise OutputError(f"cannot read {self.path}: {exc.strerror or exc}",
                              path=self.path) from exc
        lines = data.splitlines(keepends=True)
        if not lines:
            self._data, self.columns = bytearray(), None
            return []
        try:
            header = next(csv.reader([lines[0].decode("utf-8")]))
            col = header.index("step")
            kept, steps = [lines[0]], []
            for ln in lines[1:]:
                fields_ = next(csv.reader([ln.decode("utf-8")]))
                step = int(fields_[col])
                if step <= last_step and ln.endswith(b"\n"):
                    kept.append(ln)
                    steps.append(step)
        except (ValueError, IndexError, StopIteration, UnicodeDecodeError) as exc:
            raise CaseError(f"{self.path} is not a table written by fem-contact ({exc})",
                            key="--resume") from exc
        new = b"".join(kept)
        if new != data:
            _atomic_write_bytes(self.path, lambda fh: fh.write(new))
        self._data, self.columns = bytearray(new), tuple(header)
        return steps


def _parse_column(values: list[str]) -> np.ndarray:
    """int64 if every value is an integer, float64 if every non-empty value is a number
    (empty -> nan), else str."""
    if values and all(re.fullmatch(r"[+-]?\d+", v) for v in values):
        return np.array([int(v) for v in values], dtype=np.int64)
    try:
        return np.array([float(v) if v != "" else np.nan for v in values], dtype=np.float64)
    except ValueError:
        return np.array(values, dtype=str)


def read_history(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a CSV written by :class:`ResultWriter` (``history.csv``, ``newton.csv``).

    Returns ``{column: array}`` in header order; each array has one entry per row: int64
    when every value is an integer, float64 when every value is a number (empty cells and
    ``nan`` give NaN, ``inf`` gives inf), str otherwise. An empty file gives ``{}``.
    """
    with open(path, newline="", encoding="utf-8") as fh:
        rows = list(csv.reader(fh))
    if not rows:
        return {}
    header, body = rows[0], rows[1:]
    for i, r in enumerate(body, start=2):
        if len(r) != len(header):
            raise ValueError(f"{path}: line {i} has {len(r)} fields, the header {len(header)}")
    return {name: _parse_column([r[j] for r in body]) for j, name in enumerate(header)}


# --------------------------------------------------------------------------- VTK


def _as_field(name: str, arr: Any, n: int, where: str) -> np.ndarray:
    a = np.asarray(arr)
    if a.dtype == bool:
        a = a.astype(np.uint8)
    if a.dtype.kind not in "iuf":
        raise TypeError(f"{where} {name!r}: numeric array expected, got dtype {a.dtype}")
    if a.ndim not in (1, 2) or a.shape[0] != n:
        raise ValueError(
            f"{where} {name!r}: shape (n,) or (n, k) with n = {n} expected, got {a.shape}"
        )
    return a


@dataclass(frozen=True)
class VtkGrid:
    """One unstructured grid at one time step.

    * ``points``: Shape (n, 2) or (n, 3); 2D points get z = 0.
    * ``cells``: ``[(meshio_type, connectivity (m, k))]``, types ``"vertex"``, ``"line"``,
      ``"triangle"``, ``"triangle6"`` (meshio/VTK node order: vertices, then the midside
      nodes of edges 0-1, 1-2, 2-0), ...; indices into ``points``.
    * ``point_data``: ``{name: (n,) or (n, k)}``; 2-vectors are written with a zero third
      component so that ParaView treats them as vectors.
    * ``cell_data``: ``{name: [one (m_b,) or (m_b, k) array per cell block]}``.

    Arrays are validated here, not copied; bools are stored as uint8.
    """

    points: np.ndarray
    cells: list[tuple[str, np.ndarray]] = field(default_factory=list)
    point_data: dict[str, np.ndarray] = field(default_factory=dict)
    cell_data: dict[str, list[np.ndarray]] = field(default_factory=dict)

    def __post_init__(self):
        pts = np.asarray(self.points, dtype=np.float64)
        if pts.size == 0:
            pts = pts.reshape(0, pts.shape[-1] if pts.ndim == 2 and pts.shape[-1] in (2, 3) else 3)
        if pts.ndim != 2 or pts.shape[1] not in (2, 3):
            raise ValueError(f"VtkGrid points: shape (n, 2) or (n, 3) expected, got {pts.shape}")
        n = pts.shape[0]
        cells = []
        for ctype, conn in self.cells:
            if ctype not in NODES_PER_CELL:
                raise ValueError(f"VtkGrid: unknown cell type {ctype!r}")
            c = np.asarray(conn)
            k = NODES_PER_CELL[ctype]
            if c.size == 0:
                c = c.reshape(0, k).astype(np.int64)
            if c.ndim == 1 and k == 1:
                c = c[:, None]
            if c.dtype.kind not in "iu":
                raise TypeError(f"VtkGrid {ctype!r} cells: integer array expected, got {c.dtype}")
            if c.ndim != 2 or c.shape[1] != k:
                raise ValueError(f"VtkGrid {ctype!r} cells: shape (m, {k}) expected, got {c.shape}")
            if c.size and (c.min() < 0 or c.max() >= n):
                raise ValueError(f"VtkGrid {ctype!r} cells: node index out of range 0..{n - 1}")
            cells.append((ctype, c))
        point_data = {
            name: _as_field(name, a, n, "VtkGrid point_data") for name, a in self.point_data.items()
        }
        cell_data = {}
        for name, blocks in self.cell_data.items():
            blocks = list(blocks)
            if len(blocks) != len(cells):
                raise ValueError(
                    f"VtkGrid cell_data {name!r}: {len(blocks)} arrays for {len(cells)} cell blocks"
                )
            cell_data[name] = [
                _as_field(name, a, len(c), "VtkGrid cell_data")
                for a, (_, c) in zip(blocks, cells, strict=True)
            ]
            if len({a.shape[1:] for a in cell_data[name]}) > 1:
                raise ValueError(f"VtkGrid cell_data {name!r}: blocks have different widths")
        object.__setattr__(self, "points", pts)
        object.__setattr__(self, "cells", cells)
        object.__setattr__(self, "point_data", point_data)
        object.__setattr__(self, "cell_data", cell_data)

    @property
    def n_points(self) -> int:
        return self.points.shape[0]

    @property
    def n_cells(self) -> int:
        return sum(len(c) for _, c in self.cells)

    @classmethod
    def from_points(cls, points: Any, point_data: Mapping[str, Any] | None = None) -> VtkGrid:
        """A point cloud (e.g. contact points), one ``"vertex"`` cell per point; zero points
        give a valid empty grid (pass the same ``point_data`` names, as empty arrays, so that
        every step of a series has the same fields)."""
        pts = np.asarray(points, dtype=np.float64)
        if pts.size == 0:
            pts = pts.reshape(0, pts.shape[-1] if pts.ndim == 2 and pts.shape[-1] in (2, 3) else 3)
        n = pts.shape[0]
        return cls(pts, [("vertex", np.arange(n, dtype=np.int64)[:, None])], dict(point_data or {}))

    def to_meshio(self):
        """The meshio mesh written to disk: 3D points, 2-vectors padded to 3 components."""
        import meshio

        return meshio.Mesh(
            _pad3(self.points),
            [(t, c) for t, c in self.cells],
            point_data={k: _pad3(v) for k, v in self.point_data.items()},
            cell_data={k: [_pad3(a) for a in v] for k, v in self.cell_data.items()},
        )


def _pad3(a: np.ndarray) -> np.ndarray:
    if a.ndim == 2 and a.shape[1] == 2:
        return np.column_stack([a, np.zeros(a.shape[0], dtype=a.dtype)])
    return a


def vtu_arrays(g: VtkGrid) -> tuple:
    """``write_vtu``'s arguments for the grid ``g``: points and every field padded to three
    components (VTK's vectors), as :meth:`ResultWriter.write_vtk` writes them."""
    return (_pad3(g.points), list(g.cells), {k: _pad3(v) for k, v in g.point_data.items()},
            {k: [_pad3(a) for a in v] for k, v in g.cell_data.items()})


def merge_grids(
    grids: Sequence[VtkGrid], *, id_name: str = "body_id", ids: Iterable[int] | None = None
) -> VtkGrid:
    """Merge grids (one per body) into one, with an integer cell field ``id_name``
    (``ids[i]`` on every cell of ``grids[i]``; default ``i``).

    All grids must carry the same point_data and cell_data names. Points are stacked in
    order and each grid's connectivity is offset accordingly; cell blocks are kept as given.
    """
    grids = list(grids)
    ids = list(range(len(grids))) if ids is None else [int(i) for i in ids]
    if len(ids) != len(grids):
        raise ValueError(f"merge_grids: {len(ids)} ids for {len(grids)} grids")
    if not grids:
        return VtkGrid(np.zeros((0, 3)), [], {}, {id_name: []})
    # names in the first grid's order (not a set's: its order changes with the hash seed,
    # and so would the bytes of the .vtu)
    pnames, cnames = list(grids[0].point_data), list(grids[0].cell_data)
    for g in grids[1:]:
        if set(g.point_data) != set(pnames) or set(g.cell_data) != set(cnames):
            raise ValueError("merge_grids: all grids need the same point_data and cell_data names")
    if id_name in cnames:
        raise ValueError(f"merge_grids: the grids already have a cell field {id_name!r}")
    dim = max(g.points.shape[1] for g in grids)
    points = np.concatenate(
        [g.points if g.points.shape[1] == dim else _pad3(g.points) for g in grids]
    )
    cells, offset = [], 0
    cell_data: dict[str, list[np.ndarray]] = {name: [] for name in cnames}
    cell_data[id_name] = []
    for g, gid in zip(grids, ids, strict=True):
        for b, (ctype, conn) in enumerate(g.cells):
            cells.append((ctype, conn + offset))
            for name in cnames:
                cell_data[name].append(g.cell_data[name][b])
            cell_data[id_name].append(np.full(len(conn), gid, dtype=np.int32))
        offset += g.n_points
    point_data = {name: np.concatenate([g.point_data[name] for g in grids]) for name in pnames}
    return VtkGrid(points, cells, point_data, cell_data)


def _pvd_text(entries: Sequence[tuple[float, str]]) -> str:
    lines = [
        '<?xml version="1.0"?>',
        '<VTKFile type="Collection" version="0.1" byte_order="LittleEndian">',
        "  <Collection>",
    ]
    for t, file in entries:
        lines.append(f'    <DataSet timestep="{t!r}" group="" part="0" file={quoteattr(file)}/>')
    lines += ["  </Collection>", "</VTKFile>", ""]
    return "\n".join(lines)


# --------------------------------------------------------------------------- plots


def _new_figure():
    """A Figure on an Agg canvas: no display, no pyplot global state."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 4.8), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save_png(fig, path: Path) -> Path:
    _atomic_write_bytes(path, lambda fh: fig.savefig(fh, format="png"))
    return path


def draw_curve(
    ax,
    x: Any,
    y: Any,
    *,
    xlabel: str,
    ylabel: str,
    title: str,
    marker_peak: bool = False,
    what: str = "plot",
) -> None:
    """Draw ``y(x)`` on the matplotlib axes ``ax``; ``marker_peak`` marks and labels the
    maximum of ``y``. The drawing of :func:`render_curve` and of ``fem-contact plot``."""
    x = np.asarray(x, dtype=np.float64).ravel()
    y = np.asarray(y, dtype=np.float64).ravel()
    if x.shape != y.shape:
        raise ValueError(f"plot: x has {x.size} values, y {y.size}")
    ax.plot(x, y, "-", color="C0", lw=1.5, marker="." if x.size < 50 else None)
    finite = np.isfinite(x) & np.isfinite(y)
    if not finite.any():
        logger.warning("%s: no finite data", what)
    elif marker_peak:
        i = int(np.flatnonzero(finite)[np.argmax(y[finite])])
        ax.plot([x[i]], [y[i]], "o", color="C3", ms=7, label=f"peak {y[i]:.4g} at {x[i]:.4g}")
        ax.legend(loc="best")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(True, alpha=0.3)


def render_curve(
    path: str | os.PathLike,
    x: Any,
    y: Any,
    *,
    xlabel: str,
    ylabel: str,
    title: str,
    marker_peak: bool = False,
) -> Path:
    """Plot ``y(x)`` to the PNG file ``path`` (atomically). ``marker_peak`` marks and labels
    the maximum of ``y``. Used by :meth:`ResultWriter.plot_curve`."""
    path = Path(path)
    fig = _new_figure()
    draw_curve(
        fig.add_subplot(),
        x,
        y,
        xlabel=xlabel,
        ylabel=ylabel,
        title=title,
        marker_peak=marker_peak,
        what=f"plot {path.name}",
    )
    return _save_png(fig, path)


_RESIDUAL_KEYS = ("residual", "residual_norm", "res_norm", "norm_r", "rnorm")


def _newton_columns(rows: Any) -> dict[str, np.ndarray]:
    if isinstance(rows, (str, os.PathLike)):
        return read_history(rows)
    if isinstance(rows, Mapping):
        return {k: np.asarray(v) for k, v in rows.items()}
    rows = list(rows)
    names: list[str] = []
    for r in rows:
        names += [k for k in r if k not in names]
    return {k: np.array([r.get(k, np.nan) for r in rows]) for k in names}


def draw_newton(fig, ax, newton: Any, *, residual: str | None = None, what: str = "plot") -> None:
    """Draw the Newton residual norm per iteration (log scale) on ``ax`` of ``fig``, one
    line per step and attempt; see :func:`render_newton` for ``newton`` and ``residual``."""
    cols = _newton_columns(newton)
    if residual is None:
        residual = next((k for k in _RESIDUAL_KEYS if k in cols), None)
        if residual is None:
            residual = next((k for k in cols if "res" in k.lower()), None)
    missing = [k for k in ("step", "iteration", residual) if k is None or k not in cols]
    if missing and cols:
        raise ValueError(
            f"plot_newton: columns step, iteration and a residual needed, have {list(cols)}"
        )
    groups: list[tuple[Any, Any, np.ndarray, np.ndarray]] = []
    if cols and len(cols["step"]):
        step = np.asarray(cols["step"])
        attempt = np.asarray(cols["attempt"]) if "attempt" in cols else np.ones_like(step)
        it = np.asarray(cols["iteration"], dtype=np.float64)
        res = np.asarray(cols[residual], dtype=np.float64)
        seen: dict[tuple, None] = dict.fromkeys(zip(step.tolist(), attempt.tolist(), strict=True))
        for s, a in seen:
            sel = (step == s) & (attempt == a)
            ok = sel & np.isfinite(res) & (res > 0)
            groups.append((s, a, it[ok], res[ok]))
    groups = [g for g in groups if len(g[2])]
    if not groups:
        logger.warning("%s: no Newton residuals to plot", what)
        ax.text(0.5, 0.5, "no Newton iterations", ha="center", va="center", transform=ax.transAxes)
    else:
        from matplotlib import colormaps
        from matplotlib.cm import ScalarMappable
        from matplotlib.colors import Normalize

        steps = np.array([float(g[0]) for g in groups])
        norm = Normalize(steps.min(), max(steps.max(), steps.min() + 1))
        cmap = colormaps["viridis"]
        several_attempts = len({g[1] for g in groups}) > 1
        if len(groups) <= 10:
            for s, a, x, r in groups:
                label = f"step {s}" + (f" (attempt {a})" if several_attempts else "")
                ax.semilogy(x, r, "o-", ms=3, lw=1, color=cmap(norm(float(s))), label=label)
            ax.legend(loc="best", fontsize="small")
        else:
            # one collection of lines and one of markers, coloured by step: an artist per
            # step took ~3 s to draw for the 1250-disk compression's 311 steps
            from matplotlib.collections import LineCollection

            ax.set_yscale("log")
            lines = LineCollection([np.column_stack([x, r]) for _, _, x, r in groups],
                                   colors=cmap(norm(steps)), linewidths=1)
            ax.add_collection(lines)
            ax.scatter(np.concatenate([g[2] for g in groups]),
                       np.concatenate([g[3] for g in groups]),
                       c=np.repeat(steps, [len(g[2]) for g in groups]), cmap=cmap, norm=norm,
                       s=9, zorder=lines.get_zorder() + 0.1)
            ax.autoscale_view()
            fig.colorbar(ScalarMappable(norm=norm, cmap=cmap), ax=ax, label="step")
        ax.xaxis.get_major_locator().set_params(integer=True)
    ax.set_xlabel("iteration")
    ax.set_ylabel(f"{residual or 'residual'} norm")
    ax.set_title("Newton convergence")
    ax.grid(True, which="both", alpha=0.3)


def render_newton(
    path: str | os.PathLike,
    newton: Any,
    *,
    residual: str | None = None,
) -> Path:
    """Plot the Newton residual norm per iteration (log scale), one line per step (and per
    attempt, if an ``attempt`` column is present), to the PNG file ``path``.

    ``newton``: a path to ``newton.csv``, a ``{column: array}`` mapping (as from
    :func:`read_history`) or a sequence of row dicts. Columns ``step`` and ``iteration`` are
    required; ``residual`` names the residual column (default: the first of
    ``residual, residual_norm, res_norm, norm_r, rnorm`` present, else the first column whose
    name contains ``res``). Non-positive and non-finite residuals are left out.
    """
    path = Path(path)
    fig = _new_figure()
    draw_newton(fig, fig.add_subplot(), newton, residual=residual, what=f"plot {path.name}")
    return _save_png(fig, path)


# --------------------------------------------------------------------------- checkpoints

_ZIP_DATE = (1980, 1, 1, 0, 0, 0)  # fixed, so that the same state gives the same bytes
_ARRAY = "__array__"
CHECKPOINT_META = "meta.json"


_PLAIN = (bool, int, float, str, type(None))  # JSON scalars as they are


def _split_arrays(obj: Any, arrays: dict[str, np.ndarray], where: str) -> Any:
    """JSON-able data with every numpy array replaced by ``{"__array__": name}``."""
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind not in "biuf":
            raise TypeError(f"checkpoint {where}: cannot store an array of dtype {obj.dtype}")
        name = where.strip("/") or "array"
        if name in arrays:
            name = f"{name}#{len(arrays)}"
        arrays[name] = obj
        return {_ARRAY: name}
    if isinstance(obj, Mapping):
        return {str(k): _split_arrays(v, arrays, f"{where}/{k}") for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        if all(type(v) in _PLAIN for v in obj):
            # (a row of the VTK series, [step, time, file]: the checkpoint's series grow
            # with the run, ~150k calls in the 311 of the 1250-disk compression otherwise)
            return list(obj)
        return [_split_arrays(v, arrays, f"{where}/{i}") for i, v in enumerate(obj)]
    if isinstance(obj, np.generic):
        return obj.item()
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    raise TypeError(f"checkpoint {where}: cannot store a {type(obj).__name__}")


def _join_arrays(obj: Any, load: Callable[[str], np.ndarray]) -> Any:
    if isinstance(obj, dict):
        if set(obj) == {_ARRAY}:
            return load(obj[_ARRAY])
        return {k: _join_arrays(v, load) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_join_arrays(v, load) for v in obj]
    return obj


def _write_checkpoint_zip(fh: IO[bytes], meta: Any, arrays: Mapping[str, np.ndarray]) -> None:
    """``meta.json`` (the nested data, arrays replaced by references: :func:`_split_arrays`)
    and one ``.npy`` entry per array, uncompressed (``numpy.load`` reads it too), fixed
    timestamps."""
    text = json.dumps(meta, separators=(",", ":"), allow_nan=True) + "\n"
    with zipfile.ZipFile(fh, "w", compression=zipfile.ZIP_STORED) as z:
        z.writestr(zipfile.ZipInfo(CHECKPOINT_META, date_time=_ZIP_DATE), text.encode())
        for name, a in arrays.items():
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_DATE)
            with z.open(info, "w", force_zip64=True) as f:
                np.lib.format.write_array(f, a, allow_pickle=False)


def read_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """The state saved by :meth:`ResultWriter.write_checkpoint`, arrays restored (exact).

    A missing file raises ``FileNotFoundError``; a file that is not a checkpoint raises
    :class:`~fem_contact.errors.CaseError` (``key="--resume"``). (Not in ``__all__``: the
    run's own format, read by :mod:`fem_contact.interfaces.runner`.)"""
    path = Path(path)
    try:
        with zipfile.ZipFile(path) as z:
            meta = json.loads(z.read(CHECKPOINT_META).decode("utf-8"))

            def load(name: str) -> np.ndarray:
                with z.open(f"{name}.npy") as f:
                    return np.lib.format.read_array(f, allow_pickle=False)

            return _join_arrays(meta, load)
    except FileNotFoundError:
        raise
    except (zipfile.BadZipFile, KeyError, ValueError, OSError, EOFError) as exc:
        raise CaseError(f"checkpoint {path} is unreadable ({exc})", key="--resume") from exc


# --------------------------------------------------------------------------- the writer


def check_out_dir(out_dir: str | os.PathLike, *, overwrite: bool = False) -> Path:
    """Check, creating and changing nothing, that a run can write its results to ``out_dir``.

    The folder must be a folder or not exist yet; if it exists it must be empty, unless
    ``overwrite``; and it (or, if it does not exist yet, its nearest existing parent) must
    accept a new file (tried with a temporary file, removed at once: this works as root
    too, where permission bits do not stop writes). Raises
    :class:`~fem_contact.errors.CaseError` with ``key="--out"``; returns the absolute path.
    Used before meshing, so that a bad folder is reported (exit 2) before any work is done.
    """
    out = Path(out_dir).absolute()
    if out.exists() or out.is_symlink():
        if not out.is_dir():
            raise CaseError(f"output folder {out} exists and is not a folder", key="--out")
        try:
            non_empty = any(out.iterdir())
        except OSError as exc:
            raise CaseError(
                f"cannot read output folder {out}: {exc.strerror or exc}", key="--out"
            ) from exc
        if non_empty and not overwrite:
            again = (", or --resume to continue the run in it"
                     if (out / CHECKPOINT).is_file() else "")
            raise CaseError(
                f"output folder {out} exists and is not empty (use --overwrite to reuse "
                f"it{again})",
                key="--out",
            )
        where = out
    else:
        where = out.parent
        while not (where.exists() or where.is_symlink()) and where != where.parent:
            where = where.parent
        if not where.is_dir():
            raise CaseError(
                f"cannot create output folder {out}: {where} is not a folder", key="--out"
            )
    probe = _tmp_name(where / "write-probe")
    try:
        os.close(os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
        probe.unlink()
    except OSError as exc:
        what = (
            f"output folder {out} is not writable"
            if where == out
            else (f"cannot create output folder {out}: {where} is not writable")
        )
        raise CaseError(f"{what} ({exc.strerror or exc})", key="--out") from exc
    return out


class _Background:
    """One thread that writes the ``.vtu``/``.pvd`` files and the checkpoints in the order
    they were handed over (a FIFO), while the run goes on: zlib releases the GIL, and the
    solver uses one core of two. At most ``depth`` jobs wait (the snapshots' arrays are
    held until written; a step writes up to three snapshots and a checkpoint: with 2 the
    run waited for the thread at every snapshot step). The 1250 condensed disks' elastic
    steps take ~10 ms, their bodies snapshot ~0.2 s of the thread: with 8 the run's own
    output time was 3.7-3.9 s, mostly waiting for the thread at those bursts, with 64
    1.3 s (wall 55.4, 54.6 -> 50.2, 51.2 s), at 14 MB more peak memory (docs/outputs.md).
    A job that fails stops the ones after it (a checkpoint is never written after a
    snapshot it names failed); the error is raised in the run's thread by the next
    :meth:`submit` or :meth:`flush`."""

    def __init__(self, depth: int = 64):
        # the queue itself is unbounded; ``depth`` bounds the jobs that hold arrays (the
        # snapshots and checkpoints: ``heavy``). A table's rewrite holds its bytes only:
        # counted with the others, the 1250 condensed disks' run waited for the thread at
        # most steps (its checkpoints took 94 ms each instead of 5 ms)
        self._jobs: queue.Queue = queue.Queue()
        self._heavy = threading.BoundedSemaphore(depth)
        self._error: tuple[BaseException, Any] | None = None
        self.busy = 0.0  # seconds spent writing (wall time: with waits for the GIL)
        self.cpu = 0.0  # of which the thread's own CPU time
        self.done = 0  # jobs written
        self._thread = threading.Thread(target=self._work, name="fem-contact-output",
                                        daemon=True)
        self._thread.start()

    def _work(self) -> None:
        while True:
            job = self._jobs.get()
            try:
                if job is None:
                    return
                write, undo, heavy = job
                if heavy:
                    self._heavy.release()
                if self._error is None:
                    t0, c0 = time.perf_counter(), time.thread_time()
                    try:
                        write()
                    except BaseException as exc:  # raised in the run's thread
                        self._error = (exc, undo)
                    else:
                        self.done += 1
                    self.busy += time.perf_counter() - t0
                    self.cpu += time.thread_time() - c0
            finally:
                self._jobs.task_done()

    def _raise(self) -> None:
        if self._error is not None:
            (exc, undo), self._error = self._error, None
            if undo is not None:
                undo()
            raise exc

    def submit(self, write: Callable[[], None], undo: Callable[[], None] | None = None,
               heavy: bool = True) -> None:
        """Queue ``write`` (``undo`` runs in the caller's thread if it fails); waits while
        ``depth`` heavy jobs (``heavy``: it holds arrays until written) are queued."""
        self._raise()
        if heavy:
            self._heavy.acquire()
        self._jobs.put((write, undo, heavy))

    def flush(self) -> None:
        """Wait until every job is written; raise the first failure."""
        self._jobs.join()
        self._raise()

    def close(self) -> None:
        """Flush, then end the thread (also when the flush raises)."""
        try:
            self.flush()
        finally:
            self._jobs.put(None)
            self._thread.join()


class ResultWriter:
    """Owner of one output folder (DESIGN 3).

    ``ResultWriter(out_dir, overwrite=False)`` creates ``out_dir`` (and its parents). An
    existing folder must be empty, unless ``overwrite=True``: then only the files a writer
    produces are removed (``summary.json``, ``history.csv``, ``newton.csv``, ``run.log``,
    ``case.toml``, ``*.png``, ``*.pvd``, stale ``.*.tmp``, and ``*.vtu`` in ``vtk/``,
    ``vtk/`` itself if it is then empty); other files are kept and logged. Folder problems
    raise :class:`~fem_contact.errors.CaseError` with ``key="--out"``.

    Every file is replaced atomically (write a temporary file, fsync, rename), the CSV tables
    at every row: a kill at any moment leaves readable files. ``run.log`` (written by
    :func:`fem_contact.interfaces.runner.run_case`, not here) is the one exception: a log,
    appended a record at a time. Use the writer as a context manager or call :meth:`close`
    (the CSV files are complete on disk after every row, or, with ``background=True``,
    once the writing thread has written it: :meth:`flush`).

    ``background=True``: :meth:`write_vtk`, :meth:`write_checkpoint` and the CSV tables'
    rows hand their files to one writing thread, in order (a checkpoint lands after the
    snapshots it lists and the rows of its step), and return; a failure is raised by the
    next of these calls, :meth:`flush` or :meth:`close` (a table's rows from the failed one
    on are then dropped from it, as they are not on disk). A run's 1250 condensed disks
    spent a fifth of their time compressing snapshots.
    """

    def __init__(self, out_dir: str | os.PathLike, *, overwrite: bool = False,
                 resume: bool = False, background: bool = False):
        self.out_dir = Path(out_dir).absolute()
        self._prepare(overwrite, resume)
        self._series: dict[str, dict[int, tuple[float, str]]] = {}
        self._background = _Background() if background else None
        # with the background thread, the tables' rewrites go to it too (one FIFO: a
        # checkpoint is never on disk before the rows of its step; the fsyncs of two tables
        # and a checkpoint per step were ~5 % of the 1250 rigid disks' run)
        # (through _write: after close, a table's rows are written at once again; a
        # rewrite holds only the table's bytes: not a heavy job)
        submit = functools.partial(self._write, heavy=False) if background else None
        self._history = _CsvLog(self.out_dir / HISTORY, submit)
        self._newton = _CsvLog(self.out_dir / NEWTON, submit)
        self._background_done = (0, 0.0, 0.0)  # the counts of threads closed before

    def _write(self, write: Callable[[], None], undo: Callable[[], None] | None = None,
               heavy: bool = True) -> None:
        """Run ``write`` now, or hand it to the background thread (``background=True``)."""
        if self._background is None:
            _write_now(write, undo)
        else:
            self._background.submit(write, undo, heavy)

    def flush(self) -> None:
        """Wait for the background writes (``background=True``) and raise the first that
        failed (:class:`OutputError`); the files written before it stay as they were."""
        if self._background is not None:
            self._background.flush()

    @property
    def background_time(self) -> tuple[int, float, float]:
        """Files written by the background thread so far, the seconds it spent, and its
        CPU seconds of them."""
        b, (n, t, c) = self._background, self._background_done
        return (n + b.done, t + b.busy, c + b.cpu) if b is not None else (n, t, c)

    # ---- folder
    def _prepare(self, overwrite: bool, resume: bool = False) -> None:
        out = self.out_dir
        if out.exists() and not out.is_dir():
            raise CaseError(f"output folder {out} exists and is not a folder", key="--out")
        if resume and not out.is_dir():
            raise CaseError(f"output folder {out} does not exist", key="--resume")
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise CaseError(
                f"cannot create output folder {out}: {exc.strerror or exc}", key="--out"
            ) from exc
        try:
            contents = list(out.iterdir())
        except OSError as exc:
            raise CaseError(
                f"cannot read output folder {out}: {exc.strerror or exc}", key="--out"
            ) from exc
        if contents and not resume:  # resume: resume_at() takes the files over
            if not overwrite:
                raise CaseError(
                    f"output folder {out} is not empty; choose another folder or allow overwriting",
                    key="--out",
                )
            self._remove_known(out)
        probe = _tmp_name(out / "write-probe")
        try:
            os.close(os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
            probe.unlink()
        except OSError as exc:
            raise CaseError(
                f"output folder {out} is not writable: {exc.strerror or exc}", key="--out"
            ) from exc
        if resume:
            logger.info("continuing the results in %s", out)
        else:
            logger.info("writing results to %s", out)

    @staticmethod
    def _remove_known(out: Path) -> None:
        doomed = [out / name for name in _KNOWN_FILES]
        doomed += [p for pat in _KNOWN_PATTERNS for p in out.glob(pat)]
        vtk = out / VTK_DIR
        try:
            for p in doomed:
                if p.is_file() or p.is_symlink():
                    p.unlink()
            if vtk.is_symlink():
                vtk.unlink()
            elif vtk.is_dir():
                for pat in _KNOWN_VTK_PATTERNS:
                    for p in vtk.glob(pat):
                        if p.is_file() or p.is_symlink():
                            p.unlink()
                if any(vtk.iterdir()):
                    logger.warning("keeping %s: it holds files not written by fem_contact", vtk)
                else:
                    vtk.rmdir()
        except OSError as exc:
            raise CaseError(f"cannot clear output folder {out}: {exc}", key="--out") from exc
        kept = sorted(p.name for p in out.iterdir())
        if kept:
            logger.warning(
                "overwrite: keeping files not written by fem_contact in %s: %s",
                out,
                ", ".join(kept),
            )

    def path(self, name: str) -> Path:
        """``out_dir / name`` for a plain file name (no separators, no ``..``)."""
        return self.out_dir / _check_name(name, "file name")

    @property
    def log_path(self) -> Path:
        """Where the CLI should attach its log file handler (``run.log``)."""
        return self.out_dir / RUN_LOG

    def write_text(self, name: str, text: str) -> Path:
        """Write the text file ``out_dir/name`` (UTF-8) atomically; e.g. ``case.toml``."""
        path = self.path(name)
        data = text.encode("utf-8")
        _atomic_write_bytes(path, lambda fh: fh.write(data))
        return path

    # ---- checkpoint
    @property
    def checkpoint_path(self) -> Path:
        return self.out_dir / CHECKPOINT

    def write_checkpoint(self, state: Mapping[str, Any]) -> Path:
        """Replace ``checkpoint.npz`` atomically with ``state``: nested mappings and lists
        of numbers, strings, ``None`` and numpy arrays (stored exactly, as ``.npy``
        entries of an uncompressed zip beside a ``meta.json`` entry with the rest; fixed
        timestamps, so the same state gives the same bytes). :func:`read_checkpoint`
        gives it back."""
        path = self.checkpoint_path
        arrays: dict[str, np.ndarray] = {}
        meta = _split_arrays(state, arrays, "")  # TypeError here, in the caller's thread
        arrays = {k: np.array(a, copy=True) for k, a in arrays.items()}  # the state moves on
        self._write(lambda: _atomic_write_bytes(
            path, lambda fh: _write_checkpoint_zip(fh, meta, arrays)))
        return path

    def series_state(self) -> dict[str, list[list[Any]]]:
        """The VTK series written so far, ``{series: [[step, time, file], ...]}``, for a
        checkpoint (:meth:`resume_at` takes it back)."""
        return {name: [[s, t, f] for s, (t, f) in sorted(entries.items())]
                for name, entries in self._series.items()}

    def remove_temporary(self) -> None:
        """Remove the temporary files (``.*.tmp``) that interrupted writes left behind."""
        for folder in (self.out_dir, self.out_dir / VTK_DIR):
            for p in sorted(folder.glob(".*.tmp")) if folder.is_dir() else ():
                try:
                    p.unlink()
                except OSError as exc:
                    raise _output_error_for(p, exc) from exc

    def resume_at(self, step: int, series: Mapping[str, Sequence[Sequence[Any]]]) -> None:
        """Take over the folder of an interrupted run at its converged step ``step``, so
        that the continuation writes the files an uninterrupted run would have: rows of
        ``history.csv`` and ``newton.csv`` of later steps are dropped (they were written
        before the interruption and will be computed again), ``.pvd`` files are rewritten
        to the entries of ``series`` (:meth:`series_state` at that step) and ``.vtu``
        files of later steps removed, and temporary files of interrupted writes
        (``.*.tmp``) are removed. A folder that does not fit (``history.csv`` without
        exactly the steps 1..step, a ``.vtu`` named in ``series`` missing) raises
        :class:`~fem_contact.errors.CaseError` (``key="--resume"``)."""
        out, vtk = self.out_dir, self.out_dir / VTK_DIR
        self.remove_temporary()
        steps = self._history.reopen(step)
        if steps != list(range(1, step + 1)):
            raise CaseError(
                f"{self._history.path} has rows for {len(steps)} step(s), the checkpoint is "
                f"at step {step}: the folder was changed after the run",
                key="--resume",
            )
        self._newton.reopen(step)
        self._series = {}
        for name, entries in series.items():
            _check_name(name, "series name")
            kept = {int(s): (float(t), str(f)) for s, t, f in entries if int(s) <= step}
            for _, f in kept.values():
                if not (out / f).is_file():
                    raise CaseError(f"{out / f} is missing: the folder was changed after the "
                                    "run", key="--resume")
            if kept:
                self._series[name] = kept
        for pvd in sorted(out.glob("*.pvd")):
            entries = self._series.get(pvd.stem)
            try:
                if not entries:
                    pvd.unlink()
                    continue
                text = _pvd_text([entries[s] for s in sorted(entries)]).encode()
                if pvd.read_bytes() != text:
                    _atomic_write_bytes(pvd, lambda fh, text=text: fh.write(text))
            except OSError as exc:
                raise _output_error_for(pvd, exc) from exc
        if vtk.is_dir():
            for p in sorted(vtk.glob("*.vtu")):
                _, _, num = p.stem.rpartition("_")
                if num.isdigit() and int(num) > step:
                    try:
                        p.unlink()
                    except OSError as exc:
                        raise _output_error_for(p, exc) from exc
        logger.info("taking over %s at step %d", out, step)

    # ---- JSON
    def write_summary(self, summary: Mapping[str, Any]) -> Path:
        """Write ``summary.json`` atomically: sorted keys, indent 2, numpy types, Paths,
        dataclasses and enums converted, NaN and inf written as ``null``."""
        if not isinstance(summary, Mapping):
            raise TypeError("summary must be a mapping")
        text = json.dumps(_jsonable(summary), indent=2, sort_keys=True, allow_nan=False) + "\n"
        path = self.out_dir / SUMMARY
        _atomic_write_bytes(path, lambda fh: fh.write(text.encode("utf-8")))
        return path

    # ---- CSV
    def append_history(self, row: Mapping[str, Any]) -> None:
        """Append one converged step to ``history.csv`` (header = the first row's keys; a
        later row may omit keys, written empty, but a new key raises ``ValueError``)."""
        self._history.append(row)

    def append_newton(self, row: Mapping[str, Any]) -> None:
        """Append one Newton iteration to ``newton.csv`` (same rules as ``append_history``;
        expected columns: step, attempt, iteration, residual norm(s), line-search factor)."""
        self._newton.append(row)

    def append_newton_rows(self, rows: Iterable[Mapping[str, Any]]) -> None:
        """Append several rows to ``newton.csv`` in one atomic rewrite (e.g. the iterations
        of one Newton attempt); all are checked before any is written."""
        self._newton.extend(rows)

    @property
    def history_columns(self) -> tuple[str, ...] | None:
        return self._history.columns

    @property
    def newton_columns(self) -> tuple[str, ...] | None:
        return self._newton.columns

    # ---- VTK
    def write_vtk(self, series: str, step: int, time: float,
                  grid: VtkGrid | Callable[[], VtkGrid]) -> Path:
        """Write ``vtk/{series}_{step:06d}.vtu`` (zlib-compressed binary XML, VTK's appended
        raw layout, at zlib level 1: :mod:`fem_contact.interfaces.vtu`) and
        rewrite ``{series}.pvd`` listing every step of the series so far, sorted by step,
        with its time. Writing a step again replaces it. Both files are replaced atomically;
        the ``.vtu`` first, so the ``.pvd`` never names a missing file. ``grid`` may be a
        function that makes the grid from data it holds (not the run's changing state):
        with ``background=True`` it is called in the writing thread (the 1250 condensed
        disks' snapshot, interior displacements and stresses recovered, took 0.4 s)."""
        _check_name(series, "series name")
        if not (isinstance(grid, VtkGrid) or callable(grid)):
            raise TypeError("write_vtk needs a VtkGrid or a function that makes one")
        if isinstance(step, bool) or not isinstance(step, (int, np.integer)) or step < 0:
            raise ValueError(f"write_vtk: step must be an integer >= 0, got {step!r}")
        step, time = int(step), float(time)
        if not math.isfinite(time):
            raise ValueError(f"write_vtk: time must be finite, got {time!r}")
        vtk_dir = self.out_dir / VTK_DIR
        try:
            vtk_dir.mkdir(exist_ok=True)
        except OSError as exc:
            raise OutputError(_write_failure(vtk_dir, exc), path=vtk_dir) from exc
        name = f"{series}_{step:06d}.vtu"
        vtu = vtk_dir / name

        def arrays(g):  # as written (padded copies, or the grid's own: not changed later)
            if not isinstance(g, VtkGrid):
                raise TypeError(f"write_vtk {series}: the grid function gave a "
                                f"{type(g).__name__}, not a VtkGrid")
            return vtu_arrays(g)

        made = arrays(grid) if isinstance(grid, VtkGrid) else None

        entries = dict(self._series.get(series, {}))
        entries[step] = (time, f"{VTK_DIR}/{name}")
        ordered = [entries[s] for s in sorted(entries)]
        times = [t for t, _ in ordered]
        if any(b <= a for a, b in zip(times, times[1:], strict=False)):
            logger.warning("series %s: times are not increasing with the step number", series)
        text = _pvd_text(ordered).encode()
        pvd = self.out_dir / f"{series}.pvd"
        before = {k: dict(v) for k, v in self._series.items()}

        def write() -> None:
            data = made if made is not None else arrays(grid())
            with _atomic_path(vtu) as tmp, open(tmp, "wb") as fh:
                write_vtu(fh, *data)
            _atomic_write_bytes(pvd, lambda fh: fh.write(text))

        def undo() -> None:  # the series as it was on disk before this step
            self._series = before

        # listed at once: a checkpoint taken after this call names the file, and is written
        # after it (in the background, in order)
        self._series[series] = entries
        self._write(write, undo)
        return vtu

    # ---- plots
    def plot_curve(
        self,
        x: Any,
        y: Any,
        *,
        xlabel: str,
        ylabel: str,
        title: str,
        filename: str = "curve.png",
        marker_peak: bool = False,
    ) -> Path:
        """Plot ``y(x)`` to ``out_dir/filename`` (a ``.png`` name), see :func:`render_curve`."""
        return render_curve(
            self._png(filename),
            x,
            y,
            xlabel=xlabel,
            ylabel=ylabel,
            title=title,
            marker_peak=marker_peak,
        )

    def plot_newton(
        self, newton: Any = None, filename: str = "newton.png", *, residual: str | None = None
    ) -> Path:
        """Plot Newton residuals to ``out_dir/filename``, see :func:`render_newton`;
        ``newton`` defaults to this folder's ``newton.csv``."""
        if newton is None:
            self.flush()  # its rows written by the background thread
            newton = self.out_dir / NEWTON
        return render_newton(self._png(filename), newton, residual=residual)

    def _png(self, filename: str) -> Path:
        path = self.path(filename)
        if path.suffix.lower() != ".png":
            raise ValueError(f"plot file name {filename!r} must end in .png")
        return path

    # ---- lifetime
    def close(self) -> None:
        """Write what the background thread holds and end it, then fsync and close the CSV
        files (idempotent; a later append reopens the file, later writes are made at once)."""
        bg, self._background = self._background, None
        try:
            if bg is not None:
                try:
                    bg.close()
                finally:
                    n, t, c = self._background_done
                    self._background_done = (n + bg.done, t + bg.busy, c + bg.cpu)
        finally:
            try:
                self._history.close()
            finally:
                self._newton.close()

    def __enter__(self) -> ResultWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
            return
        try:  # do not hide the error already on its way out
            self.close()
        except OutputError as close_exc:
            logger.error("%s", close_exc)

    def __repr__(self) -> str:
        return f"ResultWriter({str(self.out_dir)!r})"
