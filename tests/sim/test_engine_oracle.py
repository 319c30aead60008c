"""The engine against the independent oracle (tests/oracle/loop.py), member by member.

Every channel of every kept member, every metric and every status of ``simulate`` is compared
with a plain-Python run of docs/step.md that shares no code with the package.

How a channel is compared: the normalised error of a channel is max_k |engine_k − oracle_k|
divided by max_k |oracle_k| (its scale over the run; 1e-300 if the channel is identically 0;
√(P_ii P_jj) for an off-diagonal P_ij), over the recorded steps k = 0 … end step of the member.
Rows after a member stopped are not compared: docs/step.md does not say what they hold (the
engine keeps writing rows from the frozen state; the oracle writes NaN). Metrics are compared
relatively, |a − b| ≤ tol · max(|b|, 1e-12); counts, statuses and steps_run exactly.

Why the tolerances differ: true-state loops are a few dozen flops per step, and agree to a few
ulps (1e-12 with margin). The UKF with α = 1e-3 has W_i ≈ 1.7e5 and W_c0 ≈ −1e6: the last bit of
a propagated sigma point becomes ~1e-11 of the mean, and a closed loop feeds that back through the
controller; over a couple of hundred steps this grows to ~1e-9 of a channel's scale, and to
~1e-7 on NEES, whose inverse of P amplifies it further. The observed worst cases are quoted in
each test; tolerances sit a little above them.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from oracle.loop import CHANNELS, EST_CHANNELS, run_oracle

from diffdrive.scenario import load_scenario
from diffdrive.sim.engine import simulate

# Off-diagonal covariances pass through zero; their error is judged against √(P_ii P_jj).
OFF_DIAGONAL = {"P_xy": ("P_xx", "P_yy"), "P_xtheta": ("P_xx", "P_thth"),
                "P_ytheta": ("P_yy", "P_thth")}
COUNT_METRICS = ("steps_run", "covariance_repairs", "dropouts", "outliers_injected",
                 "gate_rejections")


def agreement(scn: Any, seeds: list[int], initial_poses: np.ndarray | None = None
              ) -> tuple[dict[str, float], list[str]]:
    """Run engine and oracle on ``seeds``; return the worst error per channel and metric, and
    the structural disagreements (status, missing channels, values after a stop, counts).

    A channel's error is normalised by its scale (module doc); a metric's is relative. The
    worst error's member and first step above 1e-14 go into ``where[name]``.
    """
    res = simulate(scn, seeds=seeds, initial_poses=initial_poses)
    worst: dict[str, float] = {}
    hard: list[str] = []
    where.clear()
    channels = CHANNELS + (EST_CHANNELS if scn.estimation.enabled else ())
    kept = [int(i) for i in res.kept]
    assert kept == list(range(len(seeds))), f"expected every member kept, got {kept}"
    for j, i in enumerate(kept):
        o = run_oracle(scn, seeds[i], None if initial_poses is None else initial_poses[i])
        tag = f"seed {seeds[i]}"
        if str(res.status[i]) != o["status"]:
            hard.append(f"{tag}: status engine {res.status[i]!r} oracle {o['status']!r}")
        e = o["end_step"]
        for c in channels:
            if c not in res.trajectories:
                hard.append(f"{tag}: channel {c} missing from the engine")
                continue
            a = np.asarray(res.trajectories[c][:, j], float)
            b = o["traj"][c]
            if c in OFF_DIAGONAL:  # a covariance is judged against its diagonal
                d1, d2 = OFF_DIAGONAL[c]
                scale = float(np.max(np.sqrt(o["traj"][d1][:e + 1] * o["traj"][d2][:e + 1])))
            else:
                scale = max(float(np.max(np.abs(b[:e + 1]))), 1e-300)
            err = np.abs(a[:e + 1] - b[:e + 1]) / scale
            err[np.isnan(a[:e + 1]) & np.isnan(b[:e + 1])] = 0.0
            err[np.isnan(err)] = np.inf
            if err.max() > worst.get(c, -1.0):
                worst[c] = float(err.max())
                k = int(np.argmax(err > 1e-14)) if np.any(err > 1e-14) else 0
                where[c] = (f"{tag}, first > 1e-14 at step {k} (engine {a[k]!r}, oracle "
                            f"{b[k]!r})")
        for name, val in o["metrics"].items():
            if name not in res.metrics:
                hard.append(f"{tag}: metric {name} missing from the engine")
                continue
            got = float(res.metrics[name][i])
            if name in COUNT_METRICS:
                if got != val:
                    hard.append(f"{tag}: {name} engine {got} oracle {val}")
                continue
            if math.isnan(val) or math.isnan(got):
                rel = 0.0 if (math.isnan(val) and math.isnan(got)) else math.inf
            else:
                rel = abs(got - val) / max(abs(val), 1e-12)
            if rel > worst.get(name, -1.0):
                worst[name] = rel
                where[name] = f"{tag} (engine {got!r}, oracle {val!r})"
    return worst, hard


where: dict[str, str] = {}

# Metrics that are small differences of large channels (x̂ − x ~ mm against x ~ m) or pass
# through P⁻¹: relative to themselves they carry the channels' error times scale / value.
ESTIMATION_METRICS = ("rmse_estimation_position_m", "max_estimation_position_error_m",
                      "rmse_estimation_heading_rad", "nees_mean", "nis_mean")


def check(scn: Any, seeds: list[int], tol: float, metric_tol: float | None = None,
          channel_tol: dict[str, float] | None = None,
          initial_poses: np.ndarray | None = None) -> None:
    """Assert agreement: every channel within ``tol`` (or its ``channel_tol``), every metric
    within ``metric_tol`` (default ``tol``; the estimation metrics within channel_tol's
    "estimation_metrics" entry if given), and no structural disagreement."""
    channel_tol = channel_tol or {}
    metric_tol = tol if metric_tol is None else metric_tol
    worst, hard = agreement(scn, seeds, initial_poses)
    bad = list(hard)
    for name, err in worst.items():
        if name in CHANNELS or name in EST_CHANNELS:
            t = channel_tol.get(name, tol)
        elif name in ESTIMATION_METRICS:
            t = channel_tol.get("estimation_metrics", metric_tol)
        else:
            t = metric_tol
        if not err <= t:
            bad.append(f"{name}: error {err:.3e} > {t:g}; {where[name]}")
    assert not bad, "engine and oracle disagree:\n" + "\n".join(bad[:40])


def scenario(name: str, *overrides: str) -> Any:
    return load_scenario(name, list(overrides))


# --------------------------------------------------------------------------------------------
# true-state loops: a few ulps
# --------------------------------------------------------------------------------------------

def test_true_state_straight_with_torque_noise_and_slip():
    """paper-straight, τ_d σ = 0.2 and 1 % slip, RK4, 3 s × 4 seeds. Tolerance 1e-12 of each
    channel's scale (observed ≲ 1e-14: a few ulps of the same scalar arithmetic)."""
    scn = scenario("paper-straight", "duration=3", "robot.torque_noise_std=0.2",
                   "robot.slip_std=0.01")
    check(scn, [0, 1, 2, 3], 1e-12)


def test_true_state_limits_saturation_and_exact_integrator():
    """paper-circle with wheel-rate and torque limits, v_max / omega_max saturation, the exact
    integrator in dynamic mode and torque noise; 3 s × 3 seeds. Tolerance 1e-12 (true state)."""
    scn = scenario("paper-circle", "duration=3", "robot.wheel_rate_max=2.5",
                   "robot.tau_max=15.0", "controller.v_max=1.2", "controller.omega_max=0.8",
                   "robot.integrator=exact", "robot.torque_noise_std=0.5",
                   "robot.initial_pose_std=[0.1, 0.1, 0.05]")
    check(scn, [0, 5, 9], 1e-12)


def test_true_state_backstepping_clockwise_circle():
    """Conventional backstepping on a clockwise circle (mirrored closed form), with slip;
    3 s × 3 seeds. Tolerance 1e-12 (true state)."""
    scn = scenario("paper-circle", "duration=3", "controller.kinematic=backstepping",
                   "reference.clockwise=true", "robot.initial_pose=[4.5, 0.5, -1.9]",
                   "robot.slip_std=0.02")
    check(scn, [0, 1, 2], 1e-12)


def test_true_state_slip_episodes_and_a_stuck_wheel():
    """Plant faults: a slip episode on the right wheel, one on both, and a stuck left wheel,
    with random slip on; 3 s × 3 seeds. Tolerance 1e-12 (true state)."""
    scn = scenario(
        "paper-straight", "duration=3", "robot.slip_std=0.01",
        'robot.faults.slip=[{t_start=0.5, t_end=1.5, fraction=0.3, wheel="right"}, '
        '{t_start=1.0, t_end=2.0, fraction=0.2, wheel="both"}]',
        'robot.faults.stuck=[{wheel="left", t_start=2.0, t_end=2.4}]')
    check(scn, [0, 1, 2], 1e-12)


def test_true_state_kinematic_backstepping():
    """Kinematic mode (wheel-rate plant, exact arc) with the conventional law, motor noise,
    slip and the ucla-pset wheel-rate limit active; 3 s × 3 seeds. Tolerance 1e-12."""
    scn = scenario("paper-circle", "duration=3", "robot.mode=kinematic",
                   "controller.dynamic=none", "controller.kinematic=backstepping",
                   "robot.wheel_rate_noise_std=0.05", "robot.slip_std=0.02",
                   "robot.wheel_rate_max=1.6")
    check(scn, [0, 1, 2], 1e-12)


def test_true_state_divergence_and_leaving_a_rectangle_arena():
    """Stops: torque gains C4 = C5 = 500 at dt = 0.01 make the discrete loop blow up
    ("diverged" near step 10, the state not committed); a 3 m × 3 m arena that the robot
    drives out of ("left_arena" near step 180). Statuses and steps_run exactly, the recorded
    rows to 1e-12 (true state)."""
    check(scenario("paper-straight", "duration=3", "controller.C4=500", "controller.C5=500"),
          [0, 1], 1e-12)
    check(scenario("paper-straight", "duration=3", "arena.kind=rectangle", "arena.width=3.0",
                   "arena.height=3.0", "arena.center=[0.0, 3.0]", "robot.torque_noise_std=0.5"),
          [0, 1], 1e-12)


# --------------------------------------------------------------------------------------------
# estimated loops
# --------------------------------------------------------------------------------------------

# The UKF at α = 1e-3 (module doc). Worst observed over this file's UKF runs: 6e-9 of a
# channel's scale, 3e-7 on NEES, 1.7e-7 on an estimation metric (rmse of x̂ − x, a mm-size
# difference of m-size channels), 3e-8 on another metric (lyapunov_max_increase, a difference
# of successive V1). Tolerances sit 3-6× above.
UKF = {"tol": 2e-8, "metric_tol": 1e-7,
       "channel_tol": {"nees": 1e-6, "estimation_metrics": 1e-6}}
# The EKF has no large weights: worst observed 1.4e-13 (NEES with range beams), channels and
# metrics otherwise ≤ 1e-14.
EKF = {"tol": 1e-12, "metric_tol": 1e-12}


@pytest.mark.parametrize("variant", [
    [],
    ["estimation.ukf_noise=augmented"],
    ["estimation.velocity_input=posterior"],
])
def test_paper_straight_ukf(variant):
    """paper-straight-ukf (KF on V + 10 Hz pose UKF, τ_d and slip), 2 s × 3 seeds: additive
    UKF, augmented UKF (n = 5, Q_w = P_V), V̂_{k+1} as the input. Tolerances: UKF (observed
    ≤ 3.5e-9 on channels, 2.4e-7 on NEES, 1.7e-7 on the estimation metrics)."""
    scn = scenario("paper-straight-ukf", "duration=2", *variant)
    check(scn, [0, 1, 2], **UKF)


def test_paper_straight_ekf():
    """paper-straight-ukf with the EKF, 2 s × 3 seeds. Tolerance 1e-12 (observed 3e-14 on NEES,
    ≤ 1e-15 on the channels)."""
    scn = scenario("paper-straight-ukf", "duration=2", "estimation.pose_filter=ekf")
    check(scn, [0, 1, 2], **EKF)


def test_paper_straight_ukf_alpha_one_agrees_to_rounding():
    """The same loop with α = 1 (no large weights), and per-member initial poses given to
    simulate: tolerance 5e-12 (observed 1.2e-12, on lyapunov_max_increase), which shows that
    the looser UKF tolerances are the α = 1e-3 magnification and nothing else. (The engine
    takes the circular mean of symmetric sigma points as their centre, exactly; the oracle
    evaluates the atan2 form, equal up to rounding.)"""
    scn = scenario("paper-straight-ukf", "duration=2", "estimation.alpha=1.0")
    check(scn, [0, 1], 5e-12, initial_poses=np.array([[0.0, 3.0, 0.0], [0.5, 3.5, 0.2]]))


def test_paper_circle_ukf_gyro_wheel_rates_heading():
    """paper-circle-ukf with the gyro (with a bias) and the wheel-rate encoders feeding the KF,
    and the heading sensor at 20 Hz on the UKF; 2 s × 3 seeds. Tolerances: UKF (observed 6e-9
    on channels, 7e-8 on NEES, 1.5e-7 on the estimation metrics)."""
    scn = scenario("paper-circle-ukf", "duration=2", "sensors.gyro.enabled=true",
                   "sensors.gyro.bias=0.01", "sensors.wheel_rates.enabled=true",
                   "sensors.wheel_rates.rate_hz=50", "sensors.heading.enabled=true",
                   "sensors.heading.rate_hz=20", "sensors.heading.sigma=0.01")
    check(scn, [0, 1, 2], **UKF)


POLYGON = ["duration=2", "arena.kind=polygon",
           "arena.vertices=[[-2.0, 1.0], [5.0, 0.5], [6.0, 5.0], [2.0, 7.0], [-3.0, 5.0]]",
           "sensors.ranges.enabled=true", "sensors.ranges.mount_angles=[0.0, 1.5707963, -2.0]",
           "sensors.ranges.rate_hz=20", "sensors.pose.rate_hz=5"]


@pytest.mark.parametrize("pose_filter", ["ukf", "ekf"])
def test_polygon_arena_with_range_finders_dynamic(pose_filter):
    """Dynamic mode in a pentagon arena with three range beams (σ = 1 mm + 3 %) at 20 Hz and
    the pose sensor at 5 Hz; 2 s × 3 seeds. Tolerances: UKF (observed 2.4e-9 on channels,
    3e-7 on NEES), EKF (observed 1.4e-13 on NEES)."""
    scn = scenario("paper-straight-ukf", *POLYGON, f"estimation.pose_filter={pose_filter}")
    check(scn, [0, 1, 2], **(UKF if pose_filter == "ukf" else EKF))


def test_sensor_faults_and_nis_gate():
    """Dropouts, bursts, fixed and Student-t outliers on the encoders, the pose and the heading
    sensor, with a NIS gate at 0.99 (about 50 rejections a member); the pose sensor every 2
    steps; 3 s × 4 seeds. Tolerances: UKF (observed 5e-9 on channels, 2.2e-7 on NEES); the
    counts of dropouts, outliers and rejections exactly."""
    scn = scenario(
        "paper-straight-ukf", "duration=3", "estimation.gate_prob=0.99",
        "sensors.pose.rate_hz=50", "sensors.heading.enabled=true",
        "sensors.pose.faults.dropout_prob=0.1", "sensors.pose.faults.outlier_prob=0.1",
        "sensors.pose.faults.outlier_size=0.5", "sensors.pose.faults.outlier_kind=fixed",
        "sensors.encoders.faults.burst_prob=0.05", "sensors.encoders.faults.burst_mean_steps=4",
        "sensors.encoders.faults.outlier_prob=0.05", "sensors.encoders.faults.outlier_size=0.2",
        "sensors.encoders.faults.outlier_kind=student_t",
        "sensors.heading.faults.dropout_prob=0.2", "sensors.heading.faults.outlier_prob=0.1",
        "sensors.heading.faults.outlier_size=0.3", "sensors.heading.faults.outlier_kind=student_t")
    check(scn, [0, 1, 2, 3], **UKF)


@pytest.mark.parametrize("pose_filter", ["ukf", "ekf"])
def test_the_soft_gate_on_faulty_sensors(pose_filter):
    """The soft gate (estimation.soft_gate, ε = 0.05, κ = 5) instead of the hard one: every
    update of the KF on V (encoders with Student-t outliers) and of the pose filter (pose and
    heading readings with spikes) weighted by its reading's inlier probability, against the
    oracle's moments of the two hypotheses from scipy's densities; 2 s × 3 seeds. Tolerances:
    UKF, EKF; the rejections (w < ½) counted exactly."""
    scn = scenario(
        "paper-straight-ukf", "duration=2", f"estimation.pose_filter={pose_filter}",
        "estimation.soft_gate=true", "estimation.outlier_prob=0.05",
        "estimation.outlier_scale=5", "sensors.pose.rate_hz=50", "sensors.heading.enabled=true",
        "sensors.pose.faults.outlier_prob=0.1", "sensors.pose.faults.outlier_size=0.5",
        "sensors.encoders.faults.outlier_prob=0.05", "sensors.encoders.faults.outlier_size=0.2",
        "sensors.encoders.faults.outlier_kind=student_t",
        "sensors.heading.faults.outlier_prob=0.1", "sensors.heading.faults.outlier_size=0.3")
    check(scn, [0, 1, 2], **(UKF if pose_filter == "ukf" else EKF))


def test_sensor_faults_on_ranges_and_wheel_rates_with_the_ekf():
    """Faults on the range finders (bursts, fixed spikes), the wheel-rate encoders (dropouts,
    Student-t) and the gyro (dropouts), gated at 0.99, with the EKF in the polygon arena;
    2 s × 3 seeds. Tolerance: EKF."""
    scn = scenario(
        "paper-straight-ukf", *POLYGON, "estimation.pose_filter=ekf", "estimation.gate_prob=0.99",
        "sensors.wheel_rates.enabled=true", "sensors.gyro.enabled=true",
        "sensors.ranges.faults.burst_prob=0.1", "sensors.ranges.faults.burst_mean_steps=3",
        "sensors.ranges.faults.outlier_prob=0.2", "sensors.ranges.faults.outlier_size=0.3",
        "sensors.wheel_rates.faults.dropout_prob=0.2",
        "sensors.wheel_rates.faults.outlier_prob=0.1",
        "sensors.wheel_rates.faults.outlier_kind=student_t",
        "sensors.gyro.faults.dropout_prob=0.3")
    check(scn, [0, 1, 2], **EKF)


def test_estimated_slip_episode_and_stuck_wheel():
    """paper-straight-ukf with a slip episode and a stuck wheel (the filters do not know);
    2 s × 3 seeds. Tolerances: UKF (observed 6e-9 on NEES, 3e-8 on lyapunov_max_increase)."""
    scn = scenario(
        "paper-straight-ukf", "duration=2",
        'robot.faults.slip=[{t_start=0.3, t_end=1.0, fraction=0.4, wheel="left"}]',
        'robot.faults.stuck=[{wheel="right", t_start=1.2, t_end=1.5}]')
    check(scn, [0, 1, 2], **UKF)


def test_zero_sensor_sigmas_are_floored_in_the_filter():
    """σ = 0 on the pose sensor's θ and the encoders' ω: the filter assumes MIN_STD = 1e-6;
    1 s × 2 seeds. Tolerances: UKF."""
    scn = scenario("paper-straight-ukf", "duration=1", "sensors.pose.sigma_theta=0.0",
                   "sensors.encoders.sigma_omega=0.0")
    check(scn, [0, 1], **UKF)


# --------------------------------------------------------------------------------------------
# estimated loops, kinematic mode (the problem set)
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("variant", [[], ["estimation.ukf_noise=additive"]])
def test_pset_trial_5(variant):
    """pset-trial-5 (wheel-rate plant, range finders + heading, spiral), 10 s × 3 seeds; seed 38
    leaves the arena at step 96 (left_arena, compared up to its last recorded step 95).
    Augmented UKF (n = 7, noise through the rates), additive UKF (Q = G_w Q_w G_wᵀ).
    Tolerances: UKF (observed 4e-10 on channels, 1.5e-8 on NEES)."""
    scn = scenario("pset-trial-5", *variant)
    check(scn, [0, 38, 7], **UKF)


def test_pset_trial_5_ekf():
    """pset-trial-5 with the EKF, 10 s × 3 seeds (one leaves the arena). Tolerance: EKF
    (observed 4.5e-14 on NEES)."""
    scn = scenario("pset-trial-5", "estimation.pose_filter=ekf")
    check(scn, [0, 38, 7], **EKF)


@pytest.mark.parametrize("pose_filter", ["ukf", "ekf"])
def test_pset_with_a_finite_max_range(pose_filter):
    """pset-trial-5 with max_range = 0.3 m, so that beams come and go (the update's dimension
    changes from step to step), 10 s × 3 seeds. Tolerances: UKF (observed 1.4e-8 on NEES),
    EKF (observed 5.5e-14)."""
    scn = scenario("pset-trial-5", "sensors.ranges.max_range=0.3",
                   f"estimation.pose_filter={pose_filter}")
    check(scn, [0, 1, 2], **(UKF if pose_filter == "ukf" else EKF))


def test_pset_trial_1_noise_free_sensors():
    """pset-trial-1: sensors with simulate_noise = false (exact readings, the filter still
    assumes its σ), 10 s × 3 seeds. Tolerances: UKF (observed 2.7e-9 on NEES, 2.3e-8 on
    nees_mean)."""
    check(scenario("pset-trial-1"), [0, 1, 2], **UKF)


KINEMATIC_LINE = ["duration=2", "controller.kinematic=backstepping",
                  'reference={kind="line", start=[0.0, 0.0], speed=0.05}',
                  "robot.initial_pose_std=[0.01, 0.01, 0.01]", "sensors.pose.enabled=true",
                  "sensors.pose.sigma_xy=0.01", "sensors.pose.rate_hz=5",
                  "robot.wheel_rate_noise_std=0.2"]


def test_kinematic_estimated_backstepping():
    """Kinematic mode, estimated feedback, the conventional law on a line inside the pset
    arena, with pose sensor, heading and ranges; 2 s × 3 seeds, the commands inside the
    wheel-rate limit. Tolerances: UKF (observed 3.6e-9 on NEES)."""
    check(scenario("pset-trial-5", *KINEMATIC_LINE), [0, 1, 2], **UKF)


def test_kinematic_v_hat_is_the_last_command_beyond_the_wheel_rate_limit():
    """As test_kinematic_estimated_backstepping, but starting 0.1 m behind the line, so that
    C1 e_D asks for more than the wheel-rate limit allows: the first steps' command is
    limited. Tolerances: UKF."""
    scn = scenario("pset-trial-5", *KINEMATIC_LINE,
                   'reference={kind="line", start=[-0.1, 0.02], speed=0.05}')
    check(scn, [0, 1, 2], **UKF)
