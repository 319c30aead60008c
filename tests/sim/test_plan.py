"""The plan and parameters per member: a member with given values runs exactly as a batch of
those values alone (bit for bit), and the loop rebuilds every per-member number in its place."""

from __future__ import annotations

import numpy as np
import pytest

from diffdrive.scenario import load_scenario
from diffdrive.sim import loop
from diffdrive.sim.engine import simulate
from diffdrive.sim.plan import PlanError, make_plan, with_values

# three presets, two keys each: noise and gains, sensors and gates, the plant and the filter
CASES = [
    ("paper-straight-ukf", {"controller.C1": [1.0, 3.0, 5.0],
                            "sensors.pose.sigma_xy": [0.01, 0.05, 0.2]}),
    ("pset-trial-5", {"robot.slip_std": [0.01, 0.05, 0.1],
                      "sensors.heading.sigma": [0.001, 0.01, 0.05]}),
    ("every-feature", {"robot.m": [8.0, 10.0, 12.0],
                       "estimation.gate_prob": [0.99, 0.999, 0.9999]}),
]


@pytest.mark.parametrize(("name", "values"), CASES, ids=[c[0] for c in CASES])
def test_a_member_with_given_values_is_a_run_of_those_values(name: str,
                                                             values: dict[str, list]) -> None:
    s = load_scenario(name, ["duration=1.5"])
    seeds = [11, 12, 13]
    batch = simulate(s, seeds, keep=3, values=values)
    assert len({tuple(r) for r in make_plan(s, seeds, values).MP}) == 3  # the rows differ
    for i, seed in enumerate(seeds):
        alone = simulate(with_values(s, {k: v[i] for k, v in values.items()}), [seed], keep=1)
        for c, rows in batch.trajectories.items():
            np.testing.assert_array_equal(rows[:, i], alone.trajectories[c][:, 0], err_msg=c)
        for k, v in batch.metrics.items():
            np.testing.assert_array_equal(v[i], alone.metrics[k][0], err_msg=k)


def test_member_params_puts_every_number_of_the_row_in_its_field() -> None:
    """The compiled rebuild (hand-written offsets) against the row's column names, which
    come from the NamedTuples' own annotations."""
    lp = make_plan(load_scenario("every-feature")).lp
    row = np.arange(1.0, loop.MEMBER_WIDTH + 1.0)
    got = loop.member_params(lp, row[None, :], 0)
    parts = {"plant": got.plant, "control": got.control, "est": got.est, "rng": got.rng,
             "lm": got.lm}
    parts.update({f"sensors[{j}]": sp for j, sp in enumerate(got.sensors)})
    names = loop.member_names()
    assert len(names) == loop.MEMBER_WIDTH == len(set(names))
    for j, name in enumerate(names):
        head, field = name.rsplit(".", 1)
        assert getattr(parts[head], field) == row[j], name
    # what is not a per-member number stays the batch's
    assert got.dt == lp.dt and got.steps == lp.steps
    assert loop.member_structure(got) == loop.member_structure(lp)
    assert [sp.period for sp in got.sensors] == [sp.period for sp in lp.sensors]


def test_keys_that_change_the_loop_s_structure_cannot_vary_per_member() -> None:
    s = load_scenario("paper-straight-ukf")
    for key, vals in (("sensors.pose.rate_hz", [10.0, 20.0]),
                      ("estimation.alpha", [0.5, 1.0]),
                      ("reference.speed", [0.1, 0.2])):
        with pytest.raises(PlanError, match=key.replace(".", r"\.")):
            make_plan(s, [1, 2], {key: vals})
    with pytest.raises(PlanError, match="2 values per member, expected 3"):
        make_plan(s, [1, 2, 3], {"controller.C1": [1.0, 2.0]})
    with pytest.raises(PlanError, match="sensors.pose.sigma_xy"):
        make_plan(s, [1, 2], {"sensors.pose.sigma_xy": [0.1, -2.0]})  # a σ is ≥ 0
