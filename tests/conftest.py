"""Shared test fixtures.

The suite writes its results without fsync (``FEM_CONTACT_FSYNC=0``, inherited by the
runs it starts as processes): durability against a crash of the machine is not what a
test checks, and the fsyncs cost 10-25 % of a small run's wall time on this file system
(tuff_micro_compression 19-20 s against 22-26 s). A killed process still leaves whole
files (the rename is atomic), which the resume tests check; test_output.py checks that a
run fsyncs by default.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

try:
    import fcntl
except ImportError:  # pragma: no cover - not POSIX: each xdist worker runs its own
    fcntl = None

os.environ.setdefault("FEM_CONTACT_FSYNC", "0")


@pytest.fixture(autouse=True)
def _restore_logging():
    """The CLI sets up handlers on the ``fem_contact`` logger (console, run.log); put them
    back after each test so that one test's handlers do not write into the next."""
    logger = logging.getLogger("fem_contact")
    handlers, level = logger.handlers[:], logger.level
    yield
    logger.handlers[:] = handlers
    logger.setLevel(level)


# --------------------------------------------------------------------------- shipped runs

REPO = Path(__file__).resolve().parents[1]


@dataclass
class ShippedRun:
    """One run of a shipped case through the CLI (``fem-contact run CASE --out OUT
    --quiet``, in-process): its exit status, captured output and output folder."""

    path: Path
    out: Path
    rc: int | None
    stdout: str
    stderr: str
    wall: float
    error: str | None = None  # repr of an exception cli.main raised

    @property
    def name(self) -> str:
        return self.path.stem

    def require_ok(self) -> ShippedRun:
        if self.error is not None:
            raise AssertionError(f"{self.name}: cli.main raised {self.error}")
        assert self.rc == 0, (
            f"{self.name}: exit {self.rc}\nstdout: {self.stdout}\nstderr: {self.stderr}\n"
            f"summary: {self.summary_text()}"
        )
        return self

    def summary_text(self) -> str:
        p = self.out / "summary.json"
        return p.read_text() if p.exists() else "<no summary.json>"

    @property
    def summary(self) -> dict:
        return json.loads((self.out / "summary.json").read_text())

    @property
    def history(self) -> dict:
        from fem_contact.interfaces.output import read_history

        return read_history(self.out / "history.csv")

    @property
    def newton(self) -> dict:
        from fem_contact.interfaces.output import read_history

        return read_history(self.out / "newton.csv")

    @property
    def case(self):
        from fem_contact.interfaces.config import load_case

        return load_case(self.path)


def _run_shipped(path: Path, out: Path) -> ShippedRun:
    from fem_contact.interfaces import cli

    so, se = io.StringIO(), io.StringIO()
    rc, error = None, None
    t0 = time.perf_counter()
    logger = logging.getLogger("fem_contact")
    handlers, level = logger.handlers[:], logger.level
    try:
        with contextlib.redirect_stdout(so), contextlib.redirect_stderr(se):
            rc = cli.main(["run", str(path), "--out", str(out), "--quiet"])
    except BaseException as exc:  # noqa: BLE001 - reported by the tests that use the run
        error = repr(exc)
    finally:
        logger.handlers[:] = handlers
        logger.setLevel(level)
    return ShippedRun(path, out, rc, so.getvalue(), se.getvalue(),
                      time.perf_counter() - t0, error)


@pytest.fixture(scope="session")
def shipped_run(tmp_path_factory, request):
    """``shipped_run(path) -> ShippedRun``: the shipped case at ``path`` run once per test
    session, whichever test asks first. Under pytest-xdist the workers share one folder
    (the runs of tests/test_cases.py, test_tuff_micro.py and test_resume.py are the same
    runs): a lock file makes the second worker wait for the first worker's run and read
    it. The run's folder must not be changed by the tests that read it."""
    root = tmp_path_factory.getbasetemp()
    if hasattr(request.config, "workerinput") and fcntl is not None:  # an xdist worker
        root = root.parent
    root = root / "shipped"
    root.mkdir(exist_ok=True)
    cache: dict[Path, ShippedRun] = {}

    def get(path) -> ShippedRun:
        path = Path(path).resolve()
        if path in cache:
            return cache[path]
        key = path.relative_to(REPO).with_suffix("").as_posix().replace("/", "__")
        out, record = root / key / "out", root / f"{key}.json"
        with open(root / f"{key}.lock", "w") as lock:
            if fcntl is not None:
                fcntl.flock(lock, fcntl.LOCK_EX)
            if record.is_file():
                d = json.loads(record.read_text())
                run = ShippedRun(path, out, d["rc"], d["stdout"], d["stderr"], d["wall"],
                                 d["error"])
            else:
                run = _run_shipped(path, out)
                record.write_text(json.dumps({"rc": run.rc, "stdout": run.stdout,
                                              "stderr": run.stderr, "wall": run.wall,
                                              "error": run.error}))
        cache[path] = run
        return run

    return get
