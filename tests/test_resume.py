"""Checkpoint and restart (issue 6, item 3).

A run keeps ``checkpoint.npz`` (the state after its last converged step) in its output
folder; ``fem-contact run CASE --out DIR --resume`` continues an interrupted run from it.
The standard is the determinism test's: the resumed folder holds the same files as an
uninterrupted run, byte for byte (``history.csv``, ``newton.csv``, every ``.vtu``, the
``.pvd`` files, the plots, the final ``checkpoint.npz``), ``summary.json`` equal apart from
its timing keys and ``resumed_from_step``; only ``run.log`` (timestamps) differs.

* real processes killed by real signals (SIGKILL twice in a row, then SIGINT while
  resuming) mid-way through ``tuff_micro_compression`` (VTK on), and SIGKILL in the snap-back of
  ``hard/snapback_tension`` (indirect path following); after each kill every file left
  is readable;
* in-process interruptions (Ctrl-C raised from the progress callback) at chosen steps of
  arc-length and ``auto`` path following (the switch from displacement control included);
* the errors: no checkpoint, another case, a completed or failed run, --overwrite.

Nothing here asserts on wall time.
"""

from __future__ import annotations

import json
import logging
import shutil
import signal
import subprocess
import sys
import time
import tomllib
import xml.etree.ElementTree as ET
from pathlib import Path

import meshio
import numpy as np
import pytest

from fem_contact.interfaces.cli import main
from fem_contact.interfaces.config import load_case
from fem_contact.interfaces.output import ResultWriter, read_checkpoint, read_history
from fem_contact.interfaces.runner import RESUME_KEYS, TIMING_KEYS, resume_point, run_case

REPO = Path(__file__).resolve().parents[1]
TUFF = REPO / "cases" / "tuff_micro_compression.toml"
SNAP = REPO / "cases" / "hard" / "snapback_tension.toml"
BLOCK = REPO / "cases" / "uniform_block.toml"
# every converged step checkpointed (output.checkpoint_interval = 0): the kill tests know
# which step a checkpoint is of (by default one is written at most every second)
EVERY = ["output.checkpoint_interval=0"]
SNAP_SETS = ["output.vtk=true", "output.vtk_every=3", *EVERY]
# a soft block bonded by the softening law: it snaps back (see test_path_following.py)
SOFT = ["materials.grain.E=3e9", "loading.amplitudes.programme=[[0.0,0.0],[1.0,-60.0]]",
        "output.vtk=false", "output.plots=false"]
# the summary keys that change between a run and its resumption (the runner's own list:
# timings, cost counters of the invocation, where it resumed)
IGNORED_KEYS = set(TIMING_KEYS) | set(RESUME_KEYS)


# --------------------------------------------------------------------------- helpers

def _files(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*")
                  if p.is_file() and p.name != "run.log")


def _summary(folder: Path) -> dict:
    return json.loads((folder / "summary.json").read_text())


def assert_same_results(ref: Path, got: Path) -> None:
    """The determinism test's standard: same files, the same bytes; summary.json the same
    data apart from timings and the resume key."""
    files = _files(ref)
    assert files == _files(got)
    assert {"history.csv", "newton.csv", "summary.json", "case.toml",
            "checkpoint.npz"} <= set(files)
    for f in files:
        if f != "summary.json":
            assert (ref / f).read_bytes() == (got / f).read_bytes(), f"{f} differs"
    a, b = _summary(ref), _summary(got)
    assert {k: v for k, v in a.items() if k not in IGNORED_KEYS} == \
        {k: v for k, v in b.items() if k not in IGNORED_KEYS}


def assert_readable(folder: Path) -> None:
    """Every result file left in the folder (temporary files of interrupted writes aside)
    is complete: CSV tables parse with the header's width, JSON and TOML parse, every
    .vtu reads with meshio, every .pvd parses and names files that exist, the checkpoint
    loads."""
    seen = set()
    for p in sorted(folder.rglob("*")):
        if not p.is_file() or p.name.startswith("."):
            continue
        seen.add(p.suffix)
        if p.suffix == ".csv":
            cols = read_history(p)  # raises on a short or long row
            assert cols and len({len(v) for v in cols.values()}) == 1
        elif p.suffix == ".json":
            json.loads(p.read_text())
        elif p.suffix == ".toml":
            tomllib.loads(p.read_text())
        elif p.suffix == ".vtu":
            assert len(meshio.read(p).points) > 0
        elif p.suffix == ".pvd":
            for ds in ET.parse(p).getroot().iter("DataSet"):
                assert (folder / ds.get("file")).is_file()
        elif p.suffix == ".npz":
            assert read_checkpoint(p)["step"] >= 1
        elif p.suffix == ".png":
            assert p.read_bytes().startswith(b"\x89PNG")
    assert {".csv", ".json", ".toml", ".npz"} <= seen


def _cli_cmd(case: Path, out: Path, sets, *extra) -> list[str]:
    return [sys.executable, "-m", "fem_contact.interfaces.cli", "run", str(case), "--out",
            str(out), "--quiet", *[x for s in sets for x in ("--set", s)], *extra]


def _rows(out: Path) -> dict:
    try:
        return read_history(out / "history.csv")
    except FileNotFoundError:
        return {}


def _interrupt(cmd, cwd, out: Path, ready, sig) -> subprocess.CompletedProcess:
    """Start ``cmd``, send ``sig`` as soon as ``ready(history columns)`` holds. The run
    starts with SIGINT at its default action: pytest started as a background job (``cmd &``
    in a shell without job control) ignores SIGINT, its children inherit that, Python then
    installs no KeyboardInterrupt handler, and the run went on to its end (measured: exit
    status 0 instead of 130)."""
    proc = subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        while True:
            if proc.poll() is not None:
                _, err = proc.communicate()
                pytest.fail(f"the run ended (status {proc.returncode}) before it could be "
                            f"interrupted: {err}")
            cols = _rows(out)
            if cols and ready(cols):
                break
            time.sleep(0.005)
        proc.send_signal(sig)
        stdout, stderr = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return subprocess.CompletedProcess(cmd, proc.returncode, stdout, stderr)


def _resume(case, out, sets, cwd) -> subprocess.CompletedProcess:
    p = subprocess.run(_cli_cmd(case, out, sets, "--resume"), cwd=cwd, capture_output=True,
                       text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    assert "Traceback" not in p.stderr
    return p


@pytest.fixture(scope="module")
def tuff_ref(shipped_run):
    """tuff_micro_compression run once, uninterrupted, from the CLI in this process (the
    run test_cases.py checks; conftest.py)."""
    return shipped_run(TUFF).require_ok().out


# --------------------------------------------------------------------------- real kills

def test_sigkill_twice_then_sigint_while_resuming_then_resume_gives_the_uninterrupted_results(
        tmp_path):
    """SIGKILL mid-way, SIGKILL again while resuming, then Ctrl-C (SIGINT) while resuming,
    then resumed to the end: the same files as the uninterrupted run. (One run through all
    three interruptions: each needs its own real process.) Every step checkpointed, so
    that each resumption starts further on."""
    ref = tmp_path / "ref"
    summary, code = run_case(load_case(TUFF, EVERY), ref)
    assert code == 0, summary["message"]
    out = tmp_path / "out"
    cmd = _cli_cmd(TUFF, out, EVERY)
    p = _interrupt(cmd, tmp_path, out, lambda h: len(h["step"]) >= 5, signal.SIGKILL)
    assert p.returncode == -signal.SIGKILL
    assert_readable(out)
    assert _summary(out)["status"] == "running"
    first = resume_point(load_case(TUFF, EVERY), out)
    assert not first.ended and 4 <= first.step < 40
    # killed again while resuming
    p = _interrupt(_cli_cmd(TUFF, out, EVERY, "--resume"), tmp_path, out,
                   lambda h: len(h["step"]) >= first.step + 6, signal.SIGKILL)
    assert p.returncode == -signal.SIGKILL
    assert_readable(out)
    second = resume_point(load_case(TUFF, EVERY), out)
    assert first.step < second.step < 40
    # interrupted a third time while resuming, by Ctrl-C
    p = _interrupt(_cli_cmd(TUFF, out, EVERY, "--resume"), tmp_path, out,
                   lambda h: len(h["step"]) >= second.step + 6, signal.SIGINT)
    assert p.returncode == 130, p.stderr
    assert "Traceback" not in p.stderr
    assert "--resume" in p.stderr  # says how to continue
    assert_readable(out)
    s = _summary(out)
    assert s["status"] == "interrupted" and "--resume" in s["message"]
    for k in ("cutbacks", "jump_refinements", "freeze_retries"):  # the stepper's counts so far
        assert isinstance(s[k], int) and 0 <= s[k] <= _summary(ref)[k], k
    third = resume_point(load_case(TUFF, EVERY), out)
    assert second.step + 5 <= third.step < 40 and s["steps"] >= third.step
    p = _resume(TUFF, out, EVERY, tmp_path)
    assert f"resumed from step {third.step}" in p.stdout
    assert_same_results(ref, out)
    assert _summary(out)["resumed_from_step"] == third.step
    log = (out / "run.log").read_text()
    assert log.count("resuming from the checkpoint") == 3


def test_sigkill_in_the_snap_back_then_resume(tmp_path):
    """Indirect path following (the load factor falls): the checkpoint carries the path
    state (step length, control orientation, path step count)."""
    ref = tmp_path / "ref"
    summary, code = run_case(load_case(SNAP, SNAP_SETS), ref)
    assert code == 0, summary["message"]
    assert summary["path_following_from_step"] == 1
    out = tmp_path / "out"
    p = _interrupt(_cli_cmd(SNAP, out, SNAP_SETS), tmp_path, out,
                   lambda h: np.count_nonzero(h["dt"] < 0) >= 2, signal.SIGKILL)
    assert p.returncode == -signal.SIGKILL
    assert_readable(out)
    ck = read_checkpoint(out / "checkpoint.npz")
    st = ck["stepper"]
    assert st["mode"] == "path" and st["local"]["method"] == "indirect"
    assert st["local"]["csign"] in (-1.0, 1.0) and st["local"]["dl"] > 0
    h = read_history(ref / "history.csv")
    assert h["dt"][ck["step"] - 1] < 0, "the checkpoint is not in the snap-back"
    assert ck["step"] < len(h["step"])
    _resume(SNAP, out, SNAP_SETS, tmp_path)
    assert_same_results(ref, out)
    assert sum(f.endswith(".vtu") for f in _files(out)) >= 2 * (len(h["step"]) // 3)


# --------------------------------------------------------------------------- in process

def _interrupted_at(case, out, k):
    """Run ``case`` into ``out`` and raise Ctrl-C from the progress callback when step k
    has converged (its rows are written, its checkpoint not yet)."""
    def stop(p):
        if p.event == "step" and p.step == k:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_case(case, out, progress=stop)
    assert _summary(out)["status"] == "interrupted"


@pytest.mark.parametrize(("path", "extra", "steps"), [
    ('solver.path={method="arc_length"}', ["loading.steps=20"], (2, 15)),
    # displacement control fails at step 22 and switches to arc length (k = 22: the
    # checkpoint is of displacement control, the switch is made again; k = 23: the first
    # of path following); the path is cut short by max_steps (a failed run: its end is
    # reproduced as well)
    ('solver.path={method="auto",max_steps=12}', ["loading.steps=20"], (22, 23)),
])
def test_resume_of_path_following_in_process(tmp_path, path, extra, steps):
    sets = [*SOFT, path, *extra]
    ref = tmp_path / "ref"
    summary, code = run_case(load_case(BLOCK, sets), ref)
    assert summary["steps"] > max(steps), summary["message"]
    for k in steps:
        out = tmp_path / f"k{k}"
        _interrupted_at(load_case(BLOCK, sets), out, k)
        point = resume_point(load_case(BLOCK, sets), out)
        assert point.step == k - 1 and not point.ended
        s, c = run_case(load_case(BLOCK, sets), out, resume=True)
        assert (s["status"], c) == (summary["status"], code)
        assert s["resumed_from_step"] == k - 1
        assert_same_results(ref, out)
    if "auto" in path:
        assert summary["path_following_from_step"] == 22
        assert summary["status"] == "failed" and "max_steps" in summary["message"]
        assert read_checkpoint(tmp_path / "k23" / "checkpoint.npz")["final"]


def _wrapped_interrupt():
    """Ctrl-C as compiled code hands it on when it lands in a Python call-back (numba
    unpickling a kernel's constants): a SystemError whose cause is the KeyboardInterrupt."""
    try:
        raise KeyboardInterrupt
    except KeyboardInterrupt as ki:
        try:
            raise SystemError("<function _numba_unpickle> returned a result with an "
                              "exception set") from ki
        except SystemError as exc:
            return exc


def test_ctrl_c_inside_compiled_code_is_an_interrupt(tmp_path, monkeypatch, capsys):
    """Ctrl-C that reaches the run as numba's SystemError (its cause the
    KeyboardInterrupt; in CI a SIGINT during a run's first low-rank update exited 1 with a
    traceback) is an interrupt: the summary says so, the last converged step's checkpoint
    is kept and resumes to the uninterrupted run's files; the CLI exits 130 with its
    message. A SystemError of another cause is not taken for one."""
    from fem_contact.errors import caused_by_interrupt
    from fem_contact.orchestration import stepping

    sets = [*SOFT, "loading.steps=12"]
    ref = tmp_path / "ref"
    run_case(load_case(BLOCK, sets), ref)
    out = tmp_path / "out"

    def stop(p):
        if p.event == "step" and p.step == 5:
            raise _wrapped_interrupt()

    with pytest.raises(KeyboardInterrupt):
        run_case(load_case(BLOCK, sets), out, progress=stop)
    assert _summary(out)["status"] == "interrupted"
    assert resume_point(load_case(BLOCK, sets), out).step == 4
    run_case(load_case(BLOCK, sets), out, resume=True)
    assert_same_results(ref, out)
    # through the CLI: exit 130 and the resume hint, no traceback
    real = stepping.Stepper._accept

    def accept(self, *a, **k):
        if self._ctr["step"] == 3:
            raise _wrapped_interrupt()
        return real(self, *a, **k)

    monkeypatch.setattr(stepping.Stepper, "_accept", accept)
    sets_cli = [x for s_ in sets for x in ("--set", s_)]
    assert main(["run", str(BLOCK), "--out", str(tmp_path / "cli"), "--quiet",
                 *sets_cli]) == 130
    err = capsys.readouterr().err
    assert "interrupted" in err and "--resume" in err and "Traceback" not in err
    assert _summary(tmp_path / "cli")["status"] == "interrupted"
    assert not caused_by_interrupt(SystemError("another cause"))
    # wrapped once more, as numba's compiler may wrap what a pass raised
    try:
        raise RuntimeError("Failed in nopython mode pipeline") from _wrapped_interrupt()
    except RuntimeError as exc:
        assert caused_by_interrupt(exc)
    monkeypatch.setattr(stepping.Stepper, "_accept",
                        lambda self, *a, **k: (_ for _ in ()).throw(SystemError("a bug")))
    with pytest.raises(SystemError, match="a bug"):
        run_case(load_case(BLOCK, sets), tmp_path / "bug")
    assert _summary(tmp_path / "bug")["status"] == "failed"


def test_checkpoints_kept_back_by_the_interval(tmp_path, monkeypatch):
    """With ``output.checkpoint_interval`` longer than the run, only the first converged
    step's checkpoint is written while it runs; each later boundary's state is kept back,
    complete. A run stopped by anything but Ctrl-C (here SystemExit from the progress
    callback, as a kill) leaves step 1's; Ctrl-C writes the last converged step's. Either
    resumes to the uninterrupted run's files bit for bit."""
    # (with snapshots: a checkpoint written late names only the series up to its step)
    sets = [*SOFT, "loading.steps=12", "output.checkpoint_interval=1e9", "output.vtk=true",
            "output.vtk_every=2"]
    written = []
    real = ResultWriter.write_checkpoint

    def write(self, state):
        written.append((int(state["step"]), bool(state["final"])))
        return real(self, state)

    monkeypatch.setattr(ResultWriter, "write_checkpoint", write)
    ref = tmp_path / "ref"
    summary, code = run_case(load_case(BLOCK, sets), ref)
    assert summary["steps"] > 8, summary["message"]
    assert written == [(1, False), (summary["steps"], True)]
    assert sum(f.endswith(".vtu") for f in _files(ref)) >= summary["steps"] // 2
    k = 8

    def die(p):
        if p.event == "step" and p.step == k:
            raise SystemExit(9)

    out = tmp_path / "killed"
    with pytest.raises(SystemExit):
        run_case(load_case(BLOCK, sets), out, progress=die)
    assert len(read_history(out / "history.csv")["step"]) >= k - 1  # its rows are kept
    assert resume_point(load_case(BLOCK, sets), out).step == 1
    s, c = run_case(load_case(BLOCK, sets), out, resume=True)
    assert (s["status"], c, s["resumed_from_step"]) == (summary["status"], code, 1)
    assert_same_results(ref, out)
    out = tmp_path / "ctrl_c"
    _interrupted_at(load_case(BLOCK, sets), out, k)
    assert resume_point(load_case(BLOCK, sets), out).step == k - 1
    s, c = run_case(load_case(BLOCK, sets), out, resume=True)
    assert (s["status"], c, s["resumed_from_step"]) == (summary["status"], code, k - 1)
    assert_same_results(ref, out)


def test_resume_in_the_softening_control_of_the_macro_specimen(tmp_path):
    """6 x 12 disks of the macro compression case, interrupted past the peak, where the path
    control is the mean closure of the bonds yielding at the step start: the resumed run
    has no last evaluation and takes their stresses from the checkpoint (with none, it
    controlled every intact bond, and the paths parted at the first resumed step)."""
    from fem_contact.interfaces.bench_specimen import specimen_overrides

    macro = REPO / "cases" / "tuff_macro_compression.toml"
    sets = specimen_overrides(6, 12) + ["solver.path.max_steps=22", "output.vtk_every=4"]
    ref = tmp_path / "ref"
    summary, code = run_case(load_case(macro, sets), ref)
    h = read_history(ref / "history.csv")
    k = 17
    assert h["specimen.stress"][k - 1] < h["specimen.stress"].max()  # past the peak
    assert h["specimen.contacts.yield_n"][k - 2] > 0
    out = tmp_path / "k"
    _interrupted_at(load_case(macro, sets), out, k)
    # the linear solver's kept factors go on across steps: the checkpoint has their matrix
    # and the unknowns of their kept columns, which the continuation makes again
    st = read_checkpoint(out / "checkpoint.npz")["stepper"]["solver"]
    assert st is not None and len(st["columns"]) > 0 and st["answered"] > 0
    s, c = run_case(load_case(macro, sets), out, resume=True)
    assert (s["status"], c) == (summary["status"], code)
    assert s["resumed_from_step"] == k - 1
    assert_same_results(ref, out)


def test_a_resume_without_the_kept_factors_parts_at_round_off(tmp_path, monkeypatch):
    """The counterpart of the test above: a continuation that factorises afresh instead of
    taking back the kept factors (its solves then differ in the last bits) does not repeat
    the uninterrupted run bit for bit, so the solver's state in the checkpoint matters."""
    from fem_contact.interfaces.bench_specimen import specimen_overrides
    from fem_contact.kernels.newton import DirectSolver

    macro = REPO / "cases" / "tuff_macro_compression.toml"
    sets = specimen_overrides(6, 12) + ["solver.path.max_steps=22", "output.vtk=false"]
    ref = tmp_path / "ref"
    run_case(load_case(macro, sets), ref)
    out = tmp_path / "k"
    _interrupted_at(load_case(macro, sets), out, 17)
    load = DirectSolver.load_state_dict
    monkeypatch.setattr(DirectSolver, "load_state_dict", lambda self, st: load(self, None))
    run_case(load_case(macro, sets), out, resume=True)
    a, b = read_history(ref / "history.csv"), read_history(out / "history.csv")
    assert not np.array_equal(a["specimen.stress"], b["specimen.stress"])
    # the rows up to the checkpoint (step 16) are the interrupted run's own
    assert np.array_equal(b["specimen.stress"][:16], a["specimen.stress"][:16])
    np.testing.assert_allclose(b["specimen.stress"], a["specimen.stress"], rtol=1e-9)


def test_checkpoint_round_trip_is_exact_and_deterministic(tmp_path):
    state = {"a": np.array([0.1, -0.0, np.inf, np.nan, 5e-324]),
             "i": np.arange(4, dtype=np.int64), "b": np.array([True, False]),
             "f": np.array([1, 2], dtype=np.uint8), "n": None, "x": 0.1 + 0.2,
             "nested": [{"s": "text", "e": np.zeros((2, 3))}, 3, np.float64(2.5)]}
    w = ResultWriter(tmp_path / "out")
    w.write_checkpoint(state)
    one = w.checkpoint_path.read_bytes()
    w.write_checkpoint(state)
    assert w.checkpoint_path.read_bytes() == one  # no timestamps
    back = read_checkpoint(w.checkpoint_path)
    for k in ("a", "i", "b", "f"):
        assert back[k].dtype == state[k].dtype
        assert back[k].tobytes() == state[k].tobytes()
    assert back["n"] is None and back["x"] == 0.1 + 0.2
    assert back["nested"][0]["s"] == "text" and back["nested"][0]["e"].shape == (2, 3)
    assert back["nested"][1:] == [3, 2.5]
    assert np.load(w.checkpoint_path)["i"].tolist() == [0, 1, 2, 3]  # numpy reads it too
    # --overwrite starts again: the checkpoint is one of the files it removes
    ResultWriter(tmp_path / "out", overwrite=True).close()
    assert not w.checkpoint_path.exists()


# --------------------------------------------------------------------------- errors

@pytest.fixture
def cli(capsys):
    logger = logging.getLogger("fem_contact")
    handlers = logger.handlers[:]

    def run(*args):
        try:
            rc = main([str(a) for a in args])
        except SystemExit as exc:  # a usage error (argparse)
            rc = exc.code
        finally:
            logger.handlers[:] = handlers
        out, err = capsys.readouterr()
        return rc, out, err

    return run


def _one_line_error(rc, err, *words):
    assert rc == 2, err
    assert "Traceback" not in err
    assert len(err.strip().splitlines()) == 1, err
    for w in words:
        assert w in err, err


def test_resume_without_checkpoint(cli, tuff_ref, tmp_path):
    rc, _, err = cli("run", TUFF, "--out", tmp_path / "missing", "--resume")
    _one_line_error(rc, err, "does not exist", "--resume")
    (tmp_path / "empty").mkdir()
    rc, _, err = cli("run", TUFF, "--out", tmp_path / "empty", "--resume")
    _one_line_error(rc, err, "case.toml")
    # the run was stopped before its first step converged: case.toml, no checkpoint
    out = tmp_path / "early"
    shutil.copytree(tuff_ref, out)
    (out / "checkpoint.npz").unlink()
    rc, _, err = cli("run", TUFF, "--out", out, "--resume")
    _one_line_error(rc, err, "no checkpoint", "--overwrite")


def test_resume_with_another_case(cli, tuff_ref, tmp_path):
    tuff_ref = shutil.copytree(tuff_ref, tmp_path / "ref")  # the shared run stays as it is
    before = {f: (tuff_ref / f).read_bytes() for f in _files(tuff_ref)}
    rc, _, err = cli("run", TUFF, "--out", tuff_ref, "--resume", "--set", "loading.steps=41")
    _one_line_error(rc, err, "differs", "steps = 40", "steps = 41")
    rc, _, err = cli("run", SNAP, "--out", tuff_ref, "--resume")
    _one_line_error(rc, err, "differs", "tuff_micro_compression", "snapback_tension")
    assert before == {f: (tuff_ref / f).read_bytes() for f in _files(tuff_ref)}


def test_resume_of_a_completed_run_runs_nothing(cli, tuff_ref, tmp_path):
    tuff_ref = shutil.copytree(tuff_ref, tmp_path / "ref")  # the shared run stays as it is
    before = {f: (tuff_ref / f).read_bytes() for f in _files(tuff_ref)}
    log = (tuff_ref / "run.log").read_bytes()
    rc, out, err = cli("run", TUFF, "--out", tuff_ref, "--resume")
    assert rc == 0, err
    assert "already ended (completed, 40 steps): nothing to resume" in out
    assert before == {f: (tuff_ref / f).read_bytes() for f in _files(tuff_ref)}
    assert (tuff_ref / "run.log").read_bytes() == log
    rc, _, err = cli("run", TUFF, "--out", tuff_ref, "--resume", "--overwrite")
    assert rc == 2 and "not allowed with" in err


def test_resume_of_a_run_killed_while_writing_its_end(tuff_ref, tmp_path):
    """The final checkpoint was written, the plots and summary.json not: --resume writes
    them, without stepping again."""
    out = tmp_path / "out"
    shutil.copytree(tuff_ref, out)
    s = _summary(out)
    (out / "summary.json").write_text(json.dumps({**s, "status": "running"}))
    (out / "curve.png").unlink()
    summary, code = run_case(load_case(TUFF), out, resume=True)
    assert code == 0 and summary["resumed_from_step"] == 40
    assert_same_results(tuff_ref, out)


def test_resume_of_a_failed_run_says_so(cli, tmp_path):
    out = tmp_path / "out"
    sets = ["--set", "output.vtk=false", *[x for s in SOFT for x in ("--set", s)]]
    rc, _, err = cli("run", BLOCK, "--out", out, "--quiet", *sets)
    assert rc == 1 and "no convergence" in err  # displacement control stops at the peak
    n = _summary(out)["steps"]
    rc, stdout, err = cli("run", BLOCK, "--out", out, "--resume", *sets)
    assert rc == 1
    assert f"already ended (failed, {n} steps): nothing to resume" in stdout
    assert "no convergence" in err
