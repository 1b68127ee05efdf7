"""Verification ladder rung 3: the contact patch test (DESIGN 4).

Two flat blocks with non-matching, non-uniform P1 meshes; the lower one rests on rollers,
the upper one is pushed down uniformly; frictionless penalty contact. The exact solution is
a uniform uniaxial stress state, with a uniform contact pressure and a uniform penetration.

* ``modified`` (area-split one-pass) reproduces it to round-off;
* the classical one-pass NTS does not (its reactions on the master nodes are not the
  consistent nodal forces of a uniform pressure), nor does the two-pass with penalty.
"""

import numpy as np
import pytest
import skfem

from fem_contact.kernels.laws import FrictionlessPenalty
from fem_contact.kernels.newton import NewtonOptions
from fem_contact.model.bodies import ElasticBody
from fem_contact.model.scene import Prescribed, Scene
from fem_contact.orchestration.stepping import StepOptions, Stepper

E, NU = 1.0e9, 0.3


def _block(xs, ys):
    m = skfem.MeshTri.init_tensor(np.asarray(xs), np.asarray(ys))
    y0, y1 = min(ys), max(ys)
    return m.with_boundaries({
        "bottom": lambda x: np.isclose(x[1], y0),
        "top": lambda x: np.isclose(x[1], y1),
        "left": lambda x: np.isclose(x[0], 0.0),
    })


def run_patch(algorithm, strain=-1e-3):
    xs_lo = np.array([0.0, 0.13, 0.31, 0.47, 0.68, 0.81, 1.0])
    xs_up = np.array([0.0, 0.09, 0.22, 0.4, 0.55, 0.61, 0.77, 0.93, 1.0])
    lower = ElasticBody(_block(xs_lo, [0.0, 0.2, 0.5]), E, NU, 1.0, 1, "lower")
    upper = ElasticBody(_block(xs_up, [0.5, 0.8, 1.0]), E, NU, 1.0, 1, "upper")
    sc = Scene(bodies=[lower, upper], body_names=["lower", "upper"])
    sc.finalise()
    law = FrictionlessPenalty(E_n=1e3 * E)
    if algorithm == "two_pass":
        sc.add_contact("c1", law, ("upper", "bottom"), ("lower", "top"), algorithm="one_pass",
                       weight=0.5, search_distance=0.05)
        sc.add_contact("c2", law, ("lower", "top"), ("upper", "bottom"), algorithm="one_pass",
                       weight=0.5, search_distance=0.05)
    else:
        sc.add_contact("c", law, ("upper", "bottom"), ("lower", "top"), algorithm=algorithm,
                       search_distance=0.05)
    bo = sc.body_offset
    lo_b = lower.dirichlet_dofs("bottom", 1) + bo[0]
    lo_l = lower.dirichlet_dofs("left", 0) + bo[0]
    up_t = upper.dirichlet_dofs("top", 1) + bo[1]
    up_l = upper.dirichlet_dofs("left", 0) + bo[1]
    d = strain * 1.0  # total height 1
    presc = [Prescribed("lb", lo_b, np.zeros(len(lo_b)), None),
             Prescribed("ll", lo_l, np.zeros(len(lo_l)), None),
             Prescribed("ul", up_l, np.zeros(len(up_l)), None),
             Prescribed("ut", up_t, np.full(len(up_t), d), lambda t: t)]
    st = Stepper(sc, presc, NewtonOptions(rtol=1e-12, atol=0.0),
                 StepOptions(end_time=1.0, dt0=1.0, dt_max=1.0))
    res = st.run()
    assert res.status == "completed"
    U = res.U
    pd = [i.point_data(U) for i in sc.interfaces]
    sig = np.concatenate([p["sigma_n"] for p in pd if p is not None])
    syy = np.concatenate([b.stress(U[sc.body_dofs(n)])["sigma_yy"]
                          for b, n in zip(sc.bodies, sc.body_names, strict=True)])
    return sig, syy


def _spread(a):
    return (a.max() - a.min()) / abs(a.mean())


def test_modified_nts_passes_patch_test():
    sig, syy = run_patch("modified")
    assert _spread(sig) < 1e-9
    assert _spread(syy) < 1e-9
    # the transmitted pressure is the bodies' stress (contact compliance in series)
    assert sig.mean() == pytest.approx(-syy.mean(), rel=1e-9)


@pytest.mark.parametrize("algorithm", ["one_pass", "two_pass"])
def test_classical_nts_fails_patch_test(algorithm):
    """Documented failure: non-uniform stresses of the order of percent."""
    sig, syy = run_patch(algorithm)
    assert _spread(syy) > 1e-3
