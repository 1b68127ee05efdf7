"""A rigid platen end to end: a block on rollers compressed by a frictionless rigid platen.

Plane strain, free lateral expansion: sigma_yy = E/(1 - nu^2) eps_yy, uniform. The platen's
reaction force equals sigma_yy * width * thickness, with the penalty compliance in series
(penetration = sigma / E_n), to round-off.
"""

import pytest

from fem_contact.interfaces.config import case_from_dict
from fem_contact.interfaces.output import read_history
from fem_contact.interfaces.runner import run_case

E, NU, W, HGT, T, KN, D = 1.0e9, 0.25, 0.02, 0.01, 0.005, 1.0e14, -1.0e-6


def _case(tmp_path):
    return case_from_dict({
        "case": {"name": "platen_block"},
        "model": {"thickness": T, "mesh_cache": str(tmp_path / "meshes")},
        "materials": {"m": {"E": E, "nu": NU}},
        "bodies": {"block": {"type": "block", "material": "m", "width": W, "height": HGT,
                             "h": 2.5e-3,
                             "dirichlet": [{"boundary": "bottom", "uy": 0.0},
                                           {"boundary": "left", "ux": 0.0}]}},
        "platens": {"top": {"point": [W / 2, HGT], "normal": [0.0, -1.0], "length": 2 * W,
                            "uy": D, "amplitude": "ramp"}},
        "laws": {"pen": {"type": "frictionless", "E_n": KN}},
        "contacts": {"c": {"slave": "block.top", "master": "top", "law": "pen"}},
        "loading": {"amplitudes": {"ramp": [[0.0, 0.0], [1.0, 1.0]]}, "steps": 2},
        "solver": {"rtol": 1e-10},
        "output": {"vtk": False},
    }, base_dir=tmp_path)


def test_platen_reaction_equals_uniform_stress(tmp_path):
    summary, code = run_case(_case(tmp_path), tmp_path / "out")
    assert code == 0, summary["message"]
    h = read_history(tmp_path / "out" / "history.csv")
    Ep = E / (1 - NU**2)
    # series: the platen displacement D = strain * height + penetration
    sigma = -D / (HGT / Ep + 1.0 / KN)
    F = sigma * W * T
    # reactions are the forces the supports apply: the actuator holds the platen down
    assert h["top.fy"][-1] == pytest.approx(-F, rel=1e-8)
    assert abs(h["top.fx"][-1]) < 1e-8 * F
    assert h["top.uy"][-1] == pytest.approx(D)
    # every node of the block's top is in contact, and the bottom reaction balances
    assert h["c.closed"][-1] == summary["contact_slave_nodes"]["c"]
    assert h["block.bottom.fy"][-1] == pytest.approx(F, rel=1e-8)


def test_foreign_mesh_body_under_platen(tmp_path):
    """A body from a non-gmsh mesh file (Abaqus .inp via meshio) runs end to end."""
    from pathlib import Path

    d = _case(tmp_path).model_dump()
    mesh = Path(__file__).resolve().parents[1] / "meshes" / "example_square.inp"
    d["bodies"]["block"] = {"type": "mesh", "material": "m", "file": str(mesh),
                            "dirichlet": [{"boundary": "bottom", "uy": 0.0},
                                          {"boundary": "left", "ux": 0.0}]}
    d["platens"]["top"].update(point=[0.5, 1.0], length=2.0)
    summary, code = run_case(case_from_dict(d, base_dir=tmp_path), tmp_path / "out")
    assert code == 0, summary["message"]
    h = read_history(tmp_path / "out" / "history.csv")
    Ep = E / (1 - NU**2)
    sigma = -D / (1.0 / Ep + 1.0 / KN)  # unit square
    assert h["top.fy"][-1] == pytest.approx(-sigma * 1.0 * T, rel=1e-8)
