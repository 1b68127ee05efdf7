"""A VTK XML UnstructuredGrid (``.vtu``) writer: inline binary data, zlib-compressed blocks.

The files are those meshio writes (``binary=True, compression="zlib"``: VTK's
``vtkZLibDataCompressor`` layout, the header and the blocks base64-encoded apart, UInt32
header) and meshio, VTK, ParaView and pyvista read them. Ours differs in one thing: the
compression level. meshio calls ``zlib.compress`` at its default level (6), and that was
three quarters of the time a run spent writing its output; level 1 is 2.4 x faster on our
snapshots for files 2 % larger (the float fields of a snapshot hardly compress at any level):
measured on a 1250-disk snapshot (41250 points, 40000 triangles, 8 fields), 0.095 s and
1.45 MB at level 6 against 0.039 s and 1.48 MB at level 1; uncompressed 0.029 s and 7.2 MB.

Cell types are meshio's names (``"triangle6"`` ...) in VTK's node order (meshio's own
for every type here but the wedge, which is permuted as meshio does).
"""

from __future__ import annotations

import base64
import zlib
from collections.abc import Mapping, Sequence
from typing import IO
from xml.sax.saxutils import quoteattr

import numpy as np

# zlib level: 1 is the fastest (see the module docstring for the measurement)
LEVEL = 1
# VTK's default block size for compressed data (what meshio uses)
BLOCK = 32768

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


def _encoded(a: np.ndarray, level: int) -> bytes:
    """The base64 text of one compressed array: header (number of blocks, block size, size
    of the last block, compressed size of each block), then the compressed blocks."""
    raw = memoryview(np.ascontiguousarray(a).reshape(-1).view(np.uint8))
    blocks = [zlib.compress(raw[i:i + BLOCK], level) for i in range(0, len(raw), BLOCK)]
    last = len(raw) - (len(blocks) - 1) * BLOCK if blocks else 0
    header = np.array([len(blocks), BLOCK, last, *map(len, blocks)], dtype="<u4")
    return base64.b64encode(header.tobytes()) + base64.b64encode(b"".join(blocks))


def _little(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a)
    if a.dtype == bool:
        a = a.astype(np.uint8)
    dt = a.dtype.newbyteorder("<")
    if dt not in {d.newbyteorder("<") for d in _VTK_TYPES}:
        raise TypeError(f"VTU: no VTK type for dtype {a.dtype}")
    return a.astype(dt, copy=False)


def _array(fh: IO[bytes], a: np.ndarray, level: int, name: str | None = None) -> None:
    a = _little(a)
    if a.ndim not in (1, 2):
        raise ValueError(f"VTU: array {name!r} must have shape (n,) or (n, k), got {a.shape}")
    attrs = f'type="{_VTK_TYPES[a.dtype.newbyteorder("=")]}"'
    if name is not None:
        attrs += f" Name={quoteattr(name)}"
    if a.ndim == 2:
        attrs += f' NumberOfComponents="{a.shape[1]}"'
    fh.write(f'<DataArray {attrs} format="binary">\n'.encode())
    fh.write(_encoded(a, level))
    fh.write(b"\n</DataArray>\n")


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
    fh.write(b"<Points>\n")
    _array(fh, pts, level)
    fh.write(b"</Points>\n<Cells>\n")

    def joined(parts, dtype):
        return np.concatenate(parts) if parts else np.zeros(0, dtype=dtype)

    _array(fh, joined(conn, np.int64), level, "connectivity")
    _array(fh, joined(offsets, np.int64), level, "offsets")
    _array(fh, joined(types, np.uint8), level, "types")
    fh.write(b"</Cells>\n")
    if point_data:
        fh.write(b"<PointData>\n")
        for name, a in point_data.items():
            a = np.asarray(a)
            if a.shape[:1] != (len(pts),):
                raise ValueError(f"VTU: point data {name!r} has {a.shape[:1]} rows for "
                                 f"{len(pts)} points")
            _array(fh, a, level, name)
        fh.write(b"</PointData>\n")
    if cell_data:
        fh.write(b"<CellData>\n")
        for name, blocks in cell_data.items():
            if len(blocks) != len(types):
                raise ValueError(f"VTU: cell data {name!r} has {len(blocks)} blocks for "
                                 f"{len(types)} cell blocks")
            a = np.concatenate([np.asarray(b) for b in blocks]) if len(blocks) else np.zeros(0)
            _array(fh, a, level, name)
        fh.write(b"</CellData>\n")
    fh.write(b"</Piece>\n</UnstructuredGrid>\n</VTKFile>\n")
