"""The stepper's prescribed values and external forces: what each evaluation reads.

Without force-controlled DOFs (the macro specimen, displacement control) the stepper skips
the external forces altogether (a shared read-only zero vector, nothing gathered from it
or subtracted); these tests pin that it changes no number, and that the prescribed values
still follow their definition where prescriptions share DOFs.
"""

from pathlib import Path

import numpy as np
import pytest

from fem_contact.interfaces.config import load_case
from fem_contact.model.scene import Prescribed
from fem_contact.orchestration.build import build
from fem_contact.orchestration.stepping import Stepper

CASES = Path(__file__).parents[1] / "cases"


@pytest.fixture(scope="module")
def block():
    return build(load_case(CASES / "uniform_block.toml"))


def _stepper(b, prescribed=None, loads=()):
    return Stepper(b.scene, b.prescribed if prescribed is None else prescribed, b.newton,
                   b.steps, loads=loads)


def test_prescribed_values_follow_the_prescriptions_in_order(block):
    """Two prescriptions on shared DOFs: the later one sets them, as assigning each
    prescription's values in turn into a vector of all DOFs and gathering the fixed ones."""
    presc = list(block.prescribed)
    p0 = presc[-1]
    shared = np.asarray(p0.dofs)[: max(1, len(p0.dofs) // 2)]
    presc.append(Prescribed("again", shared, np.linspace(1.0, 2.0, len(shared)) * 1e-7,
                            lambda t: 3.0 * t * t))
    st = _stepper(block, presc)
    for t in (0.0, 0.3, 0.7, 1.0):
        Ud = np.zeros(block.scene.n_dofs)
        for p in presc:
            Ud[p.dofs] = p.ref * (1.0 if p.amplitude is None else float(p.amplitude(t)))
        np.testing.assert_array_equal(st.prescribed_values(t), Ud[st.fixed])
        np.testing.assert_array_equal(st.prescribed_values(t), Ud[st.fixed])  # (memo)


def test_without_loads_the_forces_are_one_read_only_zero_vector(block):
    st = _stepper(block)
    F = st.external_forces(0.5)
    assert not F.any() and F.shape == (block.scene.n_dofs,)
    assert st.external_forces(0.7) is F
    with pytest.raises(ValueError):
        F[0] = 1.0  # a caller that wrote into it would change every later step's forces
    dUd, dF = st._rates(0.5)
    assert dF is F
    assert dUd.any()


# path following through a snap-back (the load factor falls: the rates are taken
# backwards), as tests/test_path_following.py's softening block
SNAP_BACK = ["materials.grain.E=3e9",
             "loading.amplitudes.programme=[[0.0,0.0],[1.0,-60.0]]",
             'solver.path={method="indirect",control={"glue.opening"=1.0}}']


@pytest.mark.parametrize("sets", [[], SNAP_BACK], ids=["load control", "path following"])
def test_a_load_of_zero_gives_the_same_run_as_none(block, sets):
    """The same uniform block with a force-controlled DOF of zero force (the general path:
    forces gathered, subtracted, their rate differenced) and without any: the same
    displacements and iterations, bit for bit."""
    dof = int(_stepper(block).free[0])
    zero_load = Prescribed("zero", np.array([dof]), np.array([0.0]), lambda t: t)
    runs = []
    for loads in ((), (zero_load,)):
        b = build(load_case(CASES / "uniform_block.toml", sets))  # (a scene keeps its history)
        res = _stepper(b, loads=loads).run()
        assert res.status == "completed"
        assert (res.path_from_step is not None) == bool(sets)
        runs.append(res)
    assert runs[0].iterations == runs[1].iterations > 0
    np.testing.assert_array_equal(runs[0].U, runs[1].U)


def test_a_load_moves_its_dof_and_has_its_rate(block):
    st = _stepper(block)
    dof = int(st.free[0])
    load = Prescribed("push", np.array([dof]), np.array([2.0]), lambda t: t)
    st = _stepper(block, loads=(load,))
    F = st.external_forces(0.25)
    assert F[dof] == 0.5 and np.count_nonzero(F) == 1
    _, dF = st._rates(0.25)
    assert dF[dof] == pytest.approx(2.0, rel=1e-9)


def test_the_noise_floor_is_the_largest_displacement_magnitude(block):
    st = _stepper(block)
    kmax = float(np.abs(block.scene.K_bodies.diagonal()).max())
    eps = np.finfo(float).eps
    U = np.array([1.0, -3.0, 2.0])
    assert st._noise_floor(U) == 100.0 * eps * kmax * 3.0
    assert st._noise_floor(-U) == 100.0 * eps * kmax * 3.0
    assert st._noise_floor(np.zeros(0)) == 0.0
    assert np.isnan(st._noise_floor(np.array([1.0, np.nan, -5.0])))
