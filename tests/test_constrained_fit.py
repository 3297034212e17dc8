"""The constrained fit: the best volts the safety limits allow for a linear target."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from aoctl.control.constrained_fit import ConstrainedFit, constrained_lstsq
from drivers.mirror import ElectrodeLayout
from drivers.projection import project
from drivers.safety_limits import SafetyLimits

LAYOUT = ElectrodeLayout()
N = LAYOUT.n_electrodes
LIMITS = SafetyLimits(min_v=-200, max_v=250, max_neighbour_delta_v=120, max_step_v=30, step_interval_s=0)
PAIRS = np.array(LAYOUT.neighbours)


def test_constrained_fit_on_two_electrodes_is_the_exact_optimum():
    limits = SafetyLimits(min_v=-300, max_v=300, max_neighbour_delta_v=200)
    # |v - (100, -150)|^2 with v0 - v1 <= 200: each moves 25 V towards the other
    v = constrained_lstsq(np.eye(2), np.array([100.0, -150.0]), limits, np.array([[0, 1]]))
    assert np.allclose(v, [75.0, -125.0], atol=0.01)
    # and a box limit on one: v0 at 300, v1 as close to its target as the pair allows
    v = constrained_lstsq(np.eye(2), np.array([400.0, 50.0]), limits, np.array([[0, 1]]))
    assert np.allclose(v, [300.0, 100.0], atol=0.01)


@pytest.mark.slow  # seconds: the README's command stays under 3 min
@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_constrained_fit_is_allowed_and_no_allowed_direction_improves_it(seed):
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(80, N)) @ np.diag(np.geomspace(1, 0.02, N))  # ill-conditioned, like a mirror
    target = a @ rng.normal(0, 400, N)  # asks for far more than the limits allow
    v = constrained_lstsq(a, target, LIMITS, PAIRS)
    assert LIMITS.violations(v, PAIRS) is None

    def cost(x):
        return float(np.sum((a @ x - target) ** 2))

    # convex problem: v is optimal iff no step towards another allowed point lowers the cost
    for _ in range(20):
        p = project(LIMITS, rng.normal(0, 150, N), PAIRS)
        for t in (1e-3, 1e-2, 0.1):
            assert cost(v + t * (p - v)) >= cost(v) * (1 - 1e-5)


def test_a_reused_fit_gives_the_same_answer_as_a_fresh_one():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(60, N))
    fit = ConstrainedFit(a, LIMITS, PAIRS)
    for _ in range(3):
        target = a @ rng.normal(0, 300, N)
        warm = fit.solve(target, iterations=4000, tolerance=1e-6)
        cold = constrained_lstsq(a, target, LIMITS, PAIRS, iterations=4000, tolerance=1e-6)
        warm_cost, cold_cost = (float(np.sum((a @ v - target) ** 2)) for v in (warm, cold))
        assert abs(warm_cost - cold_cost) <= 1e-3 * cold_cost
