"""Parameter studies (issue 7): sweeps over case values, and calibration of case values
against a target stress-strain curve, with the runs as independent tasks on Dask.

* :func:`sweep`: every variant of a grid (``--vary KEY=V1,V2,...``, the cartesian product)
  or of a seeded Latin hypercube (``--sample KEY=LO:HI``, ``n`` points) runs into
  ``OUT/runs/<id>/`` (an ordinary result folder, :func:`~.runner.run_case`); the table
  ``OUT/sweep.csv`` (one row per finished variant) is rewritten atomically as each run
  finishes, ``OUT/sweep.json`` holds the design (for ``resume``), ``OUT/sweep.png`` the
  family of curves.
* :func:`calibrate`: bounded least squares (:func:`scipy.optimize.least_squares`,
  ``method="trf"``) on the free values scaled to [0, 1] by their bounds, started from the
  case's values, on the misfit of the specimen curve against a target curve
  (:class:`CurveMisfit`); every function evaluation is a run, the finite-difference
  Jacobian's runs are submitted together (in parallel on a cluster). ``OUT/calibration.json``,
  ``OUT/calibration_runs.csv``, ``OUT/calibration.png``.
* Execution (:func:`open_executor`): in-process (:class:`SerialExecutor`), a local Dask
  cluster of single-threaded worker processes started and stopped here, or an existing
  cluster (``scheduler="tcp://host:8786"``). The task is :func:`execute`: it catches every
  failure of its run and returns a record, so one variant cannot stop the others.

Bad input (option syntax, unknown keys, a base case that cannot run, an output folder in
use) raises :class:`~fem_contact.errors.CaseError` before any run starts; a variant whose
value makes the case invalid, or whose run does not complete, is a failed variant with its
reason. Nothing here prints or exits: progress goes to the logger.
"""

from __future__ import annotations

import contextlib
import csv
import io
import itertools
import json
import logging
import math
import os
import re
import secrets
import time
import traceback
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fem_contact.errors import CaseError, FemContactError, caused_by_interrupt

log = logging.getLogger(__name__)

#: overrides every run of a study starts from (its --set and values come after): no per-run
#: plots (the study plots the family; `fem-contact plot OUT/runs/<id>` makes them later)
RUN_DEFAULTS = ("output.plots=false",)

__all__ = [
    "CalibrationResult",
    "CurveMisfit",
    "DaskExecutor",
    "RunTask",
    "SerialExecutor",
    "SweepResult",
    "Variant",
    "calibrate",
    "execute",
    "grid_design",
    "open_executor",
    "parse_range",
    "parse_vary",
    "parse_weights",
    "read_table",
    "read_target",
    "sample_design",
    "sweep",
    "sweep_row",
]

RUNS = "runs"
SWEEP_CSV, SWEEP_JSON, SWEEP_PNG = "sweep.csv", "sweep.json", "sweep.png"
CAL_JSON, CAL_CSV, CAL_PNG = "calibration.json", "calibration_runs.csv", "calibration.png"
SWEEP_FORMAT = "fem_contact sweep"
#: summary.json statuses of a run that has ended (``--resume`` skips it)
FINISHED = ("completed", "failed")
#: columns of sweep.csv after the id and the varied values
RUN_FIELDS = ("status", "message", "steps", "newton_iterations", "cutbacks", "wall_time")
SPECIMEN_FIELDS = ("peak_stress", "strain_at_peak", "final_strain", "final_stress",
                   "final_over_peak", "post_peak_strain", "min_stress")
#: the columns of sweep.csv that change from run to run (timings)
TIMING_COLUMNS = ("wall_time",)


# --------------------------------------------------------------------------- option syntax

def _split_top(text: str) -> list[str]:
    """Split at the commas that are not inside brackets, braces or quotes (so that TOML
    arrays and tables can be values: ``--vary 'k=[1, 2],[3, 4]'``)."""
    parts, depth, quote, cur = [], 0, None, []
    for ch in text:
        if quote:
            if ch == quote:
                quote = None
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            parts.append("".join(cur).strip())
            cur = []
            continue
        cur.append(ch)
    parts.append("".join(cur).strip())
    return parts


def _key_of(text: str, option: str, form: str) -> tuple[str, str]:
    if not isinstance(text, str) or "=" not in text:
        raise CaseError(f"{text!r} is not of the form {form}", key=option)
    key, _, rest = text.partition("=")
    key, rest = key.strip(), rest.strip()
    if not key or any(not p.strip() for p in key.split(".")) or any(c.isspace() for c in key):
        raise CaseError(f"{text!r}: bad key {key!r} (a dotted case key, e.g. laws.tuff.E_n)",
                        key=option)
    if not rest:
        raise CaseError(f"{text!r}: nothing after '='", key=option)
    return key, rest


def parse_vary(text: str) -> tuple[str, list[str]]:
    """``"KEY=V1,V2,..."`` -> ``(KEY, ["V1", "V2", ...])``; each value is TOML text, as in
    ``--set``. CaseError (``key="--vary"``) on bad syntax or a repeated value."""
    key, rest = _key_of(text, "--vary", "KEY=V1,V2,...")
    values = _split_top(rest)
    if any(not v for v in values):
        raise CaseError(f"{text!r}: an empty value", key="--vary")
    if len(set(values)) != len(values):
        raise CaseError(f"{text!r}: a value is given twice", key="--vary")
    return key, values


def _number(text: str, what: str, option: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise CaseError(f"{what}: not a number: {text!r}", key=option) from None
    if not math.isfinite(v):
        raise CaseError(f"{what}: must be finite, got {text!r}", key=option)
    return v


def parse_range(text: str, option: str = "--sample") -> tuple[str, float, float]:
    """``"KEY=LO:HI"`` -> ``(KEY, LO, HI)`` with finite ``LO < HI``; CaseError with
    ``key=option`` otherwise."""
    key, rest = _key_of(text, option, "KEY=LO:HI")
    lo_hi = rest.split(":")
    if len(lo_hi) != 2:
        raise CaseError(f"{text!r}: give the range as LO:HI", key=option)
    lo = _number(lo_hi[0].strip(), f"{text!r}: LO", option)
    hi = _number(lo_hi[1].strip(), f"{text!r}: HI", option)
    if not lo < hi:
        raise CaseError(f"{text!r}: LO must be less than HI", key=option)
    return key, lo, hi


def parse_weights(text: str | None) -> dict[str, float]:
    """``"peak=W,post=W"`` (either may be left out; default 1) -> ``{"peak": W, "post": W}``.
    CaseError (``key="--weights"``) on anything else or a negative weight."""
    w = {"peak": 1.0, "post": 1.0}
    if text is None or not text.strip():
        return w
    for item in text.split(","):
        name, eq, val = item.partition("=")
        name = name.strip()
        if not eq or name not in w:
            raise CaseError(f"{item.strip()!r}: give peak=W and/or post=W", key="--weights")
        v = _number(val.strip(), name, "--weights")
        if v < 0:
            raise CaseError(f"{name}: a weight must be >= 0, got {v:g}", key="--weights")
        w[name] = v
    return w


def _float_text(v: float) -> str:
    return repr(float(v))


# --------------------------------------------------------------------------- designs

@dataclass(frozen=True)
class Variant:
    """One point of a design: ``id`` (its folder name under ``runs/``), ``values`` (key ->
    the value, as the table shows it) and ``overrides`` (``key=TOML text``, applied after
    the sweep's fixed ``--set`` options)."""

    id: str
    values: dict[str, Any]
    overrides: tuple[str, ...]


def _ids(n: int) -> list[str]:
    width = max(4, len(str(max(n - 1, 0))))
    return [f"{i:0{width}d}" for i in range(n)]


def grid_design(vary: Sequence[tuple[str, Sequence[str]]]) -> list[Variant]:
    """The cartesian product of ``[(key, [value texts]), ...]``, the last key varying
    fastest."""
    from fem_contact.interfaces.config import parse_value

    keys = [k for k, _ in vary]
    combos = list(itertools.product(*[list(v) for _, v in vary]))
    return [Variant(i, {k: parse_value(t) for k, t in zip(keys, combo, strict=True)},
                    tuple(f"{k}={t}" for k, t in zip(keys, combo, strict=True)))
            for i, combo in zip(_ids(len(combos)), combos, strict=True)]


def _lhs(d: int, seed: int):
    from scipy.stats import qmc

    try:  # scipy >= 1.15
        return qmc.LatinHypercube(d=d, rng=seed)
    except TypeError:  # pragma: no cover (older scipy)
        return qmc.LatinHypercube(d=d, seed=seed)


def sample_design(ranges: Sequence[tuple[str, float, float]], n: int, seed: int = 0,
                  integer_keys: Iterable[str] = ()) -> list[Variant]:
    """``n`` points of a Latin hypercube (:class:`scipy.stats.qmc.LatinHypercube`, seeded)
    over the ranges ``[(key, lo, hi), ...]``; keys in ``integer_keys`` are rounded."""
    if not isinstance(n, int) or isinstance(n, bool) or n < 1:
        raise CaseError(f"the number of samples must be an integer >= 1, got {n!r}", key="--n")
    ints = set(integer_keys)
    u = _lhs(len(ranges), int(seed)).random(n)
    out = []
    for i, row in zip(_ids(n), u, strict=True):
        values, overrides = {}, []
        for (key, lo, hi), ui in zip(ranges, row, strict=True):
            v = lo + float(ui) * (hi - lo)
            if key in ints:
                v = int(round(v))
                overrides.append(f"{key}={v}")
            else:
                overrides.append(f"{key}={_float_text(v)}")
            values[key] = v
        out.append(Variant(i, values, tuple(overrides)))
    return out


_MISSING = object()


def _lookup(d: Any, key: str) -> Any:
    """The value at a dotted key of the resolved case (integer segments index arrays), or
    ``_MISSING``."""
    node = d
    for part in key.split("."):
        if isinstance(node, dict) and part in node:
            node = node[part]
        elif isinstance(node, list) and re.fullmatch(r"\d+", part) and int(part) < len(node):
            node = node[int(part)]
        else:
            return _MISSING
    return node


def _load_base(case_path, sets):
    from fem_contact.interfaces.config import case_to_dict, check_runnable, load_case

    case = load_case(case_path, list(sets))
    check_runnable(case)
    return case, case_to_dict(case)


def _check_keys(case_path, sets, resolved: dict, candidates: dict[str, list[str]],
                option: str) -> None:
    """Every key must name a value of the case: one that the resolved case has, or one
    that at least one of its candidate values makes a valid case with (loaded once with
    that override). CaseError(``key=option``) naming the key otherwise."""
    from fem_contact.interfaces.config import load_case

    for key, texts in candidates.items():
        if _lookup(resolved, key) is not _MISSING:
            continue
        first = None
        for text in texts:
            try:
                load_case(case_path, [*sets, f"{key}={text}"])
                break
            except CaseError as exc:
                first = first or exc
        else:
            raise CaseError(f"{key}: not a value of the case: {first}", key=option)


# --------------------------------------------------------------------------- the task

@dataclass(frozen=True)
class RunTask:
    """One run: the case file, every override (``--set`` then the variant's), the output
    folder. ``resume``: continue from the folder's checkpoint if it has one (a sweep's
    ``--resume``), else start again. ``values``: the varied values (for the records).
    ``checkpoint``: keep ``checkpoint.npz`` (off for calibration runs, never resumed)."""

    id: str
    case_path: str
    overrides: tuple[str, ...]
    out_dir: str
    resume: bool = False
    log_file: bool = True
    values: dict[str, Any] = field(default_factory=dict)
    checkpoint: bool = True


def _read_json(path: Path) -> dict | None:
    try:
        d = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return d if isinstance(d, dict) else None


def _curves(case, out: Path) -> tuple[dict | None, dict | None]:
    """(specimen curve ``{"strain", "stress"}``, plot curve ``{"x", "y", "xlabel",
    "ylabel"}``) from the folder's history.csv: the plot curve is the case's
    ``output.curve``, else the specimen curve; None where there is none."""
    from fem_contact.interfaces.output import read_history

    try:
        h = read_history(out / "history.csv")
    except (OSError, ValueError):
        return None, None
    spec = None
    if "specimen.strain" in h and "specimen.stress" in h:
        spec = {"strain": [float(v) for v in h["specimen.strain"]],
                "stress": [float(v) for v in h["specimen.stress"]]}
    cv = case.output.curve if case is not None else None
    if cv is not None and cv.x in h and cv.y in h:
        plot = {"x": [float(v) * cv.x_scale for v in h[cv.x]],
                "y": [float(v) * cv.y_scale for v in h[cv.y]],
                "xlabel": cv.xlabel or cv.x, "ylabel": cv.ylabel or cv.y}
    elif spec is not None:
        plot = {"x": spec["strain"], "y": spec["stress"], "xlabel": "specimen.strain",
                "ylabel": "specimen.stress [Pa]"}
    else:
        plot = None
    return spec, plot


def _record(task: RunTask, summary: dict | None, case=None, error: str | None = None) -> dict:
    summary = summary or {}
    spec, plot = _curves(case, Path(task.out_dir))
    return {"id": task.id, "values": dict(task.values), "out_dir": task.out_dir,
            "status": str(summary.get("status", "failed")),
            "message": str(summary.get("message", "")), "summary": summary,
            "specimen": spec, "curve": plot, "error": error}


def _failed_summary(out: Path, message: str, exc: BaseException, case_name: str | None):
    """The folder's summary.json says the run failed with ``message`` (a variant that did
    not get to run, or an error that escaped the run): written so that ``--resume`` knows
    it has ended."""
    from fem_contact.interfaces.output import _atomic_write_bytes, _jsonable

    summary = _read_json(out / "summary.json") or {}
    summary.update(status="failed", message=message, error=type(exc).__name__)
    summary.setdefault("case", case_name)
    summary.setdefault("steps", 0)
    if isinstance(exc, CaseError):
        summary["key"] = exc.key
    try:
        out.mkdir(parents=True, exist_ok=True)
        text = json.dumps(_jsonable(summary), indent=2, sort_keys=True) + "\n"
        _atomic_write_bytes(out / "summary.json", lambda fh: fh.write(text.encode("utf-8")))
    except (OSError, FemContactError) as err:
        log.warning("%s: cannot write summary.json: %s", out, err)
    return summary


def _resumable(case, out: Path) -> bool:
    from fem_contact.interfaces.runner import resume_point

    if not (out / "checkpoint.npz").is_file():
        return False
    try:
        resume_point(case, out)
    except CaseError:
        return False
    return True


def execute(task: RunTask) -> dict:
    """Run one task and return its record (never raises, but for KeyboardInterrupt): the
    Dask task of every run. A value that makes the case invalid, a run that does not
    complete, or any other error gives ``status = "failed"`` with the reason in
    ``message`` (and in the folder's summary.json). The record: ``id``, ``values``,
    ``out_dir``, ``status``, ``message``, ``summary`` (the run's summary.json),
    ``specimen`` (``{"strain", "stress"}`` lists or None), ``curve`` (the plot curve or
    None), ``error`` (None, or the error's type name)."""
    logger = logging.getLogger("fem_contact")
    level = logger.level
    # run.log gets the INFO records, as with `fem-contact run` (e.g. in a Dask worker,
    # where nothing has set the logger's level)
    raise_level = task.log_file and logger.getEffectiveLevel() > logging.INFO
    if raise_level:
        logger.setLevel(logging.INFO)
    try:
        return _execute(task)
    finally:
        if raise_level:
            logger.setLevel(level)


def _execute(task: RunTask) -> dict:
    from fem_contact.interfaces.config import load_case
    from fem_contact.interfaces.runner import run_case

    out = Path(task.out_dir)
    case = None
    try:
        case = load_case(task.case_path, [*RUN_DEFAULTS, *task.overrides])
        resume = task.resume and _resumable(case, out)
        summary, _code = run_case(case, out, overwrite=not resume, resume=resume,
                                  log_file=task.log_file, checkpoint=task.checkpoint)
        return _record(task, summary, case)
    except KeyboardInterrupt:
        raise
    except Exception as exc:  # the run's failure is the variant's, not the study's
        if caused_by_interrupt(exc):  # Ctrl-C inside compiled code's call-back
            raise KeyboardInterrupt from exc
        if isinstance(exc, CaseError):
            msg = f"bad input: {exc}"
        elif isinstance(exc, FemContactError):
            msg = str(exc)
        else:
            msg = f"internal error: {type(exc).__name__}: {exc}"
            logging.getLogger(__name__).debug("%s: %s", task.id, traceback.format_exc())
        name = case.case.name if case is not None else None
        return _record(task, _failed_summary(out, msg, exc, name), case,
                       error=type(exc).__name__)


def _record_from_folder(task: RunTask) -> dict:
    """The record of a variant that had finished (``--resume``), from its folder."""
    from fem_contact.interfaces.config import load_case

    try:
        case = load_case(task.case_path, [*RUN_DEFAULTS, *task.overrides])
    except CaseError:
        case = None
    summary = _read_json(Path(task.out_dir) / "summary.json")
    return _record(task, summary, case, error=(summary or {}).get("error"))


def _finished(out: Path) -> bool:
    s = _read_json(out / "summary.json")
    return s is not None and s.get("status") in FINISHED


# --------------------------------------------------------------------------- executors

class SerialExecutor:
    """Runs the tasks one after the other in this process (``--workers 0``)."""

    workers = 1
    description = "in-process (serial)"

    def run(self, tasks: Sequence[RunTask]) -> Iterator[tuple[RunTask, dict]]:
        for t in tasks:
            yield t, execute(t)

    def close(self) -> None:
        pass


class DaskExecutor:
    """Runs the tasks on a Dask cluster through ``client``: all submitted at once, yielded
    as they finish. A task whose worker died (or any error the cluster reports) is a failed
    record. ``cluster``: a cluster started for this executor, closed with it."""

    def __init__(self, client, cluster=None):
        self.client = client
        self.cluster = cluster
        try:
            n = len(client.scheduler_info().get("workers", {}))
        except Exception:  # pragma: no cover (a scheduler that does not answer)
            n = 1
        if n == 0:
            log.warning("the Dask cluster has no workers (yet): the runs wait for some")
        self.workers = max(1, n)
        where = "local cluster" if cluster is not None else f"cluster at {client.scheduler.address}"
        self.description = f"Dask {where}, {self.workers} worker(s)"

    def run(self, tasks: Sequence[RunTask]) -> Iterator[tuple[RunTask, dict]]:
        from distributed import as_completed

        futures = {}
        for t in tasks:
            fut = self.client.submit(execute, t, key=f"fem-contact-run-{t.id}-"
                                     f"{secrets.token_hex(4)}", pure=False)
            futures[fut] = t
        try:
            for fut in as_completed(list(futures)):
                t = futures.pop(fut)
                try:
                    rec = fut.result()
                except Exception as exc:  # e.g. KilledWorker: the process running it died
                    msg = f"the task failed on the cluster: {type(exc).__name__}: {exc}"
                    rec = _record(t, _failed_summary(Path(t.out_dir), msg, exc, None),
                                  error=type(exc).__name__)
                yield t, rec
        finally:
            if futures:  # interrupted: do not leave runs behind on the cluster
                self.client.cancel(list(futures))

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.client.close()
        if self.cluster is not None:
            with contextlib.suppress(Exception):
                self.cluster.close()


def default_workers() -> int:
    """As many workers as this process may use cores."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # pragma: no cover (not Linux)
        return max(1, os.cpu_count() or 1)


@contextlib.contextmanager
def open_executor(workers: int | None = None, scheduler: str | None = None):
    """The executor of a study, closed on exit: ``scheduler`` (an address): that Dask
    cluster (it is left running); else ``workers == 0``: :class:`SerialExecutor`; else a
    local Dask cluster of ``workers`` (default: as many as cores) single-threaded worker
    processes, started here and stopped on exit. CaseError (``--scheduler`` /
    ``--workers``) when the cluster cannot be reached or ``workers`` is negative."""
    if scheduler is not None:
        from distributed import Client

        try:
            client = Client(scheduler)  # timeout: distributed.comm.timeouts.connect
        except (OSError, TimeoutError, ValueError) as exc:
            raise CaseError(f"cannot connect to the Dask scheduler at {scheduler!r}: {exc}",
                            key="--scheduler") from exc
        ex = DaskExecutor(client)
    elif workers is not None and workers < 0:
        raise CaseError(f"must be >= 0, got {workers}", key="--workers")
    elif workers == 0:
        ex = SerialExecutor()
    else:
        from distributed import Client, LocalCluster

        n = workers or default_workers()
        # no dashboard, and the scheduler's HTTP routes on a free local port (not 8787)
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                               host="127.0.0.1", dashboard_address=None,
                               scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
                               silence_logs=logging.WARNING)
        try:
            client = Client(cluster)
        except BaseException:
            cluster.close()
            raise
        ex = DaskExecutor(client, cluster)
    log.info("runs: %s", ex.description)
    try:
        yield ex
    finally:
        ex.close()


@contextlib.contextmanager
def _executor(executor, workers, scheduler):
    if executor is not None:
        yield executor
    else:
        with open_executor(workers, scheduler) as ex:
            yield ex


# --------------------------------------------------------------------------- files

def _write_text(path: Path, text: str) -> None:
    from fem_contact.interfaces.output import _atomic_write_bytes

    _atomic_write_bytes(path, lambda fh: fh.write(text.encode("utf-8")))


def _write_json(path: Path, obj: Any) -> None:
    from fem_contact.interfaces.output import _jsonable

    _write_text(path, json.dumps(_jsonable(obj, path.name), indent=2) + "\n")


def _cell(v: Any) -> str:
    from fem_contact.interfaces.output import _csv_cell

    if isinstance(v, (list, tuple, dict)):
        return json.dumps(v)
    return _csv_cell(v, "")


def _csv_text(columns: Sequence[str], rows: Iterable[dict]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    for r in rows:
        w.writerow([_cell(r.get(c)) for c in columns])
    return buf.getvalue()


def _parse_cell(text: str) -> Any:
    if text == "":
        return None
    if re.fullmatch(r"[+-]?\d+", text):
        return int(text)
    try:
        return float(text)
    except ValueError:
        return text


#: columns that are text whatever they hold (a variant's id "0001" is not a number)
TEXT_COLUMNS = ("id", "status", "message", "phase")


def read_table(path) -> list[dict]:
    """The rows of a table this module writes (``sweep.csv``, ``calibration_runs.csv``):
    integers and floats read back exactly (they are written with ``repr``), empty cells as
    None, other cells (and :data:`TEXT_COLUMNS`) as text."""
    with open(path, newline="", encoding="utf-8") as fh:
        return [{k: v if k in TEXT_COLUMNS else _parse_cell(v) for k, v in row.items()}
                for row in csv.DictReader(fh)]


def sweep_columns(keys: Sequence[str]) -> list[str]:
    """The columns of sweep.csv: ``id``, the varied keys, then :data:`RUN_FIELDS` and the
    specimen block's :data:`SPECIMEN_FIELDS` (empty without ``[specimen]``)."""
    return ["id", *keys, *RUN_FIELDS, *SPECIMEN_FIELDS]


def sweep_row(variant_id: str, values: dict, summary: dict | None) -> dict:
    """One row of sweep.csv from a variant and its run's summary.json."""
    s = summary or {}
    row = {"id": variant_id, **values}
    for k in RUN_FIELDS:
        row[k] = s.get(k)
    row["status"] = s.get("status", "failed")
    row["message"] = s.get("message", "")
    spec = s.get("specimen") or {}
    for k in SPECIMEN_FIELDS:
        row[k] = spec.get(k)
    return row


def _check_study_dir(out: Path, resume: bool, overwrite: bool, marker: str) -> Path:
    from fem_contact.interfaces.output import check_out_dir

    if resume and overwrite:
        raise CaseError("--resume continues the study in the output folder; it cannot be "
                        "combined with --overwrite", key="--resume")
    if resume:
        if not (out / marker).is_file():
            raise CaseError(f"{out} holds no {marker}: nothing to resume", key="--resume")
        return out.absolute()
    return check_out_dir(out, overwrite=overwrite)


# --------------------------------------------------------------------------- sweep

@dataclass
class SweepResult:
    """What :func:`sweep` did: ``rows`` of sweep.csv (every variant that has finished, in
    design order), the ``ran`` and ``skipped`` variant ids (skipped: already finished,
    ``resume``), and the files written."""

    out_dir: Path
    keys: list[str]
    variants: list[Variant]
    rows: list[dict]
    records: dict[str, dict]
    ran: list[str]
    skipped: list[str]
    table: Path
    plot: Path | None
    wall_time: float
    executor: str

    @property
    def completed(self) -> int:
        return sum(r["status"] == "completed" for r in self.rows)

    @property
    def failed(self) -> list[dict]:
        return [r for r in self.rows if r["status"] != "completed"]


def _design(case_path, sets, vary, sample, n, seed) -> tuple[list[str], list[Variant], dict]:
    vary, sample = list(vary or ()), list(sample or ())
    if bool(vary) == bool(sample):
        raise CaseError("give --vary KEY=V1,V2,... (a grid) or --sample KEY=LO:HI with --n "
                        "(a Latin hypercube), not both" if vary else
                        "give --vary KEY=V1,V2,... or --sample KEY=LO:HI --n N", key="--vary")
    base, resolved = _load_base(case_path, sets)
    if vary:
        specs = [parse_vary(t) for t in vary]
        keys = [k for k, _ in specs]
        option = "--vary"
        candidates = {k: v for k, v in specs}
    else:
        if n is None:
            raise CaseError("--sample needs --n N (the number of samples)", key="--n")
        ranges = [parse_range(t, "--sample") for t in sample]
        keys = [k for k, _, _ in ranges]
        option = "--sample"
        candidates = {k: [_float_text(0.5 * (lo + hi)), _float_text(lo), _float_text(hi)]
                      for k, lo, hi in ranges}
    dup = sorted({k for k in keys if keys.count(k) > 1})
    if dup:
        raise CaseError(f"{dup[0]} is varied twice", key=option)
    _check_keys(case_path, sets, resolved, candidates, option)
    if vary:
        variants = grid_design(specs)
        spec = {"design": "grid", "vary": {k: v for k, v in specs}}
    else:
        ints = [k for k in keys
                if isinstance(_lookup(resolved, k), int)
                and not isinstance(_lookup(resolved, k), bool)]
        variants = sample_design(ranges, n, seed, ints)
        spec = {"design": "latin_hypercube", "sample": {k: [lo, hi] for k, lo, hi in ranges},
                "n": n, "seed": seed, "integer_keys": ints}
    spec["case_name"] = base.case.name
    spec["output_curve"] = base.output.curve is not None
    return keys, variants, spec


def sweep(case_path, out_dir, *, vary: Sequence[str] = (), sample: Sequence[str] = (),
          n: int | None = None, seed: int = 0, sets: Sequence[str] = (),
          workers: int | None = None, scheduler: str | None = None, executor=None,
          resume: bool = False, overwrite: bool = False,
          on_result: Callable[[dict, int, int], None] | None = None) -> SweepResult:
    """Run every variant of a grid (``vary``: ``["KEY=V1,V2", ...]``) or of a Latin
    hypercube (``sample``: ``["KEY=LO:HI", ...]`` with ``n`` points and ``seed``) of the
    case ``case_path`` (with the fixed overrides ``sets`` first) into ``out_dir/runs/<id>``.

    ``out_dir/sweep.csv`` (:func:`sweep_columns`, one row per finished variant, design
    order) is rewritten atomically after every run; ``sweep.json`` holds the design;
    ``sweep.png`` the family of curves (the case's ``output.curve``, else the specimen
    curve). ``resume``: the folder's design must be the same; variants whose folder has a
    finished summary.json (completed or failed) are skipped, the others run again
    (continuing from their checkpoint where they have one). ``executor`` (else
    :func:`open_executor` with ``workers``/``scheduler``): where the runs go.
    ``on_result(record, done, total)`` is called as each variant finishes.

    Raises CaseError before any run for bad options, unknown keys, a base case that
    cannot run or an output folder in use (``key="--out"``, or ``"--resume"``)."""
    t0 = time.perf_counter()
    case_path = Path(case_path).absolute()
    sets = tuple(sets)
    out = Path(out_dir)
    keys, variants, spec = _design(case_path, sets, vary, sample, n, seed)
    out = _check_study_dir(out, resume, overwrite, SWEEP_JSON)
    design = {"format": SWEEP_FORMAT, "version": 1, "case": str(case_path), "sets": list(sets),
              **spec, "keys": keys,
              "variants": [{"id": v.id, "values": v.values, "overrides": list(v.overrides)}
                           for v in variants]}
    if resume:
        old = _read_json(out / SWEEP_JSON) or {}
        same = ("case", "sets", "keys", "variants")
        old_design = {k: old.get(k) for k in same}
        new_design = json.loads(json.dumps({k: design[k] for k in same}, default=str))
        if old_design != new_design:
            what = next(k for k in same if old_design[k] != new_design[k])
            raise CaseError(f"the sweep in {out} was started with another design (its "
                            f"{what} differ{'s' if what in ('case',) else ''}); give the same "
                            "case, --set, --vary/--sample, --n and --seed, or start again "
                            "with --overwrite", key="--resume")
    tasks = [RunTask(v.id, str(case_path), (*sets, *v.overrides), str(out / RUNS / v.id),
                     resume=resume, values=dict(v.values)) for v in variants]
    records: dict[str, dict] = {}
    skipped: list[str] = []
    if resume:
        for t in tasks:
            if _finished(Path(t.out_dir)):
                records[t.id] = _record_from_folder(t)
                skipped.append(t.id)
        if skipped:
            log.info("resume: %d of %d variants have finished, %d to run", len(skipped),
                     len(tasks), len(tasks) - len(skipped))
    todo = [t for t in tasks if t.id not in records]
    order = {v.id: i for i, v in enumerate(variants)}
    table = out / SWEEP_CSV
    columns = sweep_columns(keys)

    def write_table():
        rows = [sweep_row(i, records[i]["values"], records[i]["summary"])
                for i in sorted(records, key=order.__getitem__)]
        _write_text(table, _csv_text(columns, rows))
        return rows

    ran: list[str] = []
    desc = "none"
    plot = None
    with contextlib.ExitStack() as stack:
        # the cluster first: one that cannot be reached is bad input, nothing written yet
        ex = stack.enter_context(_executor(executor, workers, scheduler)) if todo else None
        out.mkdir(parents=True, exist_ok=True)
        (out / RUNS).mkdir(exist_ok=True)
        if not resume:
            for name in (SWEEP_CSV, SWEEP_PNG):
                (out / name).unlink(missing_ok=True)
        _write_json(out / SWEEP_JSON, design)
        rows = write_table()
        try:
            if ex is not None:
                desc = ex.description
                log.info("sweep of %s: %d variants (%d to run) -> %s", case_path.name,
                         len(tasks), len(todo), out)
                for t, rec in ex.run(todo):
                    records[t.id] = rec
                    ran.append(t.id)
                    rows = write_table()
                    s = rec["summary"] or {}
                    vals = ", ".join(f"{k}={_short(v)}" for k, v in t.values.items())
                    level = logging.INFO if rec["status"] == "completed" else logging.WARNING
                    log.log(level, "[%d/%d] variant %s (%s): %s%s", len(records), len(tasks),
                            t.id, vals, rec["status"],
                            f", {s.get('steps', 0)} steps, {s.get('wall_time', 0.0):.2f} s"
                            if rec["status"] == "completed" else f": {rec['message']}")
                    if on_result is not None:
                        on_result(rec, len(records), len(tasks))
        finally:
            try:
                plot = _plot_family(out / SWEEP_PNG, variants, records, spec["case_name"])
            except Exception as exc:  # a plot must never lose results
                log.warning("sweep.png not written: %s", exc)
    return SweepResult(out.absolute(), keys, variants, rows, records, ran, skipped, table,
                       plot, time.perf_counter() - t0, desc)


def _short(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _labels(keys: Sequence[str]) -> dict[str, str]:
    """Short names for the legend: the last segment of each key, more where two clash."""
    out = {}
    for k in keys:
        parts = k.split(".")
        for m in range(1, len(parts) + 1):
            name = ".".join(parts[-m:])
            if sum(1 for j in keys if j.split(".")[-m:] == parts[-m:]) == 1:
                break
        out[k] = name
    return out


def _plot_family(path: Path, variants: Sequence[Variant], records: dict, title: str):
    from fem_contact.interfaces.output import _new_figure, _save_png

    done = [(v, records[v.id]) for v in variants if v.id in records]
    curves = [(v, r) for v, r in done if r.get("curve")]
    if not curves:
        log.info("sweep.png: no curve to plot (no history.csv with the curve's columns)")
        return None
    keys = list(variants[0].values) if variants else []
    short = _labels(keys)
    fig = _new_figure()
    fig.set_size_inches(7.5, 5.2)
    ax = fig.add_subplot(1, 1, 1)
    for i, (v, r) in enumerate(curves):
        c = r["curve"]
        label = ", ".join(f"{short[k]}={_short(x)}" for k, x in v.values.items())
        if r["status"] != "completed":
            label += " (failed)"
        ax.plot(c["x"], c["y"], "--" if r["status"] != "completed" else "-", lw=1.2,
                color=f"C{i % 10}", label=f"{v.id}: {label}")
    xlabel, ylabel = curves[0][1]["curve"]["xlabel"], curves[0][1]["curve"]["ylabel"]
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    failed = sum(r["status"] != "completed" for _, r in done)
    ax.set_title(f"{title}: {len(done)} of {len(variants)} variants"
                 + (f" ({failed} failed)" if failed else ""))
    ax.grid(True, alpha=0.3)
    if len(curves) <= 20:
        ax.legend(loc="best", fontsize="x-small")
    return _save_png(fig, path)


# --------------------------------------------------------------------------- calibration

def _loading_branch(strain, stress) -> tuple[np.ndarray, np.ndarray]:
    """The curve up to its largest strain, keeping only the points where the strain grows
    (a stress-strain curve as a function of strain)."""
    e = np.asarray(strain, dtype=float).ravel()
    s = np.asarray(stress, dtype=float).ravel()
    ok = np.isfinite(e) & np.isfinite(s)
    e, s = e[ok], s[ok]
    if e.size == 0:
        return e, s
    i = int(np.argmax(e))
    e, s = e[: i + 1], s[: i + 1]
    keep = np.ones(e.size, dtype=bool)
    top = -np.inf
    for j, x in enumerate(e):
        keep[j] = x > top
        top = max(top, x)
    return e[keep], s[keep]


def read_target(path, stress_scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """A target curve: a text file of two columns, strain and stress (the first two of
    each line; separated by commas, semicolons or white space; a first line that is not
    numbers is a header; ``#`` starts a comment). Stress in Pa, as ``specimen.stress``
    (else scaled by ``stress_scale``). Its loading branch (up to its largest strain, the
    strain growing) is returned. CaseError (``key="--target"``) when the file cannot be
    read or has fewer than 3 points."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise CaseError(f"cannot read the target curve {path}: {exc}", key="--target") from exc
    rows, first = [], True
    for lineno, line in enumerate(text.splitlines(), start=1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        cells = [c for c in re.split(r"[,;\s]+", line) if c]
        try:
            e, s = float(cells[0]), float(cells[1])
        except (ValueError, IndexError):
            if first:  # the header
                first = False
                continue
            raise CaseError(f"{path}, line {lineno}: expected two numbers (strain, stress), "
                            f"got {line!r}", key="--target") from None
        first = False
        if not (math.isfinite(e) and math.isfinite(s)):
            raise CaseError(f"{path}, line {lineno}: not finite", key="--target")
        rows.append((e, s * stress_scale))
    if len(rows) < 3:
        raise CaseError(f"{path}: a target curve needs at least 3 points, got {len(rows)}",
                        key="--target")
    e, s = _loading_branch(*np.array(rows).T)
    if e.size < 3:
        raise CaseError(f"{path}: fewer than 3 points of growing strain", key="--target")
    if e.size < len(rows):
        log.warning("target %s: %d of %d points used (the loading branch: the strain must "
                    "grow)", path, e.size, len(rows))
    return e, s


class CurveMisfit:
    """The residual of a simulated specimen curve against the target.

    The grid: ``points`` strains evenly over the target's range, plus the target's peak
    strain. Residual: ``w * (sim - target) / max|target|`` on the grid; ``w`` is the
    ``peak`` weight at the peak point, the ``post`` weight after it, 1 before it.

    The simulated curve is taken on its loading branch (:func:`_loading_branch`), starts
    at the origin (the unloaded state before step 1) when its first strain is positive,
    and is interpolated linearly. **Where it does not cover the grid** (a run that stopped
    early: no convergence, ``specimen.stop_fraction``) **it is extended by its last value**
    (its last stress held): the misfit then stays a continuous function of the parameters
    as the covered range changes, which the least-squares steps need, and a run that stops
    at its peak is still penalised for the missing softening. A run with no converged step
    counts as the zero curve."""

    def __init__(self, strain, stress, weights: dict[str, float] | None = None,
                 points: int = 100):
        e, s = _loading_branch(strain, stress)
        if e.size < 2:
            raise CaseError("the target curve needs at least two points of growing strain",
                            key="--target")
        if not isinstance(points, int) or points < 3:
            raise CaseError(f"must be an integer >= 3, got {points!r}", key="--points")
        self.weights = {"peak": 1.0, "post": 1.0, **(weights or {})}
        self.target_strain, self.target_stress = e, s
        ip = int(np.argmax(s))
        self.peak_strain = float(e[ip])
        grid = np.union1d(np.linspace(e[0], e[-1], points), [self.peak_strain])
        self.grid = grid
        self.target = np.interp(grid, e, s)
        self.scale = float(np.max(np.abs(self.target)))
        if not self.scale > 0:
            raise CaseError("the target curve is zero everywhere", key="--target")
        self.peak_index = int(np.flatnonzero(grid == self.peak_strain)[0])
        w = np.ones(grid.size)
        w[grid > self.peak_strain] = self.weights["post"]
        w[self.peak_index] = self.weights["peak"]
        self.w = w

    def simulated(self, strain, stress) -> np.ndarray:
        """The simulated stress on the grid (see the class)."""
        if strain is None or stress is None:
            return np.zeros_like(self.grid)
        e, s = _loading_branch(strain, stress)
        if e.size == 0:
            return np.zeros_like(self.grid)
        if e[0] > 0:
            e, s = np.concatenate([[0.0], e]), np.concatenate([[0.0], s])
        return np.interp(self.grid, e, s)  # holds the end values beyond the curve

    def residual(self, strain, stress) -> np.ndarray:
        r = self.w * (self.simulated(strain, stress) - self.target) / self.scale
        return np.nan_to_num(r, nan=1e3, posinf=1e3, neginf=-1e3)


@dataclass
class CalibrationResult:
    """What :func:`calibrate` found (also in ``calibration.json``)."""

    out_dir: Path
    keys: list[str]
    bounds: dict[str, tuple[float, float]]
    start: dict[str, float]
    values: dict[str, float]
    cost: float
    rms: float
    start_cost: float
    runs: int
    failed_runs: int
    nfev: int
    njev: int
    status: int
    message: str
    success: bool
    fitted_run: str
    start_run: str
    wall_time: float
    executor: str
    json_path: Path
    plot: Path | None

    def as_dict(self) -> dict:
        return {"keys": self.keys,
                "parameters": {k: {"start": self.start[k], "fitted": self.values[k],
                                   "lower": self.bounds[k][0], "upper": self.bounds[k][1]}
                               for k in self.keys},
                "cost": self.cost, "rms": self.rms, "start_cost": self.start_cost,
                "runs": self.runs, "failed_runs": self.failed_runs, "nfev": self.nfev,
                "njev": self.njev, "status": self.status, "message": self.message,
                "success": self.success, "fitted_run": self.fitted_run,
                "start_run": self.start_run, "wall_time": self.wall_time,
                "executor": self.executor}


class _Objective:
    """The runs of a calibration: residual per scaled point, cached; one run per new point,
    the points of a batch (the Jacobian's) submitted together."""

    def __init__(self, ex, case_path, sets, keys, lo, hi, misfit, out: Path, diff_step):
        self.ex, self.case_path, self.sets = ex, str(case_path), tuple(sets)
        self.keys, self.lo, self.hi = keys, lo, hi
        self.misfit, self.out, self.h = misfit, out, diff_step
        self.cache: dict[tuple, tuple[np.ndarray, dict]] = {}
        self.rows: list[dict] = []
        self.count = 0

    def values(self, x) -> dict[str, float]:
        p = self.lo + np.clip(np.asarray(x, dtype=float), 0.0, 1.0) * (self.hi - self.lo)
        return {k: float(v) for k, v in zip(self.keys, p, strict=True)}

    def evaluate(self, xs: Sequence[np.ndarray], phase: str) -> list[np.ndarray]:
        new, tasks = [], []
        for x in xs:
            kx = tuple(float(v) for v in x)
            if kx in self.cache or kx in new:
                continue
            new.append(kx)
            vals = self.values(kx)
            rid = f"{self.count:04d}"
            self.count += 1
            tasks.append(RunTask(rid, self.case_path,
                                 (*self.sets, "output.vtk=false",
                                  *(f"{k}={_float_text(v)}" for k, v in vals.items())),
                                 str(self.out / RUNS / rid), values=vals,
                                 checkpoint=False))
        by_id = {t.id: kx for t, kx in zip(tasks, new, strict=True)}
        for t, rec in self.ex.run(tasks):
            spec = rec.get("specimen") or {}
            r = self.misfit.residual(spec.get("strain"), spec.get("stress"))
            self.cache[by_id[t.id]] = (r, rec)
            cost = 0.5 * float(r @ r)
            s = rec.get("summary") or {}
            self.rows.append({"id": t.id, "phase": phase, **t.values, "cost": cost,
                              "status": rec["status"], "message": rec["message"],
                              "steps": s.get("steps"), "wall_time": s.get("wall_time")})
            log.info("run %s (%s): %s -> %s, cost %.6g", t.id, phase,
                     ", ".join(f"{k}={v:.6g}" for k, v in t.values.items()), rec["status"],
                     cost)
        if tasks:
            self.rows.sort(key=lambda r: r["id"])
            _write_text(self.out / CAL_CSV,
                        _csv_text(["id", "phase", *self.keys, "cost", "status", "message",
                                   "steps", "wall_time"], self.rows))
        return [self.cache[tuple(float(v) for v in x)][0] for x in xs]

    def fun(self, x):
        return self.evaluate([x], "fun")[0]

    def jac(self, x, *args, **kwargs):
        """Forward differences in the scaled parameters (backward at the upper bound), the
        ``n`` perturbed runs submitted at once (with ``f(x)`` if it is not cached)."""
        x = np.asarray(x, dtype=float)
        steps, xs = [], []
        for i in range(x.size):
            h = self.h if x[i] + self.h <= 1.0 else -self.h
            xi = x.copy()
            xi[i] += h
            steps.append(h)
            xs.append(xi)
        f = self.evaluate([x, *xs], "jac")
        f0 = f[0]
        return np.stack([(fi - f0) / h for fi, h in zip(f[1:], steps, strict=True)], axis=1)


def calibrate(case_path, out_dir, *, target, free: Sequence[str],
              weights: dict[str, float] | str | None = None, sets: Sequence[str] = (),
              points: int = 100, diff_step: float = 1e-3, max_nfev: int | None = 50,
              xtol: float = 1e-8, ftol: float = 1e-8, gtol: float = 1e-8,
              stress_scale: float = 1.0, workers: int | None = None,
              scheduler: str | None = None, executor=None,
              overwrite: bool = False) -> CalibrationResult:
    """Fit the case values ``free`` (``["KEY=LO:HI", ...]``) so that the case's specimen
    stress-strain curve matches ``target`` (a file, :func:`read_target`, or a pair of
    arrays strain, stress in Pa).

    :func:`scipy.optimize.least_squares` (``method="trf"``, bounds) on the values scaled to
    [0, 1] by their bounds, started from the case's values (after ``sets``), of the
    residual of :class:`CurveMisfit` (``weights``: ``{"peak": W, "post": W}`` or the text
    ``"peak=W,post=W"``; ``points`` grid points). Each evaluation is a run into
    ``out_dir/runs/<nnnn>`` (VTK off); the finite-difference Jacobian (step ``diff_step``
    in the scaled values) submits its runs together to the executor (in parallel on a Dask
    cluster). ``max_nfev``: function evaluations allowed (the Jacobian's runs are not
    counted). Writes ``calibration.json``, ``calibration_runs.csv`` (one row per run) and
    ``calibration.png`` (target, start and fitted curves).

    CaseError before any run for bad options, unknown keys or keys without a numeric
    value, a start outside the bounds, a bound the case rejects, a case without
    ``[specimen]``, a bad target file, or an output folder in use."""
    from scipy.optimize import least_squares

    t0 = time.perf_counter()
    case_path = Path(case_path).absolute()
    sets = tuple(sets)
    if not free:
        raise CaseError("give at least one --free KEY=LO:HI", key="--free")
    if not (isinstance(diff_step, (int, float)) and 0 < diff_step < 0.5):
        raise CaseError(f"must be in (0, 0.5), got {diff_step!r}", key="--diff-step")
    if max_nfev is not None and max_nfev < 1:
        raise CaseError(f"must be >= 1, got {max_nfev!r}", key="--max-nfev")
    ranges = [parse_range(t, "--free") for t in free]
    keys = [k for k, _, _ in ranges]
    dup = sorted({k for k in keys if keys.count(k) > 1})
    if dup:
        raise CaseError(f"{dup[0]} is given twice", key="--free")
    w = parse_weights(weights) if not isinstance(weights, dict) else parse_weights(
        ",".join(f"{k}={v!r}" for k, v in weights.items()))
    base, resolved = _load_base(case_path, sets)
    if base.specimen is None:
        raise CaseError("calibration fits the specimen stress-strain curve: the case needs "
                        "a [specimen] table", key="specimen")
    start = {}
    for k, lo, hi in ranges:
        v = _lookup(resolved, k)
        if v is _MISSING:  # an unknown key: CaseError naming it
            _check_keys(case_path, sets, resolved, {k: [_float_text(lo)]}, "--free")
        if v is _MISSING or v is None:
            raise CaseError(f"{k}: the case gives it no value to start from (set one with "
                            "--set)", key="--free")
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise CaseError(f"{k}: not a number in the case ({v!r})", key="--free")
        if not lo <= v <= hi:
            raise CaseError(f"{k}: the case's value {v:g} (the start) is outside {lo:g}:{hi:g}",
                            key="--free")
        from fem_contact.interfaces.config import load_case

        for b in (lo, hi):
            try:
                load_case(case_path, [*sets, f"{k}={_float_text(b)}"])
            except CaseError as exc:
                raise CaseError(f"{k}: the bound {b:g} does not give a valid case: {exc}",
                                key="--free") from exc
        start[k] = float(v)
    if isinstance(target, (str, os.PathLike)):
        te, ts = read_target(target, stress_scale)
    else:
        te, ts = target
    misfit = CurveMisfit(te, ts, w, points)
    out = _check_study_dir(Path(out_dir), False, overwrite, CAL_JSON)
    lo = np.array([r[1] for r in ranges])
    hi = np.array([r[2] for r in ranges])
    x0 = (np.array([start[k] for k in keys]) - lo) / (hi - lo)
    # the cluster first: one that cannot be reached is bad input, nothing written yet
    with _executor(executor, workers, scheduler) as ex:
        out.mkdir(parents=True, exist_ok=True)
        for name in (CAL_JSON, CAL_CSV, CAL_PNG):
            (out / name).unlink(missing_ok=True)
        (out / RUNS).mkdir(exist_ok=True)
        log.info("calibration of %s: %s from %s (%s)", case_path.name, ", ".join(keys),
                 ", ".join(f"{start[k]:.6g}" for k in keys), ex.description)
        obj = _Objective(ex, case_path, sets, keys, lo, hi, misfit, out, diff_step)
        res = least_squares(obj.fun, x0, jac=obj.jac, bounds=(0.0, 1.0), method="trf",
                            xtol=xtol, ftol=ftol, gtol=gtol, max_nfev=max_nfev)
        r_fit, rec_fit = obj.cache.get(tuple(float(v) for v in res.x), (None, None))
        if rec_fit is None:  # pragma: no cover (least_squares returns an evaluated point)
            r_fit = obj.evaluate([res.x], "fit")[0]
            rec_fit = obj.cache[tuple(float(v) for v in res.x)][1]
        desc = ex.description
    r0, rec0 = obj.cache[tuple(float(v) for v in x0)]
    values = obj.values(res.x)
    cost = 0.5 * float(r_fit @ r_fit)
    failed = sum(1 for r in obj.rows if r["status"] != "completed")
    success = bool(res.status > 0) and rec_fit["status"] == "completed"
    message = str(res.message)
    if rec_fit["status"] != "completed":
        message += f"; the fitted run did not complete: {rec_fit['message']}"
    result = CalibrationResult(
        out.absolute(), keys, {k: (float(a), float(b)) for k, a, b in ranges}, start, values,
        cost, math.sqrt(float(np.mean(r_fit**2))), 0.5 * float(r0 @ r0), obj.count, failed,
        int(res.nfev), int(res.njev or 0), int(res.status), message, success, rec_fit["id"],
        rec0["id"], time.perf_counter() - t0, desc, out / CAL_JSON, None)
    try:
        result.plot = _plot_calibration(out / CAL_PNG, misfit, rec0, rec_fit, start, values,
                                        base.case.name)
    except Exception as exc:  # a plot must never lose results
        log.warning("calibration.png not written: %s", exc)
    _write_json(out / CAL_JSON, {
        "case": str(case_path), "sets": list(sets),
        "target": str(target) if isinstance(target, (str, os.PathLike)) else None,
        "weights": w, "grid_points": int(misfit.grid.size), "diff_step": diff_step,
        "max_nfev": max_nfev, **result.as_dict()})
    log.info("calibration: %s; cost %.6g (start %.6g), %d runs, nfev %d, njev %d",
             message, result.cost, result.start_cost, result.runs, result.nfev, result.njev)
    return result


def _plot_calibration(path: Path, misfit: CurveMisfit, rec0: dict, rec_fit: dict,
                      start: dict, values: dict, title: str):
    from fem_contact.interfaces.output import _new_figure, _save_png

    fig = _new_figure()
    fig.set_size_inches(7.5, 5.2)
    ax = fig.add_subplot(1, 1, 1)
    mpa = 1e-6
    ax.plot(misfit.target_strain, misfit.target_stress * mpa, "k-", lw=2.2, label="target")
    short = _labels(list(values))
    for rec, vals, style, name in ((rec0, start, ":", "start"), (rec_fit, values, "-", "fitted")):
        spec = rec.get("specimen")
        if not spec:
            continue
        lab = ", ".join(f"{short[k]}={v:.4g}" for k, v in vals.items())
        ax.plot(spec["strain"], np.asarray(spec["stress"]) * mpa, style, lw=1.5,
                color="C1" if name == "start" else "C0", label=f"{name}: {lab}")
    ax.plot(misfit.grid, misfit.target * mpa, "k.", ms=2.5, label="comparison grid")
    ax.axvline(misfit.peak_strain, color="0.6", lw=0.8, ls="--")
    ax.set_xlabel("specimen strain")
    ax.set_ylabel("specimen stress [MPa]")
    ax.set_title(f"{title}: calibration")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize="small")
    return _save_png(fig, path)
