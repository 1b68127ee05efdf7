"""Case-file layer: TOML -> validated Case; every error is one CaseError naming its key."""

from __future__ import annotations

import json
import tomllib

import pytest

from fem_contact.errors import CaseError
from fem_contact.interfaces.config import (
    BlockBody,
    Case,
    DiskBody,
    ElastoplasticLaw,
    MeshBody,
    SurfaceRef,
    apply_overrides,
    arc_length,
    case_from_dict,
    case_to_dict,
    dump_toml,
    load_case,
)

FULL = """
[case]
name = "two-disks"
description = "every section"

[model]
thickness = 0.01
mesh_cache = "cache"

[materials.tuff]
E = 3e10
nu = 0.25

[bodies.top]
type = "disk"
material = "tuff"
order = 2
radius = 0.01
center = [0, 0.02]
h = 1e-3
arcs = [{name = "north", start = 45, end = 135}, {name = "south", start = 225, end = 315}]
refine = [{point = [0, 0.01], h = 2e-4, radius = 1e-3, growth = 0.5}]
dirichlet = [{boundary = "north", uy = -1e-4, amplitude = "ramp"}]

[bodies.bottom]
type = "disk"
material = "tuff"
radius = 0.01
h = 1e-3
arcs = [{name = "north", start = 45, end = 135}]
[[bodies.bottom.dirichlet]]
boundary = "rest"
ux = 0
uy = 0

[bodies.base]
type = "block"
material = "tuff"
width = 0.05
height = 0.01
origin = [-0.025, -0.02]
h = 2e-3
refine = [{point = [0, -0.01], h = 5e-4, radius = 0, growth = 1}]

[bodies.grain]
type = "mesh"
material = "tuff"
file = "grain.msh"
offset = [1, 1]

[platens.press]
point = [0, 0.03]
normal = [0, -1]
length = 0.04
uy = -1e-4
amplitude = "ramp"

[laws.pen]
type = "frictionless"
E_n = 1e12

[laws.fric]
type = "coulomb"
E_n = 1e12
E_t = 1e11
mu = 0.3

[laws.tuff]
type = "elastoplastic"
E_n = 3.6e9
l_n = 2e-4
l_t = 5e-3
G = 1e9
compression = {sigma_y = 1.13e6, b1 = 0, b2 = -1.216e9}
tension = {sigma_y = 1.17e6, b1 = 1.5e9, b2 = -2.0e9}
shear = {b1 = 1.5e9, b2 = -2.8e9}
c = 1e6
eta = 0.7

[contacts.disks]
slave = "top.south"
master = "bottom.north"
law = "tuff"
algorithm = "two_pass"
bond = {radius_factor = 0.5}

[contacts.platen]
slave = "top.north"
master = "press"
law = "pen"

[contacts.base]
slave = "bottom.surface"
master = "base.top"
law = "fric"
search_distance = 1e-3

[loading]
amplitudes = {ramp = [[0, 0], [2, 1]], hold = [[0, 1], [0.5, 1]]}
steps = 20

[solver]
linear_solver = "superlu"

[output]
vtk_every = 2
curve = {x = "press_uy", y = "press_fy", y_scale = -1e-3, ylabel = "F [kN]"}

[verification]
hertz = {contact = "disks"}
"""

MINIMAL = """
[case]
name = "m"

[materials.steel]
E = 2e11
nu = 0.3

[bodies.a]
type = "disk"
material = "steel"
radius = 1
h = 0.2
"""


def write(tmp_path, text, name="case.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.fixture
def full(tmp_path):
    (tmp_path / "grain.msh").write_text("")
    return write(tmp_path, FULL)


def error(path, overrides=()):
    with pytest.raises(CaseError) as info:
        load_case(path, overrides)
    return info.value


# ---------------------------------------------------------------- valid cases


def test_apex_reading_default_choice_and_bad_value(full):
    assert load_case(full).laws["tuff"].apex == "break"
    assert load_case(full, ['laws.tuff.apex="slip"']).laws["tuff"].apex == "slip"
    e = error(full, ['laws.tuff.apex="tension"'])
    assert e.key == "laws.tuff.apex" and "slip" in str(e)




def test_full_case_reads_and_round_trips(full, tmp_path):
    case = load_case(full)
    assert isinstance(case, Case)
    assert case.path == full.resolve() and case.base_dir == tmp_path.resolve()
    top = case.bodies["top"]
    assert isinstance(top, DiskBody) and top.type == "disk"
    assert top.radius == 0.01 and top.center == (0.0, 0.02) and top.order == 2
    assert top.boundaries == ("north", "south", "surface", "rest")
    assert isinstance(case.bodies["base"], BlockBody)
    assert isinstance(case.bodies["grain"], MeshBody)
    assert case.resolve(case.bodies["grain"].file) == tmp_path.resolve() / "grain.msh"
    assert case.mesh_cache_dir == tmp_path.resolve() / "cache"
    assert case.bodies["bottom"].dirichlet[0].ux == 0.0
    assert case.bodies["bottom"].dirichlet[0].amplitude is None
    assert case.platens["press"].unit_normal == (0.0, -1.0)
    law = case.laws["tuff"]
    assert isinstance(law, ElastoplasticLaw) and law.mu_broken == law.eta == 0.7
    assert law.compression.b3 == 0.0 and law.G_FN is None
    assert case.contacts["disks"].slave_ref == SurfaceRef("body", "top", "south")
    assert case.contacts["platen"].master_ref == SurfaceRef("platen", "press")
    assert case.contacts["platen"].algorithm == "modified"
    assert case.contacts["disks"].bond.tolerance == 0.0
    # loading defaults resolved
    assert case.loading.end_time == 2.0
    assert case.loading.max_step == pytest.approx(0.1)
    assert case.loading.min_step == pytest.approx(2e-6)
    assert case.solver.max_iterations == 25 and case.solver.linear_solver == "superlu"

    d = case_to_dict(case)
    json.dumps(d)  # JSON-serialisable
    assert list(d["bodies"]["top"])[0] == "type"
    text = dump_toml(d)
    again = write(tmp_path, text, "again.toml")
    assert case_to_dict(load_case(again)) == d
    assert tomllib.loads(text)["loading"]["end_time"] == 2.0


def test_models_are_frozen(full):
    case = load_case(full)
    with pytest.raises(Exception):  # noqa: B017 - pydantic's ValidationError
        case.bodies["top"].radius = 2.0


def test_minimal_case_defaults(tmp_path):
    case = load_case(write(tmp_path, MINIMAL))
    assert case.model.thickness == 1.0 and case.model.mesh_cache is None
    assert case.mesh_cache_dir is None
    assert case.loading.end_time == 1.0 and case.loading.max_step == pytest.approx(0.1)
    assert case.output.vtk and case.output.curve is None
    assert case.verification.hertz is None
    assert case.bodies["a"].center == (0.0, 0.0)


def test_int_accepted_for_float(tmp_path):
    case = load_case(write(tmp_path, MINIMAL))
    assert isinstance(case.bodies["a"].radius, float)


def test_case_from_dict(tmp_path):
    case = case_from_dict(tomllib.loads(MINIMAL), base_dir=tmp_path)
    assert case.path is None and case.base_dir == tmp_path.resolve()


def test_touching_disks_accepted(tmp_path):
    text = MINIMAL + '[bodies.b]\ntype = "disk"\nmaterial = "steel"\nradius = 1\nh = 0.2\n'
    p = write(tmp_path, text)
    load_case(p, ["bodies.b.center=[2, 0]"])
    load_case(p, ["bodies.b.center=[1.2, 1.6]"])  # |c| = 2.0 exactly (up to rounding)
    load_case(p, ["bodies.b.center=[2.3, 0]"])  # apart


def test_touching_disk_and_block_accepted(tmp_path):
    text = MINIMAL + (
        '[bodies.b]\ntype = "block"\nmaterial = "steel"\nwidth = 4\nheight = 1\n'
        "origin = [-2, -2]\nh = 0.5\n"
    )
    load_case(write(tmp_path, text))


# ---------------------------------------------------------------- unknown keys, types, values


def test_unknown_key_suggests(full):
    e = error(full, ["bodies.top.radus=1"])
    assert e.key == "bodies.top.radus"
    assert "unknown key 'radus'; did you mean 'radius'?" in str(e)


def test_unknown_top_level_section(full):
    e = error(full, ["bodys.x=1"])
    assert e.key == "bodys" and "did you mean 'bodies'" in str(e)


def test_key_of_other_union_member_is_unknown(full):
    e = error(full, ["bodies.base.radius=1"])
    assert e.key == "bodies.base.radius"
    assert "unknown key 'radius'" in str(e) and "'disk'" in str(e)


def test_union_tag_errors_name_type_key(full, tmp_path):
    e = error(full, ['bodies.top.type="disc"'])
    assert e.key == "bodies.top.type" and "did you mean 'disk'" in str(e)
    e = error(full, ['laws.pen.type="frictionles"'])
    assert e.key == "laws.pen.type" and "did you mean 'frictionless'" in str(e)
    p = write(tmp_path, MINIMAL.replace('type = "disk"\n', ""), "notype.toml")
    e = error(p)
    assert e.key == "bodies.a.type" and "missing" in str(e)


def test_union_member_error_path_has_no_tag(full):
    e = error(full, ["laws.tuff.compression.sigma_y=0"])
    assert e.key == "laws.tuff.compression.sigma_y" and "> 0" in str(e)
    e = error(full, ['bodies.base.width="wide"'])
    assert e.key == "bodies.base.width"


def test_wrong_type(full):
    e = error(full, ['bodies.top.radius="big"'])
    assert e.key == "bodies.top.radius" and "expected a number" in str(e)
    e = error(full, ["bodies.top.h=true"])
    assert e.key == "bodies.top.h" and "expected a number" in str(e)
    e = error(full, ["loading.steps=2.5"])
    assert e.key == "loading.steps" and "integer" in str(e)
    e = error(full, ['solver.line_search="yes"'])
    assert e.key == "solver.line_search"
    e = error(full, ["bodies.top.order=2.0"])
    assert e.key == "bodies.top.order"


def test_string_not_coerced_to_number(tmp_path):
    p = write(tmp_path, MINIMAL.replace("E = 2e11", 'E = "2e11"'))
    e = error(p)
    assert e.key == "materials.steel.E" and "string" in str(e)


def test_negative_radius_and_modulus(full):
    e = error(full, ["bodies.top.radius=-0.01"])
    assert e.key == "bodies.top.radius" and "> 0" in str(e)
    e = error(full, ["materials.tuff.E=-1"])
    assert e.key == "materials.tuff.E"
    e = error(full, ["materials.tuff.nu=0.5"])
    assert e.key == "materials.tuff.nu" and "< 0.5" in str(e)
    e = error(full, ["output.checkpoint_interval=-1"])
    assert e.key == "output.checkpoint_interval" and ">= 0" in str(e)


def test_nan_and_inf_rejected(full):
    e = error(full, ["materials.tuff.E=nan"])
    assert e.key == "materials.tuff.E" and "finite" in str(e)
    e = error(full, ["bodies.top.center=[0, inf]"])
    assert e.key == "bodies.top.center[1]" and "finite" in str(e)


def test_list_item_path(full):
    e = error(full, ["bodies.top.dirichlet.0.uy=nan"])
    assert e.key == "bodies.top.dirichlet[0].uy"


def test_dirichlet_needs_a_component(full):
    e = error(full, ['bodies.top.dirichlet=[{boundary = "north"}]'])
    assert e.key == "bodies.top.dirichlet[0]" and "ux" in str(e)


def test_literal_suggestion(full):
    e = error(full, ['contacts.platen.algorithm="twopass"'])
    assert e.key == "contacts.platen.algorithm" and "did you mean 'two_pass'" in str(e)


def test_case_name_pattern(full):
    e = error(full, ['case.name="a b"'])
    assert e.key == "case.name"


def test_point_must_be_a_pair(full):
    e = error(full, ["platens.press.point=[0, 1, 2]"])
    assert e.key == "platens.press.point"
    e = error(full, ["platens.press.normal=[0, 0]"])
    assert e.key == "platens.press.normal" and "non-zero" in str(e)


def test_exactly_one_shear_modulus(full, tmp_path):
    e = error(full, ["laws.tuff.G_FN={R = 1, m = 1, G_min = 1, F_reg = 1}"])
    assert e.key == "laws.tuff.G"
    p = write(tmp_path, FULL.replace("G = 1e9\n", ""), "nog.toml")
    assert error(p).key == "laws.tuff.G"
    case = load_case(p, ["laws.tuff.G_FN={R = 1, m = 1e8, G_min = 1e6, F_reg = 1e-3}"])
    assert case.laws["tuff"].G is None and case.laws["tuff"].G_FN.m == 1e8


def test_one_error_reported_with_count(full):
    e = error(full, ["bodies.top.radius=-1", "bodies.top.h=-1"])
    assert str(e).count("bodies.top") == 1 and "more problem" in str(e)


# ---------------------------------------------------------------- files


def test_missing_mesh_file(full, tmp_path):
    (tmp_path / "grain.msh").unlink()
    e = error(full)
    assert e.key == "bodies.grain.file" and "grain.msh" in str(e)


def test_mesh_file_relative_to_case_file(tmp_path, monkeypatch):
    sub = tmp_path / "sub"
    sub.mkdir()
    (sub / "grain.msh").write_text("")
    p = write(sub, FULL)
    monkeypatch.chdir(tmp_path)  # the cwd must not matter
    load_case("sub/case.toml")
    assert p.exists()


def test_malformed_toml_names_file_and_line(tmp_path):
    p = write(tmp_path, '[case]\nname = "x"\nfoo = = 1\n')
    e = error(p)
    assert e.key == str(p) and "line 3" in str(e)


def test_missing_case_file(tmp_path):
    e = error(tmp_path / "none.toml")
    assert "not found" in str(e) and e.key.endswith("none.toml")


# ---------------------------------------------------------------- geometry cross-checks


def test_overlapping_disks(full):
    e = error(full, ["bodies.bottom.center=[0, 0.015]"])
    assert e.key == "bodies.bottom" and "'top'" in str(e)


def test_disk_overlapping_block(full):
    e = error(full, ["bodies.base.origin=[-0.025, -0.015]"])
    assert e.key == "bodies.base" and "'bottom'" in str(e)


def test_disk_inside_block(tmp_path):
    text = MINIMAL + (
        '[bodies.b]\ntype = "block"\nmaterial = "steel"\nwidth = 10\nheight = 10\n'
        "origin = [-5, -5]\nh = 0.5\n"
    )
    assert error(write(tmp_path, text)).key == "bodies.b"


def test_overlapping_blocks(tmp_path):
    block = '[bodies.{n}]\ntype = "block"\nmaterial = "steel"\nwidth = 1\nheight = 1\nh = 0.5\n'
    text = MINIMAL + block.format(n="b") + "origin = [2, 0]\n" + block.format(n="c")
    p = write(tmp_path, text)
    assert error(p, ["bodies.c.origin=[2.5, 0.5]"]).key == "bodies.c"
    load_case(p, ["bodies.c.origin=[3, 0]"])  # sharing an edge is touching


def test_refine_checks(full):
    e = error(full, ["bodies.top.refine.0.h=1"])
    assert e.key == "bodies.top.refine[0].h"
    e = error(full, ["bodies.top.refine.0.point=[1, 1]"])
    assert e.key == "bodies.top.refine[0].point"


def test_arc_checks(full):
    e = error(full, ["bodies.top.arcs.1.end=225"])
    assert e.key == "bodies.top.arcs[1].end" and "zero length" in str(e)
    e = error(full, ['bodies.top.arcs.1.name="rest"'])
    assert e.key == "bodies.top.arcs[1].name" and "reserved" in str(e)
    e = error(full, ['bodies.top.arcs.1.name="north"'])
    assert e.key == "bodies.top.arcs[1].name" and "duplicate" in str(e)
    e = error(full, ['bodies.top.arcs.1.name="so.uth"'])
    assert e.key == "bodies.top.arcs[1].name"
    # wrapping and overlapping arcs are valid (the mesher handles both)
    case = load_case(full, ["bodies.top.arcs.1.start=330", "bodies.top.arcs.1.end=30"])
    assert arc_length(case.bodies["top"].arcs[1]) == pytest.approx(60.0)
    load_case(full, ["bodies.top.arcs.1.start=100", "bodies.top.arcs.1.end=200"])


# ---------------------------------------------------------------- references


def test_unknown_material(full):
    e = error(full, ['bodies.top.material="tuf"'])
    assert e.key == "bodies.top.material" and "did you mean 'tuff'" in str(e)


def test_unknown_law(full):
    e = error(full, ['contacts.disks.law="tuf"'])
    assert e.key == "contacts.disks.law" and "did you mean 'tuff'" in str(e)


def test_unknown_amplitude(full):
    e = error(full, ['bodies.top.dirichlet.0.amplitude="rmp"'])
    assert e.key == "bodies.top.dirichlet[0].amplitude" and "'ramp'" in str(e)
    e = error(full, ['platens.press.amplitude="nope"'])
    assert e.key == "platens.press.amplitude"


def test_unknown_boundary(full):
    e = error(full, ['bodies.top.dirichlet.0.boundary="nort"'])
    assert e.key == "bodies.top.dirichlet[0].boundary" and "'north'" in str(e)
    e = error(full, ['contacts.base.master="base.tpo"'])
    assert e.key == "contacts.base.master" and "'top'" in str(e)
    e = error(full, ['contacts.base.master="bsae.top"'])
    assert e.key == "contacts.base.master" and "unknown body" in str(e)
    # a mesh body's boundaries are checked when its mesh is read
    load_case(full, ['contacts.base.master="grain.anything"'])


def test_platen_cannot_be_slave(full):
    e = error(full, ['contacts.platen.slave="press"', 'contacts.platen.master="top.north"'])
    assert e.key == "contacts.platen.slave" and "slave" in str(e)


def test_slave_is_not_master(full):
    e = error(full, ['contacts.platen.master="top.north"'])
    assert e.key == "contacts.platen.master"


def test_platen_name_clash(full):
    e = error(full, ["platens.top={point = [0, 1], normal = [0, 1], length = 1}"])
    assert e.key == "platens.top"


def test_hertz_contact_reference(full):
    e = error(full, ['verification.hertz.contact="disk"'])
    assert e.key == "verification.hertz.contact"


def test_bond_needs_elastoplastic_law(full):
    e = error(full, ["contacts.platen.bond={radius_factor = 1}"])
    assert e.key == "contacts.platen.bond"


def test_amplitude_checks(full):
    assert error(full, ["loading.amplitudes.ramp=[[0, 0]]"]).key == "loading.amplitudes.ramp"
    assert error(full, ["loading.amplitudes.ramp=[[1, 0], [2, 1]]"]).key == (
        "loading.amplitudes.ramp[0]"
    )
    assert error(full, ["loading.amplitudes.ramp=[[0, 0], [0, 1]]"]).key == (
        "loading.amplitudes.ramp[1]"
    )


# ---------------------------------------------------------------- overrides


def test_override_float(full):
    case = load_case(full, ["bodies.top.radius=9.5e-3", "bodies.top.h=2e-3"])
    assert case.bodies["top"].radius == 9.5e-3 and case.bodies["top"].h == 2e-3


def test_override_list(full):
    case = load_case(full, ["bodies.top.center=[0, 0.0205]"])
    assert case.bodies["top"].center == (0.0, 0.0205)


def test_override_new_key_and_tables(full):
    case = load_case(
        full,
        [
            "solver.max_iterations=40",
            "case.description=a bare string",
            "materials.soft.E=1e6",
            "materials.soft.nu=0.3",
        ],
    )
    assert case.solver.max_iterations == 40
    assert case.case.description == "a bare string"
    assert case.materials["soft"].E == 1e6


def test_override_array_index(full):
    case = load_case(full, ["bodies.top.dirichlet.0.uy=-2e-4"])
    assert case.bodies["top"].dirichlet[0].uy == -2e-4
    case = load_case(full, ["loading.amplitudes.ramp.1=[3, 1]"])
    assert case.loading.end_time == 3.0


def test_override_does_not_mutate_input():
    data = tomllib.loads(MINIMAL)
    out = apply_overrides(data, ["bodies.a.radius=5"])
    assert data["bodies"]["a"]["radius"] == 1 and out["bodies"]["a"]["radius"] == 5


@pytest.mark.parametrize(
    "bad",
    [
        "bodies.top.radius",  # no '='
        "=1",  # no key
        "bodies..radius=1",  # empty segment
        "bodies.top.radius=",  # no value
        "bodies.top.dirichlet.5.uy=1",  # index out of range
        "bodies.top.dirichlet.x=1",  # array indexed by a name
        "bodies.top.radius.x=1",  # into a value
    ],
)
def test_override_bad_syntax(full, bad):
    e = error(full, [bad])
    assert e.key == "--set"


# ---------------------------------------------------------------- TOML writer


def test_dump_toml_round_trips_values():
    d = {
        "a": {"s": 'q"uo\\te\n', "f": 3e10, "i": 3, "b": False, "l": [[0.0, 1.5]], "n": None},
        "t": [{"x": 1}, {"x": 2, "sub": {"y": "z"}}],
        "weird key": {},
    }
    back = tomllib.loads(dump_toml(d))
    assert back == {
        "a": {"s": 'q"uo\\te\n', "f": 3e10, "i": 3, "b": False, "l": [[0.0, 1.5]]},
        "t": [{"x": 1}, {"x": 2, "sub": {"y": "z"}}],
        "weird key": {},
    }


def test_misspelt_required_key_reports_unknown_key_not_missing(tmp_path):
    p = write(tmp_path, MINIMAL.replace("radius = 1", "radus = 1"))
    e = error(p)
    assert e.key == "bodies.a.radus" and "did you mean 'radius'" in str(e)
