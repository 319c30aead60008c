"""Speed of `fit` (issue 14): candidate evaluations per second of the batched offline filter
against a FilterPy loop over candidates, and a 4-parameter fit on a 10 000-step log.

The log is paper-straight-ukf over 100 s (10 000 steps, dt = 0.01): 100 Hz encoders, a 10 Hz
pose sensor, torques in. One candidate evaluation is one pass of the velocity KF and the pose
UKF over the whole log with that candidate's noise. The FilterPy loop is what a user would
write without batching: for each candidate, FilterPy's KalmanFilter on V and
UnscentedKalmanFilter on the pose, the same models (Euler unicycle, midpoint V̂ input,
Q = G P_V Gᵀ + Q_p).

    python benchmarks/fit_speed.py [--steps 10000] [--fit] [--set KEY=VALUE ...]

``--set`` records the log with other noise (the fit then starts from 3× the model's values
all the same): a fit's time should not depend on where the truth lies.
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np

from diffdrive.logs.fit import fit_noise
from diffdrive.logs.offline import run_filter, scenario_noise
from diffdrive.logs.record import record_log
from diffdrive.models.dynamics import input_matrix
from diffdrive.scenario import load_scenario
from diffdrive.sim.build import robot_params

PARAMS = ["robot.torque_noise_std", "sensors.encoders.sigma_v", "sensors.encoders.sigma_omega",
          "sensors.pose.sigma_xy"]


def filterpy_candidate(log, s, sig: dict[str, float]) -> float:  # type: ignore[no-untyped-def]
    """One candidate with FilterPy: its innovation log-likelihood."""
    from filterpy.kalman import KalmanFilter, MerweScaledSigmaPoints, UnscentedKalmanFilter

    dt, p, e = s.dt, robot_params(s), s.estimation
    MB = input_matrix(p)
    kf = KalmanFilter(2, 2)
    kf.x, kf.P, kf.H = np.zeros(2), np.eye(2) * e.initial_variance_floor, np.eye(2)
    kf.R = np.diag([sig["sensors.encoders.sigma_v"] ** 2,
                    sig["sensors.encoders.sigma_omega"] ** 2])
    kf.Q = dt ** 2 * MB @ MB.T * sig["robot.torque_noise_std"] ** 2 + 1e-9 * np.eye(2)

    def fx(x, dt, u):  # type: ignore[no-untyped-def]
        return np.array([x[0] + dt * u[0] * math.cos(x[2]), x[1] + dt * u[0] * math.sin(x[2]),
                         x[2] + dt * u[1]])

    def resid(a, b):  # type: ignore[no-untyped-def]
        d = a - b
        d[2] = (d[2] + math.pi) % (2 * math.pi) - math.pi
        return d

    ukf = UnscentedKalmanFilter(3, 3, dt, lambda x: x, fx,
                                MerweScaledSigmaPoints(3, e.alpha, e.beta, e.kappa),
                                residual_x=resid, residual_z=resid)
    ukf.x = np.asarray(s.robot.initial_pose, float)
    var0 = np.asarray(s.robot.initial_pose_std) ** 2 + np.asarray(e.initial_error_std) ** 2
    ukf.P = np.diag(np.maximum(var0, e.initial_variance_floor))
    ukf.R = np.diag([sig["sensors.pose.sigma_xy"] ** 2] * 2 + [s.sensors.pose.sigma_theta ** 2])
    qp = np.diag(np.asarray(e.process_pose_std, float) ** 2)
    ll = 0.0
    enc, pose = log.readings["encoders"], log.readings["pose"]
    for k in range(log.steps):
        V0 = kf.x.copy()
        kf.predict(u=None)
        kf.x = kf.x + MB @ log.inputs[k] * dt
        if np.isfinite(enc[k + 1]).all():
            kf.update(enc[k + 1])
            ll += kf.log_likelihood
        u = 0.5 * (V0 + kf.x)
        th = ukf.x[2]
        G = dt * np.array([[math.cos(th), 0], [math.sin(th), 0], [0, 1]])
        ukf.Q = G @ kf.P @ G.T + qp
        ukf.predict(u=u)
        if np.isfinite(pose[k + 1]).all():
            ukf.update(pose[k + 1])
            ll += ukf.log_likelihood
    return ll


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=10_000)
    ap.add_argument("--fit", action="store_true", help="also time the 4-parameter fit")
    ap.add_argument("--filterpy", type=int, default=2, help="FilterPy candidates to time")
    ap.add_argument("--method", default="newton", choices=("newton", "lbfgs"))
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="record the log with these changes to the scenario")
    a = ap.parse_args()
    s = load_scenario("paper-straight-ukf", [f"duration={a.steps * 0.01}"])
    log = record_log(load_scenario("paper-straight-ukf", [f"duration={a.steps * 0.01}",
                                                          *a.set]))
    base = scenario_noise(s)
    import numba

    out: dict[str, object] = {"steps": log.steps, "recorded_with": a.set,
                              "cpu_threads": numba.get_num_threads()}
    for M in (1, 9, 64, 256):
        noise = {n: base[n] * np.exp(np.random.default_rng(M).normal(0, 0.3, M))
                 for n in PARAMS}
        t0 = time.perf_counter()
        run_filter(log, s, noise, M, keep=False)
        el = time.perf_counter() - t0
        out[f"batched_M{M}_evals_per_s"] = round(M / el, 3)
    t0 = time.perf_counter()
    for i in range(a.filterpy):
        filterpy_candidate(log, s, {n: base[n] * (1 + 0.1 * i) for n in PARAMS})
    out["filterpy_loop_evals_per_s"] = round(a.filterpy / (time.perf_counter() - t0), 3)
    if a.fit:
        t0 = time.perf_counter()
        f = fit_noise(log, s, PARAMS, {n: base[n] * 3 for n in PARAMS}, method=a.method)
        out["fit_4_params_s"] = round(time.perf_counter() - t0, 1)
        out["fit_evaluations"] = f.evaluations
        out["fit_method"], out["fit_message"] = a.method, f.message
        out["fit"] = f.table()
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
