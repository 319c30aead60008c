"""--overlay FILE (diffdrive.scenario.overlay): keys laid over a scenario before --set, as
--set lays them; a bad overlay is one line."""

from __future__ import annotations

from pathlib import Path

import pytest

from diffdrive.cli import main
from diffdrive.scenario import ScenarioError, load_scenario
from diffdrive.scenario.overlay import overlay_items

OVERLAY = """\
seed = 7
[robot]
initial_pose = [0.125, -0.25, 0.1]
[sensors.ranges]
sigma_rel = 0.0625
[[robot.faults.slip]]
t_start = 1.0
t_end = 2.0
fraction = 0.5
"""


def test_an_overlay_is_its_keys_set_one_by_one(tmp_path: Path) -> None:
    f = tmp_path / "o.toml"
    f.write_text(OVERLAY)
    items = overlay_items(f)
    assert set(items) == {"seed=7", "robot.initial_pose=[0.125, -0.25, 0.1]",
                          "sensors.ranges.sigma_rel=0.0625",
                          'robot.faults.slip=[{"t_start" = 1.0, "t_end" = 2.0, '
                          '"fraction" = 0.5}]'}
    laid = load_scenario("pset-trial-5", items)
    by_hand = load_scenario("pset-trial-5")
    by_hand.seed = 7
    by_hand.robot.initial_pose = (0.125, -0.25, 0.1)
    by_hand.sensors.ranges.sigma_rel = 0.0625
    by_hand.robot.faults.slip = [{"t_start": 1.0, "t_end": 2.0,  # type: ignore[list-item]
                                  "fraction": 0.5}]
    assert laid.model_dump() == type(by_hand).model_validate(by_hand.model_dump()).model_dump()
    # the rest of a table stands: the overlay's [sensors.ranges] is one key, not the table
    assert laid.sensors.ranges.mount_angles == by_hand.sensors.ranges.mount_angles


def _estimate(tmp_path: Path, name: str, *extra: str) -> dict:  # type: ignore[type-arg]
    import json

    from diffdrive.logs import write_csv
    from diffdrive.logs.record import record_log

    log = tmp_path / "l.csv"
    if not log.exists():
        write_csv(record_log(load_scenario("pset-trial-5", ["duration=2.0"])), log)
    assert main(["estimate", str(log), "--model", "pset-trial-5", "--set", "duration=2.0",
                 *extra, "--out", str(tmp_path / name), "--no-figures", "--quiet"]) == 0
    return json.loads((tmp_path / name / "summary.json").read_text())  # type: ignore[no-any-return]


def test_estimate_overlay_goes_before_set(tmp_path: Path) -> None:
    a = tmp_path / "a.toml"
    a.write_text("[sensors.ranges]\nsigma_rel = 0.2\n")
    b = tmp_path / "b.toml"
    b.write_text("[sensors.ranges]\nsigma_rel = 0.1\n[sensors.heading]\nsigma = 0.01\n")
    plain = _estimate(tmp_path, "plain")
    over = _estimate(tmp_path, "over", "--overlay", str(a))
    by_set = _estimate(tmp_path, "set", "--set", "sensors.ranges.sigma_rel=0.2")
    assert over["log_likelihood"] == by_set["log_likelihood"] != plain["log_likelihood"]
    # overlays in order, then --set
    both = _estimate(tmp_path, "both", "--overlay", str(b), "--overlay", str(a),
                     "--set", "sensors.heading.sigma=0.02")
    want = _estimate(tmp_path, "want", "--set", "sensors.ranges.sigma_rel=0.2",
                     "--set", "sensors.heading.sigma=0.02")
    assert both["log_likelihood"] == want["log_likelihood"]


@pytest.mark.parametrize("text,expect", [
    (None, "no such file"),
    ("[robot\nm = 1", "not valid TOML"),
    ("[sensors.rangs]\nsigma_rel = 0.1\n", "with --overlay {f}: unknown key 'sensors.rangs'"),
    ("[robot]\nm = -1.0\n", "with --overlay {f}: key 'robot.m' = -1.0: expected"),
    ("[robot]\nm = nan\n", "key 'robot.m' = nan: expected a finite number"),
    ('"a.b" = 1\n', "key 'a.b': expected a scenario key"),
])
def test_a_bad_overlay_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                   text: str | None, expect: str) -> None:
    f = tmp_path / "bad.toml"
    if text is not None:
        f.write_text(text)
    for argv in (["run", "paper-straight", "--overlay", str(f), "--out", str(tmp_path / "r")],
                 ["estimate", str(f), "--model", "pset-trial-5", "--overlay", str(f),
                  "--out", str(tmp_path / "e")]):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "Traceback" not in err, err
        assert f"--overlay {f}" in err and expect.format(f=f) in err, err
        assert not (tmp_path / "r").exists() and not (tmp_path / "e").exists()


def test_overlay_items_of_an_unreadable_value(tmp_path: Path) -> None:
    f = tmp_path / "d.toml"
    f.write_text("when = 1979-05-27\n")
    with pytest.raises(ScenarioError, match="key 'when' = datetime.date.*expected a number"):
        overlay_items(f)
