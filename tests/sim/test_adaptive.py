"""Adaptive measurement noise in the compiled loop and the log replay (estimation.adaptive;
docs/model.md, "Adaptive measurement noise"): a filter told the wrong σ's learns the ones the
readings have, and its NEES comes into its χ² band; told the right ones it stays there; the
recursion against numpy on the replay's own innovations; off (or held at its prior) it changes
no bit.

The schema gives the filter the σ's it simulates (sensors.*.sigma*, the member row's R0…R2
and R_abs, R_rel), so a filter told other σ's than its readings have is made here by scaling
those columns of the batch's member rows (``Batch.MP``), its prior, after the plan."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from diffdrive.analysis.stats import chi2_band, effective_samples
from diffdrive.scenario import load_scenario
from diffdrive.sensors.kernels import SENSOR_KINDS
from diffdrive.sim import loop
from diffdrive.sim.engine import Batch, Result, simulate
from diffdrive.sim.noise import derive_seeds
from sim.test_python_loop import stepped

ADAPT = "estimation.adaptive.enabled=true"
RUNS = 20
SEEDS = derive_seeds(0, RUNS)
#: the filter's pose σ's √10 too small: its R 10× too small
SMALL = 1.0 / math.sqrt(10.0)


def run_told(scenario: Any, seeds: Any, scale: dict[str, float]) -> Result:
    """``scenario`` on the compiled loop with the filter's assumed σ's (member-row columns,
    loop.member_names) multiplied by ``scale``: its prior, the simulated σ's unchanged."""
    b = Batch(scenario, seeds, keep=0)
    names = loop.member_names()
    MP = b.MP.copy()
    for col, f in scale.items():
        MP[:, names.index(col)] *= f
    b.MP = MP
    k0 = 0
    while k0 <= b.T:
        size = b.load_chunk(k0)
        b.compiled_chunk()
        b.close_chunk()
        k0 += size
    return b.result()


POSE_TOLD_SMALL = {f"sensors[{loop.POSE}].R{a}": SMALL for a in range(3)}


@pytest.fixture(scope="module")
def small_r() -> dict[str, Result]:
    """paper-straight-ukf with the 100 Hz pose sensor (the like-for-like benchmark's), its R
    10× too small in the filter, 20 runs: adapted and not."""
    out = {}
    for tag, sets in (("on", [ADAPT]), ("off", [])):
        s = load_scenario("paper-straight-ukf", ["sensors.pose.rate_hz=100", *sets])
        out[tag] = run_told(s, SEEDS, POSE_TOLD_SMALL)
    return out


def test_a_filter_told_r_10x_too_small_is_in_its_nees_band_within_5s(
        small_r: dict[str, Result]) -> None:
    """The run-averaged NEES of 20 runs against the two-sided 95 % band of χ²(3·20)/20: from
    5 s on, adapted, inside at ≥ 90 % of the steps and its mean inside (measured: all steps
    inside from 2 s on); not adapted, inside at none and its mean 4× the band's top (the
    filter believes every reading 10× too much throughout). With the 10 Hz pose sensor of the
    preset R is as quick, but the NEES follows at the filter's own pace, P growing back by its
    small Q: inside from about 6 s (docs/model.md)."""
    lo, hi = chi2_band(3, RUNS)
    for tag in ("on", "off"):
        assert small_r[tag].engine == "compiled" and (small_r[tag].status == "ok").all()
    late = slice(int(round(5.0 / 0.01)), None)
    on = small_r["on"].extras["consistency"]["nees_avg"][late]
    off = small_r["off"].extras["consistency"]["nees_avg"][late]
    inside = float(np.mean((on >= lo) & (on <= hi)))
    assert inside >= 0.9 and lo <= on.mean() <= hi, (inside, on.mean())
    assert np.mean((off >= lo) & (off <= hi)) == 0.0 and off.mean() > 3 * hi, off.mean()


def test_the_learnt_sigma_is_the_simulated_one(small_r: dict[str, Result]) -> None:
    """The learnt σ over the prior σ: the closed form √10 for the pose (the readings' σ is
    the scenario's, the filter's prior that over √10), 1 for the encoders told the right σ;
    and the spread over the runs that of a fading mean of χ²₁ samples: the weights
    (1 − b) b^j have Σ w² = (1 − b)/(1 + b), so a variance learnt from a white innovation has
    relative σ √(2 (1 − b)/(1 + b)), half that on σ (b = 0.99: 5 %; every run within 5 of
    them)."""
    m = small_r["on"].metrics
    b = load_scenario("paper-straight-ukf", [ADAPT]).estimation.adaptive.forgetting
    spread = math.sqrt(10.0) * math.sqrt((1.0 - b) / (2.0 * (1.0 + b)))
    for comp in ("x", "y", "theta"):
        r = m[f"adapted_sigma_ratio_pose_{comp}"]
        assert abs(r.mean() / math.sqrt(10.0) - 1.0) < 0.05, (comp, r.mean())
        assert np.all(np.abs(r / math.sqrt(10.0) - 1.0) < 0.25), (comp, r)
        assert 0.5 * spread < r.std() < 2.0 * spread, (comp, r.std(), spread)
    for comp in ("v", "omega"):
        r = m[f"adapted_sigma_ratio_encoders_{comp}"]
        assert abs(r.mean() - 1.0) < 0.1, (comp, r.mean())
    assert "adapted_sigma_ratio_pose_x" not in small_r["off"].metrics
    one = small_r["on"].member_metrics(0)
    assert one["adapted_sigma_ratio_pose_x"] == pytest.approx(m["adapted_sigma_ratio_pose_x"][0])


def test_told_right_it_stays_in_band_over_100s() -> None:
    """paper-straight-ukf, 8 runs of 100 s with the right σ's, adapted: the run-averaged NEES
    inside the 95 % band of χ²(3·8)/8 at ≥ 85 % of the steps, the mean of every 20 s inside
    it, the time average inside the band of its effective sample count (Geyer's τ), and no σ
    drifting away: the mean of every learnt ratio over the runs within 10 % of 1 at the end,
    each run's within 50 % (a sample's spread grows with S/R: the encoders' ω, whose predicted
    spread is several times its R, learns its σ to some ±20 %, docs/model.md)."""
    n = 8
    r = simulate(load_scenario("paper-straight-ukf", ["duration=100", ADAPT]),
                 derive_seeds(1, n), keep=0)
    assert (r.status == "ok").all()
    nees = r.extras["consistency"]["nees_avg"]
    lo, hi = chi2_band(3, n)
    assert np.mean((nees >= lo) & (nees <= hi)) >= 0.85
    for a in range(0, 10000, 2000):
        assert lo <= nees[a:a + 2000].mean() <= hi, a
    blo, bhi = chi2_band(3, n * effective_samples(nees))
    assert blo <= nees.mean() <= bhi, (nees.mean(), blo, bhi)
    for name, v in r.metrics.items():
        if name.startswith("adapted_sigma_ratio_"):
            assert np.all(np.abs(v - 1.0) < 0.5) and abs(v.mean() - 1.0) < 0.1, (name, v)


@pytest.mark.parametrize(("preset", "sets", "told", "learnt"), [
    # the range finders in a polygon arena (the UKF, R at the predicted range): one scale for
    # every beam's σ(ρ) = hypot(σ_abs, σ_rel ρ)
    ("paper-straight-ukf",
     ['arena.kind="polygon"',
      "arena.vertices=[[-3.0, -1.0], [14.0, -1.0], [15.0, 7.0], [6.0, 10.0], [-3.0, 8.0]]",
      "sensors.ranges.enabled=true", "sensors.ranges.mount_angles=[0.0, 1.5708, -1.5708, 3.1416]",
      "sensors.ranges.sigma_abs=0.01", "sensors.ranges.sigma_rel=0.03",
      "sensors.ranges.rate_hz=20"],
     {"rng.R_abs": 0.5, "rng.R_rel": 0.5}, {"ranges": 2.0}),
    # the landmarks' range and bearing (the EKF; a range σ that grows with the range)
    ("mrclam-like", ["duration=60", "sensors.landmarks.sigma_range_rel=0.02"],
     {f"sensors[{loop.LANDMARKS}].R0": 0.5, f"sensors[{loop.LANDMARKS}].R1": 0.5,
      "lm.R_rel": 0.5}, {"landmarks_range": 2.0, "landmarks_bearing": 2.0}),
])
def test_ranges_and_landmarks_learn_their_sigma(preset: str, sets: list[str],
                                                told: dict[str, float],
                                                learnt: dict[str, float]) -> None:
    """The sensors whose σ depends on the reading: told half their σ (every part of it), each
    learns the factor 2 within 15 % (the mean over 6 runs)."""
    r = run_told(load_scenario(preset, [*sets, ADAPT]), derive_seeds(2, 6), told)
    assert (r.status == "ok").all()
    for comp, want in learnt.items():
        got = r.metrics[f"adapted_sigma_ratio_{comp}"]
        assert abs(got.mean() / want - 1.0) < 0.15, (comp, got)


def test_held_at_its_prior_it_changes_no_bit() -> None:
    """floor = ceiling = 1 holds every scale at 1: the adapting loop (its own compiled entry,
    R from the scaled σ's) then gives every metric of the loop without it, bit for bit, and
    with the detector on as well (the entry they share)."""
    for extra in ([], ["estimation.detect.enabled=true"]):
        sets = list(extra)
        s = load_scenario("every-feature", sets)
        off = simulate(s, seeds=SEEDS[:4], keep=1)
        held = simulate(load_scenario("every-feature", [
            *sets, ADAPT, "estimation.adaptive.floor=1", "estimation.adaptive.ceiling=1"]),
            seeds=SEEDS[:4], keep=1)
        assert set(held.metrics) - set(off.metrics) == {
            f"adapted_sigma_ratio_{c}" for c in ("encoders_v", "encoders_omega", "gyro",
                                                 "pose_x", "pose_y", "pose_theta", "ranges")}
        for name, v in off.metrics.items():
            assert np.array_equal(v, held.metrics[name], equal_nan=True), name
        for name, v in off.trajectories.items():
            assert np.array_equal(v, held.trajectories[name], equal_nan=True), name
        assert np.all(held.extras["adaptive"]["sigma_ratio"] == 1.0)


def test_the_python_steps_adapt_as_the_compiled_loop() -> None:
    """The step-by-step loop (users' Python components) hands the stages the same adaptive R:
    the same bits as the compiled loop."""
    s = load_scenario("paper-straight-ukf", ["duration=2", ADAPT])
    seeds = [int(x) for x in SEEDS[:2]]
    a = simulate(s, seeds=seeds)
    r = stepped(s, seeds)
    for name, v in a.metrics.items():
        assert np.array_equal(v, r.metrics[name], equal_nan=True), name
    assert np.array_equal(a.extras["adaptive"]["sigma_ratio"], r.extras["adaptive"]["sigma_ratio"])


def numpy_sage_husa(y: np.ndarray, sd: np.ndarray, prior: np.ndarray, b: float, n0: float,
                    lo: float, hi: float) -> np.ndarray:
    """The fading-memory Sage–Husa recursion on a variance scale, written again: for each
    reading (row with finite innovations y (m,), √diag S sd (m,)), per component,
    R = s R⁰, sample s (y² − S + R)/R, d = (1 − b)/(1 − b^(k+1+n₀)) for the k-th reading,
    s ← clip((1 − d) s + d sample, lo, hi). Returns the final s (m,)."""
    m = y.shape[1]
    s = np.ones(m)
    k = np.zeros(m)
    R0 = prior ** 2
    for row in range(y.shape[0]):
        for a in range(m):
            if not np.isfinite(y[row, a]):
                continue
            R = s[a] * R0[a]
            sample = s[a] * (y[row, a] ** 2 - sd[row, a] ** 2 + R) / R
            d = (1.0 - b) / (1.0 - b ** (k[a] + 1.0 + n0))
            s[a] = min(max((1.0 - d) * s[a] + d * sample, lo), hi)
            k[a] += 1.0
    return s


def test_on_a_log_the_recursion_is_sage_husa_on_the_replay_innovations() -> None:
    """`diffdrive estimate`'s replay adapts too: a recorded run of paper-straight-ukf filtered
    with a model whose pose σ's are √10 too small learns them (3.16 within 20 % in one 10 s
    log), and the learnt scales are the numpy recursion above on the replay's own innovations
    and S (its book) to 1e-9, the encoders' and the pose's."""
    from diffdrive.logs.estimate import estimate_log
    from diffdrive.logs.record import record_log

    truth_model = load_scenario("paper-straight-ukf")
    log = record_log(truth_model)
    p = truth_model.sensors.pose
    model = load_scenario("paper-straight-ukf", [
        ADAPT, f"sensors.pose.sigma_xy={p.sigma_xy * SMALL!r}",
        f"sensors.pose.sigma_theta={p.sigma_theta * SMALL!r}"])
    est = estimate_log(log, model)
    learnt = est.summary["adapted_sigma_ratio"]
    assert set(learnt) == {"encoders.v", "encoders.omega", "pose.x", "pose.y", "pose.theta"}
    for comp in ("x", "y", "theta"):
        assert abs(learnt[f"pose.{comp}"] / math.sqrt(10.0) - 1.0) < 0.2, learnt
    a = model.estimation.adaptive
    run = est.run
    assert run.sigma_ratio is not None
    enc = model.sensors.encoders
    for kind, prior in (("encoders", [enc.sigma_v, enc.sigma_omega]),
                        ("pose", [p.sigma_xy * SMALL, p.sigma_xy * SMALL,
                                  p.sigma_theta * SMALL])):
        want = numpy_sage_husa(run.y[kind][0], run.sd[kind][0], np.asarray(prior), a.forgetting,
                               a.prior_readings, a.floor ** 2, a.ceiling ** 2)
        at = loop.AD_AT[SENSOR_KINDS.index(kind)]
        got = run.sigma_ratio[0, at:at + len(prior)] ** 2
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=0, err_msg=kind)


def test_a_member_s_own_forgetting_is_its_run_alone() -> None:
    """The adaptive R's numbers may differ between the members of a batch (a sweep): each
    member then runs as the batch of its own value alone."""
    s = load_scenario("paper-straight-ukf", ["duration=2", ADAPT])
    seeds = [int(x) for x in SEEDS[:2]]
    both = simulate(s, seeds=seeds * 2, keep=0,
                    values={"estimation.adaptive.forgetting": [0.99, 0.99, 0.9, 0.9]}).metrics
    for j, b in ((0, 0.99), (2, 0.9)):
        alone = simulate(load_scenario("paper-straight-ukf", [
            "duration=2", ADAPT, f"estimation.adaptive.forgetting={b}"]), seeds=seeds,
            keep=0).metrics
        for name, v in alone.items():
            assert np.array_equal(both[name][j:j + 2], v, equal_nan=True), (b, name)
    assert not np.array_equal(both["adapted_sigma_ratio_pose_x"][:2],
                              both["adapted_sigma_ratio_pose_x"][2:])
