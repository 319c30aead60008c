"""ROS 2 bags: record --format bag → read → estimate equals the CSV's; a missing topic gets
one line and exit 2."""

from pathlib import Path

import numpy as np
import pytest

from diffdrive.cli import main
from diffdrive.logs import read
from diffdrive.logs.estimate import estimate_log
from diffdrive.scenario import load_scenario

pytest.importorskip("rosbags")


@pytest.mark.parametrize("name", ["paper-straight-ukf", "pset-trial-5"])
def test_bag_and_csv_give_the_same_estimates(name: str, tmp_path: Path) -> None:
    args = [name, "--set", "duration=2.0"]
    assert main(["record", *args, "--out", str(tmp_path / "l.csv")]) == 0
    assert main(["record", *args, "--out", str(tmp_path / "bag"), "--format", "bag"]) == 0
    assert (tmp_path / "bag" / "diffdrive.toml").is_file()
    a, b = read(str(tmp_path / "l.csv")), read(str(tmp_path / "bag"))
    np.testing.assert_array_equal(a.t, b.t)
    np.testing.assert_array_equal(a.inputs, b.inputs)  # float64 in JointState: exact
    assert a.readings.keys() == b.readings.keys()
    for k, z in a.readings.items():
        # positions and velocities exact; angles via quaternions 1 ulp; LaserScan float32
        tol = 1e-7 * np.nanmax(np.abs(z)) if k == "ranges" else 4e-16
        np.testing.assert_allclose(b.readings[k], z, rtol=0, atol=tol, err_msg=k)
        assert np.array_equal(np.isnan(b.readings[k]), np.isnan(z))
    s = load_scenario(name, ["duration=2.0"])
    ea, eb = estimate_log(a, s), estimate_log(b, s)
    # measured: 2e-9 / 4e-9 m; the UKF's α = 1e-3 centre weight magnifies the last bits
    np.testing.assert_allclose(eb.xs, ea.xs, rtol=0, atol=1e-7)
    np.testing.assert_allclose(eb.x, ea.x, rtol=0, atol=1e-7)
    if name == "paper-straight-ukf":  # no angle or range in the pose filter's input path
        np.testing.assert_array_equal(eb.run.nis["encoders"], ea.run.nis["encoders"])


def test_missing_topic_one_line_exit_2(tmp_path: Path,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    bag = tmp_path / "bag"
    assert main(["record", "pset-trial-5", "--set", "duration=1.0", "--out", str(bag),
                 "--format", "bag"]) == 0
    mapping = tmp_path / "map.toml"
    mapping.write_text((bag / "diffdrive.toml").read_text().replace('"/scan"', '"/laser"'))
    capsys.readouterr()
    assert main(["estimate", str(bag), "--mapping", str(mapping), "--model", "pset-trial-5",
                 "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert str(bag) in err and "topic '/laser' (bag.topics.ranges): not in the bag" in err
    assert not (tmp_path / "o").exists()
