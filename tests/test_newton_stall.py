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


def _counted(fun):
    calls = []

    def f(*a, **k):
        calls.append(k.get("tangent", a[-1] if isinstance(a[-1], bool) else True))
        return fun(*a, **k)

    return f, calls


def test_a_hopeless_line_search_stops_at_ls_stall_alpha():
    """With ls_giveup (and ls_stall) on, a line search with no trial below the start stops at
    ls_stall_alpha (1/16: 4 trials) instead of halving on to 1/256 (8 trials); the step it
    takes and the stall decision are the same, with fewer residual evaluations."""
    f_on, on = _counted(_kinked())
    res_on = newton(f_on, np.zeros(1), NewtonOptions(ls_stall=2, ls_giveup=True))
    f_off, off = _counted(_kinked())
    res_off = newton(f_off, np.zeros(1), NewtonOptions(ls_stall=2))
    assert res_on.iterations == res_off.iterations == 2
    assert [r["alpha"] for r in res_on.rows[:-1]] == [1 / 16, 1 / 16]
    assert [r["alpha"] for r in res_off.rows[:-1]] == [1 / 256, 1 / 256]  # off by default
    # first evaluation, then per iteration: the full step, the trials, a new tangent
    assert len(on) == 1 + 2 * (1 + 4 + 1)
    assert len(off) == 1 + 2 * (1 + 8 + 1)


def test_the_rule_leaves_a_line_search_that_finds_a_decrease():
    """A residual that decreases at 1/8 of the Newton step: found and taken as before; a
    decrease only below 1/16 would not be looked for (the stall rule counts such a step as
    short either way)."""
    def fun(u, tangent=True):  # |R| falls up to u = 0.5, rises steeply beyond
        x = u[0]
        R = np.array([1.0 - x if x <= 0.5 else 0.5 + 100.0 * (x - 0.5)])
        K = sp.csr_matrix(np.array([[-1.0 / 3.2]])) if tangent else None  # du = 3.2
        return R, K, {"changes": 0}

    res = newton(fun, np.zeros(1), NewtonOptions(ls_stall=2, ls_giveup=True, max_iterations=1))
    assert res.rows[0]["alpha"] == 1 / 8
