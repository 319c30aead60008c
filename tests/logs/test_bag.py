"""ROS 2 bags: record --format bag → read → estimate is the CSV's, bit for bit; the bag's
rounding (ranges float32, angles via quaternions) is in the recorded log and idempotent; a
missing topic gets one line and exit 2."""

import math
from pathlib import Path

import numpy as np
import pytest

from diffdrive.cli import main
from diffdrive.logs import Log, read
from diffdrive.logs.bag import _yaw, angle_quat, read_bag, ros_angle, ros_representable, write_bag
from diffdrive.logs.estimate import estimate_log
from diffdrive.logs.record import record_log
from diffdrive.scenario import load_scenario


def assert_same_log(a: Log, b: Log) -> None:
    assert (a.mode, a.dt) == (b.mode, b.dt)
    ca, cb = a.columns(), b.columns()
    assert [n for n, _, _ in ca] == [n for n, _, _ in cb]
    for (n, _, x), (_, _, y) in zip(ca, cb, strict=True):
        assert np.array_equal(x, y, equal_nan=True), (n, np.nanmax(np.abs(x - y)))


def test_ros_angle_is_exact_through_the_quaternion_and_idempotent() -> None:
    rng = np.random.default_rng(7)
    angles = np.concatenate([rng.uniform(-np.pi, np.pi, 20000), rng.uniform(-30, 30, 2000),
                             rng.uniform(-1e-6, 1e-6, 1000), [0.0, np.pi, -np.pi, 5e-324,
                                                              math.nextafter(np.pi, 0)]])
    moved = 0
    for a in map(float, angles):
        r = ros_angle(a)
        assert _yaw(0.0, 0.0, *angle_quat(r)) == r  # the bag gives it back exactly
        assert ros_angle(r) == r  # rounding twice is rounding once
        assert -np.pi <= r <= np.pi  # atan2: −π for a −π (or −0.0 sine)
        d = abs(math.remainder(r - a, 2 * np.pi))
        assert d <= 2 * math.ulp(max(abs(a), np.pi)) if abs(a) > np.pi else d <= math.ulp(a)
        moved += -np.pi < a <= np.pi and r != a
    assert moved < 0.05 * 20000  # most in-range angles are carried as they are
    assert math.isnan(ros_angle(math.nan))


@pytest.mark.parametrize("name", ["paper-straight-ukf", "pset-trial-5"])
def test_recorded_log_is_ros_representable(name: str) -> None:
    """record's log is unchanged by the rounding; the raw log rounds to it; ranges float32."""
    s = load_scenario(name, ["duration=2.0"])
    log, raw = record_log(s), record_log(s, ros=False)
    assert_same_log(ros_representable(log), log)
    assert_same_log(ros_representable(raw), log)
    for k, z in log.readings.items():
        rel = np.nanmax(np.abs(z - raw.readings[k]) / np.maximum(np.abs(raw.readings[k]), 1))
        assert rel <= (6e-8 if k == "ranges" else 4.5e-16), (k, rel)
    if "ranges" in log.readings:
        r = log.readings["ranges"]
        np.testing.assert_array_equal(r, r.astype(np.float32).astype(np.float64))


pytest.importorskip("rosbags")


@pytest.mark.parametrize("name", ["paper-straight-ukf", "pset-trial-5"])
def test_bag_and_csv_give_the_same_estimates(name: str, tmp_path: Path) -> None:
    args = [name, "--set", "duration=2.0"]
    assert main(["record", *args, "--out", str(tmp_path / "l.csv")]) == 0
    assert main(["record", *args, "--out", str(tmp_path / "bag"), "--format", "bag"]) == 0
    assert (tmp_path / "bag" / "diffdrive.toml").is_file()
    # the storage file is named for the bag, not for the temporary folder it was written in
    assert sorted(p.name for p in (tmp_path / "bag").iterdir()) == [
        "bag.db3", "diffdrive.toml", "metadata.yaml"]
    assert "tmp" not in (tmp_path / "bag" / "metadata.yaml").read_text()
    a, b = read(str(tmp_path / "l.csv")), read(str(tmp_path / "bag"))
    assert_same_log(a, b)  # every column, the truth's v, ω too (nav_msgs/Odometry)
    s = load_scenario(name, ["duration=2.0"])
    ea, eb = estimate_log(a, s), estimate_log(b, s)
    for f in ("x", "P", "xs", "Ps", "nees", "nees_s"):
        assert np.array_equal(getattr(ea, f), getattr(eb, f), equal_nan=True), f
    assert ea.summary == {**eb.summary, "log": ea.summary["log"]}


def test_bag_round_trip_is_the_rounding(tmp_path: Path) -> None:
    """write_bag → read_bag of a log not yet rounded gives ros_representable of it: the
    rounding and the bag are one thing, and a second trip changes nothing."""
    raw = record_log(load_scenario("pset-trial-5", ["duration=1.0"]), ros=False)
    once = read_bag(write_bag(raw, tmp_path / "a"))
    assert_same_log(once, ros_representable(raw))
    assert_same_log(read_bag(write_bag(once, tmp_path / "b")), once)


def test_a_pose_only_truth_is_read(tmp_path: Path) -> None:
    """A bag whose truth is geometry_msgs/PoseStamped (an earlier record's, or a robot's):
    the pose, with truth.v and truth.omega blank."""
    from rosbags.rosbag2 import Writer

    from diffdrive.logs.bag import _typestore

    ts = _typestore()
    T = ts.types
    z, w = angle_quat(0.5)
    with Writer(tmp_path / "b", version=9) as wr:
        ci = wr.add_connection("/cmd", "sensor_msgs/msg/JointState", typestore=ts)
        ct = wr.add_connection("/gt", "geometry_msgs/msg/PoseStamped", typestore=ts)
        for k in range(3):
            ns = k * 100_000_000
            hdr = T["std_msgs/msg/Header"](
                stamp=T["builtin_interfaces/msg/Time"](sec=0, nanosec=ns), frame_id="odom")
            js = T["sensor_msgs/msg/JointState"](
                header=hdr, name=["l", "r"], position=np.zeros(0),
                velocity=np.array([1.0, 2.0 + k]), effort=np.zeros(0))
            wr.write(ci, ns, ts.serialize_cdr(js, "sensor_msgs/msg/JointState"))
            pose = T["geometry_msgs/msg/Pose"](
                position=T["geometry_msgs/msg/Point"](x=0.25 * k, y=-1.0, z=0.0),
                orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=z, w=w))
            ps = T["geometry_msgs/msg/PoseStamped"](header=hdr, pose=pose)
            wr.write(ct, ns, ts.serialize_cdr(ps, "geometry_msgs/msg/PoseStamped"))
    mapping = tmp_path / "m.toml"
    mapping.write_text('[bag]\nmode = "kinematic"\ndt = 0.1\n[bag.topics]\ninputs = "/cmd"\n'
                       'truth = "/gt"\n')
    log = read_bag(tmp_path / "b", mapping)
    np.testing.assert_array_equal(log.inputs, [[1.0, 2.0], [1.0, 3.0], [1.0, 4.0]])
    np.testing.assert_array_equal(log.truth[:, :3], [[0.0, -1.0, 0.5], [0.25, -1.0, 0.5],
                                                     [0.5, -1.0, 0.5]])
    assert np.isnan(log.truth[:, 3:]).all()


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


def test_a_negative_range_in_a_bag_is_a_counted_skip(tmp_path: Path) -> None:
    """The bag reader screens the readings as the CSV reader does (one implementation)."""
    from diffdrive.logs.format import LogWarning

    log = record_log(load_scenario("pset-trial-5", ["duration=1.0"]))
    k = int(np.flatnonzero(np.isfinite(log.readings["ranges"][:, 0]))[1])
    log.readings["ranges"][k, 0] = -1.0
    path = write_bag(log, tmp_path / "neg")
    with pytest.warns(LogWarning, match=r"column 'ranges.0': 1 reading skipped"):
        back = read_bag(path)
    assert back.skipped == {"ranges.0": 1} and np.isnan(back.readings["ranges"][k, 0])
