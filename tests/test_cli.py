"""The command line (DESIGN 3): ``check``, ``run``, ``--set``, exit statuses 0/1/2, result
folder rules, determinism.

Most calls go through ``fem_contact.interfaces.cli.main([...])`` in-process with capsys; a
few go through a real ``python -m fem_contact.interfaces.cli`` subprocess to check the
process exit status and that stderr carries no traceback. Bad cases are made by editing the
text of ``cases/hertz_disk_on_block.toml`` (or by ``--set``) into ``tmp_path``.
"""

from __future__ import annotations

import json
import logging
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from fem_contact.interfaces.cli import main
from fem_contact.interfaces.output import read_history

REPO = Path(__file__).resolve().parents[1]
HERTZ = REPO / "cases" / "hertz_disk_on_block.toml"
HERTZ_TEXT = HERTZ.read_text(encoding="utf-8")
ERROR_PREFIX = "fem-contact: error: "


@pytest.fixture(autouse=True)
def _restore_logging():
    """cli.main() replaces the 'fem_contact' logger's handlers with one bound to the
    (captured) stderr of the moment; put the old ones back after each test."""
    logger = logging.getLogger("fem_contact")
    handlers, level = logger.handlers[:], logger.level
    yield
    logger.handlers[:] = handlers
    logger.setLevel(level)


def cli(capsys, *args):
    """Run the CLI in-process; returns (exit status, stdout, stderr)."""
    capsys.readouterr()
    rc = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return rc, out, err


def cli_process(*args, cwd, timeout=300):
    """Run the CLI as a real process; returns the CompletedProcess (text mode)."""
    return subprocess.run([sys.executable, "-m", "fem_contact.interfaces.cli",
                           *[str(a) for a in args]],
                          capture_output=True, text=True, cwd=cwd, timeout=timeout)


def edited(tmp_path, *replacements, name="case.toml") -> Path:
    """hertz_disk_on_block.toml with each (old, new) replaced once, written to tmp_path.
    Every ``old`` must occur, so a change of the shipped case cannot hide a test."""
    text = HERTZ_TEXT
    for old, new in replacements:
        assert old in text, f"{old!r} not in {HERTZ.name}: update the test"
        text = text.replace(old, new, 1)
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def assert_bad_input(rc, err, key, *fragments):
    """Exit 2, exactly one stderr line, no traceback, the line starts with the key path."""
    assert rc == 2, f"exit {rc}, stderr: {err!r}"
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, f"expected one line on stderr, got {len(lines)}:\n{err}"
    line = lines[0]
    assert line.startswith(f"{ERROR_PREFIX}{key}: "), f"{line!r} does not name {key!r}"
    for f in fragments:
        assert f in line, f"{f!r} not in {line!r}"
    return line


# --------------------------------------------------------------------------- check


@pytest.mark.parametrize("path", sorted((REPO / "cases").glob("*.toml")), ids=lambda p: p.stem)
def test_check_prints_the_resolved_case(capsys, tmp_path, path):
    rc, out, err = cli(capsys, "check", path)
    assert rc == 0, err
    assert err == ""
    data = tomllib.loads(out)  # it is TOML
    # every default is filled in, whether or not the file gives it
    assert "max_iterations = " in out
    assert set(data["solver"]) >= {"max_iterations", "rtol", "atol", "etol", "line_search",
                                   "max_cutbacks", "growth", "easy_iterations", "linear_solver"}
    assert set(data["loading"]) >= {"end_time", "steps", "min_step", "max_step"}
    assert set(data["output"]) >= {"vtk", "vtk_every"}
    raw = tomllib.loads(path.read_text(encoding="utf-8"))
    if "max_iterations" not in raw.get("solver", {}):
        assert data["solver"]["max_iterations"] == 25
    if "min_step" not in raw.get("loading", {}):
        assert data["loading"]["min_step"] == pytest.approx(data["loading"]["end_time"] * 1e-6)
    # the printed case is itself a valid case that resolves to the same thing
    resolved = tmp_path / "resolved.toml"
    resolved.write_text(out)
    rc1, j1, _ = cli(capsys, "check", path, "--json")
    rc2, j2, err2 = cli(capsys, "check", resolved, "--json")
    assert rc1 == rc2 == 0, err2
    assert json.loads(j1) == json.loads(j2)


def test_check_json_is_valid_json(capsys):
    rc, out, err = cli(capsys, "check", HERTZ, "--json")
    assert rc == 0 and err == ""
    d = json.loads(out)
    assert d["case"]["name"] == "hertz_disk_on_block"
    assert d["bodies"]["disk"]["radius"] == 0.01
    assert d["bodies"]["disk"]["type"] == "disk"
    assert d["solver"]["max_iterations"] == 25
    assert d["solver"]["max_cutbacks"] == 10
    assert d["contacts"]["disk_block"]["law"] == "hard"


def test_set_override_is_seen_by_check(capsys):
    rc, out, err = cli(capsys, "check", HERTZ, "--json",
                       "--set", "bodies.disk.radius=0.008",
                       "--set", "bodies.disk.center=[0.0, 0.008]",
                       "--set", "solver.max_iterations=7")
    assert rc == 0, err
    d = json.loads(out)
    assert d["bodies"]["disk"]["radius"] == 0.008
    assert d["bodies"]["disk"]["center"] == [0.0, 0.008]
    assert d["solver"]["max_iterations"] == 7
    # the file itself is untouched
    assert HERTZ.read_text(encoding="utf-8") == HERTZ_TEXT
    rc, out, _ = cli(capsys, "check", HERTZ, "--json")
    assert json.loads(out)["bodies"]["disk"]["radius"] == 0.01


# --------------------------------------------------------------------------- bad input (exit 2)


MESH_BODY = ('[bodies.block]\ntype = "mesh"\nmaterial = "steel"\nfile = "missing_block.msh"\n'
             'dirichlet = [{ boundary = "bottom", ux = 0.0, uy = 0.0 }]\n\n')


def _mesh_body_case(tmp_path):
    text = HERTZ_TEXT
    i, j = text.index("[bodies.block]"), text.index("[laws.hard]")
    path = tmp_path / "case.toml"
    path.write_text(text[:i] + MESH_BODY + text[j:], encoding="utf-8")
    assert not (tmp_path / "missing_block.msh").exists()
    return path


# id -> builder(tmp_path) -> (case file, extra args, key path, fragments of the message)
BAD_INPUTS = {
    "unknown_key": lambda tp: (
        edited(tp, ("radius = 0.01", "radus = 0.01")), [],
        "bodies.disk.radus", ["unknown key 'radus'", "did you mean 'radius'"]),
    "wrong_type_string_for_number": lambda tp: (
        edited(tp, ("E = 210e9", 'E = "210e9"')), [],
        "materials.steel.E", ["expected a number", "string"]),
    "wrong_type_int_for_bool": lambda tp: (
        HERTZ, ["--set", "solver.line_search=1"],
        "solver.line_search", ["true or false"]),
    "wrong_type_float_for_int": lambda tp: (
        HERTZ, ["--set", "solver.max_iterations=2.5"],
        "solver.max_iterations", ["integer"]),
    "negative_radius": lambda tp: (
        edited(tp, ("radius = 0.01", "radius = -0.01")), [],
        "bodies.disk.radius", ["> 0", "-0.01"]),
    "negative_radius_set": lambda tp: (
        HERTZ, ["--set", "bodies.disk.radius=-0.01"],
        "bodies.disk.radius", ["> 0"]),
    "negative_modulus": lambda tp: (
        edited(tp, ("E = 210e9", "E = -210e9")), [],
        "materials.steel.E", ["> 0"]),
    "missing_mesh_file": lambda tp: (
        _mesh_body_case(tp), [],
        "bodies.block.file", ["not found", "missing_block.msh"]),
    "overlapping_bodies": lambda tp: (
        edited(tp, ("center = [0.0, 0.01]", "center = [0.0, 0.009]")), [],
        "bodies.block", ["overlaps body 'disk'"]),
    "malformed_toml": lambda tp: (
        edited(tp, ("[loading]", "[loading")), [],
        str(tp / "case.toml"), ["malformed TOML", "line"]),
    "missing_case_file": lambda tp: (
        tp / "nope.toml", [], str(tp / "nope.toml"), ["not found"]),
    "set_without_equals": lambda tp: (
        HERTZ, ["--set", "bodies.disk.radius"], "--set", ["bodies.disk.radius"]),
    "set_empty_segment": lambda tp: (
        HERTZ, ["--set", "bodies..radius=1"], "--set", ["empty key segment"]),
    "set_missing_value": lambda tp: (
        HERTZ, ["--set", "bodies.disk.radius="], "--set", ["missing value"]),
    "set_index_out_of_range": lambda tp: (
        HERTZ, ["--set", "bodies.disk.dirichlet.3.uy=0"], "--set", ["out of range"]),
    "set_name_indexes_array": lambda tp: (
        HERTZ, ["--set", "bodies.disk.dirichlet.first.uy=0"], "--set", ["integer"]),
    "contact_unknown_boundary": lambda tp: (
        edited(tp, ('master = "block.top"', 'master = "block.tpo"')), [],
        "contacts.disk_block.master", ["unknown boundary 'tpo'", "did you mean 'top'"]),
    "contact_unknown_body": lambda tp: (
        edited(tp, ('slave = "disk.contact"', 'slave = "disc.contact"')), [],
        "contacts.disk_block.slave", ["unknown body 'disc'", "did you mean 'disk'"]),
}


@pytest.mark.parametrize("command", ["check", "run"])
@pytest.mark.parametrize("kind", sorted(BAD_INPUTS))
def test_bad_input_exits_2_with_one_line(capsys, tmp_path, kind, command):
    case, extra, key, fragments = BAD_INPUTS[kind](tmp_path)
    out_dir = tmp_path / "out"
    args = [command, case, *extra]
    if command == "run":
        args += ["--out", out_dir, "--quiet"]
    rc, out, err = cli(capsys, *args)
    assert_bad_input(rc, err, key, *fragments)
    assert out == ""
    # bad input is reported before anything is written
    assert not out_dir.exists()


@pytest.mark.parametrize("kind", ["malformed_toml", "unknown_key", "set_without_equals"])
def test_bad_input_in_a_real_process(tmp_path, kind):
    case, extra, key, fragments = BAD_INPUTS[kind](tmp_path)
    p = cli_process("run", case, *extra, "--out", tmp_path / "out", cwd=tmp_path)
    assert p.returncode == 2, p.stderr
    assert_bad_input(p.returncode, p.stderr, key, *fragments)
    assert not (tmp_path / "out").exists()


def test_output_folder_not_empty(capsys, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    rc, stdout, err = cli(capsys, "run", HERTZ, "--out", out, "--quiet")
    line = assert_bad_input(rc, err, "--out", "not empty")
    assert str(out) in line
    assert stdout == ""
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]
    assert (out / "notes.txt").read_text() == "mine"


# --------------------------------------------------------------------------- exit 1


def test_run_that_cannot_converge_keeps_converged_steps(capsys, tmp_path):
    """Step 1 (t = 0.5, 10% of the load) converges in 6 iterations; step 2 jumps to 3x the
    load and needs 13, more than max_iterations = 8 allows, with no cut-back: exit 1, and
    the converged step 1 is kept in every result file."""
    out = tmp_path / "out"
    rc, stdout, err = cli(capsys, "run", HERTZ, "--out", out, "--quiet",
                          "--set", "loading.steps=2",
                          "--set", "loading.amplitudes.ramp=[[0.0, 0.0], [0.5, 0.1], [1.0, 3.0]]",
                          "--set", "solver.max_iterations=8",
                          "--set", "solver.max_cutbacks=0")
    assert rc == 1, f"expected no convergence (exit 1), got {rc}\n{stdout}\n{err}"
    assert "Traceback" not in err
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "failed"
    assert s["steps"] == 1
    assert s["end_time"] == pytest.approx(0.5)
    assert "convergence" in s["message"] and "t=1" in s["message"], s["message"]
    assert "failed" in stdout
    assert s["message"] in err  # the CLI says why, on stderr
    h = read_history(out / "history.csv")
    assert list(h["step"]) == [1]
    assert list(h["time"]) == [0.5]
    assert h["disk.load.uy"][0] == pytest.approx(0.1 * -2e-5)
    assert h["disk_block.closed"][0] > 0
    n = read_history(out / "newton.csv")
    assert 2 in set(n["step"])  # the failed attempt is logged
    pvd = (out / "bodies.pvd").read_text()
    assert pvd.count("<DataSet") == 1 and 'timestep="0.5"' in pvd
    assert (out / "curve.png").is_file()


def test_run_that_fails_at_the_first_step_in_a_real_process(tmp_path):
    """No step converges: exit 1, summary.json says where and why, and nothing past the
    last converged step exists: history.csv is absent (it is created by its first row) or
    holds no row, and there is no VTK series."""
    out = tmp_path / "out"
    p = cli_process("run", HERTZ, "--out", out,
                    "--set", "solver.max_iterations=1", "--set", "solver.max_cutbacks=0",
                    "--set", "solver.line_search=false", cwd=tmp_path)
    assert p.returncode == 1, p.stderr
    assert "Traceback" not in p.stderr
    assert "did not complete" in p.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "failed" and s["steps"] == 0
    assert "t=0.25" in s["message"] and "convergence" in s["message"], s["message"]
    hist = out / "history.csv"
    assert not hist.exists() or read_history(hist) == {} or all(
        len(v) == 0 for v in read_history(hist).values())
    assert not (out / "bodies.pvd").exists()
    n = read_history(out / "newton.csv")
    assert len(n["step"]) >= 1 and set(n["step"]) == {1}


def test_overwrite_replaces_own_files_and_keeps_others(capsys, tmp_path):
    out = tmp_path / "out"
    (out / "vtk").mkdir(parents=True)
    (out / "summary.json").write_text('{"status": "completed"}')
    (out / "bodies.pvd").write_text("stale")
    (out / "vtk" / "bodies_000009.vtu").write_text("stale")
    (out / "notes.txt").write_text("mine")
    rc, _, err = cli(capsys, "run", HERTZ, "--out", out, "--overwrite", "--quiet",
                     "--set", "solver.max_iterations=1", "--set", "solver.max_cutbacks=0")
    assert rc == 1, err
    assert json.loads((out / "summary.json").read_text())["status"] == "failed"
    assert (out / "notes.txt").read_text() == "mine"
    assert not (out / "bodies.pvd").exists()
    assert not (out / "vtk" / "bodies_000009.vtu").exists()


# --------------------------------------------------------------------------- determinism

NO_VTK = ["--set", "output.vtk=false"]
TIMING_WORDS = ("wall", "cpu", "elapsed", "seconds", "duration")


@pytest.fixture(scope="module")
def hertz_run(tmp_path_factory):
    """hertz_disk_on_block, VTK off, run once in-process (module scope)."""
    out = tmp_path_factory.mktemp("hertz") / "a"
    logger = logging.getLogger("fem_contact")
    handlers = logger.handlers[:]
    try:
        rc = main(["run", str(HERTZ), "--out", str(out), "--quiet", *NO_VTK])
    finally:
        logger.handlers[:] = handlers
    assert rc == 0
    return out


def _without_timing(path: Path) -> bytes:
    """The file's bytes, minus any column whose name says it is a timing."""
    text = path.read_bytes()
    header = text.split(b"\n", 1)[0].decode().split(",")
    drop = [i for i, c in enumerate(header) if any(w in c.lower() for w in TIMING_WORDS)]
    if not drop:
        return text
    lines = text.decode().splitlines()
    return "\n".join(",".join(f for i, f in enumerate(ln.split(",")) if i not in drop)
                     for ln in lines).encode()


def test_runs_are_deterministic(hertz_run, tmp_path):
    """A second run with the same settings, this time in a real process, gives the same
    history.csv and newton.csv byte for byte (floats are written with repr, so any change
    in the last bit shows)."""
    b = tmp_path / "b"
    p = cli_process("run", HERTZ, "--out", b, *NO_VTK, cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    assert "Traceback" not in p.stderr
    assert "completed" in p.stdout
    assert json.loads((b / "summary.json").read_text())["status"] == "completed"
    for name in ("history.csv", "newton.csv"):
        one, two = _without_timing(hertz_run / name), _without_timing(b / name)
        assert one == two, f"{name} differs between two identical runs"
    assert len(read_history(b / "history.csv")["step"]) == 4


def test_max_iterations_allows_that_many_iterations(capsys, hertz_run, tmp_path):
    """solver.max_iterations is 'Newton iterations per attempt' (case_reference): with it
    set to the largest 'iterations' of a run's history and no cut-backs, the same run
    must complete with the same history. (Regression: up to dd6163a the state reached by
    the last allowed iteration was never tested, so this run failed at step 1 with
    'no convergence in 8 iterations (|R| = 2.578e-10)', its converged residual.)"""
    ref = json.loads((hertz_run / "summary.json").read_text())
    if ref["cutbacks"]:
        pytest.skip("the reference run needed cut-backs")
    n_max = int(np.max(read_history(hertz_run / "history.csv")["iterations"]))
    out = tmp_path / "out"
    rc, _, err = cli(capsys, "run", HERTZ, "--out", out, "--quiet", *NO_VTK,
                     "--set", f"solver.max_iterations={n_max}",
                     "--set", "solver.max_cutbacks=0")
    assert rc == 0, err
    assert (out / "history.csv").read_bytes() == (hertz_run / "history.csv").read_bytes()


def test_newton_csv_logs_the_last_iterate_of_a_failed_attempt(capsys, tmp_path):
    out = tmp_path / "out"
    rc, _, err = cli(capsys, "run", HERTZ, "--out", out, "--quiet", *NO_VTK,
                     "--set", "solver.max_iterations=1", "--set", "solver.max_cutbacks=0",
                     "--set", "solver.line_search=false")
    assert rc == 1, err
    n = read_history(out / "newton.csv")
    assert list(n["iteration"]) == [0, 1]
    msg = json.loads((out / "summary.json").read_text())["message"]
    assert f"|R| = {n['residual'][-1]:.3e}" in msg, msg
