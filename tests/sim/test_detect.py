"""Fault detection in the compiled loop (estimation.detect; docs/step.md, "Fault detection"):
a stuck wheel found, told apart and recovered from; no alarm without a fault; the statistics
against a numpy CUSUM on the independent oracle's innovations."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from oracle.loop import run_oracle

from diffdrive.analysis.stats import chi2_band, summarize
from diffdrive.estimation.detect import CATEGORIES, FAULT_CLASSES
from diffdrive.scenario import load_scenario
from diffdrive.sim.engine import simulate
from diffdrive.sim.noise import derive_seeds
from sim.test_python_loop import stepped

T_STUCK = 4.0  # mid-run on the line at 1 m/s, the robot settled on it


def stuck(wheel: str, *sets: str) -> Any:
    return load_scenario("paper-straight-ukf", [
        f'robot.faults.stuck=[{{wheel="{wheel}", t_start={T_STUCK}, t_end={T_STUCK + 0.1}}}]',
        *sets])


DETECT = "estimation.detect.enabled=true"
SWITCH = "estimation.detect.switch=true"
SEEDS = derive_seeds(0, 20)


def test_a_stuck_wheel_is_found_named_and_recovered_from() -> None:
    """The right wheel stuck for 0.1 s: found within 0.2 s in 20 of 20 runs, from the
    encoders, as the right wheel; with the model switched the final error stays within 5 cm
    (without detection it is 0.25–0.33 m: test_detection_alone_changes_nothing)."""
    res = simulate(stuck("right", DETECT, SWITCH), seeds=SEEDS, keep=1)
    m = res.metrics
    delay = m["fault_detection_time_s"] - T_STUCK
    assert np.all((delay > 0.0) & (delay <= 0.2)), delay
    assert np.all(m["fault_class"] == FAULT_CLASSES.index("right wheel stuck"))
    assert np.all(m["fault_sensor"] == 1)  # encoders (kind 0) + 1
    assert m["final_position_error_m"].max() <= 0.05, m["final_position_error_m"]
    # metrics.json names the fault; summary.json counts the runs by it
    one = res.member_metrics(0)
    assert one["fault_class"] == "right wheel stuck" and one["fault_sensor"] == "encoders"
    summary = summarize(m, res.status, CATEGORIES)
    assert summary["categories"]["fault_class"] == {"right wheel stuck": 20}
    assert "fault_class" not in summary["metrics"]


def test_detection_alone_changes_nothing() -> None:
    """Without the switch the detector only watches: every other metric the same bits as a
    run without it. It still names the left wheel; the filter, never told, ends 0.2–0.31 m off
    (docs/model.md)."""
    on = simulate(stuck("left", DETECT), seeds=SEEDS, keep=0).metrics
    off = simulate(stuck("left"), seeds=SEEDS, keep=0).metrics
    assert set(on) - set(off) == {"fault_detection_time_s", "fault_class", "fault_sensor",
                                  "fault_alarms", "fault_switches"}
    assert np.all(on["fault_switches"] == 0)
    for name, v in off.items():
        assert np.array_equal(v, on[name], equal_nan=True), name
    assert np.all(on["fault_class"] == FAULT_CLASSES.index("left wheel stuck"))
    assert off["final_position_error_m"].min() > 0.15


def test_no_alarm_without_a_fault() -> None:
    """100 fault-free runs of paper-straight-ukf: no alarm. With k = 0.5 and h = 20,
    Siegmund's ARL₀ ≈ (e^{2kb} − 2kb − 1)/(2k²), b = h + 1.166, is 3.1e9 readings per one-sided
    statistic; these runs make 100 × (1000 encoder readings × 4 + 100 pose readings × 6)
    = 4.6e5 statistic-readings, so an alarm here would say the innovations are not what the
    filter claims. The largest statistic at the end stays far below h."""
    res = simulate(load_scenario("paper-straight-ukf", [DETECT]), seeds=derive_seeds(0, 100),
                   keep=0)
    m = res.metrics
    assert np.all(m["fault_alarms"] == 0) and np.all(np.isnan(m["fault_detection_time_s"]))
    assert np.all(m["fault_class"] == 0)
    assert res.extras["detect"]["cusum"].max() < 10.0


def numpy_detector(innovations: list[Any], k: float, h: float, c: float
                   ) -> tuple[dict[tuple[str, int], list[float]], int, int]:
    """Page's two-sided CUSUM per sensor component on y_a / √S_aa clipped to ±c, a sensor's
    statistics restarting at 0 after its alarm: (final (g⁺, g⁻) by (sensor, component),
    alarms, step of the first)."""
    g: dict[tuple[str, int], list[float]] = {}
    alarms, first = 0, 0
    for step, name, y, S in innovations:
        r = np.clip(np.asarray(y) / np.sqrt(np.diag(S)), -c, c)
        hit = False
        for a, x in enumerate(r):
            up, down = g.get((name, a), [0.0, 0.0])
            up, down = max(0.0, up + x - k), max(0.0, down - x - k)
            g[(name, a)] = [up, down]
            hit = hit or up > h or down > h
        if hit:
            alarms += 1
            first = first or step
            for a in range(len(r)):
                g[(name, a)] = [0.0, 0.0]
    return g, alarms, first


def test_the_statistics_are_page_cusum_on_the_oracle_innovations() -> None:
    """The engine's statistics at the end, its alarm count and first alarm, against the
    CUSUM above on the innovations of the oracle (tests/oracle: the loop written again from
    docs/step.md): a stuck wheel, whose misled pose filter then alarms again and again."""
    scn = stuck("left", DETECT)
    seeds = [int(s) for s in SEEDS[:2]]
    res = simulate(scn, seeds=seeds, keep=0)
    d = scn.estimation.detect
    names = res.extras["detect"]["components"]
    for i, seed in enumerate(seeds):
        g, alarms, first = numpy_detector(run_oracle(scn, seed)["innovations"], d.drift,
                                          d.threshold, d.clip)
        assert alarms > 3 and res.metrics["fault_alarms"][i] == alarms
        assert res.metrics["fault_detection_time_s"][i] == pytest.approx(first * scn.dt)
        for (name, a), want in g.items():
            got = res.extras["detect"]["cusum"][i, names.index(f"{name}[{a}]")]
            assert got == pytest.approx(want, abs=1e-6), (name, a)


def test_a_slip_episode_is_seen_by_the_gyro_as_the_right_wheel_s_slip() -> None:
    """every-feature's slip of the right wheel at 6–7 s (its stuck wheel left out), watched
    only (no switch): the gyro, which sees the ground turn where the encoders see the
    wheels, raises the first alarm within 0.25 s in 20 of 20 runs, taken for the right
    wheel's slip (the ground turns against the right wheel's rate); its dropouts, outliers
    (50 σ each, clipped to c) and gate raise none before. At a tenth of the slip the same."""
    for fraction in (0.2, 0.1):
        res = simulate(load_scenario("every-feature", [
            DETECT, "estimation.detect.switch=false", "robot.faults.stuck=[]",
            f"robot.faults.slip=[{{t_start=6.0, t_end=7.0, fraction={fraction}, "
            'wheel="right"}]']), seeds=SEEDS, keep=0)
        m = res.metrics
        delay = m["fault_detection_time_s"] - 6.0
        assert np.all((delay > 0.0) & (delay <= 0.25)), delay
        assert np.all(m["fault_class"] == FAULT_CLASSES.index("right wheel slip"))
        assert np.all(m["fault_sensor"] == 3)  # gyro (kind 2) + 1
        assert np.all(m["fault_switches"] == 0)


def _position_errors(res: Any) -> Any:
    """(rows, K) the kept members' position estimation errors, and (rows,) the times."""
    tr = res.trajectories
    return tr["t"][:, 0], np.hypot(tr["x_hat"] - tr["x"], tr["y_hat"] - tr["y"])


def test_a_slip_switches_the_model_and_the_error_stays_within_5_cm() -> None:
    """every-feature's 20 % slip of the right wheel for 1 s (stuck wheel left out): with the
    switch, the pose filter takes the ground's motion from the gyro and the left wheel
    while it lasts (detect.slip_input); the position error stays under 5 cm throughout, so
    it is under 5 cm within 2 s of the episode's end, in 20 of 20 runs, and the switch is
    counted (one per run, the hold released after the episode). Without the switch the same
    runs go beyond 5 cm, every one (measured 9.5–17 cm), and the gate rejects more."""
    s = ["robot.faults.stuck=[]"]
    on = simulate(load_scenario("every-feature", s), seeds=SEEDS, keep=20)
    off = simulate(load_scenario("every-feature", [*s, "estimation.detect.switch=false"]),
                   seeds=SEEDS, keep=20)
    t, e_on = _position_errors(on)
    _, e_off = _position_errors(off)
    assert e_on.max() < 0.05, e_on.max(axis=0)
    assert np.all(e_on[t >= 9.0] < 0.05)
    assert np.all(e_off.max(axis=0) > 0.05), e_off.max(axis=0)
    assert np.all(on.metrics["fault_switches"] >= 1)
    assert np.all(on.metrics["fault_class"] == FAULT_CLASSES.index("right wheel slip"))
    assert on.metrics["gate_rejections"].sum() < off.metrics["gate_rejections"].sum()


def test_every_feature_rides_through_its_slip_and_stuck_wheel_consistently() -> None:
    """The every-feature preset as shipped (20 % slip at 6–7 s, a stuck left wheel at
    9.5–9.6 s, outliers and dropouts on every sensor, the gate, the detector switching the
    model): over 20 runs the mean NEES is inside its 95 % χ² band, no run is flagged
    inconsistent, and no run's position estimate is ever 5 cm off. The switch hands the
    pose's P the error of the detection's lag (detect.lag_covariance): without it the
    stuck wheel's 50 ms before its alarm put the NEES at 70 for the rest of the run."""
    res = simulate(load_scenario("every-feature"), seeds=SEEDS, keep=0)
    m = res.metrics
    lo, hi = chi2_band(3, len(SEEDS))  # the band montecarlo's consistency check uses
    assert lo <= np.mean(m["nees_mean"]) <= hi, (np.mean(m["nees_mean"]), lo, hi)
    assert np.all(m["estimator_inconsistent"] == 0)
    assert np.all(m["max_estimation_position_error_m"] <= 0.05), \
        m["max_estimation_position_error_m"]
    assert np.all(m["fault_switches"] >= 2)  # the slip's and the stuck wheel's


def test_the_python_steps_run_the_same_detector() -> None:
    """The step-by-step loop (users' Python components) hands the stages the same detector:
    the same bits as the compiled loop, the switch included."""
    s = stuck("right", DETECT, SWITCH, "duration=5")
    seeds = [int(x) for x in SEEDS[:2]]
    a = simulate(s, seeds=seeds)
    r = stepped(s, seeds)
    for name, v in a.metrics.items():
        assert np.array_equal(v, r.metrics[name], equal_nan=True), name
    assert np.array_equal(a.extras["detect"]["cusum"], r.extras["detect"]["cusum"])
    assert np.all(a.metrics["fault_class"] == FAULT_CLASSES.index("right wheel stuck"))


def test_a_member_s_own_threshold_is_its_run_alone() -> None:
    """The detector's numbers may differ between the members of a batch (a sweep): each
    member then runs as the batch of its own value alone."""
    s = stuck("left", DETECT)
    seeds = [int(x) for x in SEEDS[:2]]
    both = simulate(s, seeds=seeds * 2, keep=0,
                    values={"estimation.detect.threshold": [20.0, 20.0, 1e5, 1e5]}).metrics
    for j, h in ((0, 20.0), (2, 1e5)):
        alone = simulate(stuck("left", DETECT, f"estimation.detect.threshold={h}"),
                         seeds=seeds, keep=0).metrics
        for name, v in alone.items():
            assert np.array_equal(both[name][j:j + 2], v, equal_nan=True), (h, name)
    assert np.all(both["fault_alarms"][:2] > 0) and np.all(both["fault_alarms"][2:] == 0)


def test_a_biased_gyro_taken_for_slip_is_refuted_by_the_pose_readings() -> None:
    """every-feature without its faults, the gyro reading 0.1 rad/s too much (10 σ) from the
    start: at speed that looks like a slip of the right wheel, and the model switches; the
    pose readings then disagree with the switched input (the ground does not turn as the
    gyro says) and their alarm ends the hold for good (the gyro's bias: no further switch).
    The estimate is then back: within 5 cm over the last 5 s of every run (with the slip
    held on, the robot's estimate ended 4 m off, its pose readings gated out)."""
    s = load_scenario("every-feature", ["robot.faults.stuck=[]", "robot.faults.slip=[]",
                                        "sensors.gyro.bias=0.1"])
    res = simulate(s, seeds=SEEDS[:10], keep=10)
    t, e = _position_errors(res)
    assert np.all(e[t >= 5.0] < 0.05), e[t >= 5.0].max(axis=0)
    assert np.all(res.metrics["fault_switches"] == 1)
