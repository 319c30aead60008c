"""`fit` over several logs each with its own model (`--model` once per log): each log's
likelihood is that of its own model (its start, here), the parameters shared."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from diffdrive.cli import main
from diffdrive.logs import write
from diffdrive.logs.fit import log_likelihood
from diffdrive.logs.record import record_log
from diffdrive.logs.toml_out import to_toml
from diffdrive.scenario import load_scenario

# on the preset's circle (centre (2, 0), radius 2.5): at phase 0, and half-way round
STARTS = (([4.5, 0.0, 1.5707963267948966], 0.0),
          ([-0.5, 0.0, -1.5707963267948966], 3.141592653589793))
PARAMS = ["sensors.landmarks.sigma_range", "sensors.landmarks.sigma_bearing"]


@pytest.fixture(scope="module")
def two_robots(tmp_path_factory: pytest.TempPathFactory) -> tuple[list, list, list[Path]]:
    """Two mrclam-like robots on circles from their own starts: (scenarios, logs, files of
    the scenario and the log, per robot)."""
    d = tmp_path_factory.mktemp("two")
    models, logs, files = [], [], []
    for k, (x0, phase) in enumerate(STARTS):
        s = load_scenario("mrclam-like", ["duration=20", f"robot.initial_pose={x0}",
                                          f"reference.phase={phase}"])
        log = record_log(s, 5 + k)
        path = d / f"robot{k}.csv"
        write(log, path)
        scn = d / f"robot{k}.toml"
        scn.write_text(to_toml(s.model_dump(mode="json")))
        models.append(s)
        logs.append(log)
        files += [scn, path]
    return models, logs, files


def test_each_log_is_scored_with_its_own_model(two_robots: tuple) -> None:
    models, logs, _ = two_robots
    sig = np.array([[0.1, 0.03], [0.2, 0.05]])
    joint = log_likelihood(logs, models, PARAMS, sig)
    apart = sum(log_likelihood([lg], m, PARAMS, sig) for lg, m in zip(logs, models, strict=True))
    np.testing.assert_allclose(joint, apart, rtol=1e-12)
    # the second robot scored from the first one's start: a filter 4 m off its readings
    wrong = log_likelihood(logs, models[0], PARAMS, sig)
    assert (wrong < joint - 100.0).all()


def test_fit_takes_a_model_per_log(two_robots: tuple, tmp_path: Path,
                                   capsys: pytest.CaptureFixture[str]) -> None:
    _, _, (s0, l0, s1, l1) = two_robots
    out = tmp_path / "fit"
    assert main(["fit", str(l0), str(l1), "--model", str(s0), "--model", str(s1), "--params",
                 ",".join(PARAMS), "--out", str(out), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    # the readings were simulated with σ_range 0.1 m, σ_bearing 0.03 rad (the preset's)
    assert doc["params"]["sensors.landmarks.sigma_range"]["value"] == pytest.approx(0.1, rel=0.2)
    assert doc["params"]["sensors.landmarks.sigma_bearing"]["value"] == pytest.approx(0.03,
                                                                                       rel=0.2)
    assert (out / "fitted_params.toml").is_file()
    assert main(["fit", str(l0), str(l1), "--model", str(s0), "--model", str(s1), "--model",
                 str(s0), "--params", ",".join(PARAMS), "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "3 --model for 2 logs" in err[0]
    assert not (tmp_path / "x").exists()
