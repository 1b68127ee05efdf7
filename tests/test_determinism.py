"""Determinism (issue 6, item 4): the same case gives identical outputs, timings aside.

Each case runs twice: once in this process (``run_case``) and once in a real process (the
CLI, so a fresh interpreter, a fresh hash seed and a new mesh read from the cache). Every
result file is compared byte for byte (``history.csv``, ``newton.csv``, ``case.toml``,
``*.pvd``, every ``.vtu``, the PNG plots), ``summary.json`` as data apart from its timing
keys. ``run.log`` carries timestamps and is left out.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from fem_contact.interfaces.config import load_case
from fem_contact.interfaces.runner import run_case

REPO = Path(__file__).resolve().parents[1]
TIMING_KEYS = {"wall_time", "time_build", "time_output", "time_split", "peak_memory_mib"}
CASES = {
    # bonded contact, the paper's law: plastic history fields in contacts.vtu
    "uniform_block": ("uniform_block.toml", []),
    # two meshed bodies, contact search, Hertz fit in summary.json
    "hertz_coarse": ("hertz_disk_on_block.toml",
                     ["bodies.disk.refine.0.h=1e-4", "bodies.block.refine.0.h=1e-4",
                      "loading.steps=2"]),
}


def _files(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*")
                  if p.is_file() and p.name != "run.log")


@pytest.mark.parametrize("name", sorted(CASES))
def test_same_case_same_outputs(name, tmp_path):
    file, overrides = CASES[name]
    case_path = REPO / "cases" / file
    a, b = tmp_path / "a", tmp_path / "b"
    summary, code = run_case(load_case(case_path, overrides), a)
    assert code == 0, summary["message"]
    sets = [x for o in overrides for x in ("--set", o)]
    p = subprocess.run([sys.executable, "-m", "fem_contact.interfaces.cli", "run",
                        str(case_path), "--out", str(b), "--quiet", *sets],
                       capture_output=True, text=True, cwd=tmp_path, timeout=600,
                       env=dict(os.environ, PYTHONHASHSEED="12345"))
    assert p.returncode == 0, p.stderr

    files = _files(a)
    assert files == _files(b)
    assert {"history.csv", "newton.csv", "case.toml", "summary.json", "bodies.pvd",
            "contacts.pvd", "curve.png", "newton.png"} <= set(files)
    assert sum(f.endswith(".vtu") for f in files) >= 4
    for f in files:
        if f == "summary.json":
            continue
        assert (a / f).read_bytes() == (b / f).read_bytes(), f"{f} differs between two runs"
    sa, sb = (json.loads((o / "summary.json").read_text()) for o in (a, b))
    assert TIMING_KEYS <= set(sa)
    for k in TIMING_KEYS:
        sa.pop(k), sb.pop(k)
    assert sa == sb
    assert sa["status"] == "completed"


def _same_on_one_and_two_threads(tmp_path, sets, in_log):
    """The macro compression with ``sets`` in two processes, OpenBLAS (and OpenMP) on 1
    and on 2 threads: ``in_log`` in the first's run.log, the same history and newton.csv
    bit for bit."""
    case_path = REPO / "cases" / "tuff_macro_compression.toml"
    outs = []
    for threads in ("1", "2"):
        out = tmp_path / threads
        p = subprocess.run([sys.executable, "-m", "fem_contact.interfaces.cli", "run",
                            str(case_path), "--out", str(out), "--quiet",
                            *[x for o in sets for x in ("--set", o)]],
                           capture_output=True, text=True, cwd=tmp_path, timeout=600,
                           env=dict(os.environ, OPENBLAS_NUM_THREADS=threads,
                                    OMP_NUM_THREADS=threads))
        assert p.returncode in (0, 1), p.stderr  # 1: stopped at max_steps, as asked
        outs.append(out)
    assert in_log in (outs[0] / "run.log").read_text()
    for f in ("history.csv", "newton.csv"):
        assert (outs[0] / f).read_bytes() == (outs[1] / f).read_bytes(), f


def test_low_rank_updates_do_not_depend_on_the_blas_thread_count(tmp_path):
    """6 x 12 disks of the macro compression through the peak, with the low-rank updates
    (on by default) taken: the same files bit for bit with OpenBLAS on 1 and on 2 threads.
    BLAS calls above a size split their work between threads and round by the split;
    with them in the updates, the micro compression differed from step 14 on between 1
    and 2 threads, and so did a run resumed in a fresh process from the uninterrupted one
    (tests/test_resume.py)."""
    from fem_contact.interfaces.bench_specimen import specimen_overrides

    sets = specimen_overrides(6, 12) + ["solver.path.max_steps=22", "output.vtk=false",
                                        "output.plots=false"]
    _same_on_one_and_two_threads(tmp_path, sets, "low-rank updates of kept factors")


def test_condensed_results_do_not_depend_on_the_blas_thread_count(tmp_path):
    """12 x 24 condensed disks of the macro compression, 8 path steps, in two processes with
    OpenBLAS on 1 and on 2 threads: the same files bit for bit. The two-level solver's
    products and Gram-Schmidt go through BLAS, whose calls above a size round by the split
    of their work between threads: the history differed from the first path step on until a
    run held BLAS to one thread (kernels/newton.py: blas_on_one_thread)."""
    from fem_contact.interfaces.bench_specimen import specimen_overrides

    sets = specimen_overrides(12, 24) + ['bodies.specimen.model="condensed"',
                                         "solver.path.max_steps=8", "output.vtk=false",
                                         "output.plots=false"]
    _same_on_one_and_two_threads(tmp_path, sets, "two-level")
