"""``fem-contact show`` and ``fem-contact plot`` (issue 6, item 1): pictures of a result
folder, rendered here off screen; errors are one line and exit 2.

Two small shipped cases are run once (module scope) into tmp folders: uniform_block (one
block bonded to a platen: intact bonds) and a coarse hertz_disk_on_block (two bodies, a
contact zone). Pictures are checked to be non-blank (pixel variance), to differ when the
field, the step or the deformation scale differs, and to show the contact forces.
"""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import numpy as np
import pytest

from fem_contact.errors import CaseError
from fem_contact.interfaces.cli import main
from fem_contact.interfaces.show import (
    ResultFolder,
    available_fields,
    field_values,
    render_frame,
)

REPO = Path(__file__).resolve().parents[1]
HERTZ_COARSE = ["--set", "bodies.disk.refine.0.h=1e-4", "--set", "bodies.block.refine.0.h=1e-4",
                "--set", "loading.steps=2"]


def _run(tmp_path_factory, case, *extra):
    out = tmp_path_factory.mktemp("show") / "out"
    logger = logging.getLogger("fem_contact")
    handlers, level = logger.handlers[:], logger.level
    try:
        rc = main(["run", str(REPO / "cases" / case), "--out", str(out), "--quiet", *extra])
    finally:
        logger.handlers[:] = handlers
        logger.setLevel(level)
    assert rc == 0
    return out


@pytest.fixture(scope="module")
def block_run(tmp_path_factory):
    return _run(tmp_path_factory, "uniform_block.toml")


@pytest.fixture(scope="module")
def hertz_run(tmp_path_factory):
    return _run(tmp_path_factory, "hertz_disk_on_block.toml", *HERTZ_COARSE)


def cli(capsys, *args):
    capsys.readouterr()
    rc = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return rc, out, err


def image(path: Path) -> np.ndarray:
    from matplotlib.image import imread

    img = imread(path)[..., :3]
    assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100
    return img


def assert_not_blank(path: Path, coloured_share: float = 0.05) -> np.ndarray:
    """Not blank: pixel variance, and a share of coloured pixels (a show picture's colour
    map; a plot's lines need only a little)."""
    img = image(path)
    assert img.var() > 1e-3, f"{path.name} is blank"
    coloured = (img.max(axis=-1) - img.min(axis=-1)) > 0.2
    assert coloured.mean() > coloured_share, f"{path.name}: too few coloured pixels"
    return img


def assert_plot(path: Path) -> np.ndarray:
    return assert_not_blank(path, coloured_share=0.002)


def assert_one_line_error(rc, err, key, *fragments):
    assert rc == 2, f"exit {rc}: {err!r}"
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(f"fem-contact: error: {key}: "), lines[0]
    for f in fragments:
        assert f in lines[0], f"{f!r} not in {lines[0]!r}"


# --------------------------------------------------------------------------- show


def test_show_png_is_not_blank_and_changes_with_the_field(capsys, hertz_run, tmp_path):
    pics = {}
    for field in ("von_mises", "displacement", "stress_yy"):
        out = tmp_path / f"{field}.png"
        rc, stdout, err = cli(capsys, "show", hertz_run, "--field", field, "--out", out)
        assert rc == 0, err
        assert f"wrote {out}" in stdout
        pics[field] = assert_not_blank(out)
        assert out.stat().st_size < 300_000
    assert not np.array_equal(pics["von_mises"], pics["displacement"])
    assert not np.array_equal(pics["von_mises"], pics["stress_yy"])
    assert not list(tmp_path.glob(".*.tmp"))  # written atomically, nothing left over


def test_show_step_scale_and_region_change_the_picture(capsys, hertz_run, tmp_path):
    def show(name, *args):
        out = tmp_path / f"{name}.png"
        rc, _, err = cli(capsys, "show", hertz_run, "--out", out, *args)
        assert rc == 0, err
        return assert_not_blank(out)

    last = show("last")
    np.testing.assert_array_equal(last, show("step2", "--step", "2"))  # default: the last
    assert not np.array_equal(last, show("step1", "--step", "1"))
    assert not np.array_equal(last, show("auto", "--scale", "auto"))
    assert not np.array_equal(last, show("zoom", "--region=-6e-4,6e-4,-4e-4,4e-4"))


def test_contact_forces_are_drawn_in_the_contact_zone(capsys, hertz_run, tmp_path):
    """The force segments are black: the zoomed contact zone has many more dark pixels with
    forces than without."""
    zoom = "--region=-6e-4,6e-4,-4e-4,4e-4"
    a, b = tmp_path / "f.png", tmp_path / "nof.png"
    assert cli(capsys, "show", hertz_run, "--out", a, zoom)[0] == 0
    assert cli(capsys, "show", hertz_run, "--out", b, zoom, "--no-forces")[0] == 0
    dark = [int((image(p).max(axis=-1) < 0.15).sum()) for p in (a, b)]
    assert dark[0] > dark[1] + 500, dark


def test_bonds_are_marked(block_run, tmp_path):
    """uniform_block: every contact point is an intact bond; the marker is drawn in blue."""
    frame = ResultFolder(block_run).frame()
    flags = frame.contact_data["flags"].astype(int)
    assert len(flags) and np.all(flags & 8)
    with_marks = render_frame(frame, tmp_path / "b.png", forces=False)
    frame.contact_data["flags"] = np.zeros_like(frame.contact_data["flags"])
    without = render_frame(frame, tmp_path / "nob.png", forces=False)
    assert not np.array_equal(image(with_marks), image(without))


def test_contacts_without_force_and_without_contacts(hertz_run, tmp_path):
    """Broken bonds carry no force, a step may have no contact point: both render."""
    frame = ResultFolder(hertz_run).frame()
    frame.contact_data["force"] = np.zeros_like(frame.contact_data["force"])
    frame.contact_data["flags"] = np.full(len(frame.contact_points), 16.0)  # all broken
    assert_not_blank(render_frame(frame, tmp_path / "broken.png"))
    frame.contact_points = np.zeros((0, 2))
    frame.contact_data = {}
    assert_not_blank(render_frame(frame, tmp_path / "none.png", scale="auto"))


def test_fields_listed_and_read(block_run, capsys):
    frame = ResultFolder(block_run).frame(1)
    names = available_fields(frame.point_data)
    for f in ("von_mises", "displacement", "displacement_x", "displacement_y", "stress_xx",
              "stress_yy", "stress_xy", "stress_zz"):
        assert f in names
    u = frame.point_data["displacement"]
    np.testing.assert_array_equal(field_values(frame.point_data, "displacement_y")[0], u[:, 1])
    np.testing.assert_allclose(field_values(frame.point_data, "displacement")[0],
                               np.linalg.norm(u, axis=1))
    sxy, label = field_values(frame.point_data, "stress_xy")
    np.testing.assert_array_equal(sxy, frame.point_data["stress"][:, 2])
    assert label == "stress_xy [Pa]"
    rc, out, err = cli(capsys, "show", block_run, "--list")
    assert rc == 0, err
    assert out.startswith("steps: 1 (t = ")
    assert "fields: displacement, displacement_x" in out and "contact fields:" in out


def test_show_pyvista_off_screen(capsys, hertz_run, tmp_path):
    out = tmp_path / "pv.png"
    rc, _, err = cli(capsys, "show", hertz_run, "--backend", "pyvista", "--out", out,
                     "--size", "400", "300")
    assert rc == 0, err
    img = assert_not_blank(out)
    assert img.shape[:2] == (300, 400)


def test_show_without_display_writes_into_the_result_folder(capsys, hertz_run, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr("sys.platform", "linux")
    rc, out, err = cli(capsys, "show", hertz_run, "--field", "displacement_x")
    assert rc == 0, err
    png = hertz_run / "show_displacement_x_step2.png"
    assert out.strip() == f"wrote {png}"
    assert_not_blank(png)
    png.unlink()


def test_a_window_that_cannot_open_falls_back_to_a_png(hertz_run, monkeypatch, caplog):
    """With a display, no --out opens a pyvista window; if that fails, a PNG is written."""
    import fem_contact.interfaces.show as show

    def no_window(*args, **kwargs):
        raise RuntimeError("bad X server connection")

    monkeypatch.setattr(show, "display_available", lambda: True)
    monkeypatch.setattr(show, "_render_pyvista", no_window)
    path = show.show_results(hertz_run, field_name="stress_xx")
    assert path == hertz_run / "show_stress_xx_step2.png"
    assert_not_blank(path)
    assert "cannot open a window" in caplog.text
    path.unlink()


@pytest.mark.parametrize("kind", ["missing", "not_a_folder", "no_pvd", "bad_step", "bad_field",
                                  "bad_out", "bad_region", "missing_vtu", "corrupt_vtu"])
def test_show_errors_exit_2_with_one_line(capsys, hertz_run, tmp_path, kind):
    folder = hertz_run
    args = []
    if kind == "missing":
        folder = tmp_path / "nope"
        key, frag = str(folder), ["result folder not found"]
    elif kind == "not_a_folder":
        folder = tmp_path / "file.txt"
        folder.write_text("x")
        key, frag = str(folder), ["not a folder"]
    elif kind == "no_pvd":
        folder = tmp_path / "empty"
        folder.mkdir()
        key, frag = str(folder / "bodies.pvd"), ["no bodies.pvd"]
    elif kind == "bad_step":
        args = ["--step", "7"]
        key, frag = "--step", ["no step 7", "steps: 1-2"]
    elif kind == "bad_field":
        args = ["--field", "von_mieses"]
        key, frag = "--field", ["unknown field 'von_mieses'", "did you mean 'von_mises'",
                                "available: displacement"]
    elif kind == "bad_out":
        args = ["--out", tmp_path / "pic.jpg"]
        key, frag = "--out", [".png"]
    elif kind == "bad_region":
        args = ["--region=1,0,0,1"]
        key, frag = "--region", ["XMIN < XMAX"]
    else:
        folder = tmp_path / "copy"
        shutil.copytree(hertz_run, folder)
        vtu = folder / "vtk" / "bodies_000002.vtu"
        if kind == "missing_vtu":
            vtu.unlink()
            frag = ["missing"]
        else:
            vtu.write_bytes(b"<VTKFile garbage")
            frag = ["cannot read"]
        key = str(vtu)
    out = tmp_path / "x.png"
    if "--out" not in args:
        args += ["--out", out]
    rc, stdout, err = cli(capsys, "show", folder, *args)
    assert_one_line_error(rc, err, key, *frag)
    assert stdout == ""
    assert not out.exists()


def test_library_raises_case_error_for_a_bad_field(hertz_run, tmp_path):
    with pytest.raises(CaseError) as info:
        render_frame(ResultFolder(hertz_run).frame(), tmp_path / "x.png", field_name="gap")
    assert info.value.key == "--field"


# --------------------------------------------------------------------------- plot


def test_plot_specimen_curve_and_newton(capsys, block_run, tmp_path):
    out = tmp_path / "plot.png"
    rc, stdout, err = cli(capsys, "plot", block_run, "--out", out)
    assert rc == 0, err
    assert stdout.strip() == f"wrote {out}"
    img = assert_plot(out)
    assert img.shape[1] > img.shape[0]  # two panels side by side


def test_plot_default_out_and_the_case_curve(capsys, hertz_run):
    rc, stdout, err = cli(capsys, "plot", hertz_run)
    assert rc == 0, err
    png = hertz_run / "plot.png"
    assert stdout.strip() == f"wrote {png}"
    assert_plot(png)
    png.unlink()


def test_plot_without_the_stored_case_uses_a_moving_boundary(capsys, hertz_run, tmp_path):
    folder = tmp_path / "copy"
    shutil.copytree(hertz_run, folder)
    (folder / "case.toml").unlink()
    rc, _, err = cli(capsys, "plot", folder, "--out", tmp_path / "p.png")
    assert rc == 0, err
    assert_plot(tmp_path / "p.png")
    rc, _, err = cli(capsys, "plot", folder, "--out", tmp_path / "q.png",
                     "--x", "disk.load.uy", "--y", "disk.load.fyy")
    assert_one_line_error(rc, err, "--y", "no column 'disk.load.fyy'",
                          "did you mean 'disk.load.fy'")


def test_plot_errors(capsys, tmp_path):
    rc, _, err = cli(capsys, "plot", tmp_path / "nope")
    assert_one_line_error(rc, err, str(tmp_path / "nope"), "result folder not found")
    (tmp_path / "empty").mkdir()
    rc, _, err = cli(capsys, "plot", tmp_path / "empty")
    assert_one_line_error(rc, err, str(tmp_path / "empty" / "history.csv"), "no history.csv")


def test_usage_errors_are_one_line(capsys, hertz_run):
    with pytest.raises(SystemExit) as info:
        main(["show", str(hertz_run), "--step", "last"])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert err.strip().splitlines() == [
        "fem-contact: error: argument --step: not an integer: 'last' "
        "(see fem-contact show --help)"]


def test_steps_are_shown_at_their_load_factor_under_path_following(tmp_path_factory,
                                                                    capsys, tmp_path):
    """Under path following the .pvd's time of a step is its number (the load factor falls
    on a snap-back and ParaView would play the series out of order); `show` titles a step
    and lists the steps with the load factor from history.csv instead (it titled the
    macro compression's last picture "step 175, t = 175"). Without a readable history,
    the series' own times."""
    from fem_contact.interfaces.output import read_history

    sets = ["materials.grain.E=3e9", "loading.amplitudes.programme=[[0.0,0.0],[1.0,-60.0]]",
            'solver.path={method="arc_length"}', "loading.steps=8", "output.plots=false"]
    out = _run(tmp_path_factory, "uniform_block.toml", *[x for s in sets for x in ("--set", s)])
    h = read_history(out / "history.csv")
    load = dict(zip(h["step"].tolist(), h["time"].tolist(), strict=True))
    res = ResultFolder(out)
    entries = res.series("bodies")
    assert len(entries) >= 2
    for step, t, _ in entries:
        assert t == load[step] and t != float(step)
    last = entries[-1][0]
    assert res.frame(last).time == load[last]
    rc, text, _ = cli(capsys, "show", out, "--list")
    assert rc == 0 and f"{last} (t = {load[last]:.6g})" in text
    bare = tmp_path / "bare"
    shutil.copytree(out, bare)
    (bare / "history.csv").unlink()
    assert [t for _, t, _ in ResultFolder(bare).series("bodies")] == [
        float(s) for s, _, _ in entries]
