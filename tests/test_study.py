"""Parameter studies (issue 7): ``fem-contact sweep`` and ``fem-contact calibrate``.

The tiny case is ``cases/uniform_block.toml`` (62 DOFs) with 12 load steps and no VTK: a
run takes a fraction of a second. Checked:

* a grid sweep gives the table (and the result files) of running the variants one by one;
* a sweep on a local Dask cluster of two workers gives the serial sweep's table and files;
* failed variants (a value the case rejects, a run that does not converge) are recorded
  with their reason, and the others finish; the CLI exits 1;
* ``--resume`` after an interruption runs only the variants that had not finished;
* bad options and unknown keys are bad input (CaseError, exit 2) before any run;
* calibration recovers E_n and the compression sigma_y of the law to 1 % from a target
  curve the code made with them, from a start 33 % away;
* the misfit's grid, weights and its extension of curves that stop early.

Nothing here asserts on wall time.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fem_contact.errors import CaseError
from fem_contact.interfaces.cli import main
from fem_contact.interfaces.config import load_case
from fem_contact.interfaces.output import read_history
from fem_contact.interfaces.runner import run_case
from fem_contact.interfaces.study import (
    RUN_DEFAULTS,
    TIMING_COLUMNS,
    CurveMisfit,
    grid_design,
    parse_range,
    parse_vary,
    parse_weights,
    read_table,
    read_target,
    sample_design,
    sweep,
    sweep_row,
)

REPO = Path(__file__).resolve().parents[1]
CASE = REPO / "cases" / "uniform_block.toml"
FAST = ["loading.steps=12", "output.vtk=false"]
GRID = ["laws.tuff.E_n=3.0e9,3.6e9", "laws.tuff.compression.sigma_y=1.0e6,1.13e6"]
# monotonic compression into softening (the loading branch the calibration compares)
COMPRESSION = ["loading.amplitudes.programme=[[0.0,0.0],[1.0,-12.0]]", "loading.steps=16",
               "output.vtk=false"]
TRUE = {"laws.tuff.E_n": 3.6e9, "laws.tuff.compression.sigma_y": 1.13e6}
START = {"laws.tuff.E_n": 2.4e9, "laws.tuff.compression.sigma_y": 0.75e6}  # 33 %, 34 % off


def _untimed(rows):
    return [{k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in rows]


def _results(folder: Path) -> dict[str, bytes]:
    """The result files that are the same from run to run (not run.log or summary.json)."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file() and p.name in ("history.csv", "case.toml")}


# --------------------------------------------------------------------------- syntax, no runs

def test_option_syntax():
    assert parse_vary("a.b=1,2.5,\"s\"") == ("a.b", ["1", "2.5", "\"s\""])
    assert parse_vary("k=[1, 2],[3, 4]") == ("k", ["[1, 2]", "[3, 4]"])
    assert parse_range("laws.tuff.E_n=1e9:5e9") == ("laws.tuff.E_n", 1e9, 5e9)
    assert parse_weights("peak=3") == {"peak": 3.0, "post": 1.0}
    assert parse_weights("post=0.5,peak=2") == {"peak": 2.0, "post": 0.5}
    for bad, key in [("E_n", "--vary"), ("=1,2", "--vary"), ("a=", "--vary"),
                     ("a=1,,2", "--vary"), ("a=1,1", "--vary")]:
        with pytest.raises(CaseError) as e:
            parse_vary(bad)
        assert e.value.key == key, bad
    for bad in ["a=1", "a=2:1", "a=x:2", "a=1:inf", "a=1:2:3"]:
        with pytest.raises(CaseError) as e:
            parse_range(bad, "--free")
        assert e.value.key == "--free", bad
    for bad in ["peak", "tail=1", "peak=-1", "post=x"]:
        with pytest.raises(CaseError) as e:
            parse_weights(bad)
        assert e.value.key == "--weights", bad


def test_designs():
    g = grid_design([parse_vary(GRID[0]), parse_vary(GRID[1])])
    assert [v.id for v in g] == ["0000", "0001", "0002", "0003"]
    assert g[1].values == {"laws.tuff.E_n": 3.0e9, "laws.tuff.compression.sigma_y": 1.13e6}
    assert g[1].overrides == ("laws.tuff.E_n=3.0e9", "laws.tuff.compression.sigma_y=1.13e6")
    ranges = [("a", 1.0, 2.0), ("b", 10.0, 20.0)]
    s = sample_design(ranges, 8, seed=3)
    assert s == sample_design(ranges, 8, seed=3) != sample_design(ranges, 8, seed=4)
    for j, (k, lo, hi) in enumerate(ranges):  # a Latin hypercube: one point per stratum
        u = np.array([(v.values[k] - lo) / (hi - lo) for v in s])
        assert sorted(np.floor(u * 8).astype(int)) == list(range(8)), j
    assert sample_design([("n", 1.0, 9.0)], 3, integer_keys=["n"])[0].overrides[0] \
        .partition("=")[2].isdigit()


def test_bad_input_before_any_run(tmp_path, capsys):
    out = tmp_path / "sw"
    cases = [
        (dict(vary=["laws.tuff.E_nn=1e9,2e9"]), "--vary", "E_nn"),  # unknown key
        (dict(vary=["laws.tuff.E_n.x=1"]), "--vary", "not a table"),  # a value, not a table
        (dict(vary=GRID[:1], sample=["laws.tuff.E_n=1e9:2e9"], n=2), "--vary", "not both"),
        (dict(), "--vary", "--vary"),
        (dict(sample=["laws.tuff.E_n=1e9:2e9"]), "--n", "--n"),
        (dict(sample=["laws.tuff.nope=1e9:2e9"], n=2), "--sample", "nope"),
        (dict(vary=["laws.tuff.E_n=1e9,2e9", "laws.tuff.E_n=3e9"]), "--vary", "twice"),
    ]
    for kw, key, text in cases:
        with pytest.raises(CaseError) as e:
            sweep(CASE, out, sets=FAST, workers=0, **kw)
        assert e.value.key == key and text in str(e.value), (kw, e.value)
        assert not out.exists()
    (out / "x").mkdir(parents=True)  # an output folder in use
    with pytest.raises(CaseError) as e:
        sweep(CASE, out, vary=GRID[:1], sets=FAST, workers=0)
    assert e.value.key == "--out"
    with pytest.raises(CaseError) as e:  # nothing to resume
        sweep(CASE, out, vary=GRID[:1], sets=FAST, workers=0, resume=True)
    assert e.value.key == "--resume"
    code = main(["sweep", str(CASE), "--vary", "laws.tuff.E_nn=1,2", "--out",
                 str(tmp_path / "cli"), "--serial"])
    err = capsys.readouterr().err
    assert code == 2 and "E_nn" in err and "Traceback" not in err
    assert not (tmp_path / "cli").exists()
    base = ["calibrate", str(CASE), "--target", str(tmp_path / "none.csv"), "--serial",
            "--out", str(tmp_path / "cal")]
    assert main(base + ["--free", "laws.tuff.E_n=1e9:2e9"]) == 2  # start 3.6e9 outside
    assert "outside" in capsys.readouterr().err
    assert main(base + ["--free", "laws.tuff.E_n=0:5e9"]) == 2  # a bound the case rejects
    assert "bound 0" in capsys.readouterr().err
    assert main(base + ["--free", "laws.tuff.E_n=1e9:5e9"]) == 2  # no target file
    assert "none.csv" in capsys.readouterr().err
    assert main(base + ["--free", "laws.tuff.E_n=1e9:5e9", "--weights", "top=1"]) == 2
    assert not (tmp_path / "cal").exists()


# --------------------------------------------------------------------------- sweeps

def test_sweep_equals_runs_one_by_one(tmp_path):
    res = sweep(CASE, tmp_path / "sw", vary=GRID, sets=FAST, workers=0)
    assert res.completed == 4 and res.ran == ["0000", "0001", "0002", "0003"]
    rows = read_table(res.table)
    assert [r["id"] for r in rows] == ["0000", "0001", "0002", "0003"]
    assert rows == res.rows  # the file reads back to the rows, floats exactly
    assert (tmp_path / "sw" / "sweep.png").stat().st_size > 0
    design = json.loads((tmp_path / "sw" / "sweep.json").read_text())
    assert [v["id"] for v in design["variants"]] == [r["id"] for r in rows]
    one = []
    for v in grid_design([parse_vary(g) for g in GRID]):
        # as `fem-contact run --set output.plots=false ...` (study.RUN_DEFAULTS)
        summary, code = run_case(load_case(CASE, [*RUN_DEFAULTS, *FAST, *v.overrides]),
                                 tmp_path / "one" / v.id, log_file=False)
        assert code == 0
        one.append(sweep_row(v.id, v.values, summary))
        assert _results(tmp_path / "one" / v.id) == _results(tmp_path / "sw" / "runs" / v.id)
    assert _untimed(rows) == _untimed(one)
    # the variants skip the per-run plots
    assert not (tmp_path / "sw" / "runs" / "0000" / "newton.png").exists()
    assert "plots = false" in (tmp_path / "sw" / "runs" / "0000" / "case.toml").read_text()
    peaks = {(r["laws.tuff.E_n"], r["laws.tuff.compression.sigma_y"]): r["peak_stress"]
             for r in rows}
    assert peaks[(3.6e9, 1.13e6)] > peaks[(3.6e9, 1.0e6)]  # the table is the variants'


def test_dask_two_workers_equals_serial(tmp_path):
    serial = sweep(CASE, tmp_path / "serial", vary=GRID, sets=FAST, workers=0)
    dask = sweep(CASE, tmp_path / "dask", vary=GRID, sets=FAST, workers=2)
    assert "Dask local cluster, 2 worker(s)" in dask.executor
    assert sorted(dask.ran) == serial.ran
    assert _untimed(read_table(dask.table)) == _untimed(read_table(serial.table))
    for v in serial.variants:
        a = _results(tmp_path / "serial" / "runs" / v.id)
        assert a and a == _results(tmp_path / "dask" / "runs" / v.id), v.id
        assert (tmp_path / "dask" / "runs" / v.id / "run.log").stat().st_size > 0


def test_existing_scheduler(tmp_path):
    """``--scheduler ADDRESS``: the runs go to that cluster, which is left running."""
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster:
        res = sweep(CASE, tmp_path / "sw", vary=GRID[:1], sets=FAST,
                    scheduler=cluster.scheduler_address)
        assert res.completed == 2 and res.executor.startswith("Dask cluster at tcp://")
        with Client(cluster) as client:  # still up
            assert len(client.scheduler_info()["workers"]) == 1
    import dask

    with dask.config.set({"distributed.comm.timeouts.connect": "1s"}), \
            pytest.raises(CaseError) as e:
        sweep(CASE, tmp_path / "none", vary=GRID[:1], sets=FAST,
              scheduler="tcp://127.0.0.1:1")
    assert e.value.key == "--scheduler" and not (tmp_path / "none").exists()


def test_failed_variants_are_recorded(tmp_path, capsys):
    out = tmp_path / "sw"
    code = main(["sweep", str(CASE), "--vary", "laws.tuff.E_n=-1.0,3.6e9", "--vary",
                 "solver.max_iterations=1,25", *[f"--set={s}" for s in FAST],
                 "--set", "solver.max_cutbacks=0", "--out", str(out), "--serial"])
    captured = capsys.readouterr()
    assert code == 1
    assert "4 variants, 1 completed, 3 failed" in captured.out
    rows = {(r["laws.tuff.E_n"], r["solver.max_iterations"]): r
            for r in read_table(out / "sweep.csv")}
    assert len(rows) == 4
    for it in (1, 25):  # a value the case rejects: bad input, no run
        r = rows[(-1.0, it)]
        assert r["status"] == "failed" and r["steps"] == 0
        assert r["message"].startswith("bad input: laws.tuff.E_n: must be > 0")
        s = json.loads((out / "runs" / r["id"] / "summary.json").read_text())
        assert s["status"] == "failed" and s["key"] == "laws.tuff.E_n"
    r = rows[(3.6e9, 1)]  # a run that does not converge (exit 1 of `run`): its steps kept
    assert r["status"] == "failed" and "no convergence" in r["message"] and r["steps"] > 0
    assert r["peak_stress"] > 0
    assert rows[(3.6e9, 25)]["status"] == "completed"
    assert f"variant {r['id']}" in captured.err and "no convergence" in captured.err


def test_resume_runs_only_what_had_not_finished(tmp_path):
    out = tmp_path / "sw"

    class Stop(KeyboardInterrupt):
        pass

    def stop_after_two(rec, done, total):
        if done == 2:
            raise Stop

    with pytest.raises(Stop):
        sweep(CASE, out, vary=GRID, sets=FAST, workers=0, on_result=stop_after_two)
    assert [r["id"] for r in read_table(out / "sweep.csv")] == ["0000", "0001"]
    # a variant killed while it ran (summary.json says running): it runs again
    s = out / "runs" / "0001" / "summary.json"
    s.write_text(s.read_text().replace('"status": "completed"', '"status": "running"'))
    before = (out / "runs" / "0000" / "history.csv").stat().st_mtime_ns
    with pytest.raises(CaseError) as e:  # another design
        sweep(CASE, out, vary=GRID[:1], sets=FAST, workers=0, resume=True)
    assert e.value.key == "--resume"
    res = sweep(CASE, out, vary=GRID, sets=FAST, workers=0, resume=True)
    assert res.skipped == ["0000"] and sorted(res.ran) == ["0001", "0002", "0003"]
    assert (out / "runs" / "0000" / "history.csv").stat().st_mtime_ns == before
    full = sweep(CASE, tmp_path / "full", vary=GRID, sets=FAST, workers=0)
    assert _untimed(read_table(out / "sweep.csv")) == _untimed(read_table(full.table))
    again = sweep(CASE, out, vary=GRID, sets=FAST, workers=0, resume=True)  # all finished
    assert again.ran == [] and len(again.skipped) == 4 and again.completed == 4
    assert main(["sweep", str(CASE), *[f"--vary={g}" for g in GRID],
                 *[f"--set={s}" for s in FAST], "--out", str(out), "--resume",
                 "--serial"]) == 0


def test_sample_sweep(tmp_path):
    res = sweep(CASE, tmp_path / "lhs", sample=["laws.tuff.E_n=2e9:5e9"], n=3, seed=1,
                sets=FAST, workers=0)
    rows = read_table(res.table)
    e = [r["laws.tuff.E_n"] for r in rows]
    assert len(rows) == 3 and all(2e9 <= x <= 5e9 for x in e) and len(set(e)) == 3
    assert e == [v.values["laws.tuff.E_n"] for v in
                 sample_design([("laws.tuff.E_n", 2e9, 5e9)], 3, seed=1)]
    assert all(r["status"] == "completed" for r in rows)


# --------------------------------------------------------------------------- calibration

def test_misfit_grid_weights_and_extension():
    e = np.linspace(0.0, 1.0, 11)
    s = np.where(e <= 0.5, e, 1.0 - e)  # peak 0.5 at 0.5
    m = CurveMisfit(e, s, {"peak": 4.0, "post": 2.0}, points=21)
    assert m.grid[m.peak_index] == 0.5 and m.scale == 0.5
    assert np.all(m.w[m.grid < 0.5] == 1) and np.all(m.w[m.grid > 0.5] == 2)
    assert m.w[m.peak_index] == 4
    assert np.allclose(m.residual(e, s), 0, atol=1e-15)
    # a run that stopped at the peak: its last value is held beyond
    r = m.residual(e[:6], s[:6])
    after = m.grid > 0.5
    assert np.allclose(r[~after], 0, atol=1e-15)
    assert np.allclose(r[after], 2.0 * (0.5 - (1.0 - m.grid[after])) / 0.5)
    # a curve from step 1 on starts at the origin; no steps at all: the zero curve
    assert np.allclose(m.residual(e[1:], s[1:]), 0, atol=1e-15)
    assert np.allclose(m.residual(None, None), -m.w * m.target / m.scale)
    # unloading after the largest strain is left out
    assert np.allclose(m.residual(np.r_[e, 0.8], np.r_[s, -1.0]), 0, atol=1e-15)


def test_read_target(tmp_path):
    p = tmp_path / "t.csv"
    p.write_text("strain;stress [MPa]\n# lab\n0 0\n1e-4  0.5\n2e-4, 1.0\n1.5e-4, 0.2\n")
    e, s = read_target(p, stress_scale=1e6)
    assert list(e) == [0, 1e-4, 2e-4] and list(s) == [0, 0.5e6, 1.0e6]
    p.write_text("0,0\n1,x\n")
    with pytest.raises(CaseError) as err:
        read_target(p)
    assert err.value.key == "--target" and "line 2" in str(err.value)


def test_calibration_recovers_two_parameters(tmp_path, capsys):
    target_run = tmp_path / "target_run"
    summary, code = run_case(load_case(CASE, [*COMPRESSION, *(f"{k}={v!r}" for k, v in
                                                              TRUE.items())]),
                             target_run, log_file=False)
    assert code == 0 and summary["specimen"]["post_peak_strain"] > 0  # into softening
    h = read_history(target_run / "history.csv")
    target = tmp_path / "target.csv"
    np.savetxt(target, np.c_[h["specimen.strain"], h["specimen.stress"]], delimiter=",",
               header="strain,stress", comments="")
    for k in TRUE:
        assert abs(START[k] / TRUE[k] - 1) >= 0.30
    out = tmp_path / "cal"
    code = main(["calibrate", str(CASE), "--target", str(target),
                 "--free", "laws.tuff.E_n=1.0e9:8.0e9",
                 "--free", "laws.tuff.compression.sigma_y=0.3e6:3.0e6",
                 *[f"--set={s}" for s in COMPRESSION],
                 *[f"--set={k}={v!r}" for k, v in START.items()],
                 "--out", str(out), "--serial", "--quiet"])
    printed = capsys.readouterr().out
    assert code == 0, printed
    cal = json.loads((out / "calibration.json").read_text())
    for k, v in TRUE.items():
        p = cal["parameters"][k]
        assert p["start"] == START[k]
        assert abs(p["fitted"] / v - 1) < 0.01, (k, p)
    assert cal["success"] and cal["cost"] < 1e-6 * cal["start_cost"]
    assert cal["runs"] == len(read_table(out / "calibration_runs.csv"))
    # one run per function evaluation, two per Jacobian (f(x) is the evaluation's)
    assert cal["runs"] == cal["nfev"] + 2 * cal["njev"]
    assert (out / "calibration.png").stat().st_size > 0
    with capsys.disabled():
        print(f"\ncalibration: {cal['runs']} runs, nfev {cal['nfev']}, njev {cal['njev']}, "
              f"cost {cal['start_cost']:.3g} -> {cal['cost']:.3g}; fitted "
              + ", ".join(f"{k}={cal['parameters'][k]['fitted']:.9g} (error "
                          f"{cal['parameters'][k]['fitted'] / TRUE[k] - 1:+.1e})"
                          for k in TRUE)
              + f"; {cal['wall_time']:.1f} s")

