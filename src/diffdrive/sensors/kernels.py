"""The sensors' equations, once, as scalar kernels: ray casting on a polygon of walls, the
range finders, the fault table of every sensor and the NIS gate (docs/step.md step 10).

:class:`~diffdrive.sensors.WallMap`, :class:`~diffdrive.sensors.RangeFinders` and the compiled
loop call these.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from diffdrive._jit import entry, inline_kernel, kernel
from diffdrive.angles import wrap
from diffdrive.models.kernels import body_to_wheels

Array = NDArray[np.float64]

# sensor kinds, in the order they are measured and laid out in the random rows
ENCODERS, WHEEL_RATES, GYRO, POSE, HEADING, RANGES, LANDMARKS = 0, 1, 2, 3, 4, 5, 6
SENSOR_KINDS = ("encoders", "wheel_rates", "gyro", "pose", "heading", "ranges", "landmarks")
N_SENSORS = len(SENSOR_KINDS)
# The landmark readings of one step: at most this many, as (id, range, bearing) triples after
# their count (the row of a step's readings, READING_WIDTH values).
LANDMARK_SLOTS = 8
READING_WIDTH = 1 + 3 * LANDMARK_SLOTS
# The floor of every σ a filter assumes: a filter told "no noise" would be singular.
MIN_STD = 1e-6
# Contact tolerance of the ray cast, relative to the map's size.
CONTACT_RTOL = 1e-12
# A point this far outside the walls still counts as inside (closed set, rounding).
ARENA_ATOL = 1e-12


class SensorParams(NamedTuple):
    """One sensor of the loop: its rate, noise, faults and gate (scalars only, so that the
    compiled loop copies it for free)."""

    enabled: bool
    period: int  # steps between two samples
    dim: int
    sigma0: float  # simulated noise σ per component (0 with simulate_noise = false)
    sigma1: float
    sigma2: float
    R0: float  # the filter's assumed σ per component, floored
    R1: float
    R2: float
    bias: float  # a constant offset of the reading (gyro)
    noise_col: int  # first column of its normals in the step's random row
    fault_col: int  # first column of its block in the fault row
    faults_on: bool
    dropout_prob: float
    burst_prob: float
    burst_leave: float  # 1 / burst_mean_steps
    outlier_prob: float
    outlier_size: float
    student_t: bool
    position_only: bool  # a fixed spike moves x, y only (the pose sensor)
    gate: float  # χ²(dim) quantile of gate_prob; inf: no gate; −1: the soft gate (sim.loop)


class RangeParams(NamedTuple):
    """The range finders' noise (σ(ρ) = hypot(σ_abs, σ_rel ρ)) and the arena's scalars; the
    beams' mount angles and the wall segments travel as arrays beside it."""

    sigma_abs: float
    sigma_rel: float
    R_abs: float  # the filter's assumed noise
    R_rel: float
    max_range: float
    tol: float  # contact tolerance of the ray cast
    cx: float  # the walls' vertex centroid
    cy: float


class LandmarkParams(NamedTuple):
    """The landmark sensor's geometry and calibration (its σ's and range bias are its
    SensorParams'): a camera at (mount_x, mount_y) in the robot's frame reads a landmark at
    range ρ and bearing β as z = (range_scale ρ + bias, wrap(β + bearing_offset)); it sees the
    landmarks within max_range and |β| ≤ half_fov. The range's σ grows with the range:
    σ_r(ρ) = hypot(σ_range, sigma_rel ρ) simulated, hypot(R0, R_rel ẑ) assumed (a camera's
    range from a barcode's apparent size, whose error grows with distance). The map travels
    as arrays beside it."""

    range_scale: float
    bearing_offset: float
    mount_x: float
    mount_y: float
    max_range: float
    half_fov: float
    sigma_rel: float  # simulated σ_r's part proportional to the range (0 without noise)
    R_rel: float  # the filter's assumed one


@kernel
def ray_cast(ox: float, oy: float, angle: float, starts: Array, ends: Array, lengths: Array,
             tol: float) -> tuple[float, int, float]:
    """Distance from (ox, oy) along ``angle`` to the first wall, the segment hit (−1: none) and
    n·u of that segment (n its outward normal, u the beam direction).

    Hits are decided from the side of the beam line on which each vertex lies, computed by the
    same expression for both segments that share it, so a beam through a corner cannot slip
    between them (watertight). A beam collinear with a segment ignores it. An origin on a wall
    sees it at range 0 only if the beam points out through it.
    """
    return ray_cast_dir(ox, oy, math.cos(angle), math.sin(angle), starts, ends, lengths, tol)


@kernel
def ray_cast_dir(ox: float, oy: float, ux: float, uy: float, starts: Array, ends: Array,
                 lengths: Array, tol: float) -> tuple[float, int, float]:
    """:func:`ray_cast` along the unit direction (ux, uy)."""
    best = math.inf
    best_k = -1
    best_nu = math.nan
    K = starts.shape[0]
    for k in range(K):
        ax = starts[k, 0]
        ay = starts[k, 1]
        bx = ends[k, 0]
        by = ends[k, 1]
        c0 = (ax - ox) * uy - (ay - oy) * ux
        c1 = (bx - ox) * uy - (by - oy) * ux
        straddle = (c0 <= 0.0 and c1 >= 0.0) or (c0 >= 0.0 and c1 <= 0.0)
        if not straddle or (c0 == 0.0 and c1 == 0.0):
            continue
        dc = c0 - c1  # = |e| (n·u)
        s = c0 / dc
        s = 0.0 if s < 0.0 else (1.0 if s > 1.0 else s)
        qx = ax + s * (bx - ax)
        qy = ay + s * (by - ay)
        t = (qx - ox) * ux + (qy - oy) * uy
        if t > tol or (t >= -tol and dc > 0.0):
            t = t if t > 0.0 else 0.0
            if t < best:
                best = t
                best_k = k
                best_nu = dc / lengths[k]
    return best, best_k, best_nu


@kernel
def ray_distance_jacobian(ox: float, oy: float, angle: float, starts: Array, ends: Array,
                          lengths: Array, normals: Array, tol: float,
                          out: Array) -> float:
    """The ray distance and, into out (3,), its derivatives with respect to (x, y, angle):
    ρ = n·(p_w − p)/(n·u) gives ∂ρ/∂x = −n_x/(n·u), ∂ρ/∂y = −n_y/(n·u),
    ∂ρ/∂a = −ρ (n·u⊥)/(n·u), u⊥ = (−sin a, cos a). Zero where no wall is hit."""
    d, k, nu = ray_cast(ox, oy, angle, starts, ends, lengths, tol)
    _hit_jacobian(d, k, nu, angle, normals, out)
    return d


@kernel
def _hit_jacobian(d: float, k: int, nu: float, angle: float, normals: Array,
                  out: Array) -> None:
    """The derivatives of :func:`ray_distance_jacobian` from a cast's (distance, segment, n·u)."""
    if k < 0:
        out[0] = 0.0
        out[1] = 0.0
        out[2] = 0.0
        return
    nx = normals[k, 0]
    ny = normals[k, 1]
    inv = 1.0 / nu
    out[0] = -nx * inv
    out[1] = -ny * inv
    out[2] = -d * (-nx * math.sin(angle) + ny * math.cos(angle)) * inv


@kernel
def wall_distance(px: float, py: float, starts: Array, ends: Array,
                  lengths: Array) -> tuple[float, float, float]:
    """Distance from (px, py) to the nearest wall, and that nearest point."""
    best = math.inf
    bx_ = px
    by_ = py
    for k in range(starts.shape[0]):
        ax = starts[k, 0]
        ay = starts[k, 1]
        ex = ends[k, 0] - ax
        ey = ends[k, 1] - ay
        s = ((px - ax) * ex + (py - ay) * ey) / (lengths[k] * lengths[k])
        s = 0.0 if s < 0.0 else (1.0 if s > 1.0 else s)
        qx = ax + s * ex
        qy = ay + s * ey
        d = math.hypot(px - qx, py - qy)
        if d < best:
            best = d
            bx_ = qx
            by_ = qy
    return best, bx_, by_


@kernel
def contains(px: float, py: float, starts: Array, ends: Array, lengths: Array,
             include_boundary: bool, atol: float) -> bool:
    """Whether (px, py) lies inside the polygon: the even-odd rule with the half-open
    convention (a_y > y) != (b_y > y); points within atol of a wall are include_boundary.

    The distance to the walls is computed only when some wall's line passes within 4 atol
    (plus the cross product's rounding): a point farther from every line is farther than atol
    from every segment, so the answer is the same, without a hypot per wall."""
    near = False
    for k in range(starts.shape[0]):
        ex = ends[k, 0] - starts[k, 0]
        ey = ends[k, 1] - starts[k, 1]
        dx = px - starts[k, 0]
        dy = py - starts[k, 1]
        mag = abs(dx * ey) + abs(dy * ex)
        if abs(dx * ey - dy * ex) <= 4.0 * atol * lengths[k] + 1e-14 * mag:
            near = True
            break
    if near:
        d, _, _ = wall_distance(px, py, starts, ends, lengths)
        if d <= atol:
            return include_boundary
    inside = False
    for k in range(starts.shape[0]):
        ax = starts[k, 0]
        ay = starts[k, 1]
        bx = ends[k, 0]
        by = ends[k, 1]
        if (ay > py) != (by > py):
            x_cross = ax + (py - ay) * (bx - ax) / (by - ay)
            if px < x_cross:
                inside = not inside
    return inside


@kernel
def inside_point(px: float, py: float, starts: Array, ends: Array, lengths: Array,
                 cx: float, cy: float) -> tuple[float, float]:
    """(px, py) itself when inside the walls, else the nearest wall point moved 1e-9 m toward
    the centroid (cx, cy): the range model has no answer outside, and a filter's sigma point
    needs one."""
    if contains(px, py, starts, ends, lengths, True, ARENA_ATOL):
        return px, py
    _, qx, qy = wall_distance(px, py, starts, ends, lengths)
    dx = cx - qx
    dy = cy - qy
    n = math.hypot(dx, dy)
    if n > 0.0:
        qx += 1e-9 * dx / n
        qy += 1e-9 * dy / n
    return qx, qy


@kernel
def ranges_rotated(x: float, y: float, th: float, cb: Array, sb: Array, starts: Array,
                   ends: Array, lengths: Array, rp: RangeParams, out: Array, o: int) -> None:
    """Noise-free ranges of the beams from the pose into out[o, 0:B] (not clipped to
    max_range; a point outside the walls ranged from just inside, :func:`inside_point`), the
    beams' directions by angle addition from cos θ, sin θ and the mount angles' cos cb (B,)
    and sin sb (B,): one sincos per pose instead of one per beam."""
    px, py = inside_point(x, y, starts, ends, lengths, rp.cx, rp.cy)
    c = math.cos(th)
    s = math.sin(th)
    for b in range(cb.shape[0]):
        d, _, _ = ray_cast_dir(px, py, c * cb[b] - s * sb[b], s * cb[b] + c * sb[b], starts,
                               ends, lengths, rp.tol)
        out[o, b] = d


@kernel
def ranges_jacobian(x: float, y: float, th: float, beams: Array, starts: Array, ends: Array,
                    lengths: Array, normals: Array, rp: RangeParams, out: Array, o: int,
                    H: Array, J: Array) -> None:
    """Ranges into out[o, 0:B] and their Jacobian rows into H[b, 0:3]; J (3,) scratch."""
    px, py = inside_point(x, y, starts, ends, lengths, rp.cx, rp.cy)
    for b in range(beams.shape[0]):
        out[o, b] = ray_distance_jacobian(px, py, th + beams[b], starts, ends, lengths, normals,
                                       rp.tol, J)
        H[b, 0] = J[0]
        H[b, 1] = J[1]
        H[b, 2] = J[2]


@kernel
def range_sigma(rho: float, sigma_abs: float, sigma_rel: float) -> float:
    """σ(ρ) = hypot(σ_abs, σ_rel ρ)."""
    return math.hypot(sigma_abs, sigma_rel * rho)


@kernel
def normal_cdf(x: float) -> float:
    """Φ(x), the standard normal CDF (uniforms from the fault stream's normals)."""
    return 0.5 * math.erfc(-x / math.sqrt(2.0))


@kernel
def apply_faults(z: Array, d: int, fr: Array, o: int, sp: SensorParams,
                 in_burst: bool) -> tuple[bool, bool, bool]:
    """Dropouts, Gilbert–Elliott bursts and outliers of one due measurement z (d,), in place.

    fr[o:]: the sensor's block of the fault row: 4 normals for the uniforms (drop, burst
    start, burst end, outlier), d for the spike's direction, 3 for a Student-t denominator.
    Returns (lost, outlier, in_burst after this sample).
    """
    if not sp.faults_on:
        return False, False, in_burst
    u_drop = normal_cdf(fr[o + 0])
    if in_burst:
        in_burst = not (normal_cdf(fr[o + 2]) < sp.burst_leave)
    else:
        in_burst = normal_cdf(fr[o + 1]) < sp.burst_prob
    lost = u_drop < sp.dropout_prob or in_burst
    out = (normal_cdf(fr[o + 3]) < sp.outlier_prob) and not lost
    if out:
        if sp.student_t:
            c0, c1, c2 = fr[o + 4 + d], fr[o + 5 + d], fr[o + 6 + d]
            chi = c0 * c0 + c1 * c1 + c2 * c2
            k = sp.outlier_size / math.sqrt(max(chi, 1e-300) / 3.0)
            for a in range(d):
                z[a] += k * fr[o + 4 + a]
        else:
            nrm = 0.0
            for a in range(d):
                if not (sp.position_only and a >= 2):
                    nrm += fr[o + 4 + a] * fr[o + 4 + a]
            nrm = math.sqrt(nrm)
            if nrm > 0.0:
                for a in range(d):
                    if not (sp.position_only and a >= 2):
                        z[a] += sp.outlier_size * fr[o + 4 + a] / nrm
    return lost, out, in_burst


@kernel
def reading(value: float, sigma: float, eps: float) -> float:
    """An additive-Gaussian sensor's reading: value + σ ε."""
    return value + sigma * eps


@kernel
def range_reading(rho: float, eps: float, sigma_abs: float, sigma_rel: float,
                  max_range: float) -> float:
    """A range finder's reading: clip(ρ + σ(ρ) ε, 0, max_range), and max_range without noise
    for a beam whose true range is at or beyond it (no return)."""
    if rho >= max_range:
        return max_range
    return min(max(rho + range_sigma(rho, sigma_abs, sigma_rel) * eps, 0.0), max_range)


# ---------------------------------------------------------------------------------------------
# The measurement models, one per sensor and written once: h (the noise-free reading), its
# Jacobian, which components are angles, which readings are usable and the R a filter assumes.
# The loop's simulation, its UKF, EKF and particle filter (and so the log replay and the fit),
# the bound and the Python models of diffdrive.sensors.models all call these; a new sensor is a
# new kind here (docs/architecture.md, "Adding a sensor").


@inline_kernel
def velocity_jacobian(kind: int, l: float, r: float, H: Array) -> None:
    """H (2, 2) of a velocity-level sensor on V = (v, ω): encoders I, wheel rates
    [[1/r, −l/r], [1/r, l/r]] (of body_to_wheels), gyro [0, 1] (row 0)."""
    if kind == ENCODERS:
        H[0, 0], H[0, 1], H[1, 0], H[1, 1] = 1.0, 0.0, 0.0, 1.0
    elif kind == WHEEL_RATES:
        H[0, 0], H[0, 1] = 1.0 / r, -l / r
        H[1, 0], H[1, 1] = 1.0 / r, l / r
    else:
        H[0, 0], H[0, 1] = 0.0, 1.0


@kernel
def camera_position(x: float, y: float, th: float, lm: LandmarkParams) -> tuple[float, float]:
    """The landmark camera's position in the world from the robot's pose."""
    c = math.cos(th)
    s = math.sin(th)
    return x + lm.mount_x * c - lm.mount_y * s, y + lm.mount_x * s + lm.mount_y * c


@kernel
def landmark_geometry(x: float, y: float, th: float, lx: float, ly: float,
                      lm: LandmarkParams) -> tuple[float, float]:
    """The true range ρ and bearing β ∈ (−π, π] from the camera to the landmark (lx, ly)."""
    cx, cy = camera_position(x, y, th, lm)
    dx = lx - cx
    dy = ly - cy
    return math.hypot(dx, dy), wrap(math.atan2(dy, dx) - th)


@kernel
def landmark_jacobian(x: float, y: float, th: float, lx: float, ly: float, bias: float,
                      lm: LandmarkParams, H: Array, o: int) -> tuple[float, float]:
    """h = (scale ρ + bias, wrap(β + offset)) of the landmark (lx, ly) and its Jacobian
    rows into H[o:o+2, 0:3]: with (dx, dy) from the camera c(x) to the landmark and q = ρ²,
    ∂ρ/∂(x, y) = −(dx, dy)/ρ, ∂ρ/∂θ = −(dx ċx + dy ċy)/ρ, ∂β/∂(x, y) = (dy, −dx)/q,
    ∂β/∂θ = (dy ċx − dx ċy)/q − 1, where ċ = ∂c/∂θ."""
    c = math.cos(th)
    s = math.sin(th)
    cx = x + lm.mount_x * c - lm.mount_y * s
    cy = y + lm.mount_x * s + lm.mount_y * c
    dcx = -lm.mount_x * s - lm.mount_y * c
    dcy = lm.mount_x * c - lm.mount_y * s
    dx = lx - cx
    dy = ly - cy
    q = dx * dx + dy * dy
    rho = math.sqrt(q)
    k = lm.range_scale
    H[o, 0] = -k * dx / rho
    H[o, 1] = -k * dy / rho
    H[o, 2] = -k * (dx * dcx + dy * dcy) / rho
    H[o + 1, 0] = dy / q
    H[o + 1, 1] = -dx / q
    H[o + 1, 2] = (dy * dcx - dx * dcy) / q - 1.0
    return k * rho + bias, wrap(math.atan2(dy, dx) - th + lm.bearing_offset)


@inline_kernel
def expected(kind: int, x: float, y: float, th: float, lx: float, ly: float,
             sp: SensorParams, rp: RangeParams, lm: LandmarkParams, cb: Array, sb: Array,
             starts: Array, ends: Array, lengths: Array, out: Array, o: int) -> None:
    """h(x) of a pose-level sensor into out[o, :dim]: the pose, the heading, the ranges of the
    beams (mount angles' cos cb, sin sb; not clipped to max_range) or the landmark (lx, ly)'s
    (range, bearing)."""
    if kind == POSE:
        out[o, 0], out[o, 1], out[o, 2] = x, y, th
    elif kind == HEADING:
        out[o, 0] = th
    elif kind == RANGES:
        ranges_rotated(x, y, th, cb, sb, starts, ends, lengths, rp, out, o)
    else:
        rho, beta = landmark_geometry(x, y, th, lx, ly, lm)
        out[o, 0] = lm.range_scale * rho + sp.bias
        out[o, 1] = wrap(beta + lm.bearing_offset)


@inline_kernel
def expected_jacobian(kind: int, x: float, y: float, th: float, lx: float, ly: float,
                      sp: SensorParams, rp: RangeParams, lm: LandmarkParams, beams: Array,
                      starts: Array, ends: Array, lengths: Array, normals: Array, out: Array,
                      H: Array, J: Array) -> None:
    """h(x) into out[0, :dim] and its Jacobian into H[:dim, 0:3] (J (3,) scratch)."""
    if kind == RANGES:
        ranges_jacobian(x, y, th, beams, starts, ends, lengths, normals, rp, out, 0, H, J)
        return
    if kind == LANDMARKS:
        out[0, 0], out[0, 1] = landmark_jacobian(x, y, th, lx, ly, sp.bias, lm, H, 0)
        return
    for a in range(sp.dim):
        for b in range(3):
            H[a, b] = 0.0
    if kind == POSE:
        H[0, 0], H[1, 1], H[2, 2] = 1.0, 1.0, 1.0
        out[0, 0], out[0, 1], out[0, 2] = x, y, th
    else:
        H[0, 2] = 1.0
        out[0, 0] = th


@inline_kernel
def is_angle(kind: int, a: int) -> bool:
    """Whether component a of the sensor's reading is an angle (residuals wrapped)."""
    return kind == HEADING or (kind == POSE and a == 2) or (kind == LANDMARKS and a == 1)


@inline_kernel
def reads_state(kind: int) -> bool:
    """h copies state components (pose, heading): its angles are symmetric about the centre
    sigma point's, which the unscented mean may use."""
    return kind == POSE or kind == HEADING


@inline_kernel
def usable(kind: int, rp: RangeParams, z: float) -> bool:
    """Whether a component's reading carries information: a range beam at or beyond max_range
    (no return) or NaN does not."""
    if kind == RANGES:
        return z < rp.max_range
    return z == z


@inline_kernel
def assumed_sigma(sp: SensorParams, a: int) -> float:
    """The filter's assumed σ of component a (floored at MIN_STD by the plan)."""
    return sp.R0 if a == 0 else (sp.R1 if a == 1 else sp.R2)


@inline_kernel
def reading_sigma(kind: int, sp: SensorParams, rp: RangeParams, lm: LandmarkParams,
                  zhat: float, a: int) -> float:
    """The σ a filter assumes for component a (its R[a, a] = σ²): σ_a, or for a range beam
    max(σ(ẑ), MIN_STD) at the predicted range ẑ, for a landmark's range hypot(σ_range,
    R_rel ẑ)."""
    if kind == RANGES:
        return max(range_sigma(zhat, rp.R_abs, rp.R_rel), MIN_STD)
    if kind == LANDMARKS and a == 0:
        return range_sigma(zhat, sp.R0, lm.R_rel)
    return assumed_sigma(sp, a)


@kernel
def measure(kind: int, sp: SensorParams, rp: RangeParams, lm: LandmarkParams, l: float,
            r: float, pose: Array, V: Array, Vg: Array, eps: Array, cb: Array, sb: Array,
            starts: Array, ends: Array, lengths: Array, marks: Array, mark_ids: Array,
            z: Array, Y: Array, ids: Array, cast: bool) -> int:
    """The measurement of sensor ``kind`` of the true state, noise included, into z (angles
    not yet wrapped): encoders (v, ω) of V, wheel rates (φ̇_L, φ̇_R) of V, the gyro on the
    ground yaw rate Vg[1] plus its bias, and h(pose) of the pose-level sensors (:func:`expected`)
    plus noise: the pose, the heading, the ranges of the beams, and (range, bearing) pairs of
    the landmarks in view (map order, at most LANDMARK_SLOTS; their ids into ``ids``).

    eps: the step's random row, the sensor's normals from ``sp.noise_col``. Y: (≥ 1, ≥ B)
    scratch; with ``cast`` false, Y[0, :B] already holds the true ranges (a plant's own ray
    cast) instead of this map's. marks (K, 2): landmark positions by id; mark_ids (L,): the
    map's ids. Returns the measurement's dimension (2 per landmark seen).
    """
    col = sp.noise_col
    if kind == ENCODERS:
        z[0] = reading(V[0], sp.sigma0, eps[col])
        z[1] = reading(V[1], sp.sigma1, eps[col + 1])
        return 2
    if kind == WHEEL_RATES:
        left, right = body_to_wheels(V[0], V[1], l, r)
        z[0] = reading(left, sp.sigma0, eps[col])
        z[1] = reading(right, sp.sigma1, eps[col + 1])
        return 2
    if kind == GYRO:
        z[0] = reading(Vg[1] + sp.bias, sp.sigma0, eps[col])
        return 1
    if kind == LANDMARKS:
        k = 0
        for j in range(mark_ids.shape[0]):
            if k == LANDMARK_SLOTS:
                break
            mid = int(mark_ids[j])
            rho, beta = landmark_geometry(pose[0], pose[1], pose[2], marks[mid, 0],
                                          marks[mid, 1], lm)
            if not (rho <= lm.max_range and abs(beta) <= lm.half_fov):
                continue
            ids[k] = mid
            r0 = lm.range_scale * rho + sp.bias
            z[2 * k] = max(reading(r0, range_sigma(r0, sp.sigma0, lm.sigma_rel),
                                   eps[col + 2 * k]), 0.0)
            z[2 * k + 1] = reading(beta + lm.bearing_offset, sp.sigma1, eps[col + 2 * k + 1])
            k += 1
        return 2 * k
    if kind == RANGES:
        if cast:
            expected(kind, pose[0], pose[1], pose[2], 0.0, 0.0, sp, rp, lm, cb, sb, starts,
                     ends, lengths, Y, 0)
        nb = cb.shape[0]
        for b in range(nb):
            z[b] = range_reading(Y[0, b], eps[col + b], rp.sigma_abs, rp.sigma_rel,
                                 rp.max_range)
        return nb
    expected(kind, pose[0], pose[1], pose[2], 0.0, 0.0, sp, rp, lm, cb, sb, starts, ends,
             lengths, Y, 0)
    for a in range(sp.dim):
        z[a] = reading(Y[0, a], sp.sigma0 if a == 0 else (sp.sigma1 if a == 1 else sp.sigma2),
                       eps[col + a])
    return sp.dim


@entry
def readings(values: Array, sigma: Array, eps: Array, out: Array) -> None:
    """:func:`reading` over (N, D) values with per-component σ (D,)."""
    for i in range(values.shape[0]):
        for j in range(values.shape[1]):
            out[i, j] = reading(values[i, j], sigma[j], eps[i, j])


@entry
def range_sigmas(rho: Array, sigma_abs: float, sigma_rel: float, out: Array) -> None:
    """:func:`range_sigma` over (M,) ranges."""
    for i in range(rho.shape[0]):
        out[i] = range_sigma(rho[i], sigma_abs, sigma_rel)


@entry
def range_readings(rho: Array, eps: Array, sigma_abs: float, sigma_rel: float,
                   max_range: float, out: Array) -> None:
    """:func:`range_reading` over (M,) ranges."""
    for i in range(rho.shape[0]):
        out[i] = range_reading(rho[i], eps[i], sigma_abs, sigma_rel, max_range)


@entry
def ray_casts(ox: Array, oy: Array, angle: Array, starts: Array, ends: Array, lengths: Array,
              normals: Array, tol: float, dist: Array, seg: NDArray[np.int64],
              jac: Array) -> None:
    """:func:`ray_distance_jacobian` over M rays: distance, segment hit and (M, 3) Jacobian."""
    for i in range(ox.shape[0]):
        d, k, nu = ray_cast(ox[i], oy[i], angle[i], starts, ends, lengths, tol)
        dist[i] = d
        seg[i] = k
        _hit_jacobian(d, k, nu, angle[i], normals, jac[i])


@entry
def contains_all(px: Array, py: Array, starts: Array, ends: Array, lengths: Array,
                 include_boundary: bool, atol: float, out: NDArray[np.bool_]) -> None:
    """:func:`contains` over M points."""
    for i in range(px.shape[0]):
        out[i] = contains(px[i], py[i], starts, ends, lengths, include_boundary, atol)


@entry
def ranges_all(poses: Array, cb: Array, sb: Array, starts: Array, ends: Array, lengths: Array,
               rp: RangeParams, out: Array) -> None:
    """The range finders' h (:func:`expected`) of every pose (K, 3) into out (K, B); cb, sb
    (B,) the cos and sin of the beams' mount angles."""
    for i in range(poses.shape[0]):
        ranges_rotated(poses[i, 0], poses[i, 1], poses[i, 2], cb, sb, starts, ends, lengths,
                       rp, out, i)


@entry
def reading_sigmas(kind: int, sp: SensorParams, rp: RangeParams, lm: LandmarkParams, Z: Array,
                   out: Array) -> None:
    """:func:`reading_sigma` of every predicted reading Z (K, m) into out (K, m)."""
    for i in range(Z.shape[0]):
        for a in range(Z.shape[1]):
            out[i, a] = reading_sigma(kind, sp, rp, lm, Z[i, a], a)


@entry
def expected_all(kind: int, poses: Array, lx: Array, ly: Array, sp: SensorParams,
                 rp: RangeParams, lm: LandmarkParams, beams: Array, cb: Array, sb: Array,
                 starts: Array, ends: Array, lengths: Array, normals: Array, out: Array,
                 H: Array, jacobian: bool, row: Array, J: Array) -> None:
    """h of a pose-level sensor at every pose (K, 3) into out (K, dim), and with
    ``jacobian`` its Jacobian into H (K, dim, 3); lx, ly (K,) the landmark each pose's
    reading names (landmark sensor); row (1, dim), J (3,) scratch. The Python measurement
    models (diffdrive.sensors.models) call this."""
    for i in range(poses.shape[0]):
        x, y, th = poses[i, 0], poses[i, 1], poses[i, 2]
        if jacobian:
            expected_jacobian(kind, x, y, th, lx[i], ly[i], sp, rp, lm, beams, starts, ends,
                              lengths, normals, row, H[i], J)
            for a in range(out.shape[1]):
                out[i, a] = row[0, a]
        else:
            expected(kind, x, y, th, lx[i], ly[i], sp, rp, lm, cb, sb, starts, ends, lengths,
                     out, i)


@entry
def ranges_jacobian_all(poses: Array, beams: Array, starts: Array, ends: Array,
                        lengths: Array, normals: Array, rp: RangeParams, out: Array,
                        H: Array, J: Array) -> None:
    """:func:`ranges_jacobian` of every pose (K, 3): ranges into out (K, B), Jacobian rows
    into H (K, B, 3); J (3,) scratch."""
    for i in range(poses.shape[0]):
        ranges_jacobian(poses[i, 0], poses[i, 1], poses[i, 2], beams, starts, ends, lengths,
                        normals, rp, out, i, H[i], J)
