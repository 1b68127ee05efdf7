"""Progress on long runs and the run's log file (issue 6, item 2).

The progress line is drawn by the CLI (rich) only when stderr is a terminal and --quiet is
not given; the library only calls a ``progress`` callback. ``run.log`` in the output folder
keeps the run's log records, one line per converged step included.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
from pathlib import Path

import pytest

from fem_contact.interfaces.cli import _ProgressLine, main
from fem_contact.interfaces.config import load_case
from fem_contact.interfaces.output import read_history
from fem_contact.interfaces.runner import RunProgress, run_case

REPO = Path(__file__).resolve().parents[1]
HERTZ = REPO / "cases" / "hertz_disk_on_block.toml"
BLOCK = REPO / "cases" / "uniform_block.toml"
COARSE = ["bodies.disk.refine.0.h=1e-4", "bodies.block.refine.0.h=1e-4", "output.vtk=false"]


def test_progress_callback_reports_steps_iterations_and_cutbacks(tmp_path, capsys):
    """One step for the whole load with 8 iterations allowed cannot converge (the coarse
    Hertz case needs more): the step is cut back, and the callback is told so."""
    case = load_case(HERTZ, [*COARSE, "loading.steps=1", "solver.max_iterations=8"])
    events: list[RunProgress] = []
    summary, code = run_case(case, tmp_path / "out", progress=events.append)
    assert code == 0, summary["message"]
    assert summary["cutbacks"] >= 1
    steps = [p for p in events if p.event == "step"]
    assert [p.step for p in steps] == list(range(1, summary["steps"] + 1))
    assert [p.iterations for p in steps] == read_history(
        tmp_path / "out" / "history.csv")["iterations"].tolist()
    assert steps[-1].fraction == 1.0 and steps[-1].time == pytest.approx(1.0)
    assert all(0 < a.fraction <= b.fraction for a, b in zip(steps, steps[1:], strict=False))
    assert steps[-1].total_iterations == summary["newton_iterations"]
    assert steps[-1].retries == (summary["cutbacks"] + summary["jump_refinements"]
                                 + summary["freeze_retries"])
    retries = [p for p in events if p.event == "attempt"]
    assert retries and retries[0].step == 0 and retries[0].retries == 1
    assert all(b.elapsed >= a.elapsed for a, b in zip(events, events[1:], strict=False))
    out, err = capsys.readouterr()
    assert out == "" and err == ""  # library code does not print


def test_every_retry_is_an_attempt_of_its_own(tmp_path, caplog):
    """The 4 x 8 macro compression retries steps in all three ways: cut-backs (failed
    attempts), refinements (converged attempts taken again smaller) and freeze retries
    (cycling attempts taken again with breakage frozen). Each attempt has its own
    (step, attempt) in newton.csv (numbered 0, 1, ... within the step; its iterations 0, 1,
    ... once), and the progress callback's and run.log's retries are the summary's three
    counts together (a refinement was numbered as the attempt before it, so that two
    attempts' rows ran together under one number and run.log's 'cut-backs' disagreed with
    summary.json's)."""
    import csv
    import re

    from fem_contact.interfaces.bench_specimen import specimen_overrides

    case = load_case(REPO / "cases" / "tuff_macro_compression.toml",
                     [*specimen_overrides(4, 8), "output.vtk=false"])
    caplog.set_level(logging.INFO, logger="fem_contact")  # run.log's step lines
    events: list[RunProgress] = []
    summary, code = run_case(case, tmp_path / "out", progress=events.append)
    assert code == 0, summary["message"]
    cut, ref, frz = (summary[k] for k in ("cutbacks", "jump_refinements", "freeze_retries"))
    assert cut > 0 and ref > 0 and frz > 0  # every kind of retry is exercised
    with open(tmp_path / "out" / "newton.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    attempts: dict[tuple[int, int], list[int]] = {}
    for r in rows:
        attempts.setdefault((int(r["step"]), int(r["attempt"])), []).append(int(r["iteration"]))
    assert len(attempts) == summary["steps"] + cut + ref + frz
    per_step: dict[int, list[int]] = {}
    for (step, a), its in attempts.items():
        assert its == list(range(len(its))), (step, a, its)
        per_step.setdefault(step, []).append(a)
    assert sorted(per_step) == list(range(1, summary["steps"] + 1))
    assert all(a == list(range(len(a))) for a in per_step.values())
    assert events[-1].retries == cut + ref + frz
    log_text = (tmp_path / "out" / "run.log").read_text()
    last = re.findall(r"step \d+: .*, (\d+) retries so far", log_text)[-1]
    assert int(last) == cut + ref + frz


def test_progress_line_text():
    line = _ProgressLine("case")
    assert line.text(200).startswith("case: meshing")
    line(RunProgress("step", 12, 0.45, 1.0, 3, 40, 2, 3.0))
    full = line.text(200)
    for part in ("step 12", "t 0.45/1 ( 45%)", "Newton 3 (40 in all)", "retries 2",
                 "elapsed", "left"):
        assert part in full, full
    short = line.text(60)
    assert len(short) <= 60 and "step 12" in short and "45%" in short
    line(RunProgress("attempt", 12, 0.5, 1.0, 0, 44, 3, 4.0))
    assert line.text(200).startswith("retrying step 13")


def test_no_progress_line_when_stderr_is_not_a_terminal(tmp_path, capsys):
    rc = main(["run", str(BLOCK), "--out", str(tmp_path / "out"), "--set", "loading.steps=3"])
    assert rc == 0
    out, err = capsys.readouterr()
    assert "\r" not in err and "elapsed" not in err
    assert "step 1:" not in err  # per-step records go to run.log only
    assert "writing results to" in err  # information messages still do
    rc = main(["run", str(BLOCK), "--out", str(tmp_path / "q"), "--quiet",
               "--set", "loading.steps=3"])
    assert rc == 0
    out, err = capsys.readouterr()
    assert err == ""
    assert out.startswith("uniform_block: completed in ")


def test_run_log_in_the_output_folder(tmp_path, capsys):
    o = tmp_path / "out"
    assert main(["run", str(BLOCK), "--out", str(o), "--quiet", "--set", "loading.steps=3"]) == 0
    log = (o / "run.log").read_text()
    lines = log.splitlines()
    assert any("fem_contact.orchestration.build" in ln and "nodes" in ln for ln in lines)
    assert any("writing results to" in ln for ln in lines)  # records from before the folder
    steps = [ln for ln in lines if "fem_contact.interfaces.runner: step " in ln]
    assert len(steps) == len(read_history(o / "history.csv")["step"])
    assert lines[-1].endswith("uniform_block: completed: completed")
    # the handler is gone after the run: a later record does not reach the file
    logging.getLogger("fem_contact").warning("after the run")
    assert "after the run" not in (o / "run.log").read_text()


def _pty_run(args, columns=200, timeout=300):
    """Run the CLI with stderr on a pseudo-terminal; returns (exit, stdout, terminal text)."""
    master, slave = os.openpty()
    env = dict(os.environ, COLUMNS=str(columns), TERM="xterm")
    p = subprocess.Popen([sys.executable, "-m", "fem_contact.interfaces.cli", *args],
                         stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=slave,
                         env=env, cwd=REPO)
    os.close(slave)
    chunks = []
    while True:
        try:
            data = os.read(master, 65536)
        except OSError:  # EIO: the other end is closed
            break
        if not data:
            break
        chunks.append(data)
    os.close(master)
    stdout, _ = p.communicate(timeout=timeout)
    return p.returncode, stdout.decode(), b"".join(chunks).decode(errors="replace")


@pytest.mark.skipif(not hasattr(os, "openpty"), reason="needs a pseudo-terminal")
def test_progress_line_on_a_terminal(tmp_path):
    rc, out, term = _pty_run(["run", str(BLOCK), "--out", str(tmp_path / "out"),
                              "--set", "loading.steps=3", "--set", "output.plots=false"])
    assert rc == 0, term
    assert "completed" in out
    assert "step " in term and "Newton" in term and "retries 0" in term
    assert "elapsed" in term and "left" in term
    assert "\r" in term or "\x1b[" in term  # the line is redrawn in place
    assert "Traceback" not in term
    rc, out, term = _pty_run(["run", str(BLOCK), "--out", str(tmp_path / "q"), "--quiet",
                              "--set", "loading.steps=3", "--set", "output.plots=false"])
    assert rc == 0 and "elapsed" not in term and "Newton" not in term


@pytest.mark.skipif(not hasattr(os, "openpty"), reason="needs a pseudo-terminal")
def test_bad_input_on_a_terminal_leaves_one_line(tmp_path):
    """The progress line starts before the output folder is checked; on bad input it is
    erased (transient), so the terminal shows only the one-line error."""
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "mine.txt").write_text("x")
    rc, out, term = _pty_run(["run", str(BLOCK), "--out", str(tmp_path / "out")])
    assert rc == 2 and out == ""
    assert "Traceback" not in term
    before, _, error = term.rpartition("fem-contact: error: --out: ")
    assert "not empty" in error
    assert "meshing" not in before or "\x1b[2K" in before  # the line was cleared
