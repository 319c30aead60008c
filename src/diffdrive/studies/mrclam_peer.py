"""Peer: the FilterPy EKF a user would write for one MRCLAM robot, scored against Vicon.

    python benchmarks/mrclam_peer.py DATA/MRCLAM_Dataset6 \
        [--robots 1,2,3,4,5] [--start S] [--end E] [--gate] [--json PATH]

(``diffdrive study mrclam`` runs it beside the engine; it needs FilterPy, the bench extra.)

Dataset: K. Y. K. Leung, Y. Halpern, T. D. Barfoot and H. H. T. Liu, "The UTIAS Multi-Robot
Cooperative Localization and Mapping Dataset", IJRR 30(8):969–974, 2011.

The filter (:class:`filterpy.kalman.ExtendedKalmanFilter`, state (x, y, θ)):

* started at the Vicon pose at the first odometry row (``truth_at(t_odometry[0])``), P = 1e-4 I;
* motion: Euler, x' = x + dt (v cos θ, v sin θ, ω), each odometry row's (v, ω) held from its
  time to the next row's; F = ∂f/∂x; Q = G diag(σ_v², σ_ω²) Gᵀ with G = ∂f/∂(v, ω) (which
  carries the dt), σ_v = 0.05 m/s, σ_ω = 0.2 rad/s;
* readings in time order, each applied at its own timestamp: the interval between two
  odometry rows is predicted in pieces, to the reading's time, update, on to the next;
  readings before the first or after the last odometry row are not used;
* update: range and bearing to the reading's landmark (its map position from
  Landmark_Groundtruth.dat, the map's σ ignored: they are 0.1 mm), R = diag(σ_r², σ_b²) with
  σ_r = 0.15 m, σ_b = 0.05 rad, the bearing residual wrapped to (−π, π];
* ``--gate``: a reading whose NIS yᵀ S⁻¹ y exceeds χ²₂(0.99) = 9.21 is skipped.

An estimate (x, P) is recorded at every odometry row, after the readings up to and including
that row's time. Scored at the rows that the Vicon series spans (``truth_at`` is NaN outside,
e.g. the last 128 s of robot 1 of dataset 6): position RMSE, heading RMSE (wrapped), mean
NEES eᵀ P⁻¹ e (3 dof, expectation 3 for a consistent filter). ``µs/row`` is the filter
loop's wall time over the odometry rows, updates included, reading and scoring excluded.

Measured on dataset 6 (whole logs, robots 1–5; ``--at row`` in brackets, the issue's
reference figures): position RMSE 0.209 0.233 0.335 0.312 0.217 m [0.210 0.233 0.336 0.311
0.218], mean NEES 22.5–218 [22.1–216]; with ``--gate`` 0.177 0.237 1.623 0.284 0.179 m
[0.177 0.235 0.182 0.283 0.186], NEES 14.5–300 [14.2–52]. Robot 3 gated diverges with
``--at reading``: after a 25 s stretch without readings (t0 + 489 s to 514 s) its heading is
0.3–0.5 rad off with σ_θ ≈ 0.1, every later reading has NIS > 9.21 and is skipped, and the
filter never recovers (1561 of 4348 readings gated). The hard gate makes the figures that
fragile: a 10 ms shift of when readings are applied decides whether a robot locks out.

From a study: ``peer_ekf(read_mrclam(folder, robot), gate)`` or ``peer_ekf(log, gate,
landmarks=map)`` on the log ``diffdrive import mrclam`` writes (its rows, the engine's; the
estimates at the odometry rows are the same, tests/test_benchmark_mrclam_peer.py) returns the
RMSEs, the mean NEES and the timing as a dict. Checked again with it on dataset 6, whole logs,
no gate: 0.209 0.233 0.335 0.312 0.217 m, NEES 22.5 46.3 218 21.7 102, 10–12 µs/row on a
shared machine.

This module imports only the dataset reader from diffdrive (numpy only), not its filters:
it is an independent implementation for the engine's figures to be compared against (it
lives in the package so that the study can run it; benchmarks/mrclam_peer.py is its
command line).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from diffdrive.datasets.mrclam import MrclamError, MrclamRobotLog, read_mrclam

__all__ = ["CHI2_2_99", "SIGMA", "PeerResult", "PoseEKF", "bearing_residual", "hx_range_bearing",
           "jacobian_range_bearing", "make_ekf", "peer_ekf", "predict", "run_peer", "score",
           "update", "wrap"]

SIGMA = {"v": 0.05, "omega": 0.2, "range": 0.15, "bearing": 0.05}
CHI2_2_99 = 9.21  # χ²₂ 0.99 quantile (9.2103…)
P0 = 1e-4


def wrap(a: float) -> float:
    """Scalar angle in (−π, π]."""
    return a - 2.0 * math.pi * math.floor((a + math.pi) / (2.0 * math.pi)) if not (
        -math.pi < a <= math.pi) else a


class PoseEKF(ExtendedKalmanFilter):
    """ExtendedKalmanFilter with the nonlinear Euler step as its state prediction.

    FilterPy's ``predict()`` computes x = F x + B u; the unicycle is not linear, so
    ``predict_x`` is overridden with f(x, u), u = (v, ω, dt). F and Q are set by
    :func:`predict` before each call, from the prior x (where the Jacobians belong).
    """

    def predict_x(self, u: Any = 0) -> None:
        v, w, dt = u
        x: np.ndarray = self.x  # type: ignore[has-type]  # FilterPy is untyped
        th = float(x[2, 0])
        x = x + dt * np.array([[v * math.cos(th)], [v * math.sin(th)], [w]])
        x[2, 0] = wrap(float(x[2, 0]))
        self.x = x


def make_ekf(x0: np.ndarray, p0: float = P0) -> PoseEKF:
    """EKF at pose x0 (3,), P = p0 I, R from SIGMA."""
    ekf = PoseEKF(dim_x=3, dim_z=2)
    ekf.x = np.asarray(x0, dtype=float).reshape(3, 1).copy()
    ekf.P = np.eye(3) * p0
    ekf.R = np.diag([SIGMA["range"] ** 2, SIGMA["bearing"] ** 2])
    return ekf


def predict(ekf: PoseEKF, v: float, w: float, dt: float,
            sigma_v: float = SIGMA["v"], sigma_w: float = SIGMA["omega"]) -> None:
    """One Euler step of length dt with (v, ω) held: F, Q at the prior, then FilterPy's
    predict (x = f(x, u), P = F P Fᵀ + Q)."""
    th = float(ekf.x[2, 0])
    c, s = math.cos(th), math.sin(th)
    ekf.F = np.array([[1.0, 0.0, -v * s * dt],
                      [0.0, 1.0, v * c * dt],
                      [0.0, 0.0, 1.0]])
    g = np.array([[c * dt, 0.0], [s * dt, 0.0], [0.0, dt]])
    ekf.Q = g @ np.diag([sigma_v ** 2, sigma_w ** 2]) @ g.T
    ekf.predict(u=(v, w, dt))


def hx_range_bearing(x: np.ndarray, lm: np.ndarray) -> np.ndarray:
    """(2, 1) predicted (range, bearing) of landmark lm = (x, y) from pose x (3, 1)."""
    dx, dy = lm[0] - x[0, 0], lm[1] - x[1, 0]
    return np.array([[math.hypot(dx, dy)], [wrap(math.atan2(dy, dx) - x[2, 0])]])


def jacobian_range_bearing(x: np.ndarray, lm: np.ndarray) -> np.ndarray:
    """(2, 3) ∂h/∂x of :func:`hx_range_bearing`."""
    dx, dy = lm[0] - x[0, 0], lm[1] - x[1, 0]
    q = dx * dx + dy * dy
    r = math.sqrt(q)
    return np.array([[-dx / r, -dy / r, 0.0],
                     [dy / q, -dx / q, -1.0]])


def bearing_residual(z: np.ndarray, hz: np.ndarray) -> np.ndarray:
    """z − h(x) with the bearing difference wrapped (a reading at −π+ε of a landmark
    predicted at π−ε is 2ε off, not 2π−2ε)."""
    y = z - hz
    y[1, 0] = wrap(float(y[1, 0]))
    return y


def update(ekf: PoseEKF, r: float, b: float, lm: np.ndarray, gate: float | None = None
           ) -> tuple[bool, float]:
    """Range-bearing update; returns (applied, NIS). With ``gate``, a reading whose NIS
    exceeds it is not applied (FilterPy's update has no gate, so S is formed first)."""
    z = np.array([[r], [b]])
    h = jacobian_range_bearing(ekf.x, lm)
    s = h @ ekf.P @ h.T + ekf.R
    y = bearing_residual(z, hx_range_bearing(ekf.x, lm))
    nis = float((y.T @ np.linalg.solve(s, y))[0, 0])
    if gate is not None and nis > gate:
        return False, nis
    ekf.update(z, jacobian_range_bearing, hx_range_bearing, args=(lm,), hx_args=(lm,),
               residual=bearing_residual)
    ekf.x[2, 0] = wrap(float(ekf.x[2, 0]))
    return True, nis


@dataclass
class PeerResult:
    """One robot's run. x: (n, 3) estimates at the odometry rows, P: (n, 3, 3)."""

    robot: int
    rows: int
    readings: int
    applied: int
    gated: int
    unused: int
    seconds: float
    us_per_row: float
    scored_rows: int
    position_rmse: float
    heading_rmse: float
    mean_nees: float
    mean_nis: float


def run_peer(log: MrclamRobotLog, gate: bool = False, hold: str = "start",
             at: str = "reading") -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """Filter one robot's log. Returns x (n, 3), P (n, 3, 3) at log.t_odometry and counts.

    ``hold="start"`` (the peer as described): row i's (v, ω) drives [t_i, t_{i+1}).
    ``hold="end"``: row i's (v, ω) drives (t_{i−1}, t_i], the other reading of a velocity
    log; kept to show how much the gated figures depend on it.
    ``at="reading"`` (as described): each reading is applied at its own time, the interval
    predicted in pieces. ``at="row"``: a reading in (t_{i−1}, t_i] is applied at t_i, after
    the whole interval's prediction (the choice that reproduces the issue's figures).
    """
    t, v, w = log.t_odometry, log.v, log.omega
    if hold == "end":
        v, w = np.r_[v[1:], v[-1]], np.r_[w[1:], w[-1]]
    elif hold != "start":
        raise ValueError(f"hold={hold!r}: expected 'start' or 'end'")
    tm, rr, bb = log.t_meas, log.range, log.bearing
    if at == "row":
        k = np.searchsorted(t, tm, side="left")
        tm = np.where(k < t.size, t[np.minimum(k, t.size - 1)], tm)  # after the last: unused
    elif at != "reading":
        raise ValueError(f"at={at!r}: expected 'reading' or 'row'")
    lm_xy = log.landmark_xy(log.landmark_id)
    n, m = t.size, tm.size
    x0 = log.truth_at(t[:1])[0]
    if not np.all(np.isfinite(x0)):
        raise MrclamError(f"robot {log.robot}: no Vicon pose at the first odometry row "
                          f"(t0 + {t[0] - log.t0:.3f} s) to start the filter from")
    g = CHI2_2_99 if gate else None
    ekf = make_ekf(x0)
    xs = np.empty((n, 3))
    ps = np.empty((n, 3, 3))
    j = int(np.searchsorted(tm, t[0], side="left"))  # readings before the first row: unused
    unused = j
    applied = gated = 0
    nis_sum = 0.0
    tf = float(t[0])
    t_start = time.perf_counter()
    for i in range(n):
        ti = float(t[i])
        vi, wi = (float(v[i - 1]), float(w[i - 1])) if i else (0.0, 0.0)
        while j < m and tm[j] <= ti:  # readings in (tf, t_i], each at its own time
            tj = float(tm[j])
            if tj > tf:
                predict(ekf, vi, wi, tj - tf)
                tf = tj
            ok, nis = update(ekf, float(rr[j]), float(bb[j]), lm_xy[j], g)
            nis_sum += nis
            applied += ok
            gated += not ok
            j += 1
        if ti > tf:
            predict(ekf, vi, wi, ti - tf)
            tf = ti
        xs[i] = ekf.x[:, 0]
        ps[i] = ekf.P
    seconds = time.perf_counter() - t_start
    unused += m - j
    info = {"readings": m, "applied": applied, "gated": gated, "unused": unused,
            "seconds": seconds, "us_per_row": 1e6 * seconds / n,
            "mean_nis": nis_sum / max(applied + gated, 1)}
    return xs, ps, info


def score(log: MrclamRobotLog, x: np.ndarray, p: np.ndarray) -> dict[str, float | int]:
    """Position RMSE [m], heading RMSE [rad], mean NEES at the odometry rows Vicon spans."""
    truth = log.truth_at(log.t_odometry)
    ok = np.all(np.isfinite(truth), axis=1)
    e = x[ok] - truth[ok]
    e[:, 2] = np.mod(e[:, 2] + math.pi, 2.0 * math.pi) - math.pi
    nees = np.einsum("ni,ni->n", e, np.linalg.solve(p[ok], e[:, :, None])[:, :, 0])
    return {"scored_rows": int(ok.sum()),
            "position_rmse": float(np.sqrt(np.mean(e[:, 0] ** 2 + e[:, 1] ** 2))),
            "heading_rmse": float(np.sqrt(np.mean(e[:, 2] ** 2))),
            "mean_nees": float(np.mean(nees))}


def _record_of_log(log: Any, landmarks: dict[int, tuple[float, float]]) -> MrclamRobotLog:
    """A diffdrive log (version 2, velocity inputs, landmark readings in slots, truth) as the
    reader's record, so that the peer runs on the rows the engine filters: every row is an
    "odometry" row (a reading row holds the input before it, so predicting to it changes
    nothing but where the interval is cut), each filled slot a reading at its row's time."""
    lm = np.asarray(log.readings["landmarks"], dtype=np.float64)
    k, s = np.nonzero(np.isfinite(lm[:, 0::3]))  # row-major: rows in order, slots in order
    if log.truth is None:
        raise ValueError(f"{log.source}: no truth columns; the peer is scored against them")
    t = np.asarray(log.t, dtype=np.float64)
    return MrclamRobotLog(
        folder=Path(log.source), robot=0, t0=float(t[0]), start=None, end=None,
        t_odometry=t, v=np.asarray(log.inputs[:, 0]), omega=np.asarray(log.inputs[:, 1]),
        t_meas=t[k], landmark_id=lm[k, 3 * s].astype(np.int64), range=lm[k, 3 * s + 1],
        bearing=lm[k, 3 * s + 2],
        landmarks={int(i): (float(x), float(y), 0.0, 0.0) for i, (x, y) in landmarks.items()},
        t_truth=t, truth=np.asarray(log.truth[:, :3]), skipped_robot=0, skipped_unknown=0,
        skipped_nonfinite=0, skipped_bearing=0)


def peer_ekf(log_or_arrays: Any, gate: bool = False,
             landmarks: dict[int, tuple[float, float]] | None = None) -> dict[str, Any]:
    """The peer on one robot, for a study: ``log_or_arrays`` is the reader's
    :class:`MrclamRobotLog` (its own odometry rows and readings), or a diffdrive log of
    ``import mrclam`` (``landmarks``: id → (x, y), the scenario's map; then the peer runs on
    the log's rows and is scored on them, as ``estimate`` scores the engine). ``gate``: the
    99 % NIS gate. Returns position_rmse [m], heading_rmse [rad], mean_nees, scored_rows,
    rows, readings, applied, gated, unused, seconds (the filter loop's wall time),
    us_per_row and mean_nis."""
    if isinstance(log_or_arrays, MrclamRobotLog):
        rec = log_or_arrays
    else:
        if landmarks is None:
            raise ValueError("peer_ekf: a diffdrive log needs landmarks= (id → (x, y))")
        rec = _record_of_log(log_or_arrays, landmarks)
    x, p, info = run_peer(rec, gate=gate)
    return {"rows": int(rec.t_odometry.size), **info, **score(rec, x, p)}


def run_robot(folder: Path, robot: int, start: float | None, end: float | None,
              gate: bool, hold: str = "start", at: str = "reading") -> PeerResult:
    log = read_mrclam(folder, robot, start=start, end=end)
    x, p, info = run_peer(log, gate=gate, hold=hold, at=at)
    s = score(log, x, p)
    return PeerResult(robot=robot, rows=log.t_odometry.size, **info, **s)  # type: ignore[arg-type]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="FilterPy EKF peer on MRCLAM robots, scored "
                                 "against Vicon.")
    ap.add_argument("dataset", type=Path, help="an MRCLAM_DatasetN folder")
    ap.add_argument("--robots", default="1,2,3,4,5", help="comma-separated (default 1–5)")
    ap.add_argument("--start", type=float, default=None, help="seconds from t0")
    ap.add_argument("--end", type=float, default=None, help="seconds from t0")
    ap.add_argument("--gate", action="store_true", help="skip readings with NIS > 9.21")
    ap.add_argument("--hold", choices=("start", "end"), default="start",
                    help="which interval a row's (v, ω) drives: from its time to the next "
                    "row's (start, default) or from the previous row's to its own (end)")
    ap.add_argument("--at", choices=("reading", "row"), default="reading",
                    help="apply a reading at its own time (reading, default) or at the next "
                    "odometry row's (row)")
    ap.add_argument("--json", type=Path, default=None, help="write the results here")
    a = ap.parse_args(argv)
    try:
        robots = [int(r) for r in a.robots.split(",") if r.strip()]
    except ValueError:
        ap.error(f"--robots {a.robots!r}: expected comma-separated robot numbers")
    results = []
    last = "the end" if a.end is None else f"t0+{a.end:g} s"
    window = f"t0+{a.start if a.start is not None else 0:g} s to {last}"
    print(f"{a.dataset}  window {window}  gate {'NIS ≤ 9.21' if a.gate else 'off'}  "
          f"hold {a.hold}  readings at {a.at}")
    print(f"{'robot':>5} {'rows':>6} {'read':>5} {'used':>5} {'gated':>5} {'scored':>6} "
          f"{'pos RMSE m':>10} {'hdg RMSE rad':>12} {'mean NEES':>9} {'mean NIS':>8} "
          f"{'µs/row':>7}")
    for r in robots:
        try:
            res = run_robot(a.dataset, r, a.start, a.end, a.gate, a.hold, a.at)
        except MrclamError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        results.append(res)
        print(f"{res.robot:>5} {res.rows:>6} {res.readings:>5} {res.applied:>5} "
              f"{res.gated:>5} {res.scored_rows:>6} {res.position_rmse:>10.3f} "
              f"{res.heading_rmse:>12.3f} {res.mean_nees:>9.1f} {res.mean_nis:>8.2f} "
              f"{res.us_per_row:>7.1f}", flush=True)
    rows = sum(x.rows for x in results)
    us = 1e6 * sum(x.seconds for x in results) / max(rows, 1)
    print(f"all robots: {us:.1f} µs per odometry row ({rows} rows)")
    if a.json is not None:
        a.json.write_text(json.dumps({
            "command": " ".join(["python", "benchmarks/mrclam_peer.py", *(
                argv if argv is not None else sys.argv[1:])]),
            "dataset": str(a.dataset), "start": a.start, "end": a.end, "gate": a.gate,
            "hold": a.hold, "at": a.at,
            "sigma": SIGMA, "us_per_row": us,
            "robots": [asdict(x) for x in results]}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
