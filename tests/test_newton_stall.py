"""NewtonOptions.ls_stall: an attempt whose line search keeps taking tiny steps with no
contact state change is given up early (the stepper then cuts back)."""

import numpy as np
import pytest
import scipy.sparse as sp

from fem_contact.kernels.newton import NewtonOptions, newton, newton_path


def _kinked(changes=0):
    """|R| = 1 + 1e3 |u| with a tangent of -1e-3: every Newton step overshoots the kink
    at u = 0 by a factor of 1e6, and no step of the line search reduces |R|."""

    def fun(u, tangent=True):
        R = np.array([1.0 + 1e3 * abs(u[0])])
        K = sp.csr_matrix(np.array([[-1e-3]])) if tangent else None
        return R, K, {"changes": changes}

    return fun


@pytest.mark.parametrize("n", [1, 2, 3])
def test_newton_gives_up_after_ls_stall_short_steps(n):
    res = newton(_kinked(), np.zeros(1), NewtonOptions(ls_stall=n))
    assert not res.converged
    assert res.reason.startswith("line search stalled")
    assert res.iterations == n
    assert all(r["alpha"] <= 1 / 16 for r in res.rows[:-1])


def test_newton_without_ls_stall_iterates_until_the_stagnation_test():
    res = newton(_kinked(), np.zeros(1), NewtonOptions())
    assert not res.converged
    assert not res.reason.startswith("line search stalled")
    assert res.iterations >= NewtonOptions().stall_after


def test_contact_state_changes_keep_newton_going():
    # while contacts change state, short steps are how the active set settles
    res = newton(_kinked(changes=3), np.zeros(1), NewtonOptions(ls_stall=2))
    assert not res.reason.startswith("line search stalled")
    assert res.iterations > 2


def test_a_converging_newton_is_not_stopped():
    def fun(u, tangent=True):  # smooth, converges from far with full steps
        R = np.array([np.arctan(u[0] - 0.3)])
        K = sp.csr_matrix(np.array([[1.0 / (1.0 + (u[0] - 0.3) ** 2)]])) if tangent else None
        return R, K, {}

    res = newton(fun, np.array([0.5]), NewtonOptions(ls_stall=1))
    assert res.converged
    assert res.u[0] == pytest.approx(0.3, abs=1e-9)


def test_newton_path_gives_up_too():
    base = _kinked()

    def fun(u, t, tangent=True):
        R, K, info = base(u, tangent)
        return R, K, (np.array([1e-3]) if tangent else None), info

    def constraint(u, t):  # the load factor is held: g = t - 1
        return t - 1.0, np.zeros(1), 1.0

    res = newton_path(fun, constraint, np.zeros(1), 1.0, NewtonOptions(ls_stall=2))
    assert not res.converged
    assert res.reason.startswith("line search stalled")
    assert res.iterations == 2
