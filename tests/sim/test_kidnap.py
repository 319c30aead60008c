"""The kidnapped-robot fault (``robot.faults.kidnap``): the true pose jumps by (dx, dy, dθ) at
the first step with t_k ≥ t, checked against the same run without the fault in closed form."""

from __future__ import annotations

import math

import numpy as np

from diffdrive.scenario.loader import load_scenario
from diffdrive.sim.build import kidnaps
from diffdrive.sim.engine import simulate


def _pose(r) -> np.ndarray:  # (T + 1, 3) of the first kept member
    tr = r.trajectories
    return np.column_stack([tr["x"][:, 0], tr["y"][:, 0], tr["theta"][:, 0]])


def test_the_jump_lands_on_the_first_step_at_or_after_t_and_is_exact() -> None:
    """Closed loop on the estimate (paper-straight-ukf): before the kidnap's step k (t_k the
    first t_k ≥ t = 2.005 s, so k = 201 at dt = 0.01) both runs are the same bits; the pose at
    t_k is the unkidnapped one plus the jump, to rounding; the estimate at t_k is unmoved."""
    jump = (0.3, -0.2, 0.4)
    base = load_scenario("paper-straight-ukf", ["duration=3"])
    kid = load_scenario("paper-straight-ukf", ["duration=3", "robot.faults.kidnap=[{t=2.005, "
                                               f"dx={jump[0]}, dy={jump[1]}, dtheta={jump[2]}}}]"])
    ra, rb = simulate(base, [3]), simulate(kid, [3])
    a, b = _pose(ra), _pose(rb)
    k = 201
    assert (k - 1) * 0.01 < 2.005 <= k * 0.01
    assert np.array_equal(a[:k], b[:k])
    assert np.allclose(b[k] - a[k], jump, rtol=0.0, atol=1e-12)
    assert ra.trajectories["x_hat"][k, 0] == rb.trajectories["x_hat"][k, 0]
    assert not np.allclose(b[k + 1] - a[k + 1], jump, atol=1e-6)  # the loop reacts after it


def test_after_the_jump_an_open_loop_run_is_the_rigid_motion_of_the_other() -> None:
    """Open loop (pset-trial-5's wheel-rate spiral, kinematic, exact arc): the commands and the
    plant's noise do not depend on the pose, so from the jump on the kidnapped trajectory is
    the unkidnapped one turned by dθ about the pose at the jump and moved by (dx, dy):
    p'(t) = p(t_j) + (dx, dy) + R(dθ)(p(t) − p(t_j)), θ'(t) = θ(t) + dθ."""
    dx, dy, dth = 0.4, -0.3, 0.7
    big = ["arena.width=100", "arena.height=100"]  # walls far away: nothing stops either run
    base = load_scenario("pset-trial-5", big)
    kid = load_scenario("pset-trial-5", big + [
        f"robot.faults.kidnap=[{{t=4.0, dx={dx}, dy={dy}, dtheta={dth}}}]"])
    a, b = _pose(simulate(base, [11])), _pose(simulate(kid, [11]))
    j = 40  # t_40 = 4.0 s
    assert np.array_equal(a[:j], b[:j])
    c, s = math.cos(dth), math.sin(dth)
    rel = a[j:, :2] - a[j, :2]
    want = a[j, :2] + (dx, dy) + rel @ np.array([[c, s], [-s, c]])
    assert np.max(np.abs(b[j:, :2] - want)) < 1e-12
    assert np.max(np.abs(b[j:, 2] - (a[j:, 2] + dth))) < 1e-12


def test_kidnaps_fall_on_the_first_step_at_or_after_t() -> None:
    """build.kidnaps: each kidnap at the step k with t_(k−1) < t ≤ t_k (the loop's products
    k dt); two on one step add up."""
    s = load_scenario("pset-trial-5", [
        "robot.faults.kidnap=[{t=2.05, dx=0.1, dy=0.2}, {t=2.01, dx=0.01, dy=0.0, dtheta=0.5}, "
        "{t=7.3, dx=-0.1, dy=0.0}, {t=0.0, dx=0.0, dy=0.1}]"])
    got = kidnaps(s)
    assert sorted(got) == [0, 21, 73]  # t_21 = 2.1 s takes 2.01 and 2.05; 73 × 0.1 ≥ 7.3
    assert np.allclose(got[21], (0.11, 0.2, 0.5)) and got[73] == (-0.1, 0.0, 0.0)
    for t, k in ((2.05, 21), (7.3, 73), (0.0, 0)):
        assert (k - 1) * s.dt < t <= k * s.dt


def test_a_kidnap_at_the_start_moves_the_first_row() -> None:
    """t = 0: the start itself is moved (the estimate, drawn about the nominal start, not)."""
    base = load_scenario("paper-straight-ukf", ["duration=0.1"])
    kid = load_scenario("paper-straight-ukf", ["duration=0.1",
                                               "robot.faults.kidnap=[{t=0.0, dx=0.5, dy=0.0}]"])
    a, b = _pose(simulate(base, [2])), _pose(simulate(kid, [2]))
    assert np.allclose(b[0] - a[0], (0.5, 0.0, 0.0), atol=1e-15)


def test_a_users_plant_with_a_kidnap_is_one_error() -> None:
    """A user's plant keeps its own state, which the loop cannot move: refused, by name in the
    scenario (schema) and when handed to simulate as a component."""
    import pytest

    from diffdrive.components import ComponentError
    from tests.sim.test_python_loop import KINEMATIC, ArcPlant

    s = load_scenario("paper-circle", KINEMATIC + [
        "duration=1", "robot.faults.kidnap=[{t=0.5, dx=0.1, dy=0.0}]"])
    with pytest.raises(ComponentError, match="robot.faults.kidnap with a user's plant"):
        simulate(s, components={"plant": ArcPlant})
