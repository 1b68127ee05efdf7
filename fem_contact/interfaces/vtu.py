"""A VTK XML UnstructuredGrid (``.vtu``) writer: zlib-compressed blocks, appended raw.

The files are VTK's own default layout (``vtkXMLWriter``: appended data, raw, the
``vtkZLibDataCompressor``'s blocks, UInt32 headers): every ``DataArray`` names its offset
into one ``<AppendedData encoding="raw">`` section at the end, which holds each array's
block header and blocks as bytes. VTK, ParaView, pyvista and meshio read it. Until the
fifteenth session the arrays were inline and base64-encoded (the layout meshio writes
with ``binary=True, compression="zlib"``); the encoding held the interpreter's lock for
36 ms of a 1250 condensed disks' snapshot (20 MB) while the solver waited, and made the
files a third larger. The compression level is 1, not zlib's default 6 that meshio uses
(that was three quarters of the time a run spent writing its output; level 1 is 2.4 x
faster on our snapshots for files 2 % larger: measured on a 1250-disk snapshot, 41250
points, 40000 triangles, 8 fields, 0.095 s and 1.45 MB at level 6 against 0.039 s and 1.48
MB at level 1; uncompressed 0.029 s and 7.2 MB). An array that zlib cannot shrink (its
first 32 kB to more than INCOMPRESSIBLE) is stored at level 0, and the encodings of arrays
a series repeats (its mesh) are kept (_Encodings): docs/outputs.md. An array is split into
at most MAX_BLOCKS blocks (VTK reads any block size; meshio joins the blocks it decompresses
one by one, quadratic in their number).

Cell types are meshio's names (``"triangle6"`` ...) in VTK's node order (meshio's own
for every type here but the wedge, which is permuted as meshio does).
"""

from __future__ import annotations

import threading
import zlib
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from typing import IO
from xml.sax.saxutils import quoteattr

import numpy as np

# zlib level: 1 is the fastest (see the module docstring for the measurement)
LEVEL = 1
# VTK's default block size for compressed data (what meshio uses): the compressibility
# probe's size, and the unit of an array's block size
BLOCK = 32768
# an array is cut into at most this many blocks (of a multiple of BLOCK)
MAX_BLOCKS = 16

VTK_CELL_TYPES = {
    "vertex": 1,
    "line": 3,
    "triangle": 5,
    "quad": 9,
    "tetra": 10,
    "hexahedron": 12,
    "wedge": 13,
    "pyramid": 14,
    "line3": 21,
    "triangle6": 22,
    "quad8": 23,
    "tetra10": 24,
    "quad9": 28,
}
# meshio's node order -> VTK's, where they differ (meshio: gmsh's prism)
_TO_VTK_ORDER = {"wedge": np.array([0, 2, 1, 3, 5, 4])}

_VTK_TYPES = {
    np.dtype(np.float64): "Float64",
    np.dtype(np.float32): "Float32",
    np.dtype(np.int64): "Int64",
    np.dtype(np.int32): "Int32",
    np.dtype(np.int16): "Int16",
    np.dtype(np.int8): "Int8",
    np.dtype(np.uint64): "UInt64",
    np.dtype(np.uint32): "UInt32",
    np.dtype(np.uint16): "UInt16",
    np.dtype(np.uint8): "UInt8",
}


class _Encodings:
    """The encodings of large arrays written more than once, reused for an array of the
    same type and bytes: a series repeats its mesh (points, connectivity, offsets, types) in
    every snapshot, and compressing it again was most of a snapshot of 1250 condensed disks
    (26 of its 44 MB). An array of at least MIN_BYTES is remembered by its CRC-32 when first
    seen and its encoding kept when seen again (fields that change every snapshot are never
    kept); at most MAX_BYTES are kept, the least recently used dropped first. One lock: the
    runner's output thread and the main thread may both write."""

    MIN_BYTES = 1 << 18
    MAX_BYTES = 1 << 27
    SEEN_MAX = 256  # CRCs of arrays seen once

    def __init__(self):
        self._kept: OrderedDict = OrderedDict()  # key -> (raw bytes, encoding)
        self._seen: OrderedDict = OrderedDict()  # key -> None
        self._size = 0
        self._lock = threading.Lock()
        self.hits = 0

    def encoding(self, a: np.ndarray, level: int, encode) -> bytes:
        """``a``'s encoding: a kept one, else ``encode(raw bytes)`` (kept if ``a`` was seen
        before)."""
        raw = np.ascontiguousarray(a).reshape(-1).view(np.uint8)
        if raw.nbytes < self.MIN_BYTES:
            return encode(memoryview(raw))
        raw = raw.tobytes()
        key = (a.dtype.str, a.shape, level, zlib.crc32(raw))
        with self._lock:
            item = self._kept.get(key)
            if item is not None and item[0] == raw:
                self._kept.move_to_end(key)
                self.hits += 1
                return item[1]
            again = key in self._seen
            if not again:
                self._seen[key] = None
                if len(self._seen) > self.SEEN_MAX:
                    self._seen.popitem(last=False)
        enc = encode(memoryview(raw))
        if again and len(raw) + len(enc) <= self.MAX_BYTES:
            with self._lock:
                old = self._kept.pop(key, None)
                if old is not None:
                    self._size -= len(old[0]) + len(old[1])
                self._kept[key] = (raw, enc)
                self._size += len(raw) + len(enc)
                while self._size > self.MAX_BYTES:
                    _, (r, e) = self._kept.popitem(last=False)
                    self._size -= len(r) + len(e)
        return enc


_ENCODINGS = _Encodings()


def _encoded(a: np.ndarray, level: int) -> bytes:
    """The bytes of one compressed array as the appended section holds them: header (number
    of blocks, block size, size of the last block, compressed size of each block; UInt32),
    then the compressed blocks."""
    return _ENCODINGS.encoding(a, level, lambda raw: _compressed(raw, level))


# an array whose first block zlib shrinks to more than this fraction is stored (level 0):
# float fields of a snapshot hardly compress (1250 condensed disks: displacements and
# stresses, 17.7 MB, to 93 %, at 0.4 s a snapshot; stored, 0.02 s). A 2-D vector padded to
# three components (VTK's vectors: the displacement) shrinks to 67 .. 70 %, its zeros only,
# and zlib spends as long on its random mantissas: the 1250 condensed disks' displacement,
# 4.26 MB, took 120 ms at level 1 (170 ms in the run, beside the solver) to save 1.3 MB;
# stored, 6 ms. Meshes (points, connectivity: to 22 .. 42 %) are compressed.
INCOMPRESSIBLE = 0.6


def _compressed(raw: memoryview, level: int) -> bytes:
    if level > 0 and len(raw) > 2 * BLOCK:
        first = zlib.compress(raw[:BLOCK], level)
        if len(first) > INCOMPRESSIBLE * BLOCK:
            level = 0
    size = BLOCK * max(1, -(-len(raw) // (BLOCK * MAX_BLOCKS)))
    blocks = [zlib.compress(raw[i:i + size], level) for i in range(0, len(raw), size)]
    last = len(raw) - (len(blocks) - 1) * size if blocks else 0
    header = np.array([len(blocks), size, last, *map(len, blocks)], dtype="<u4")
    return header.tobytes() + b"".join(blocks)


def _little(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a)
    if a.dtype == bool:
        a = a.astype(np.uint8)
    dt = a.dtype.newbyteorder("<")
    if dt not in {d.newbyteorder("<") for d in _VTK_TYPES}:
        raise TypeError(f"VTU: no VTK type for dtype {a.dtype}")
    return a.astype(dt, copy=False)


class _Appended:
    """The appended section being made: each array's bytes, and the offset of the next.

    meshio (5.3) reads a raw appended section by rewriting, array after array in the order
    of their offsets, each ``DataArray``'s offset to that of its data re-encoded in base64
    (a multiple of 4), and looks the next one up by its raw offset: an array whose raw
    offset equals an offset already rewritten is taken for that earlier array (measured:
    6 of 300 random small grids misread or refused; tests/test_output.py). So every raw
    offset after the first array's is made 1 modulo 4: the first array's bytes are padded
    to 1 modulo 4, every later one's to 0, with zero bytes after the zlib stream of its
    last block (counted in that block's size; zlib, and VTK and meshio through it, stop at
    the end of the stream). An empty array (12 header bytes, no block) needs no padding."""

    def __init__(self):
        self.parts: list[bytes] = []
        self.offset = 0

    def add(self, data: bytes) -> int:
        pad = ((1 if not self.parts else 0) - len(data)) % 4
        n_blocks = int.from_bytes(data[:4], "little")
        if pad and n_blocks:
            at = 4 * (2 + n_blocks)  # the last block's compressed size
            size = int.from_bytes(data[at:at + 4], "little") + pad
            data = data[:at] + size.to_bytes(4, "little") + data[at + 4:] + bytes(pad)
        off = self.offset
        self.parts.append(data)
        self.offset += len(data)
        return off


def _array(fh: IO[bytes], app: _Appended, a: np.ndarray, level: int,
           name: str | None = None) -> None:
    a = _little(a)
    if a.ndim not in (1, 2):
        raise ValueError(f"VTU: array {name!r} must have shape (n,) or (n, k), got {a.shape}")
    attrs = f'type="{_VTK_TYPES[a.dtype.newbyteorder("=")]}"'
    if name is not None:
        attrs += f" Name={quoteattr(name)}"
    if a.ndim == 2:
        attrs += f' NumberOfComponents="{a.shape[1]}"'
    off = app.add(_encoded(a, level))
    fh.write(f'<DataArray {attrs} format="appended" offset="{off}"/>\n'.encode())


def write_vtu(
    fh: IO[bytes],
    points: np.ndarray,
    cells: Sequence[tuple[str, np.ndarray]],
    point_data: Mapping[str, np.ndarray] | None = None,
    cell_data: Mapping[str, Sequence[np.ndarray]] | None = None,
    *,
    level: int = LEVEL,
) -> None:
    """Write one UnstructuredGrid to the binary file ``fh``.

    ``points`` (n, 3); ``cells`` ``[(meshio type, connectivity (m, k))]``; ``point_data``
    ``{name: (n,) or (n, k)}``; ``cell_data`` ``{name: [one array per cell block]}``
    (blocks joined in order). Arrays are written as given (3-vectors for ParaView's vectors:
    the caller pads)."""
    point_data = dict(point_data or {})
    cell_data = dict(cell_data or {})
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"VTU: points of shape (n, 3) expected, got {pts.shape}")
    conn, offsets, types = [], [], []
    end = 0
    for ctype, c in cells:
        if ctype not in VTK_CELL_TYPES:
            raise ValueError(f"VTU: no VTK cell type for {ctype!r}")
        c = np.asarray(c, dtype=np.int64)
        if ctype in _TO_VTK_ORDER:
            c = c[:, _TO_VTK_ORDER[ctype]]
        m, k = c.shape
        conn.append(c.reshape(-1))
        offsets.append(end + k * np.arange(1, m + 1, dtype=np.int64))
        types.append(np.full(m, VTK_CELL_TYPES[ctype], dtype=np.uint8))
        end += m * k
    n_cells = sum(len(t) for t in types)
    # every array is converted to little endian, whatever the machine's byte order
    fh.write(
        b'<?xml version="1.0"?>\n'
        b'<VTKFile type="UnstructuredGrid" version="0.1" byte_order="LittleEndian" '
        b'compressor="vtkZLibDataCompressor">\n<UnstructuredGrid>\n'
        + f'<Piece NumberOfPoints="{len(pts)}" NumberOfCells="{n_cells}">\n'.encode()
    )
    app = _Appended()
    fh.write(b"<Points>\n")
    _array(fh, app, pts, level)
    fh.write(b"</Points>\n<Cells>\n")

    def joined(parts, dtype):
        return np.concatenate(parts) if parts else np.zeros(0, dtype=dtype)

    _array(fh, app, joined(conn, np.int64), level, "connectivity")
    _array(fh, app, joined(offsets, np.int64), level, "offsets")
    _array(fh, app, joined(types, np.uint8), level, "types")
    fh.write(b"</Cells>\n")
    if point_data:
        fh.write(b"<PointData>\n")
        for name, a in point_data.items():
            a = np.asarray(a)
            if a.shape[:1] != (len(pts),):
                raise ValueError(f"VTU: point data {name!r} has {a.shape[:1]} rows for "
                                 f"{len(pts)} points")
            _array(fh, app, a, level, name)
        fh.write(b"</PointData>\n")
    if cell_data:
        fh.write(b"<CellData>\n")
        for name, blocks in cell_data.items():
            if len(blocks) != len(types):
                raise ValueError(f"VTU: cell data {name!r} has {len(blocks)} blocks for "
                                 f"{len(types)} cell blocks")
            a = np.concatenate([np.asarray(b) for b in blocks]) if len(blocks) else np.zeros(0)
            _array(fh, app, a, level, name)
        fh.write(b"</CellData>\n")
    fh.write(b'</Piece>\n</UnstructuredGrid>\n<AppendedData encoding="raw">\n_')
    for part in app.parts:
        fh.write(part)
    fh.write(b"\n</AppendedData>\n</VTKFile>\n")
