"""ROS 2 bags through the ``rosbags`` package (the ``ros`` extra): a bag → :class:`Log` by a
small topic mapping, and a :class:`Log` → bag (``diffdrive record --format bag``).

The mapping (a TOML file, or the ``diffdrive.toml`` that ``record`` puts in the bag folder)::

    [bag]
    mode = "kinematic"      # or "dynamic"
    dt = 0.1                # the log's step [s]; a message goes to row round(t / dt)
    [bag.topics]            # a sensor kind (or inputs / truth) → its topic
    inputs = "/wheel_command"   # sensor_msgs/JointState [left, right]: velocity or effort
    encoders = "/odom"          # nav_msgs/Odometry: twist.linear.x, twist.angular.z
    wheel_rates = "/joint_states"  # sensor_msgs/JointState velocity [left, right]
    gyro = "/imu"               # sensor_msgs/Imu angular_velocity.z
    heading = "/imu/heading"    # sensor_msgs/Imu orientation (yaw)
    pose = "/pose_fix"          # geometry_msgs/PoseStamped (x, y, yaw)
    ranges = "/scan"            # sensor_msgs/LaserScan, or a list of sensor_msgs/Range topics
    truth = "/ground_truth"     # nav_msgs/Odometry (pose, twist), or geometry_msgs/PoseStamped
    [bag.beams]
    ranges = [0, 1]             # the LaserScan indices of the model's beams, in order

Times are the messages' header stamps relative to the first input's. With ``version = 2`` in
``[bag]`` (``dt`` then optional) the rows are the messages' own stamps, in integer nanoseconds
(t = ns / 1e9), not a grid: each stamp is a row, its input the last input message's (held), and
``inputs = "velocity"`` takes the inputs from a nav_msgs/Odometry twist (v, ω). Floats of
sensor_msgs/LaserScan and Range are float32 in ROS, and angles travel as quaternions: a bag
round trip is exact for positions, velocities and torques, and for ranges and angles it is
:func:`ros_representable`, which ``record`` applies already, so that a recorded log's bag
round trip is exact (docs/logs.md).
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from diffdrive.logs.format import (
    MODES,
    SENSOR_COLUMNS,
    VERSION,
    VERSION_TIMED,
    Log,
    LogError,
    accept,
)

MAPPING_NAME = "diffdrive.toml"
DEFAULT_TOPICS = {"inputs": "/wheel_command", "encoders": "/odom",
                  "wheel_rates": "/joint_states", "gyro": "/imu", "heading": "/imu/heading",
                  "pose": "/pose_fix", "ranges": "/scan", "truth": "/ground_truth"}
MSGTYPE = {"inputs": "sensor_msgs/msg/JointState", "encoders": "nav_msgs/msg/Odometry",
           "wheel_rates": "sensor_msgs/msg/JointState", "gyro": "sensor_msgs/msg/Imu",
           "heading": "sensor_msgs/msg/Imu", "pose": "geometry_msgs/msg/PoseStamped",
           "ranges": "sensor_msgs/msg/LaserScan", "truth": "nav_msgs/msg/Odometry"}
#: other message types a kind may come in (a truth of the pose only: v, ω blank)
ALSO_READ = {"truth": ("geometry_msgs/msg/PoseStamped",)}
RANGE_MSG = "sensor_msgs/msg/Range"
#: the inputs' type with inputs = "velocity" (the odometry's twist)
VELOCITY_MSG = "nav_msgs/msg/Odometry"


def _typestore() -> Any:
    try:
        from rosbags.typesys import Stores, get_typestore
    except ImportError:  # pragma: no cover - the ros extra
        raise LogError("ROS 2 bags need the rosbags package: pip install 'diffdrive[ros]'") \
            from None
    return get_typestore(Stores.ROS2_HUMBLE)


def _yaw(x: float, y: float, z: float, w: float) -> float:
    """Yaw of a quaternion (x, y, z, w) (ZYX Euler angles), in [−π, π]."""
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def yaw(q: Any) -> float:
    """Yaw of a quaternion message (its x, y, z, w)."""
    return _yaw(q.x, q.y, q.z, q.w)


#: the (z, w) ulp steps angle_quat tries, nearest first (found within them: 98 % of angles)
_NUDGES = sorted(((i, j) for i in range(-3, 4) for j in range(-3, 4)),
                 key=lambda p: (abs(p[0]) + abs(p[1]), p))


def _step(v: float, n: int) -> float:
    """``v`` moved by n ulps (up for n > 0)."""
    for _ in range(abs(n)):
        v = math.nextafter(v, math.copysign(math.inf, n))
    return v


def angle_quat(a: float) -> tuple[float, float]:
    """(z, w) of the yaw-only quaternion the bag writer sends for the angle ``a`` [rad]:
    (sin a/2, cos a/2) moved by a few ulps so that :func:`yaw` gives back exactly ``a`` where
    such a neighbour exists (yaw ∘ the plain (sin, cos) is off by an ulp for a fifth of the
    angles, and does not settle when repeated); else the plain (sin a/2, cos a/2)."""
    z0, w0 = math.sin(a / 2), math.cos(a / 2)
    for i, j in _NUDGES:
        z, w = _step(z0, i), _step(w0, j)
        if _yaw(0.0, 0.0, z, w) == a:
            return z, w
    return z0, w0


def ros_angle(a: float) -> float:
    """The angle a bag carries for ``a``: ``yaw(angle_quat(·))`` repeated to its fixed point,
    so a second rounding and every later bag round trip leave it unchanged. ``a`` wrapped to
    [−π, π], moved by at most a few ulps (in practice at most 1); a blank (NaN) stays blank."""
    if not math.isfinite(a):
        return math.nan
    for _ in range(16):
        b = _yaw(0.0, 0.0, *angle_quat(a))
        if b == a:
            return a
        a = b
    raise AssertionError(f"angle {a!r}: no bag-exact neighbour found")  # pragma: no cover


def read_mapping(path: str | Path, source: str) -> dict[str, Any]:
    p = Path(path)
    try:
        doc = tomllib.loads(p.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise LogError(f"{p}: cannot read the bag mapping ({exc})") from None
    bag = doc.get("bag")
    if not isinstance(bag, dict):
        raise LogError(f"{p}: key 'bag': missing, expected a [bag] table")
    if bag.get("version", VERSION) not in (VERSION, VERSION_TIMED):
        raise LogError(f"{p}: key 'bag.version' = {bag.get('version')!r}: expected {VERSION} "
                       f"or {VERSION_TIMED}")
    if bag.get("mode") not in MODES:
        raise LogError(f"{p}: key 'bag.mode' = {bag.get('mode')!r}: expected kinematic or "
                       "dynamic")
    timed = bag.get("version", VERSION) == VERSION_TIMED
    if (not timed or "dt" in bag) and (not isinstance(bag.get("dt"), int | float)
                                       or not bag["dt"] > 0):
        raise LogError(f"{p}: key 'bag.dt' = {bag.get('dt')!r}: expected a positive number")
    if bag.get("inputs", "commands") not in ("commands", "velocity") or (
            bag.get("inputs") == "velocity" and (not timed or bag["mode"] != "kinematic")):
        raise LogError(f"{p}: key 'bag.inputs' = {bag.get('inputs')!r}: expected \"velocity\" "
                       "with version = 2 and mode = \"kinematic\", or none")
    topics = bag.get("topics", {})
    for k in topics:
        if k not in DEFAULT_TOPICS:
            raise LogError(f"{p}: key 'bag.topics.{k}': unknown, expected one of "
                           f"{', '.join(DEFAULT_TOPICS)}")
    if "inputs" not in topics:
        raise LogError(f"{p}: key 'bag.topics.inputs': missing, expected the inputs' topic")
    return bag


def read_bag(path: str | Path, mapping: str | Path | None = None) -> Log:
    """A ROS 2 bag folder → :class:`Log` (the mapping defaults to the bag's diffdrive.toml)."""
    from rosbags.rosbag2 import Reader

    ts = _typestore()
    path = Path(path)
    src = str(path)
    bag = read_mapping(mapping or path / MAPPING_NAME, src)
    mode, topics = bag["mode"], dict(bag["topics"])
    dt = float(bag.get("dt", math.nan))
    version = int(bag.get("version", VERSION))
    velocity = bag.get("inputs") == "velocity"
    beams = list(bag.get("beams", {}).get("ranges", []))
    try:
        reader = Reader(path)
        reader.open()
    except Exception as exc:  # rosbags raises its own errors for a missing/bad bag
        raise LogError(f"{src}: not a readable ROS 2 bag ({exc})") from None
    try:
        by_topic = {c.topic: c for c in reader.connections}
        wanted: dict[str, list[str]] = {}
        for kind, t in topics.items():
            names = list(t) if isinstance(t, list) else [t]
            for n in names:
                if n not in by_topic:
                    raise LogError(f"{src}: topic {n!r} (bag.topics.{kind}): not in the bag; "
                                   f"it has {', '.join(sorted(by_topic)) or 'no topics'}")
                exp = (RANGE_MSG,) if isinstance(t, list) else (
                    (VELOCITY_MSG,) if kind == "inputs" and velocity
                    else (MSGTYPE[kind], *ALSO_READ.get(kind, ())))
                if by_topic[n].msgtype not in exp:
                    raise LogError(f"{src}: topic {n!r}: type {by_topic[n].msgtype}, expected "
                                   f"{' or '.join(exp)}")
            wanted[kind] = names
        rows: dict[str, dict[int, list[float]]] = {k: {} for k in topics}
        stamps: list[tuple[str, float, list[float], int]] = []
        nss: list[int] = []
        for conn, _, raw in reader.messages([by_topic[n] for ns in wanted.values() for n in ns]):
            msg = ts.deserialize_cdr(raw, conn.msgtype)
            t = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec
            for kind, names in wanted.items():
                if conn.topic in names:
                    stamps.append((kind, t, _values(kind, msg, mode, beams, src, velocity),
                                   names.index(conn.topic)))
                    nss.append(msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec)
    finally:
        reader.close()
    if version == VERSION_TIMED:
        return _timed_log(src, mode, dt, topics, wanted, beams, stamps, nss, velocity)
    t_in = [t for k, t, _, _ in stamps if k == "inputs"]
    if not t_in:
        raise LogError(f"{src}: topic {topics['inputs']!r}: no messages, expected the inputs")
    t0 = min(t_in)
    T1 = int(round((max(t for _, t, _, _ in stamps) - t0) / dt)) + 1
    for kind, t, vals, j in stamps:
        k = int(round((t - t0) / dt))
        if k >= 0:
            rows[kind].setdefault(k, [math.nan] * len(wanted[kind]) if len(wanted[kind]) > 1
                                  else [])
            if len(wanted[kind]) > 1:
                rows[kind][k][j] = vals[0]
            else:
                rows[kind][k] = vals

    def table(kind: str, m: int) -> np.ndarray:
        a = np.full((T1, m), np.nan)
        for k, v in rows[kind].items():
            if k < T1:
                a[k, :len(v)] = v
        return a

    inputs = table("inputs", 2)
    readings = {}
    for kind in ("encoders", "wheel_rates", "gyro", "pose", "heading", "ranges"):
        if kind in topics:
            m = len(SENSOR_COLUMNS[kind]) if kind != "ranges" else (
                len(wanted[kind]) if len(wanted[kind]) > 1 else len(beams))
            readings[kind] = table(kind, m)
    truth = None
    if "truth" in topics:
        truth = table("truth", 5)
    log = Log(mode, dt, np.arange(T1, dtype=np.float64) * dt, inputs, readings, truth, src)
    return accept(log)


def _timed_log(src: str, mode: str, dt: float, topics: dict[str, Any],
               wanted: dict[str, list[str]], beams: list[int],
               stamps: list[tuple[str, float, list[float], int]], nss: list[int],
               velocity: bool) -> Log:
    """A version-2 log of a bag's messages: a row per distinct stamp from the first input's
    on, t = (ns − ns₀) / 1e9 (integer nanoseconds, so a write-read round trip keeps every
    time); each row's input the last input message's at or before it (held)."""
    ns_in = [n for (k, _, _, _), n in zip(stamps, nss, strict=True) if k == "inputs"]
    if not ns_in:
        raise LogError(f"{src}: topic {topics['inputs']!r}: no messages, expected the inputs")
    ns0 = min(ns_in)
    grid = np.unique(np.asarray([n - ns0 for n in nss if n >= ns0], dtype=np.int64))
    T1 = grid.size
    row = {int(n): k for k, n in enumerate(grid)}
    width = {k: (2 if k == "inputs" else 5 if k == "truth" else
                 len(wanted[k]) if (k == "ranges" and len(wanted[k]) > 1) else
                 len(beams) if k == "ranges" else len(SENSOR_COLUMNS[k])) for k in topics}
    tables = {k: np.full((T1, m), np.nan) for k, m in width.items()}
    for (kind, _, vals, j), n in zip(stamps, nss, strict=True):
        if n < ns0:
            continue
        k = row[n - ns0]
        if kind == "ranges" and len(wanted[kind]) > 1:
            tables[kind][k, j] = vals[0]
        else:
            tables[kind][k, :len(vals)] = vals
    inputs = tables.pop("inputs")
    have = np.isfinite(inputs).all(axis=1)
    last = np.maximum.accumulate(np.where(have, np.arange(T1), 0))
    inputs = inputs[last]  # held from the last input message (row 0 has one)
    truth = tables.pop("truth", None)
    log = Log(mode, dt, grid.astype(np.float64) / 1e9, inputs, tables, truth, src,  # type: ignore[arg-type]
              VERSION_TIMED, "velocity" if velocity else "commands")
    return accept(log)


def _values(kind: str, msg: Any, mode: str, beams: list[int], src: str,
            velocity: bool = False) -> list[float]:
    if kind == "inputs" and velocity:  # nav_msgs/Odometry: the twist's (v, ω)
        tw = msg.twist.twist
        return [float(tw.linear.x), float(tw.angular.z)]
    if kind == "inputs":
        a = msg.velocity if mode == "kinematic" else msg.effort
        if len(a) != 2:
            raise LogError(f"{src}: inputs JointState: {len(a)} values, expected 2 "
                           "(left, right wheel)")
        return [float(a[0]), float(a[1])] if mode == "kinematic" else [float(a[1]),
                                                                       float(a[0])]
    if kind == "encoders":
        tw = msg.twist.twist
        return [float(tw.linear.x), float(tw.angular.z)]
    if kind == "wheel_rates":
        return [float(msg.velocity[0]), float(msg.velocity[1])]
    if kind == "gyro":
        return [float(msg.angular_velocity.z)]
    if kind == "heading":
        return [yaw(msg.orientation)]
    if kind in ("pose", "truth"):
        p = msg.pose.pose if hasattr(msg, "twist") else msg.pose  # Odometry or PoseStamped
        xyt = [float(p.position.x), float(p.position.y), yaw(p.orientation)]
        if hasattr(msg, "twist"):  # a truth's v, ω
            xyt += [float(msg.twist.twist.linear.x), float(msg.twist.twist.angular.z)]
        return xyt
    if hasattr(msg, "ranges"):  # LaserScan: the chosen beams
        r = np.asarray(msg.ranges, dtype=np.float64)
        if any(b >= r.size for b in beams):
            raise LogError(f"{src}: LaserScan with {r.size} ranges, expected the indices "
                           f"bag.beams.ranges = {beams}")
        return [float(r[b]) for b in beams]
    return [float(msg.range)]


def _series(log: Log) -> dict[str, np.ndarray]:
    """Each topic's values, (T+1, m): the inputs, every sensor, the truth."""
    series: dict[str, np.ndarray] = {"inputs": log.inputs, **log.readings}
    if log.truth is not None:
        series["truth"] = log.truth
    return series


def _sent(kind: str, a: np.ndarray) -> np.ndarray:
    """(T+1,) bool: the rows of ``kind`` that go into the bag as a message: every value
    finite (a truth: the pose; its v, ω may be blank)."""
    return np.isfinite(a[:, :3] if kind == "truth" else a).all(axis=1)


def ros_representable(log: Log) -> Log:
    """``log`` as a ROS 2 bag carries it, so that ``read_bag(write_bag(·))`` gives it back bit
    for bit, and the CSV, Parquet and bag of one recorded run are the same log.

    The ranges as float32 (sensor_msgs/LaserScan, Range: a relative change ≤ 6e-8); every
    angle (heading, pose θ, truth θ) by :func:`ros_angle` (the quaternion's yaw: wrapped to
    [−π, π], at most a few ulps, in practice ≤ 1); t = k·dt (the bag's rows are its stamps
    over dt); a row the writer does not send (a value blank) blank. All far below any
    sensor's σ. Idempotent: rounding twice is rounding once.
    """
    angles = np.vectorize(ros_angle, otypes=[np.float64])
    T1 = log.t.size
    s = {}
    for kind, a in _series(log).items():
        a = np.array(a, dtype=np.float64)
        if kind == "landmarks":  # no ROS message carries them: kept as they are
            s[kind] = a
            continue
        a[~_sent(kind, a)] = np.nan
        if kind == "ranges":
            a = a.astype(np.float32).astype(np.float64)
        j = {"heading": 0, "pose": 2, "truth": 2}.get(kind)
        if j is not None and a.shape[0]:
            a[:, j] = angles(a[:, j])
        s[kind] = a
    truth = s.pop("truth", None)
    inputs = s.pop("inputs")
    if log.version == VERSION_TIMED:  # the stamps in integer ns from the first row's
        t = np.round((log.t - log.t[0]) * 1e9) / 1e9
    else:
        t = np.arange(T1, dtype=np.float64) * log.dt
    return Log(log.mode, log.dt, t, inputs, s, truth, log.source, log.version, log.inputs_kind)


def write_bag(log: Log, path: str | Path, name: str | None = None) -> Path:
    """``log`` as a ROS 2 bag folder (sqlite3) with its diffdrive.toml mapping. ``name``: the
    storage file's stem when ``path`` is a temporary folder that will be renamed to it."""
    from rosbags.rosbag2 import Writer

    if "landmarks" in log.readings:
        raise LogError(f"{log.source}: sensor 'landmarks': no ROS 2 message type carries "
                       "landmark readings here; expected --format csv or parquet")
    ts = _typestore()
    T = ts.types
    path = Path(path)
    Header, Time = T["std_msgs/msg/Header"], T["builtin_interfaces/msg/Time"]
    Q, V3, Pt = T["geometry_msgs/msg/Quaternion"], T["geometry_msgs/msg/Vector3"], \
        T["geometry_msgs/msg/Point"]
    Pose = T["geometry_msgs/msg/Pose"]
    z9, z36 = np.zeros(9), np.zeros(36)

    def hdr(t: float) -> Any:
        ns = int(round(t * 1e9))
        return Header(stamp=Time(sec=ns // 10**9, nanosec=ns % 10**9), frame_id="odom")

    def quat(th: float) -> Any:
        z, w = angle_quat(float(th))
        return Q(x=0.0, y=0.0, z=z, w=w)

    def pose(v: Any) -> Any:
        return Pose(position=Pt(x=float(v[0]), y=float(v[1]), z=0.0), orientation=quat(v[2]))

    def joint(t: float, a: Any, field: str) -> Any:
        vals = {"position": np.zeros(0), "velocity": np.zeros(0), "effort": np.zeros(0)}
        vals[field] = np.asarray(a, dtype=np.float64)
        return T["sensor_msgs/msg/JointState"](header=hdr(t), name=["left_wheel",
                                                                     "right_wheel"], **vals)

    def imu(t: float, th: float = 0.0, w: float = 0.0) -> Any:
        return T["sensor_msgs/msg/Imu"](header=hdr(t), orientation=quat(th),
                                         orientation_covariance=z9,
                                         angular_velocity=V3(x=0.0, y=0.0, z=float(w)),
                                         angular_velocity_covariance=z9,
                                         linear_acceleration=V3(x=0.0, y=0.0, z=0.0),
                                         linear_acceleration_covariance=z9)

    def make(kind: str, t: float, v: Any) -> Any:
        if kind == "inputs" and log.inputs_kind == "velocity":
            return make("encoders", t, v)  # nav_msgs/Odometry: the twist
        if kind == "inputs":
            if log.mode == "kinematic":
                return joint(t, v, "velocity")
            return joint(t, [v[1], v[0]], "effort")  # (τ_R, τ_L) → [left, right]
        if kind in ("encoders", "truth"):  # encoders: the twist; truth: pose and twist
            pv = (v[:3], v[3:]) if kind == "truth" else ([0, 0, 0], v)
            tw = T["geometry_msgs/msg/Twist"](linear=V3(x=float(pv[1][0]), y=0.0, z=0.0),
                                              angular=V3(x=0.0, y=0.0, z=float(pv[1][1])))
            return T["nav_msgs/msg/Odometry"](
                header=hdr(t), child_frame_id="base_link",
                pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose(pv[0]),
                                                                covariance=z36),
                twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=tw, covariance=z36))
        if kind == "wheel_rates":
            return joint(t, v, "velocity")
        if kind == "gyro":
            return imu(t, w=v[0])
        if kind == "heading":
            return imu(t, th=v[0])
        if kind == "pose":
            return T["geometry_msgs/msg/PoseStamped"](header=hdr(t), pose=pose(v))
        return T["sensor_msgs/msg/LaserScan"](
            header=hdr(t), angle_min=0.0, angle_max=0.0, angle_increment=0.0,
            time_increment=0.0, scan_time=0.0, range_min=0.0, range_max=float("inf"),
            ranges=np.asarray(v, dtype=np.float32), intensities=np.zeros(0, np.float32))

    series = _series(log)
    with Writer(path, version=9) as w:
        types = {k: VELOCITY_MSG if (k == "inputs" and log.inputs_kind == "velocity")
                 else MSGTYPE[k] for k in series}
        conns = {k: w.add_connection(DEFAULT_TOPICS[k], types[k], typestore=ts)
                 for k in series}
        sent = {k: _sent(k, a) for k, a in series.items()}
        for k in range(log.t.size):
            t = float(log.t[k] - log.t[0])
            for kind, a in series.items():
                if sent[kind][k]:
                    msg = make(kind, t, a[k])
                    w.write(conns[kind], int(round(t * 1e9)),
                            ts.serialize_cdr(msg, types[kind]))
    lines = ["[bag]", f'mode = "{log.mode}"']
    if log.version == VERSION_TIMED:
        lines += [f"version = {VERSION_TIMED}"]
        if log.inputs_kind == "velocity":
            lines += ['inputs = "velocity"']
    if log.version == VERSION or math.isfinite(log.dt):
        lines += [f"dt = {log.dt!r}"]
    lines += ["", "[bag.topics]"]
    lines += [f'{k} = "{DEFAULT_TOPICS[k]}"' for k in series]
    if "ranges" in series:
        lines += ["", "[bag.beams]", f"ranges = {list(range(series['ranges'].shape[1]))}"]
    (path / MAPPING_NAME).write_text("\n".join(lines) + "\n")
    if name is not None and name != path.name:
        _rename_storage(path, name)
    return path


def _rename_storage(path: Path, name: str) -> None:
    """rosbags names the storage file after the folder it writes; a bag written in a
    temporary folder (to be renamed into place) gets its storage file named for the final
    one, ``name``.db3, and metadata.yaml's references with it."""
    old = path / f"{path.name}.db3"
    if not old.is_file():
        return
    old.rename(path / f"{name}.db3")
    meta = path / "metadata.yaml"
    meta.write_text(meta.read_text().replace(old.name, f"{name}.db3"))
