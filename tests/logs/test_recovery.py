"""Issue 14's recovery check: ten simulated pset-trial-5 logs with known noise, each fitted
alone from guesses 10× too large; the median estimate within 20 % of the truth, the 95 %
intervals covering it in at least 8 of 10 logs, and the fitted filter consistent on ten fresh
logs (its ensemble-average NEES inside the χ² band of ten runs at ≥ 90 % of the steps, 95 %
expected).

Motor noise and slip both add wheel-rate variance (σ_m² + u²σ_s²), and the spiral's wheel
rates vary too little to split the sum from one 10 s log (docs/logs.md, "What a log cannot
tell"), so each is fitted with the other known; the last test shows the confounding when both
are fitted together (benchmarks/fit_recovery.py reports their correlation). Where a log does
separate them, they are recovered together (the last test)."""

import numpy as np
import pytest

from diffdrive.logs.fit import fit_noise, log_likelihood
from diffdrive.logs.record import record_log
from diffdrive.logs.recovery import IDENTIFIABLE_PSET, recovery_study
from diffdrive.scenario import load_scenario

SENSORS = ["sensors.ranges.sigma_rel", "sensors.heading.sigma"]


@pytest.fixture(scope="module")
def scenario():  # type: ignore[no-untyped-def]
    return load_scenario("pset-trial-5", list(IDENTIFIABLE_PSET))


@pytest.mark.slow  # ten fits and ten fresh filtered logs each: 6 to 8 s
@pytest.mark.parametrize("process", ["robot.wheel_rate_noise_std", "robot.slip_std"])
def test_fit_recovers_known_noise_from_ten_logs(scenario, process) -> None:  # type: ignore[no-untyped-def]
    r = recovery_study(scenario, [process, *SENSORS], logs=10, fresh=10, scale=10.0,
                       method="newton")
    s = r.summary()
    assert np.all(np.abs(r.median_rel_error) <= 0.2), s
    assert np.all(r.covering >= 8), s
    assert r.nees_inside >= 0.9, s
    # from 10× off, every fit climbed at least as high as the truth's likelihood (a maximum)
    at_truth = [log_likelihood([record_log(scenario, 1000 + i)], scenario, r.names,
                               r.truth[None])[0] for i in range(10)]
    assert all(f.loglik >= lt - 1e-6 for f, lt in zip(r.fits, at_truth, strict=True))



def test_motor_noise_and_slip_are_recovered_together_where_the_log_separates_them() -> None:
    """The filter's process noise has the plant's structure (σ_m² + u²σ_s² per wheel): with
    a precise pose sensor and wheel rates that swing between 0 and 5 rad/s in antiphase,
    both are fitted together, jointly on ten logs from 10×/10× off, within 10 % and with
    intervals covering."""
    s = load_scenario("pset-trial-5", [
        *IDENTIFIABLE_PSET, "reference.times=[0.0, 2.5, 5.0, 7.5, 10.0]",
        "reference.left=[0.0, 5.0, 0.0, 5.0, 0.0]", "reference.right=[5.0, 0.0, 5.0, 0.0, 5.0]",
        "sensors.pose.enabled=true", "sensors.pose.simulate_noise=true",
        "sensors.pose.sigma_xy=1e-5", "sensors.pose.sigma_theta=1e-5",
        "sensors.ranges.enabled=false", "sensors.heading.enabled=false",
        # the additive UKF, whose Q is the plant's σ_m² + u²σ_s² written out (the augmented
        # one's points carry the same noise; on these logs its fit is −8 % on σ_m)
        "estimation.ukf_noise=additive"])
    names = ["robot.wheel_rate_noise_std", "robot.slip_std"]
    truth = np.array([0.2, 0.1])
    f = fit_noise([record_log(s, 1000 + i) for i in range(10)], s, names,
                  dict(zip(names, truth * 10, strict=True)))
    assert np.all(np.abs(f.value / truth - 1) < 0.1), f.table()
    assert np.all((f.lower <= truth) & (truth <= f.upper)), f.table()
