"""Bad input and faults (issue 6, item 5): each gives its exit status and one line naming
the key or file, with no traceback; a full disk mid-run keeps every step written before.

The table of ``docs/bad_input.md`` is made from the outcomes here, so that it is true for
the code: ``test_docs_table_is_current`` fails when the code's messages change; then
regenerate it with ``FEM_CONTACT_UPDATE_DOCS=1 python -m pytest -q tests/test_bad_input.py``.
Each input goes through ``fem-contact run`` in-process (``cli.main``); a few also through a
real process.
"""

from __future__ import annotations

import builtins
import errno
import json
import os
import subprocess
import sys
import xml.etree.ElementTree as ET
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from fem_contact.interfaces.cli import main
from fem_contact.interfaces.output import ResultWriter, read_history

REPO = Path(__file__).resolve().parents[1]
HERTZ = REPO / "cases" / "hertz_disk_on_block.toml"
TWO_DISKS = REPO / "cases" / "hertz_two_disks.toml"
BLOCK = REPO / "cases" / "uniform_block.toml"
SQUARE = REPO / "meshes" / "example_square.inp"
DOC = REPO / "docs" / "bad_input.md"
ERROR = "fem-contact: error: "

MESH_CASE = """\
[case]
name = "mesh_block"

[materials.rock]
E = 1e9
nu = 0.25

[bodies.block]
type = "mesh"
material = "rock"
file = "{file}"
dirichlet = [{{ boundary = "bottom", ux = 0.0, uy = 0.0 }},
             {{ boundary = "{top}", uy = -1e-4, amplitude = "ramp" }}]

[loading]
amplitudes = {{ ramp = [[0.0, 0.0], [1.0, 1.0]] }}
steps = 2
"""


def edited(tmp, source: Path, *replacements, name="case.toml") -> Path:
    text = source.read_text(encoding="utf-8")
    for old, new in replacements:
        assert old in text, f"{old!r} not in {source.name}: update the test"
        text = text.replace(old, new, 1)
    path = tmp / name
    path.write_text(text, encoding="utf-8")
    return path


def mesh_case(tmp, file="square.inp", top="top", content: bytes | None = None) -> Path:
    if content is None:
        content = SQUARE.read_bytes()
    if file:
        (tmp / file).write_bytes(content)
    path = tmp / "case.toml"
    path.write_text(MESH_CASE.format(file=file or "missing.inp", top=top), encoding="utf-8")
    return path


def out(tmp) -> list:
    return ["--out", tmp / "out", "--quiet"]


# --------------------------------------------------------------------------- the inputs


@dataclass(frozen=True)
class Bad:
    """One bad input: ``build(tmp, monkeypatch)`` returns the ``fem-contact`` arguments."""

    id: str
    what: str
    build: Callable
    key: str  # "{tmp}" stands for the test's folder
    fragments: tuple[str, ...]
    rc: int = 2


def _unreadable_mesh(tmp, mp):
    case = mesh_case(tmp)
    mesh = tmp / "square.inp"
    if os.geteuid() == 0:  # root reads through permission bits: refuse the open instead
        real = builtins.open

        def deny(file, *args, **kwargs):
            if os.fspath(file) == os.fspath(mesh):
                raise PermissionError(errno.EACCES, "Permission denied", os.fspath(file))
            return real(file, *args, **kwargs)

        mp.setattr(builtins, "open", deny)
    else:
        mesh.chmod(0)
    return ["run", case, *out(tmp)]


def _unwritable_out(tmp, mp):
    (tmp / "ro").mkdir()
    if os.geteuid() == 0:  # root writes through permission bits: refuse the probe file
        real = os.open

        def deny(path, flags, *args):
            if "write-probe" in os.fspath(path):
                raise PermissionError(errno.EACCES, "Permission denied")
            return real(path, flags, *args)

        mp.setattr(os, "open", deny)
    else:
        (tmp / "ro").chmod(0o500)
    return ["run", BLOCK, "--out", tmp / "ro", "--quiet"]


def _non_empty_out(tmp, mp):
    (tmp / "out").mkdir()
    (tmp / "out" / "notes.txt").write_text("mine")
    return ["run", BLOCK, *out(tmp)]


def _out_is_a_file(tmp, mp):
    (tmp / "out").write_text("x")
    return ["run", BLOCK, *out(tmp)]


def _out_under_a_file(tmp, mp):
    (tmp / "file.txt").write_text("x")
    return ["run", BLOCK, "--out", tmp / "file.txt" / "out", "--quiet"]


def _disk_full(tmp, mp):
    """The writer raises OSError(ENOSPC) at the 4th history row (steps 1-3 are written)."""
    real = ResultWriter.append_history
    calls = {"n": 0}

    def full(self, row):
        calls["n"] += 1
        if calls["n"] > 3:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(self, row)

    mp.setattr(ResultWriter, "append_history", full)
    return ["run", BLOCK, *out(tmp), "--set", "loading.steps=6"]


BAD = [
    Bad("malformed_toml", "malformed TOML (an unclosed table header)",
        lambda t, m: ["run", edited(t, HERTZ, ("[loading]", "[loading")), *out(t)],
        "{tmp}/case.toml", ("malformed TOML", "line")),
    Bad("not_utf8", "a case file that is not text (binary bytes)",
        lambda t, m: ["run", _write(t / "case.toml", b"\xff\xfe\x00garbage"), *out(t)],
        "{tmp}/case.toml", ("not valid UTF-8",)),
    Bad("missing_case", "a case file that does not exist",
        lambda t, m: ["run", t / "nope.toml", *out(t)], "{tmp}/nope.toml", ("not found",)),
    Bad("unknown_key", "unknown key (misspelt `radius`)",
        lambda t, m: ["run", edited(t, HERTZ, ("radius = 0.01", "radus = 0.01")), *out(t)],
        "bodies.disk.radus", ("unknown key 'radus'", "did you mean 'radius'")),
    Bad("unknown_section", "unknown section (`[solverr]`)",
        lambda t, m: ["run", edited(t, HERTZ, ("[loading]", "[solverr]\nrtol = 1e-9\n\n"
                                                "[loading]")), *out(t)],
        "solverr", ("unknown key 'solverr'", "did you mean 'solver'")),
    Bad("wrong_type_string", "wrong type: a string for a number (`E = \"210e9\"`)",
        lambda t, m: ["run", edited(t, HERTZ, ("E = 210e9", 'E = "210e9"')), *out(t)],
        "materials.steel.E", ("expected a number",)),
    Bad("wrong_unit", "a value with a unit (`E = \"210 GPa\"`)",
        lambda t, m: ["run", edited(t, HERTZ, ("E = 210e9", 'E = "210 GPa"')), *out(t)],
        "materials.steel.E", ("expected a number", "SI numbers without units")),
    Bad("wrong_unit_mm", "a length in millimetres where metres are meant (`radius = 10`): "
        "the disk then overlaps the block",
        lambda t, m: ["run", HERTZ, "--set", "bodies.disk.radius=10", *out(t)],
        "bodies.block", ("overlaps body 'disk'",)),
    Bad("wrong_type_bool", "wrong type: an integer for a boolean (`--set solver.line_search=1`)",
        lambda t, m: ["run", HERTZ, "--set", "solver.line_search=1", *out(t)],
        "solver.line_search", ("true or false",)),
    Bad("wrong_type_table", "wrong type: a number for a table (`--set solver=3`)",
        lambda t, m: ["run", HERTZ, "--set", "solver=3", *out(t)],
        "solver", ("expected a table",)),
    Bad("nan", "non-finite value: `E = nan`",
        lambda t, m: ["run", edited(t, HERTZ, ("E = 210e9", "E = nan")), *out(t)],
        "materials.steel.E", ("finite",)),
    Bad("inf", "non-finite value: `radius = inf`",
        lambda t, m: ["run", edited(t, HERTZ, ("radius = 0.01", "radius = inf")), *out(t)],
        "bodies.disk.radius", ("finite",)),
    Bad("negative_E", "non-physical value: `E = -210e9`",
        lambda t, m: ["run", edited(t, HERTZ, ("E = 210e9", "E = -210e9")), *out(t)],
        "materials.steel.E", ("> 0",)),
    Bad("nu_half", "non-physical value: `nu = 0.5` (incompressible: singular in plane strain)",
        lambda t, m: ["run", edited(t, HERTZ, ("nu = 0.3", "nu = 0.5")), *out(t)],
        "materials.steel.nu", ("< 0.5",)),
    Bad("nu_above_half", "non-physical value: `nu = 0.7`",
        lambda t, m: ["run", HERTZ, "--set", "materials.steel.nu=0.7", *out(t)],
        "materials.steel.nu", ("< 0.5",)),
    Bad("zero_h", "non-physical value: element size `h = 0`",
        lambda t, m: ["run", HERTZ, "--set", "bodies.block.h=0", *out(t)],
        "bodies.block.h", ("> 0",)),
    Bad("mesh_missing", "mesh file that does not exist",
        lambda t, m: ["run", mesh_case(t, file=None), *out(t)],
        "bodies.block.file", ("mesh file not found", "missing.inp")),
    Bad("mesh_unreadable", "mesh file that cannot be read (permission denied)",
        _unreadable_mesh, "{tmp}/square.inp", ("cannot read mesh file", "Permission denied")),
    Bad("mesh_garbage", "mesh file of its format's name but garbage inside (`.msh`)",
        lambda t, m: ["run", mesh_case(t, file="block.msh", content=b"garbage\n"), *out(t)],
        "{tmp}/block.msh", ("cannot read mesh file",)),
    Bad("mesh_foreign", "mesh file of a format no reader knows (`.json`)",
        lambda t, m: ["run", mesh_case(t, file="block.json"), *out(t)],
        "{tmp}/block.json", ("cannot read mesh file", "Could not deduce file format")),
    Bad("mesh_other_format", "mesh file in another format than its name says (Abaqus in "
        "`.dat`, Tecplot's extension)",
        lambda t, m: ["run", mesh_case(t, file="block.dat"), *out(t)],
        "{tmp}/block.dat", ("cannot read mesh file", "not a valid .dat file")),
    Bad("mesh_not_a_mesh", "mesh file that is not a mesh (a TOML file named `.vtu`)",
        lambda t, m: ["run", mesh_case(t, file="block.vtu", content=b"[case]\n"), *out(t)],
        "{tmp}/block.vtu", ("cannot read mesh file",)),
    Bad("mesh_boundary", "mesh file without the named boundary (`base`)",
        lambda t, m: ["run", mesh_case(t, top="base"), *out(t)],
        "{tmp}/square.inp", ("lacks boundary 'base'", "has: bottom")),
    Bad("overlapping_disks", "two disks that overlap",
        lambda t, m: ["run", edited(t, TWO_DISKS, ("center = [0.0, 0.01]",
                                                   "center = [0.0, 0.009]")), *out(t)],
        "bodies.upper", ("overlaps body 'lower'", "centre distance")),
    Bad("disk_in_block", "a disk that reaches into a block",
        lambda t, m: ["run", edited(t, HERTZ, ("center = [0.0, 0.01]",
                                               "center = [0.0, 0.009]")), *out(t)],
        "bodies.block", ("overlaps body 'disk'",)),
    Bad("free_body", "a body held by nothing (no dirichlet condition, no contact)",
        lambda t, m: ["run", HERTZ, "--set",
                      'bodies.extra={type = "disk", material = "steel", radius = 0.005, '
                      'center = [0.05, 0.05], h = 2e-3}', *out(t)],
        "bodies.extra", ("held by nothing",)),
    Bad("floating_group", "bodies held only by each other (a contact, no support)",
        lambda t, m: ["run", edited(t, HERTZ,
                                    ('dirichlet = [{ boundary = "load", ux = 0.0, uy = -2.0e-5, '
                                     'amplitude = "ramp" }]\n', ""),
                                    ('dirichlet = [{ boundary = "bottom", ux = 0.0, uy = 0.0 }]'
                                     '\n', "")), *out(t)],
        "bodies.disk", ("not connected to any support", "'block'")),
    Bad("free_platen", "a force-controlled platen that no contact names",
        lambda t, m: ["run", HERTZ, "--set",
                      "platens.press={point = [0.0, 0.03], normal = [0.0, -1.0], "
                      "length = 0.01, fx = 0.0, fy = -1.0}", *out(t)],
        "platens.press", ("force-controlled", "no contact names it")),
    Bad("mesh_cache_outside", "a mesh cache outside the case's folder (`../elsewhere`)",
        lambda t, m: ["run", HERTZ, "--set", 'model.mesh_cache="../elsewhere"', *out(t)],
        "model.mesh_cache", ("outside the case file's folder",)),
    Bad("mesh_cache_absolute", "a mesh cache at an absolute path elsewhere (`/srv/elsewhere`)",
        lambda t, m: ["run", HERTZ, "--set", 'model.mesh_cache="/srv/elsewhere"', *out(t)],
        "model.mesh_cache", ("outside the case file's folder",)),
    Bad("case_name_path", "a case name that is a path (`../../x`, the default --out)",
        lambda t, m: ["run", HERTZ, "--set", 'case.name="../../x"', "--quiet"],
        "case.name", ("must match",)),
    Bad("set_malformed", "an override without `=`",
        lambda t, m: ["run", HERTZ, "--set", "bodies.disk.radius", *out(t)],
        "--set", ("key.path=value",)),
    Bad("out_not_empty", "output folder that exists and is not empty (no --overwrite)",
        _non_empty_out, "--out", ("not empty", "--overwrite")),
    Bad("out_is_file", "output folder that is a file",
        _out_is_a_file, "--out", ("not a folder",)),
    Bad("out_under_file", "output folder that cannot be created (its parent is a file)",
        _out_under_a_file, "--out", ("cannot create output folder", "is not a folder")),
    Bad("out_not_writable", "output folder that is not writable",
        _unwritable_out, "--out", ("not writable", "Permission denied")),
    Bad("disk_full", "disk full mid-run (the writer raises ENOSPC at step 4 of 6)",
        _disk_full, "fem-contact: did not complete", ("disk full", "history.csv",
                                                     "the 3 step(s) written before are kept"),
        rc=1),
]
BY_ID = {b.id: b for b in BAD}


def _write(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


_OUTCOMES: dict[str, tuple[int, str, str]] = {}  # id -> (exit, stderr line, normalised)


def outcome(bad: Bad, tmp: Path, capsys) -> tuple[int, str, str]:
    """Run one bad input; (exit status, the stderr line, the line with paths normalised)."""
    capsys.readouterr()
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(tmp)
        args = [str(a) for a in bad.build(tmp, mp)]
        rc = main(args)
    _, err = capsys.readouterr()
    assert "Traceback" not in err, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, f"{bad.id}: expected one line on stderr, got:\n{err}"
    line = lines[0]
    norm = line.replace(str(tmp.resolve()), "<tmp>").replace(str(tmp), "<tmp>")
    norm = norm.replace(str(REPO), "<repo>")
    _OUTCOMES[bad.id] = (rc, line, norm)
    return rc, line, norm


@pytest.mark.parametrize("bad", BAD, ids=lambda b: b.id)
def test_bad_input_gives_its_status_and_one_line(bad, tmp_path, capsys):
    rc, line, _ = outcome(bad, tmp_path, capsys)
    assert rc == bad.rc, f"{bad.id}: exit {rc}: {line}"
    key = bad.key.format(tmp=tmp_path)
    prefix = f"{ERROR}{key}: " if bad.rc == 2 else f"{key}: "
    assert line.startswith(prefix), f"{line!r} does not start with {prefix!r}"
    for f in bad.fragments:
        assert f in line, f"{f!r} not in {line!r}"
    if bad.rc == 2 and bad.id not in ("out_not_empty", "out_is_file", "out_not_writable"):
        assert not (tmp_path / "out").exists()  # refused before anything is written


# --------------------------------------------------------------------------- faults in detail


def test_disk_full_keeps_every_step_written_before(tmp_path, capsys):
    rc, line, _ = outcome(BY_ID["disk_full"], tmp_path, capsys)
    assert rc == 1
    o = tmp_path / "out"
    s = json.loads((o / "summary.json").read_text())
    assert s["status"] == "failed" and s["steps"] == 3
    assert "disk full" in s["message"]
    h = read_history(o / "history.csv")
    assert h["step"].tolist() == [1, 2, 3]
    import meshio

    pvd = (o / "bodies.pvd").read_text()
    assert pvd.count("<DataSet") == 3
    for k in (1, 2, 3):
        m = meshio.read(o / "vtk" / f"bodies_{k:06d}.vtu")
        assert np.all(np.isfinite(m.point_data["von_mises"]))
    assert not list(o.rglob(".*.tmp"))
    assert "disk full" in (o / "run.log").read_text()


def test_disk_full_everywhere_still_exits_1_with_the_message(tmp_path, capsys, monkeypatch):
    """Every rename fails from the 6th on (history, newton, VTK, then summary.json): the run
    still ends with exit 1 and says the disk is full; files written before stay readable."""
    real = os.replace
    calls = {"n": 0}

    def full(src, dst, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] > 6:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(src, dst, *args, **kwargs)

    monkeypatch.setattr(os, "replace", full)
    capsys.readouterr()
    rc = main(["run", str(BLOCK), "--out", str(tmp_path / "out"), "--quiet"])
    monkeypatch.undo()
    _, err = capsys.readouterr()
    assert rc == 1
    assert "Traceback" not in err
    assert "disk full" in err.strip().splitlines()[-1]
    o = tmp_path / "out"
    json.loads((o / "summary.json").read_text())  # the start-up summary, readable
    for name in ("history.csv", "newton.csv"):
        if (o / name).exists():
            read_history(o / name)
    assert not list(o.rglob(".*.tmp"))


def test_bad_input_in_a_real_process(tmp_path):
    """Exit status and stderr of a real process (no traceback, one line)."""
    case = edited(tmp_path, HERTZ, ("nu = 0.3", "nu = 0.5"))
    p = subprocess.run([sys.executable, "-m", "fem_contact.interfaces.cli", "run", str(case),
                        "--out", str(tmp_path / "out")], capture_output=True, text=True,
                       cwd=tmp_path, timeout=300)
    assert p.returncode == 2
    assert p.stderr.strip().splitlines() == [
        "fem-contact: error: materials.steel.nu: must be < 0.5, got 0.5"]
    assert not (tmp_path / "out").exists()


def test_case_files_are_data(tmp_path, capsys):
    """Code in a case's strings or in --set values is never run."""
    marker = tmp_path / "PWNED"
    code = f"__import__('os').system('touch {marker}')"
    case = edited(tmp_path, BLOCK, ('x = "specimen.strain"', f'x = "{code}"'),
                  ('description = "', f'description = "$(touch {marker}) `touch {marker}` '))
    rc = main(["run", str(case), "--out", str(tmp_path / "out"), "--quiet",
               "--set", f"case.description=$(touch {marker})",
               "--set", "loading.steps=3"])
    assert rc == 0
    assert not marker.exists()
    assert "touch" in (tmp_path / "out" / "case.toml").read_text()  # kept as plain text


def test_outputs_stay_inside_the_chosen_folder(tmp_path, capsys, monkeypatch):
    """A run writes only into --out and the mesh cache the case names inside its folder."""
    work = tmp_path / "work"
    work.mkdir()
    case = edited(work, HERTZ, ("thickness = 0.01", 'thickness = 0.01\nmesh_cache = "cache"'))
    monkeypatch.chdir(work)
    before = {p for p in tmp_path.rglob("*")}
    rc = main(["run", str(case), "--out", str(work / "out"), "--quiet",
               "--set", "bodies.disk.refine.0.h=2e-4", "--set", "bodies.block.refine.0.h=2e-4",
               "--set", "loading.steps=1"])
    assert rc == 0
    new = {p for p in tmp_path.rglob("*")} - before
    outside = [p for p in new if not (p.is_relative_to(work / "out")
                                      or p.is_relative_to(work / "cache"))]
    assert outside == []
    assert any(p.suffix == ".msh" for p in new)


# --------------------------------------------------------------------------- the doc table

INTRO = """\
# Bad input and faults: what each gives

Every row is one input tried by `tests/test_bad_input.py`, through `fem-contact run` (or
`check`, which gives the same for everything before the output folder). The message is
the exact line printed on stderr (paths shortened: `<tmp>` is the test's folder, `<repo>`
the checkout). The table is generated by that test from what the code prints, and the test
fails when they differ; regenerate it with

```bash
FEM_CONTACT_UPDATE_DOCS=1 python -m pytest -q tests/test_bad_input.py
```

Exit status (DESIGN 3): **2** bad input, reported before anything is meshed or written (a
mesh file's own faults: before anything is written), one line that starts with the key
path or file at fault, no traceback; **1** the run started but did not complete: every
converged step written before is kept and readable, `summary.json` says why.

Case files are data: TOML is parsed by `tomllib`, overrides by `tomllib` too, and nothing in
them is evaluated (`test_case_files_are_data` puts Python and shell code in a case's strings
and checks nothing runs). Outputs go only into the `--out` folder (a case name is a plain
name, `[A-Za-z0-9_-]+`, so the default `results/<name>` cannot leave `results/`) and into
the mesh cache, which a case may only put inside its own folder
(`test_outputs_stay_inside_the_chosen_folder`; a shared cache elsewhere is the user's
choice: the environment variable `FEM_CONTACT_MESH_CACHE`). Every result file is replaced
atomically (write, fsync, rename), the CSV tables at every row, so a kill or a full disk
leaves readable files.

| # | bad input | exit | message (stderr) |
| --- | --- | --- | --- |
"""


def _table(rows) -> str:
    lines = [INTRO.rstrip("\n")]
    for i, (bad, (rc, _, norm)) in enumerate(rows, start=1):
        msg = norm.replace("|", "\\|")
        lines.append(f"| {i} | {bad.what} | {rc} | `{msg}` |")
    return "\n".join(lines) + "\n"


def test_docs_table_is_current(tmp_path_factory, capsys):
    rows = []
    for bad in BAD:
        res = _OUTCOMES.get(bad.id) or outcome(bad, tmp_path_factory.mktemp(bad.id), capsys)
        rows.append((bad, res))
    text = _table(rows)
    if os.environ.get("FEM_CONTACT_UPDATE_DOCS"):
        DOC.write_text(text, encoding="utf-8")
    assert DOC.is_file(), "docs/bad_input.md is missing: run with FEM_CONTACT_UPDATE_DOCS=1"
    assert DOC.read_text(encoding="utf-8") == text, (
        "docs/bad_input.md is out of date: run FEM_CONTACT_UPDATE_DOCS=1 "
        "python -m pytest -q tests/test_bad_input.py")


def test_disk_full_in_the_background_snapshot_writer_then_resume(tmp_path, capsys,
                                                                 monkeypatch):
    """Snapshots and checkpoints are written by the run's output thread: the bodies'
    snapshot of step 4 fails there with a full disk. The run still stops with exit 1 and the file's
    name, the checkpoint left behind names only snapshots on disk, and ``--resume``, once
    there is room again, completes the run with every snapshot listed."""
    from fem_contact.interfaces import output
    from fem_contact.interfaces.output import read_checkpoint

    real = output.write_vtu

    def full(fh, *args, **kwargs):
        if "bodies_000004.vtu" in str(fh.name):  # the temporary file beside it
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(fh, *args, **kwargs)

    monkeypatch.setattr(output, "write_vtu", full)
    args = ["run", str(BLOCK), "--out", str(tmp_path / "out"), "--quiet",
            "--set", "loading.steps=8", "--set", "output.checkpoint_interval=0"]
    capsys.readouterr()
    rc = main(args)
    monkeypatch.undo()
    _, err = capsys.readouterr()
    o = tmp_path / "out"
    assert rc == 1 and "Traceback" not in err
    assert "disk full" in err and "bodies_000004.vtu" in err
    s = json.loads((o / "summary.json").read_text())
    assert s["status"] == "failed" and "bodies_000004.vtu" in s["message"]
    ck = read_checkpoint(o / "checkpoint.npz")
    assert ck["step"] >= 3 and not ck["final"]
    listed = [f for _, _, f in ck["series"]["bodies"]]
    assert listed == [f"vtk/bodies_{k:06d}.vtu" for k in range(1, len(listed) + 1)]
    assert all((o / f).is_file() for f in listed)
    assert "vtk/bodies_000004.vtu" not in listed
    assert main([*args, "--resume"]) == 0
    pvd = ET.parse(o / "bodies.pvd").getroot().findall("./Collection/DataSet")
    steps = json.loads((o / "summary.json").read_text())["steps"]
    assert steps > 4
    assert [d.get("file") for d in pvd] == [f"vtk/bodies_{k:06d}.vtu"
                                            for k in range(1, steps + 1)]
    assert all((o / d.get("file")).is_file() for d in pvd)
