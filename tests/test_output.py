"""Output layer (DESIGN 3): summary.json, CSV logs, .pvd/.vtu series, PNG plots."""

from __future__ import annotations

import errno
import json
import math
import os
import threading
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from fem_contact.errors import CaseError, FemContactError
from fem_contact.interfaces import output
from fem_contact.interfaces.output import (
    OutputError,
    ResultWriter,
    VtkGrid,
    merge_grids,
    read_history,
)


@pytest.fixture
def writer(tmp_path):
    with ResultWriter(tmp_path / "out") as w:
        yield w


def _tmp_files(folder: Path) -> list[Path]:
    return [p for p in folder.rglob("*") if p.name.endswith(".tmp")]


def _strict_json(path: Path):
    def reject(token):
        raise AssertionError(f"non-standard JSON token {token}")

    return json.loads(path.read_text(), parse_constant=reject)


# --------------------------------------------------------------------------- durability


@pytest.mark.parametrize(("env", "synced"), [(None, True), ("1", True), ("0", False)])
def test_every_file_is_fsynced_unless_switched_off(tmp_path, monkeypatch, env, synced):
    """By default each file and its folder are fsynced before and after the rename;
    FEM_CONTACT_FSYNC=0 (the test suite's setting, conftest.py) skips both."""
    if env is None:
        monkeypatch.delenv("FEM_CONTACT_FSYNC", raising=False)
    else:
        monkeypatch.setenv("FEM_CONTACT_FSYNC", env)
    calls = []
    real = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (calls.append(fd), real(fd))[1])
    with ResultWriter(tmp_path / "out") as w:
        w.write_summary({"status": "completed"})
    assert json.loads((tmp_path / "out" / "summary.json").read_text())["status"] == "completed"
    assert (len(calls) >= 2) if synced else (calls == [])


# --------------------------------------------------------------------------- summary


def test_summary_json_converts_numpy_path_and_nonfinite(writer):
    summary = {
        "status": "completed",
        "steps": np.int64(12),
        "peak_stress": np.float32(1.5),
        "converged": np.bool_(True),
        "u": np.array([[0.0, 1.0], [2.0, np.nan]]),
        "mesh": Path("meshes") / "disk.msh",
        "bad": float("nan"),
        "big": np.float64(np.inf),
        "nested": {"b": (1, 2.5), "a": [np.int32(3)]},
        7: "int key",
    }
    path = writer.write_summary(summary)
    assert path == writer.out_dir / "summary.json"
    data = _strict_json(path)  # no NaN / Infinity tokens
    assert data == {
        "status": "completed",
        "steps": 12,
        "peak_stress": 1.5,
        "converged": True,
        "u": [[0.0, 1.0], [2.0, None]],
        "mesh": os.path.join("meshes", "disk.msh"),
        "bad": None,
        "big": None,
        "nested": {"a": [3], "b": [1, 2.5]},
        "7": "int key",
    }
    assert type(data["steps"]) is int and type(data["converged"]) is bool
    text = path.read_text()
    assert text.endswith("}\n") and '\n  "7": "int key"' in text  # indent 2, sorted keys
    assert not _tmp_files(writer.out_dir)


def test_summary_bytes_do_not_depend_on_insertion_order(tmp_path):
    a = {"z": 1, "a": {"y": 2.0, "b": 3}}
    b = {"a": {"b": 3, "y": 2.0}, "z": 1}
    with ResultWriter(tmp_path / "a") as wa, ResultWriter(tmp_path / "b") as wb:
        assert wa.write_summary(a).read_bytes() == wb.write_summary(b).read_bytes()


def test_summary_rejects_unserialisable_value(writer):
    with pytest.raises(TypeError, match=r"summary\.obj"):
        writer.write_summary({"obj": object()})
    assert not (writer.out_dir / "summary.json").exists()


@pytest.mark.parametrize("fail", ["replace", "fsync"])
def test_summary_write_failure_keeps_previous_file(writer, monkeypatch, fail):
    monkeypatch.setenv("FEM_CONTACT_FSYNC", "1")  # the fsync path is under test
    path = writer.write_summary({"status": "running", "steps": 1})
    before = path.read_bytes()

    def boom(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, fail, boom)
    with pytest.raises(OutputError, match="No space left") as info:
        writer.write_summary({"status": "completed", "steps": 2})
    monkeypatch.undo()
    assert isinstance(info.value, FemContactError) and info.value.path == path
    assert path.read_bytes() == before
    assert not _tmp_files(writer.out_dir)


# --------------------------------------------------------------------------- CSV


def test_history_csv_header_rows_exact_floats_and_missing_key(writer):
    rows = [
        {"step": 1, "load": 0.1 + 0.2, "force": 1 / 3, "state": "elastic, bonded"},
        {"step": 2, "load": np.float64(1e-300), "force": np.float32(0.1), "state": "slip"},
        {"step": 3, "load": float("nan"), "force": -math.inf},  # "state" missing
    ]
    for r in rows:
        writer.append_history(r)
    path = writer.out_dir / "history.csv"
    # flushed as they come: readable while the writer is still open
    lines = path.read_text().splitlines()
    assert lines[0] == "step,load,force,state"
    assert lines[1] == '1,0.30000000000000004,0.3333333333333333,"elastic, bonded"'
    assert lines[3] == "3,nan,-inf,"
    h = read_history(path)
    assert list(h) == ["step", "load", "force", "state"]
    assert h["step"].dtype == np.int64 and h["step"].tolist() == [1, 2, 3]
    assert h["load"][0] == 0.1 + 0.2 and h["load"][1] == 1e-300 and np.isnan(h["load"][2])
    assert h["force"][0] == 1 / 3 and np.float32(h["force"][1]) == np.float32(0.1)
    assert h["force"][2] == -math.inf
    assert h["state"].tolist() == ["elastic, bonded", "slip", ""]


def test_csv_new_key_raises_and_writes_nothing(writer):
    writer.append_newton({"step": 1, "attempt": 1, "iteration": 0, "residual": 1.0})
    path = writer.out_dir / "newton.csv"
    before = path.read_text()
    with pytest.raises(ValueError, match="line_search"):
        writer.append_newton({"step": 1, "iteration": 1, "residual": 0.1, "line_search": 1.0})
    with pytest.raises(TypeError, match="residual"):
        writer.append_newton({"step": 1, "iteration": 1, "residual": np.zeros(2)})
    assert path.read_text() == before
    writer.append_newton({"step": 1, "iteration": 1, "residual": 0.1})  # attempt omitted
    assert path.read_text().splitlines() == [
        "step,attempt,iteration,residual",
        "1,1,0,1.0",
        "1,,1,0.1",
    ]
    assert writer.newton_columns == ("step", "attempt", "iteration", "residual")
    assert writer.history_columns is None and not (writer.out_dir / "history.csv").exists()


def test_csv_append_after_close_continues_the_file(tmp_path):
    w = ResultWriter(tmp_path / "out")
    w.append_history({"step": 1, "load": 0.5})
    w.close()
    w.close()  # idempotent
    w.append_history({"step": 2, "load": 1.0})
    w.close()
    assert read_history(w.out_dir / "history.csv")["step"].tolist() == [1, 2]


@pytest.mark.parametrize("fail", ["replace", "fsync"])
def test_csv_disk_full_raises_output_error_and_keeps_the_table(writer, monkeypatch, fail):
    """A CSV table is replaced atomically at every row: a failed write (disk full) leaves the
    file as it was, every earlier row complete, and the next row goes on from there."""
    monkeypatch.setenv("FEM_CONTACT_FSYNC", "1")  # the fsync path is under test
    writer.append_history({"step": 1, "load": 0.5})
    path = writer.out_dir / "history.csv"
    before = path.read_bytes()

    def boom(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, fail, boom)
    with pytest.raises(OutputError, match=r"disk full: .*history\.csv") as info:
        writer.append_history({"step": 2, "load": 1.0})
    monkeypatch.undo()
    assert info.value.path == path
    assert path.read_bytes() == before
    assert not _tmp_files(writer.out_dir)
    writer.append_history({"step": 3, "load": 1.5})
    assert read_history(path)["step"].tolist() == [1, 3]


def test_csv_is_replaced_never_appended_in_place(writer, monkeypatch):
    """Each row renames a complete new table onto history.csv (write then rename)."""
    replaced = []
    real = os.replace

    def spy(src, dst, *args, **kwargs):
        replaced.append((Path(src).name, Path(dst).name, Path(src).read_bytes()))
        return real(src, dst, *args, **kwargs)

    monkeypatch.setattr(os, "replace", spy)
    writer.append_history({"step": 1, "load": 0.5})
    writer.append_history({"step": 2, "load": 1.0})
    assert [(d, data) for _, d, data in replaced] == [
        ("history.csv", b"step,load\n1,0.5\n"),
        ("history.csv", b"step,load\n1,0.5\n2,1.0\n"),
    ]
    assert all(src.startswith(".history.csv.") and src.endswith(".tmp") for src, _, _ in replaced)


# --------------------------------------------------------------------------- folder


def test_refuses_non_empty_folder_unless_overwrite(tmp_path):
    out = tmp_path / "out"
    with ResultWriter(out) as w:
        w.write_summary({"status": "completed"})
        w.append_history({"step": 1})
        w.write_vtk("bodies", 0, 0.0, VtkGrid.from_points(np.zeros((1, 2))))
        w.plot_curve([0, 1], [0, 1], xlabel="x", ylabel="y", title="t")
    (out / "run.log").write_text("log\n")
    (out / "notes.txt").write_text("mine\n")
    (out / "mine").mkdir()

    with pytest.raises(CaseError, match="not empty") as info:
        ResultWriter(out)
    assert info.value.key == "--out"
    assert (out / "summary.json").exists()  # refusing touched nothing

    with ResultWriter(out, overwrite=True):
        pass
    assert sorted(p.name for p in out.iterdir()) == ["mine", "notes.txt"]


def test_overwrite_keeps_foreign_files_in_vtk_folder(tmp_path):
    out = tmp_path / "out"
    with ResultWriter(out) as w:
        w.write_vtk("contacts", 0, 0.0, VtkGrid.from_points(np.zeros((0, 2))))
    (out / "vtk" / "README").write_text("mine\n")
    ResultWriter(out, overwrite=True).close()
    assert [p.name for p in (out / "vtk").iterdir()] == ["README"]
    assert not (out / "contacts.pvd").exists()


def test_empty_existing_folder_accepted_and_parents_created(tmp_path):
    (tmp_path / "empty").mkdir()
    ResultWriter(tmp_path / "empty").close()
    ResultWriter(tmp_path / "a" / "b" / "c").close()
    assert (tmp_path / "a" / "b" / "c").is_dir()


def test_output_folder_that_cannot_be_made(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(CaseError, match="not a folder") as info:
        ResultWriter(tmp_path / "file")
    assert info.value.key == "--out"
    with pytest.raises(CaseError, match="cannot create") as info:
        ResultWriter(tmp_path / "file" / "sub")
    assert info.value.key == "--out"


def test_output_folder_not_writable(tmp_path, monkeypatch):
    real_open = os.open

    def deny(path, flags, *args):
        if "write-probe" in os.fspath(path):
            raise PermissionError(errno.EACCES, "Permission denied")
        return real_open(path, flags, *args)

    monkeypatch.setattr(os, "open", deny)  # works even as root, where chmod does not
    with pytest.raises(CaseError, match="not writable") as info:
        ResultWriter(tmp_path / "ro")
    assert info.value.key == "--out"


@pytest.mark.parametrize("bad", ["../escape", "a/b", "..", "", ".hidden", "/abs/x", "a\\b"])
def test_names_escaping_out_dir_rejected(writer, tmp_path, bad):
    grid = VtkGrid.from_points(np.zeros((1, 2)))
    with pytest.raises(ValueError, match="invalid"):
        writer.write_vtk(bad, 0, 0.0, grid)
    with pytest.raises(ValueError, match="invalid"):
        writer.plot_curve(
            [0, 1], [0, 1], xlabel="x", ylabel="y", title="t", filename=bad + ".png" if bad else bad
        )
    with pytest.raises(ValueError):
        writer.path(bad)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    assert list(writer.out_dir.iterdir()) == []


def test_plot_filename_must_be_png(writer):
    with pytest.raises(ValueError, match=r"\.png"):
        writer.plot_curve([0, 1], [0, 1], xlabel="x", ylabel="y", title="t", filename="c.txt")


# --------------------------------------------------------------------------- VTK


def _bodies_grid(k: int) -> VtkGrid:
    """A P1 square (2 triangles) and a P2 triangle, merged; fields depend on the step k."""
    p1 = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    p2 = np.array([[2.0, 0.0], [3.0, 0.0], [2.0, 1.0], [2.5, 0.0], [2.5, 0.5], [2.0, 0.5]])
    a = VtkGrid(
        p1,
        [("triangle", np.array([[0, 1, 2], [0, 2, 3]]))],
        {"u": k * p1 * 1e-3, "p": np.arange(4) + 10.0 * k},
        {"s": [np.array([1.0, 2.0]) * k]},
    )
    b = VtkGrid(
        p2,
        [("triangle6", np.arange(6)[None, :])],
        {"u": -k * p2 * 1e-3, "p": np.arange(6) + 100.0 + 10.0 * k},
        {"s": [np.array([3.0]) * k]},
    )
    return merge_grids([a, b], ids=[7, 8])


def test_merge_grids_offsets_and_body_id():
    g = _bodies_grid(1)
    assert g.n_points == 10 and g.n_cells == 3
    assert [t for t, _ in g.cells] == ["triangle", "triangle6"]
    np.testing.assert_array_equal(g.cells[1][1], np.arange(4, 10)[None, :])
    assert [b.tolist() for b in g.cell_data["body_id"]] == [[7, 7], [8]]
    with pytest.raises(ValueError, match="same point_data"):
        merge_grids([g, VtkGrid.from_points(np.zeros((1, 2)))])


def test_vtk_series_read_back_with_pyvista_and_meshio(writer):
    import meshio
    import pyvista as pv

    times = [0.0, 0.25, 1e-3 + 0.5]
    for k, t in enumerate(times):
        writer.write_vtk("bodies", k, t, _bodies_grid(k))
    pvd = writer.out_dir / "bodies.pvd"

    root = ET.parse(pvd).getroot()
    assert root.get("type") == "Collection"
    sets = root.findall("./Collection/DataSet")
    assert [float(d.get("timestep")) for d in sets] == times
    assert [d.get("file") for d in sets] == [f"vtk/bodies_{k:06d}.vtu" for k in range(3)]

    assert isinstance(pv.read(pvd), pv.MultiBlock)
    reader = pv.get_reader(pvd)
    assert reader.number_time_points == 3
    assert reader.time_values == pytest.approx(times, rel=0, abs=0)
    for k, t in enumerate(times):
        reader.set_active_time_value(t)
        block = reader.read()[0]
        expect = _bodies_grid(k)
        assert block.n_points == 10 and block.n_cells == 3
        assert sorted(set(block.celltypes.tolist())) == [
            int(pv.CellType.TRIANGLE),
            int(pv.CellType.QUADRATIC_TRIANGLE),
        ]
        u = np.asarray(block.point_data["u"])
        assert u.shape == (10, 3)  # 2-vector padded for ParaView
        np.testing.assert_array_equal(u[:, :2], expect.point_data["u"])
        np.testing.assert_array_equal(u[:, 2], 0.0)
        np.testing.assert_array_equal(block.point_data["p"], expect.point_data["p"])
        np.testing.assert_array_equal(block.cell_data["body_id"], [7, 7, 8])
        np.testing.assert_array_equal(block.cell_data["s"], np.array([1.0, 2.0, 3.0]) * k)
        np.testing.assert_array_equal(np.asarray(block.points)[:, :2], expect.points)

    m = meshio.read(writer.out_dir / "vtk" / "bodies_000002.vtu")
    assert [c.type for c in m.cells] == ["triangle", "triangle6"]
    np.testing.assert_array_equal(m.cells[1].data, np.arange(4, 10)[None, :])
    np.testing.assert_array_equal(m.point_data["p"], _bodies_grid(2).point_data["p"])
    np.testing.assert_array_equal(np.concatenate(m.cell_data["body_id"]), [7, 7, 8])
    assert not _tmp_files(writer.out_dir)


def test_vtu_reads_back_as_the_meshio_written_file(writer, tmp_path):
    """Our writer (zlib level 1) against meshio's (level 6): the same mesh read back, every
    cell type's node order (the wedge is permuted for VTK and back), arrays larger than
    one compression block, integer, uint8 and NaN fields, cell data over several blocks."""
    import meshio

    rng = np.random.default_rng(3)
    n = 6000  # 6000 x 3 float64 = 144 kB: five 32 kB blocks
    pts = rng.standard_normal((n, 3))
    cells = [
        ("triangle", rng.integers(0, n, (50, 3))),
        ("triangle6", rng.integers(0, n, (7, 6))),
        ("vertex", np.arange(n)[:, None]),
        ("line", rng.integers(0, n, (4, 2))),
        ("wedge", rng.integers(0, n, (3, 6))),
    ]
    u = rng.standard_normal((n, 2))
    u[5, 1] = np.nan
    grid = VtkGrid(
        pts, cells,
        {"u": u, "flags": rng.integers(0, 8, n).astype(np.uint8), "id": np.arange(n)},
        {"s": [rng.standard_normal(len(c)) for _, c in cells],
         "k": [np.full(len(c), b, dtype=np.int32) for b, (_, c) in enumerate(cells)]},
    )
    writer.write_vtk("bodies", 0, 0.0, grid)
    ours = meshio.read(writer.out_dir / "vtk" / "bodies_000000.vtu")
    meshio.write(tmp_path / "ref.vtu", grid.to_meshio(), binary=True, compression="zlib")
    ref = meshio.read(tmp_path / "ref.vtu")
    np.testing.assert_array_equal(ours.points, ref.points)
    assert [c.type for c in ours.cells] == [c.type for c in ref.cells] == [t for t, _ in cells]
    for a, b, (_, c) in zip(ours.cells, ref.cells, cells, strict=True):
        np.testing.assert_array_equal(a.data, b.data)
        np.testing.assert_array_equal(a.data, c)
    assert ours.point_data.keys() == ref.point_data.keys()
    for k in ref.point_data:
        assert ours.point_data[k].dtype == ref.point_data[k].dtype
        np.testing.assert_array_equal(ours.point_data[k], ref.point_data[k])
    assert ours.cell_data.keys() == ref.cell_data.keys()
    for k in ref.cell_data:
        for a, b in zip(ours.cell_data[k], ref.cell_data[k], strict=True):
            np.testing.assert_array_equal(a, b)


def test_a_repeated_mesh_is_compressed_once(tmp_path, monkeypatch):
    """A series' snapshots repeat their mesh: an array's encoding is kept when it is seen a
    second time and written again from then on (vtu._Encodings); an array that differs in
    one value is encoded anew; the files are those of a writer that keeps nothing, bit for
    bit."""
    from fem_contact.interfaces import vtu

    rng = np.random.default_rng(4)
    n = 40000  # points 960 kB, connectivity 960 kB, offsets 320 kB: above MIN_BYTES
    pts = rng.standard_normal((n, 3))
    tri = rng.integers(0, n, (n, 3))
    other = tri.copy()
    other[7, 1] += 1
    u1, u2 = rng.standard_normal((n, 2)), rng.standard_normal((n, 2))

    def write(name, u, conn):
        with open(tmp_path / name, "wb") as fh:
            vtu.write_vtu(fh, pts, [("triangle", conn)], {"u": u})
        return (tmp_path / name).read_bytes()

    monkeypatch.setattr(vtu, "_ENCODINGS", vtu._Encodings())
    jobs = [(u1, tri), (u2, tri), (u2, other), (u1, tri), (u2, other)]
    hits = []
    files = []
    for k, (u, conn) in enumerate(jobs):
        files.append(write(f"a{k}.vtu", u, conn))
        hits.append(vtu._ENCODINGS.hits)
    # kept on the second sight: points, tri, offsets after 2; u2 after 3; u1 after 4
    # (the 40 kB types array is below MIN_BYTES)
    assert hits == [0, 0, 2, 5, 8]
    monkeypatch.setattr(vtu._Encodings, "MIN_BYTES", 1 << 40)  # nothing kept
    monkeypatch.setattr(vtu, "_ENCODINGS", vtu._Encodings())
    for k, (u, conn) in enumerate(jobs):
        assert write(f"b{k}.vtu", u, conn) == files[k]
    assert vtu._ENCODINGS.hits == 0


def _random_small_grids(rng, count):
    for _ in range(count):
        n, m = int(rng.integers(1, 60)), int(rng.integers(1, 20))
        pts = np.column_stack([rng.random((n, 2)), np.zeros(n)])
        fields = {f"f{k}": rng.random(n) if k % 2 else np.zeros((n, 3))
                  for k in range(int(rng.integers(0, 8)))}
        yield pts, rng.integers(0, n, (m, 3)), fields


def _meshio_reads_back(path, pts, tri, fields) -> bool:
    import meshio

    try:
        m = meshio.read(path)
    except BaseException:  # meshio exits (SystemExit) on what it cannot read
        return False
    return (np.array_equal(m.points, pts) and np.array_equal(m.cells[0].data, tri)
            and all(np.array_equal(m.point_data[k], v) for k, v in fields.items()))


def test_appended_raw_files_read_back_with_meshio_and_vtk(tmp_path, monkeypatch):
    """The raw appended layout: 300 random small grids (a few to tens of points and
    triangles, zero to seven fields) read back exactly with meshio and with VTK (pyvista).
    meshio finds an array by its raw offset after rewriting the earlier ones' (multiples of
    4): the writer makes every raw offset after the first 1 modulo 4 (vtu._Appended).
    Without that padding some of the same grids are misread or not read at all."""
    import pyvista as pv

    from fem_contact.interfaces import vtu

    path = tmp_path / "g.vtu"
    for pts, tri, fields in _random_small_grids(np.random.default_rng(0), 300):
        with open(path, "wb") as fh:
            vtu.write_vtu(fh, pts, [("triangle", tri)], fields)
        assert _meshio_reads_back(path, pts, tri, fields)
        g = pv.read(path)
        np.testing.assert_array_equal(np.asarray(g.points), pts)
        for k, v in fields.items():
            np.testing.assert_array_equal(np.asarray(g.point_data[k]), v)

    def unpadded(self, data):
        off = self.offset
        self.parts.append(data)
        self.offset += len(data)
        return off

    monkeypatch.setattr(vtu._Appended, "add", unpadded)
    misread = 0
    for pts, tri, fields in _random_small_grids(np.random.default_rng(0), 300):
        with open(path, "wb") as fh:
            vtu.write_vtu(fh, pts, [("triangle", tri)], fields)
        misread += not _meshio_reads_back(path, pts, tri, fields)
    assert misread >= 1


def test_padded_vectors_are_stored_and_meshes_compressed(tmp_path):
    """A 2-D vector field padded to three components (VTK's vectors) compresses to ~69 %
    (its zeros only) at the cost of compressing its mantissas: stored (vtu.INCOMPRESSIBLE);
    a mesh's points and connectivity compress to well under half and are compressed. Both
    read back exactly (meshio)."""
    import zlib

    import meshio

    from fem_contact.interfaces import vtu

    rng = np.random.default_rng(5)
    n = 20000  # 480 kB per padded field: 15 blocks
    u = np.zeros((n, 3))
    u[:, :2] = 1e-9 * rng.standard_normal((n, 2))
    raw = u.tobytes()
    ratio = len(zlib.compress(raw[:vtu.BLOCK], vtu.LEVEL)) / vtu.BLOCK
    assert vtu.INCOMPRESSIBLE < ratio < 0.75, ratio  # what the threshold is for

    def stored_size(b):  # the blocks' size as written (the encoding's header)
        enc = vtu._compressed(memoryview(b), vtu.LEVEL)
        n_blocks = int(np.frombuffer(enc[:4], "<u4")[0])
        header = np.frombuffer(enc[:4 * (3 + n_blocks)], "<u4")
        assert 1 <= n_blocks <= vtu.MAX_BLOCKS and header[1] % vtu.BLOCK == 0
        assert header[1] * (n_blocks - 1) + header[2] == len(b)
        assert len(enc) == 4 * (3 + n_blocks) + header[3:].sum()
        return int(header[3:].sum())

    assert stored_size(raw) > len(raw)  # stored: level 0, a few bytes per block more
    side = int(np.sqrt(n))
    x, y = np.meshgrid(np.arange(side) * 1e-4, np.arange(side) * 1e-4)
    pts = np.column_stack([x.ravel(), y.ravel(), np.zeros(side * side)])
    tri = np.column_stack([np.arange(side * side - side - 1), np.arange(1, side * side - side),
                           np.arange(side, side * side - 1)])
    for a in (pts, tri):
        assert stored_size(a.tobytes()) < 0.5 * a.nbytes  # compressed
    with open(tmp_path / "a.vtu", "wb") as fh:
        vtu.write_vtu(fh, pts, [("triangle", tri)], {"u": u[:len(pts)]})
    m = meshio.read(tmp_path / "a.vtu")
    np.testing.assert_array_equal(m.points, pts)
    np.testing.assert_array_equal(m.cells[0].data, tri)
    np.testing.assert_array_equal(m.point_data["u"], u[:len(pts)])


def test_empty_contacts_grid_in_series(writer):
    import pyvista as pv

    fields = ("gap", "traction")

    def contacts(n: int) -> VtkGrid:
        pts = np.column_stack([np.arange(n, dtype=float), np.zeros(n)])
        return VtkGrid.from_points(
            pts, {"gap": -1e-6 * np.arange(n), "traction": np.ones((n, 2)) * n}
        )

    sizes = [3, 0, 2]
    for k, n in enumerate(sizes):
        writer.write_vtk("contacts", k, float(k), contacts(n))

    empty = (writer.out_dir / "vtk" / "contacts_000001.vtu").read_bytes()
    # (the XML before the raw appended data)
    piece = ET.fromstring(empty.split(b'<AppendedData encoding="raw">')[0]
                          + b"</VTKFile>").find("./UnstructuredGrid/Piece")
    assert piece.get("NumberOfPoints") == "0" and piece.get("NumberOfCells") == "0"

    reader = pv.get_reader(writer.out_dir / "contacts.pvd")
    assert reader.number_time_points == 3
    for k, n in enumerate(sizes):
        reader.set_active_time_value(float(k))
        block = reader.read()[0]
        assert block.n_points == n and block.n_cells == n
        assert set(fields) <= set(block.point_data.keys())  # same fields at every step
        assert np.asarray(block.point_data["traction"]).shape == (n, 3)
        np.testing.assert_array_equal(block.point_data["gap"], -1e-6 * np.arange(n))
    if sizes[0]:
        assert set(
            np.asarray(pv.read(writer.out_dir / "vtk" / "contacts_000000.vtu").celltypes).tolist()
        ) == {int(pv.CellType.VERTEX)}


def test_rewriting_a_step_replaces_it(writer):
    g = VtkGrid.from_points(np.zeros((1, 2)))
    writer.write_vtk("contacts", 0, 0.0, g)
    writer.write_vtk("contacts", 1, 0.5, g)
    writer.write_vtk("contacts", 1, 0.6, g)
    sets = ET.parse(writer.out_dir / "contacts.pvd").getroot().findall("./Collection/DataSet")
    assert [(d.get("timestep"), d.get("file")) for d in sets] == [
        ("0.0", "vtk/contacts_000000.vtu"),
        ("0.6", "vtk/contacts_000001.vtu"),
    ]


def test_vtk_write_failure_keeps_previous_series(writer, monkeypatch):
    writer.write_vtk("bodies", 0, 0.0, _bodies_grid(0))
    pvd = writer.out_dir / "bodies.pvd"
    before = pvd.read_bytes()

    def boom(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OutputError, match="bodies_000001.vtu"):
        writer.write_vtk("bodies", 1, 1.0, _bodies_grid(1))
    monkeypatch.undo()
    assert pvd.read_bytes() == before
    assert not (writer.out_dir / "vtk" / "bodies_000001.vtu").exists()
    assert not _tmp_files(writer.out_dir)
    writer.write_vtk("bodies", 1, 1.0, _bodies_grid(1))  # and the series goes on
    assert len(ET.parse(pvd).getroot().findall("./Collection/DataSet")) == 2


def _write_series(w: ResultWriter) -> None:
    for k in range(4):
        w.write_vtk("bodies", k, 0.5 * k, _bodies_grid(k))
        w.append_newton_rows([{"step": k, "iteration": i, "residual": 0.1 ** i}
                              for i in range(3)])
        w.append_history({"step": k, "time": 0.5 * k, "force": 1.0 / (k + 1)})
        state = {"step": k, "U": np.arange(5.0) * k, "series": w.series_state()}
        w.write_checkpoint(state)
        state["U"][:] = -1.0  # the caller's state moves on: what was handed over is written


def test_background_writes_the_same_files(tmp_path):
    with ResultWriter(tmp_path / "now") as w:
        _write_series(w)
    with ResultWriter(tmp_path / "bg", background=True) as w:
        _write_series(w)
        w.flush()
        assert w.background_time[0] == 16  # 4 snapshots, 4 checkpoints, 8 table rewrites
    names = sorted(p.relative_to(tmp_path / "now") for p in (tmp_path / "now").rglob("*"))
    assert names == sorted(p.relative_to(tmp_path / "bg") for p in (tmp_path / "bg").rglob("*"))
    for n in names:
        if (tmp_path / "now" / n).is_file():
            assert (tmp_path / "now" / n).read_bytes() == (tmp_path / "bg" / n).read_bytes(), n
    ck = output.read_checkpoint(tmp_path / "bg" / "checkpoint.npz")
    np.testing.assert_array_equal(ck["U"], np.arange(5.0) * 3)


def test_background_tables_are_written_in_order_with_the_checkpoints(tmp_path, monkeypatch):
    """With the background thread, a table's row returns before it is on disk; the thread
    writes the files in the order they were handed over (the rows of a step before its
    checkpoint); flush() lands them; after close() the rows are written at once again."""
    order = []
    real = output._atomic_write_bytes

    def recording(final, write):
        order.append(Path(final).name)
        real(final, write)

    monkeypatch.setattr(output, "_atomic_write_bytes", recording)
    w = ResultWriter(tmp_path / "out", background=True)
    gate = threading.Event()
    w._background.submit(gate.wait)  # the thread waits: nothing is written yet
    w.append_history({"step": 1, "x": 1.0})
    w.append_newton({"step": 1, "iteration": 0, "residual": 1.0})
    w.write_checkpoint({"step": 1})
    assert not (w.out_dir / "history.csv").exists() and order == []
    gate.set()
    w.flush()
    assert order == ["history.csv", "newton.csv", "checkpoint.npz"]
    assert output.read_history(w.out_dir / "history.csv")["x"].tolist() == [1.0]
    w.close()
    w.append_history({"step": 2, "x": 2.0})  # at once
    assert output.read_history(w.out_dir / "history.csv")["x"].tolist() == [1.0, 2.0]
    assert not _tmp_files(w.out_dir)


def test_background_light_jobs_do_not_wait_for_the_heavy_ones():
    """The thread's queue bounds the jobs that hold arrays (``depth`` heavy ones: a submit
    waits while they are queued), not the tables' rewrites, which are queued at once."""
    bg = output._Background(depth=1)
    gate = threading.Event()
    done = []
    bg.submit(gate.wait)  # the thread takes it and waits
    bg.submit(lambda: done.append("heavy"))  # one heavy job queued: depth reached

    def light_then_heavy():
        for k in range(20):
            bg.submit(lambda k=k: done.append(k), heavy=False)
        done.append("lights queued")
        bg.submit(lambda: done.append("second heavy"))  # waits for the first to be taken

    t = threading.Thread(target=light_then_heavy)
    t.start()
    t.join(timeout=5.0)
    assert t.is_alive() and done == ["lights queued"]  # the lights did not wait
    gate.set()
    t.join(timeout=5.0)
    assert not t.is_alive()
    bg.close()
    assert done == ["lights queued", "heavy", *range(20), "second heavy"]


def test_background_table_failure_drops_its_rows(tmp_path, monkeypatch):
    """A table's rewrite that fails in the background thread: raised by the next call or
    flush; the table, on disk and in the writer, is as before that row (also without the
    rows handed over after it, which the thread did not write); it goes on from there."""
    w = ResultWriter(tmp_path / "out", background=True)
    w.append_history({"step": 1, "x": 1.0})
    w.flush()
    before = (w.out_dir / "history.csv").read_bytes()
    real = output._atomic_write_bytes

    def full(final, write):
        if Path(final).name == "history.csv":
            raise OutputError("disk full: cannot write history.csv", path=final)
        real(final, write)

    monkeypatch.setattr(output, "_atomic_write_bytes", full)
    w.append_history({"step": 2, "x": 2.0})  # returns: written in the background
    with pytest.raises(OutputError, match="disk full"):
        w.append_history({"step": 3, "x": 3.0})
        w.flush()
    monkeypatch.undo()
    w.flush()  # raised once
    assert (w.out_dir / "history.csv").read_bytes() == before
    w.append_history({"step": 2, "x": 2.5})
    w.close()
    h = output.read_history(w.out_dir / "history.csv")
    assert h["step"].tolist() == [1, 2] and h["x"].tolist() == [1.0, 2.5]


def test_a_grid_made_in_the_writing_thread(tmp_path):
    """``write_vtk`` with a function that makes the grid: called in the background thread,
    the same file as the grid handed over itself; a function that gives something else
    is an error raised by the next call."""
    with ResultWriter(tmp_path / "a") as w:
        w.write_vtk("bodies", 0, 0.0, _bodies_grid(2))
    calls = []

    def make():
        calls.append(threading.current_thread().name)
        return _bodies_grid(2)

    with ResultWriter(tmp_path / "b", background=True) as w:
        w.write_vtk("bodies", 0, 0.0, make)
        w.flush()
        assert calls == ["fem-contact-output"]
        w.write_vtk("bodies", 1, 1.0, lambda: "not a grid")
        with pytest.raises(TypeError, match="not a VtkGrid"):
            w.flush()
    name = "vtk/bodies_000000.vtu"
    assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
    assert not (tmp_path / "b" / "vtk" / "bodies_000001.vtu").exists()


def test_background_failure_is_raised_later_and_stops_the_writes_after_it(tmp_path,
                                                                          monkeypatch):
    """A snapshot that fails in the background thread: the call returned; the next one
    raises the OutputError naming the file; the checkpoint handed over after the failed
    snapshot is not written (it would list it); the series is as before the failure, on
    disk and in the writer, and goes on once the disk has room."""
    w = ResultWriter(tmp_path / "out", background=True)
    w.write_vtk("bodies", 0, 0.0, _bodies_grid(0))
    w.write_checkpoint({"step": 0, "series": w.series_state()})
    w.flush()
    ck0 = w.checkpoint_path.read_bytes()
    pvd0 = (w.out_dir / "bodies.pvd").read_bytes()

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(output, "write_vtu", full)
    w.write_vtk("bodies", 1, 1.0, _bodies_grid(1))  # returns: written in the background
    with pytest.raises(OutputError, match=r"disk full: .*bodies_000001\.vtu"):
        # raises if the thread has failed by now; else it is queued behind the failure
        w.write_checkpoint({"step": 1, "series": w.series_state()})
        w.flush()
    monkeypatch.undo()
    w.flush()  # raised once
    assert w.checkpoint_path.read_bytes() == ck0
    assert (w.out_dir / "bodies.pvd").read_bytes() == pvd0
    assert w.series_state() == {"bodies": [[0, 0.0, "vtk/bodies_000000.vtu"]]}
    assert not (w.out_dir / "vtk" / "bodies_000001.vtu").exists()
    assert not _tmp_files(w.out_dir)
    w.write_vtk("bodies", 1, 1.0, _bodies_grid(1))
    w.close()
    assert len(ET.parse(w.out_dir / "bodies.pvd").getroot().findall("./Collection/DataSet")) == 2


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"points": np.zeros((3, 4))}, "points"),
        ({"cells": [("hexagon", np.zeros((1, 6), int))]}, "unknown cell type"),
        ({"cells": [("triangle", np.array([[0, 1]]))]}, r"\(m, 3\)"),
        ({"cells": [("triangle", np.array([[0, 1, 3]]))]}, "out of range"),
        ({"point_data": {"u": np.zeros(2)}}, "n = 3"),
        ({"cell_data": {"s": [np.zeros(1), np.zeros(1)]}}, "2 arrays for 1"),
    ],
)
def test_vtkgrid_validation(kwargs, match):
    args = {"points": np.zeros((3, 2)), "cells": [("triangle", np.array([[0, 1, 2]]))]}
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        VtkGrid(**args)


def test_vtk_bad_step_and_time(writer):
    g = VtkGrid.from_points(np.zeros((1, 2)))
    for step, time in [(-1, 0.0), (1.5, 0.0), (0, float("nan"))]:
        with pytest.raises(ValueError):
            writer.write_vtk("bodies", step, time, g)


# --------------------------------------------------------------------------- plots


def _assert_not_blank(path: Path):
    from matplotlib.image import imread

    img = imread(path)
    assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100
    rgb = img[..., :3]
    assert rgb.var() > 1e-3
    return rgb


def _colored_pixels(rgb: np.ndarray) -> int:
    """Pixels that are neither white, black nor gray (axes and text are): the data lines."""
    return int(((rgb.max(axis=-1) - rgb.min(axis=-1)) > 0.3).sum())


def test_plot_curve_png(writer):
    x = np.linspace(0, 1e-3, 40)
    y = 1e6 * np.sin(np.pi * x / 1e-3)
    path = writer.plot_curve(
        x, y, xlabel="strain", ylabel="stress [Pa]", title="specimen", marker_peak=True
    )
    assert path == writer.out_dir / "curve.png"
    rgb = _assert_not_blank(path)
    assert _colored_pixels(rgb) > 200  # the curve is drawn
    # the peak marker is drawn in C3 (red): some strongly red pixels exist
    red = (rgb[..., 0] > 0.7) & (rgb[..., 1] < 0.3) & (rgb[..., 2] < 0.3)
    assert red.sum() > 20
    assert not _tmp_files(writer.out_dir)


def test_plot_newton_from_rows_and_from_csv(writer):
    rows = []
    for step in (1, 2, 3):
        for it, r in enumerate([1.0, 1e-2, 1e-5, 1e-11, 0.0]):
            row = {
                "step": step,
                "attempt": 1,
                "iteration": it,
                "residual": r * step,
                "line_search": 1.0,
            }
            rows.append(row)
            writer.append_newton(row)
    from_rows = writer.plot_newton(rows, filename="newton_rows.png")
    from_csv = writer.plot_newton()  # this folder's newton.csv
    assert from_csv == writer.out_dir / "newton.png"
    a, b = _assert_not_blank(from_rows), _assert_not_blank(from_csv)
    np.testing.assert_array_equal(a, b)  # same data, same picture
    assert _colored_pixels(a) > 200  # the residual lines are drawn
    # no usable residual (all zero): a valid picture, but without lines
    empty = writer.plot_newton([{"step": 1, "iteration": 0, "residual": 0.0}], filename="e.png")
    assert _colored_pixels(_assert_not_blank(empty)) == 0


def test_plot_newton_many_steps_one_collection(writer):
    """More than 10 steps: one line collection and one set of markers coloured by step
    (an artist per step took seconds for hundreds of steps), on a log axis that holds
    every positive residual; zeros are left out as with few steps."""
    from matplotlib.collections import LineCollection, PathCollection

    from fem_contact.interfaces.output import _new_figure, draw_newton

    rows = [{"step": s, "attempt": 1 + (s == 7), "iteration": it, "residual": r}
            for s in range(1, 16) for it, r in enumerate([3.0 * s, 1e-3, 1e-9 / s, 0.0])]
    fig = _new_figure()
    ax = fig.add_subplot()
    draw_newton(fig, ax, rows)
    assert ax.get_yscale() == "log"
    (lines,) = [c for c in ax.collections if isinstance(c, LineCollection)]
    (marks,) = [c for c in ax.collections if isinstance(c, PathCollection)]
    segs = lines.get_segments()
    assert len(segs) == 15 and all(len(seg) == 3 for seg in segs)  # the zero left out
    np.testing.assert_array_equal(segs[4][:, 1], [15.0, 1e-3, 1e-9 / 5])
    assert len(marks.get_offsets()) == 45
    np.testing.assert_array_equal(marks.get_array()[:3], [1.0, 1.0, 1.0])
    lo, hi = ax.get_ylim()
    assert lo <= 1e-9 / 15 and hi >= 45.0
    png = writer.plot_newton(rows, filename="many.png")
    assert _colored_pixels(_assert_not_blank(png)) > 200


def test_plot_newton_needs_a_residual_column(writer):
    with pytest.raises(ValueError, match="residual"):
        writer.plot_newton([{"step": 1, "iteration": 0, "norm": 1.0}])


def test_library_code_does_not_print(tmp_path, capsys):
    with ResultWriter(tmp_path / "out") as w:
        w.write_vtk("bodies", 0, 0.0, _bodies_grid(1))
        w.write_vtk("contacts", 0, 0.0, VtkGrid.from_points(np.zeros((0, 2)), {"gap": []}))
        w.append_history({"step": 0, "load": 0.0})
        w.write_summary({"status": "completed"})
        w.plot_curve([0, 1], [0, 2], xlabel="x", ylabel="y", title="t")
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err == ""


def test_module_exports():
    assert set(output.__all__) == {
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
    }


def test_wall_time_counts_the_wait_for_the_last_files(tmp_path, monkeypatch):
    """A run is over when its files are: with a writing thread slower than the run (each
    snapshot held 0.15 s here), ``wall_time`` and the output's share include the wait for
    the files still queued at the end, which all land before summary.json is written."""
    import time as _time

    from fem_contact.interfaces.config import load_case
    from fem_contact.interfaces.runner import run_case

    inner = output.write_vtu

    def slow(*args, **kwargs):
        _time.sleep(0.15)
        return inner(*args, **kwargs)

    monkeypatch.setattr(output, "write_vtu", slow)
    case = load_case(Path(__file__).parents[1] / "cases" / "uniform_block.toml",
                     ["loading.steps=12", "output.vtk_every=1"])
    out = tmp_path / "run"
    summary, code = run_case(case, out, log_file=False)
    assert code == 0, summary["message"]
    snapshots = sorted((out / "vtk").glob("*.vtu"))
    assert len(snapshots) >= summary["steps"] >= 6  # at least one series per step
    # the files are written one after the other, all within the wall time (the run's own
    # 14 steps take ~1 s of the 4.2 s the files take)
    assert summary["wall_time"] >= 0.15 * len(snapshots)
    assert summary["time_split"]["output"] == summary["time_output"]
