"""The compiled smoothers of `estimate` (sim.loop.smooth_run, on what the loop's filter
stored) against the package's numpy smoothers (estimation.urts_smoother, erts_smoother,
rts_smoother, themselves checked against FilterPy) run on the same filter output."""

from __future__ import annotations

import numpy as np
import pytest

from diffdrive.estimation import (
    angle_residual,
    circular_mean,
    erts_smoother,
    rts_smoother,
    unicycle_jacobian_state,
    unicycle_step,
    urts_smoother,
)
from diffdrive.logs.estimate import smooth
from diffdrive.logs.offline import run_filter
from diffdrive.logs.record import record_log
from diffdrive.models import wheels_to_body
from diffdrive.models.kinematics import arc_jacobians, arc_step
from diffdrive.scenario import load_scenario
from diffdrive.sim.build import robot_params


def _body(s, us):  # type: ignore[no-untyped-def]
    """The predict's body velocity: the wheel rates' (kinematic) or V̂ itself."""
    if s.robot.mode == "kinematic":
        return np.asarray(wheels_to_body(us, robot_params(s)))
    return us


@pytest.mark.parametrize(("name", "extra"), [
    ("pset-trial-5", []), ("pset-trial-5", ["estimation.pose_filter=ekf"]),
    ("paper-straight-ukf", []), ("paper-straight-ukf", ["estimation.pose_filter=ekf"])])
def test_the_compiled_smoothers_are_the_numpy_ones(name: str, extra: list[str]) -> None:
    s = load_scenario(name, ["duration=3", *extra])
    run = run_filter(record_log(s, 5), s)
    xs, Ps, Vs, PVs = smooth(run)
    ub = _body(s, run.us[0])[None]
    dt = s.dt
    if s.robot.mode == "kinematic":
        def f(x, u):  # type: ignore[no-untyped-def]
            return np.asarray(arc_step(x, u[:, 0], u[:, 1], dt))

        def F(x, u):  # type: ignore[no-untyped-def]
            return np.asarray(arc_jacobians(x, u[:, 0], u[:, 1], dt)[0])

        def fx(sig, dt_, u):  # type: ignore[no-untyped-def]
            n, S, _ = sig.shape
            r = np.repeat(u, S, axis=0)
            return arc_step(sig.reshape(n * S, 3), r[:, 0], r[:, 1], dt_).reshape(n, S, 3)
    else:
        def f(x, u):  # type: ignore[no-untyped-def]
            return np.asarray(unicycle_step(x, u, dt))

        def F(x, u):  # type: ignore[no-untyped-def]
            return np.asarray(unicycle_jacobian_state(x, u, dt))

        def fx(sig, dt_, u):  # type: ignore[no-untyped-def]
            n, S, _ = sig.shape
            return unicycle_step(sig.reshape(n * S, 3), np.repeat(u, S, axis=0),
                                 dt_).reshape(n, S, 3)
    if run.ekf:
        ref = erts_smoother(run.x, run.P, f, F, run.Qs, ub, residual_x=angle_residual(2))
    else:
        ref = urts_smoother(run.x, run.P, fx, run.points, dt, run.Qs, ub,
                            x_mean_fn=circular_mean(2), residual_x=angle_residual(2))
    np.testing.assert_allclose(xs, ref.x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(Ps, ref.P, rtol=0, atol=1e-11)
    assert np.max(np.abs(xs - run.x)) > 1e-4  # it smooths
    if run.V is not None:
        assert Vs is not None and PVs is not None
        tau = np.vstack([np.zeros((1, 2)), run.inputs])
        rv = rts_smoother(run.V[0], run.PV[0], np.eye(2), run.QV[0], run.BV, tau)
        np.testing.assert_allclose(Vs[0], rv.x, rtol=0, atol=1e-10)
        np.testing.assert_allclose(PVs[0], rv.P, rtol=0, atol=1e-12)
    else:
        assert Vs is None
