"""WallMap ray casting and inside test against an independent scalar implementation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from diffdrive.sensors import WallMap

# A simple non-convex polygon with slanted walls and three reflex vertices (2, 4, 6), listed
# counter-clockwise; the tests hand it to WallMap clockwise to exercise the re-orientation.
NONCONVEX = np.array(
    [
        (0.0, 0.0),
        (2.0, 0.1),
        (1.6, 0.9),
        (2.2, 1.8),
        (1.0, 1.3),
        (0.2, 2.0),
        (0.5, 1.0),
        (-0.3, 0.6),
    ]
)
RECT = np.array([(-0.25, -0.375), (0.25, -0.375), (0.25, 0.375), (-0.25, 0.375)])


# ----------------------------------------------------------------------------- reference
def ref_ray_distance(p: np.ndarray, angle: float, verts: np.ndarray) -> float:
    """Scalar reference: per segment, solve p + t u = a + s (b - a) with numpy.linalg.solve.

    Segment interiors need 0 < s < 1 strictly; vertices are tested separately as points lying on
    the ray (perpendicular offset <= 1e-15 m), so no tolerance on s is needed.
    """
    u = np.array([math.cos(angle), math.sin(angle)])
    best = math.inf
    k = len(verts)
    for i in range(k):
        a, b = verts[i], verts[(i + 1) % k]
        m = np.array([[u[0], a[0] - b[0]], [u[1], a[1] - b[1]]])
        try:
            t, s = np.linalg.solve(m, a - p)
        except np.linalg.LinAlgError:  # parallel: only its endpoints can be hit
            continue
        if 0.0 < s < 1.0 and t >= 0.0:
            best = min(best, float(t))
    for v in verts:
        d = v - p
        along = d[0] * u[0] + d[1] * u[1]
        if along >= 0.0 and abs(d[0] * u[1] - d[1] * u[0]) <= 1e-15:
            best = min(best, float(along))
    return best


def ref_inside(p: np.ndarray, verts: np.ndarray) -> bool:
    """Winding number by summing the signed angles subtended by each edge."""
    total = 0.0
    k = len(verts)
    for i in range(k):
        a, b = verts[i] - p, verts[(i + 1) % k] - p
        total += math.atan2(a[0] * b[1] - a[1] * b[0], a[0] * b[0] + a[1] * b[1])
    return abs(total) > math.pi


def random_inside(verts: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    lo, hi = verts.min(axis=0), verts.max(axis=0)
    out: list[np.ndarray] = []
    while len(out) < n:
        p = rng.uniform(lo, hi)
        if ref_inside(p, verts):
            out.append(p)
    return np.array(out)


def grazes(p: np.ndarray, angle: float, verts: np.ndarray, j: int) -> bool:
    """Whether a beam through vertex j has both neighbours strictly on the same side."""
    u = (math.cos(angle), math.sin(angle))

    def side(v: np.ndarray) -> float:
        return (v[0] - p[0]) * u[1] - (v[1] - p[1]) * u[0]

    k = len(verts)
    return side(verts[j - 1]) * side(verts[(j + 1) % k]) > 0.0


# ----------------------------------------------------------------------------- agreement
@pytest.mark.parametrize("name", ["rectangle", "nonconvex"])
def test_ray_distance_matches_reference_on_random_and_corner_beams(name: str) -> None:
    rng = np.random.default_rng(20240601 if name == "rectangle" else 7)
    if name == "rectangle":
        verts, wm = RECT, WallMap.rectangle()
    else:
        verts, wm = NONCONVEX, WallMap.polygon(NONCONVEX[::-1])
    # 3000 poses × 4 beams against the scalar reference; on the non-convex walls about 700 of
    # the vertex-aimed beams are tangent at a reflex vertex (734 here), well over
    # the 100 that the check below asks for
    n = 3_000
    pts = random_inside(verts, n, rng)
    rand_ang = rng.uniform(-np.pi, np.pi, n)
    # One vertex per pose, aimed at exactly and 1e-12 rad either side of it.
    j = rng.integers(0, len(verts), n)
    to_v = verts[j] - pts
    aim = np.arctan2(to_v[:, 1], to_v[:, 0])
    angles = np.stack([rand_ang, aim, aim - 1e-12, aim + 1e-12], axis=1)  # (n, 4)

    got = wm.ray_distance(pts[:, None, :], angles)
    assert got.shape == (n, 4)
    assert np.all(np.isfinite(got))  # from inside, every beam meets a wall

    n_graze = 0
    for i in range(n):
        ref = [ref_ray_distance(pts[i], float(a), verts) for a in angles[i]]
        if np.hypot(*to_v[i]) < 1e-3:
            continue  # corner offset beams are not resolvable that close to the vertex
        for c in (0, 2, 3):
            assert abs(got[i, c] - ref[c]) <= 1e-9, (i, c, got[i, c], ref[c])
        if grazes(pts[i], float(aim[i]), verts, int(j[i])):
            # Exactly tangent at a reflex vertex: touching (vertex distance) and passing (the
            # one-sided limit, met by one of the offset beams) are both correct answers.
            n_graze += 1
            assert min(abs(got[i, 1] - r) for r in ref[1:]) <= 1e-9, (i, got[i, 1], ref)
        else:
            assert abs(got[i, 1] - ref[1]) <= 1e-9, (i, got[i, 1], ref[1])
    if name == "nonconvex":
        assert n_graze > 100  # the tangent case was really exercised


def test_orientation_does_not_matter() -> None:
    rng = np.random.default_rng(3)
    pts = random_inside(NONCONVEX, 500, rng)
    ang = rng.uniform(-np.pi, np.pi, 500)
    a = WallMap.polygon(NONCONVEX).ray_distance(pts, ang)
    b = WallMap.polygon(NONCONVEX[::-1]).ray_distance(pts, ang)
    c = WallMap.polygon(np.vstack([NONCONVEX, NONCONVEX[:1]])).ray_distance(pts, ang)  # closed
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a, c)


# ----------------------------------------------------------------------------- closed form
def test_default_arena_closed_form() -> None:
    wm = WallMap.rectangle()
    np.testing.assert_array_equal(wm.vertices.min(axis=0), [-0.25, -0.375])
    np.testing.assert_array_equal(wm.vertices.max(axis=0), [0.25, 0.375])
    o = np.zeros(2)
    assert wm.ray_distance(o, 0.0) == pytest.approx(0.25, abs=1e-15)
    assert wm.ray_distance(o, -np.pi / 2) == pytest.approx(0.375, abs=1e-15)
    assert wm.ray_distance(o, np.pi) == pytest.approx(0.25, abs=1e-15)
    # At +-45 deg from the centre the side walls (x = +-0.25) are met first: 0.25 * sqrt(2).
    for a in (np.pi / 4, -np.pi / 4, 3 * np.pi / 4):
        assert wm.ray_distance(o, a) == pytest.approx(0.25 * math.sqrt(2), abs=1e-15)
    # Exactly at the corner, and from an off-centre pose.
    a = math.atan2(0.375, 0.25)
    assert wm.ray_distance(o, a) == pytest.approx(math.hypot(0.25, 0.375), abs=1e-15)
    assert wm.ray_distance([0.1, 0.2], np.pi / 2) == pytest.approx(0.175, abs=1e-15)
    assert wm.ray_distance([0.1, 0.2], 0.0) == pytest.approx(0.15, abs=1e-15)
    # Shifted, resized rectangle.
    wm2 = WallMap.rectangle(2.0, 1.0, center=(5.0, -1.0))
    assert wm2.ray_distance([5.0, -1.0], 0.0) == pytest.approx(1.0)
    assert wm2.ray_distance([5.0, -1.0], np.pi / 2) == pytest.approx(0.5)


def test_contact_and_parallel_conventions() -> None:
    wm = WallMap.rectangle()
    # On the bottom wall, beam exactly along it (angle 0 is exact): slides to the corner.
    assert wm.ray_distance([0.0, -0.375], 0.0) == pytest.approx(0.25, abs=1e-15)
    # From the same point into the arena and out of it.
    assert wm.ray_distance([0.0, -0.375], np.pi / 2) == pytest.approx(0.75, abs=1e-15)
    assert wm.ray_distance([0.0, -0.375], -np.pi / 2) == 0.0
    # On the right wall: outward -> 0, inward -> the opposite wall.
    assert wm.ray_distance([0.25, 0.0], 0.0) == 0.0
    assert wm.ray_distance([0.25, 0.0], np.pi) == pytest.approx(0.5, abs=1e-15)
    # In a corner, inward diagonal to the opposite corner; outward -> 0.
    a_in = math.atan2(-0.75, -0.5)
    assert wm.ray_distance([0.25, 0.375], a_in) == pytest.approx(math.hypot(0.5, 0.75), abs=1e-14)
    assert wm.ray_distance([0.25, 0.375], np.pi / 4) == 0.0
    # Outside: facing away -> inf; facing the arena -> the near wall.
    assert wm.ray_distance([0.3, 0.0], 0.0) == np.inf
    assert wm.ray_distance([0.3, 0.0], np.pi) == pytest.approx(0.05, abs=1e-15)
    dist, seg = wm.ray_cast(np.array([[0.3, 0.0], [0.0, 0.0]]), np.array([0.0, 0.0]))
    assert seg[0] == -1 and seg[1] >= 0
    np.testing.assert_allclose(wm.starts[seg[1], 0], 0.25)
    np.testing.assert_allclose(wm.ends[seg[1], 0], 0.25)
    assert np.isinf(dist[0])


def test_broadcasting_over_leading_axes() -> None:
    wm = WallMap.polygon(NONCONVEX)
    rng = np.random.default_rng(11)
    pts = random_inside(NONCONVEX, 24, rng).reshape(2, 3, 4, 2)
    ang = rng.uniform(-np.pi, np.pi, (2, 3, 4))
    got = wm.ray_distance(pts, ang)
    assert got.shape == (2, 3, 4)
    flat = wm.ray_distance(pts.reshape(-1, 2), ang.reshape(-1))
    np.testing.assert_array_equal(got.reshape(-1), flat)
    # Scalar angle broadcast against many origins, and many angles from one origin.
    assert wm.ray_distance(pts, 0.3).shape == (2, 3, 4)
    assert wm.ray_distance(np.array([1.0, 0.5]), ang).shape == (2, 3, 4)


def test_invalid_polygons() -> None:
    with pytest.raises(ValueError):
        WallMap.polygon([(0, 0), (1, 0)])
    with pytest.raises(ValueError):
        WallMap.polygon([(0, 0), (1, 0), (2, 0)])  # zero area
    with pytest.raises(ValueError):
        WallMap.polygon([(0, 0), (1, 0), (1, 0), (0, 1)])  # repeated vertex
    with pytest.raises(ValueError):
        WallMap.polygon(np.zeros((4, 3)))
    with pytest.raises(ValueError):
        WallMap.rectangle(width=-1.0)


# ----------------------------------------------------------------------------- jacobian
def test_range_jacobian_closed_form_rectangle() -> None:
    wm = WallMap.rectangle()
    # Beam hitting x = 0.25: rho = (0.25 - x) / cos a.
    x, y, a = 0.05, -0.1, 0.4
    expect = [-1 / math.cos(a), 0.0, (0.25 - x) * math.sin(a) / math.cos(a) ** 2]
    np.testing.assert_allclose(wm.range_jacobian([x, y], a), expect, rtol=1e-12, atol=1e-15)
    # Beam hitting y = 0.375: rho = (0.375 - y) / sin a.
    a = 1.9
    expect = [0.0, -1 / math.sin(a), -(0.375 - y) * math.cos(a) / math.sin(a) ** 2]
    np.testing.assert_allclose(wm.range_jacobian([x, y], a), expect, rtol=1e-12, atol=1e-15)
    # No hit -> zero.
    np.testing.assert_array_equal(wm.range_jacobian([1.0, 0.0], 0.0), [0.0, 0.0, 0.0])


@pytest.mark.parametrize("verts", [RECT, NONCONVEX], ids=["rectangle", "nonconvex"])
def test_range_jacobian_matches_central_differences(verts: np.ndarray) -> None:
    wm = WallMap.polygon(verts)
    rng = np.random.default_rng(5)
    n = 2000
    pts = random_inside(verts, n, rng)
    ang = rng.uniform(-np.pi, np.pi, n)
    jac = wm.range_jacobian(pts, ang)
    d0, seg = wm.ray_cast(pts, ang)
    h = 1e-6
    fd = np.empty((n, 3))
    same_seg = np.ones(n, dtype=bool)
    for k in range(3):
        dp = np.zeros((n, 2))
        da = np.zeros(n)
        if k < 2:
            dp[:, k] = h
        else:
            da[:] = h
        dplus, sp = wm.ray_cast(pts + dp, ang + da)
        dminus, sm = wm.ray_cast(pts - dp, ang - da)
        fd[:, k] = (dplus - dminus) / (2 * h)
        same_seg &= (sp == seg) & (sm == seg)
    # Away from corners (same wall hit at every perturbation, hit point 1e-4 m from any vertex)
    # and from grazing incidence, where rho is smooth.
    hit = pts + d0[:, None] * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    near_vertex = np.min(np.linalg.norm(hit[:, None, :] - verts[None], axis=2), axis=1) < 1e-4
    ok = same_seg & ~near_vertex & (np.abs(jac[:, 0]) + np.abs(jac[:, 1]) < 20)
    assert ok.sum() > 0.9 * n
    np.testing.assert_allclose(jac[ok], fd[ok], rtol=1e-6, atol=1e-6)


# ----------------------------------------------------------------------------- contains
def test_contains_rectangle() -> None:
    wm = WallMap.rectangle()
    rng = np.random.default_rng(1)
    p = rng.uniform([-0.4, -0.5], [0.4, 0.5], (20_000, 2))
    expect = (np.abs(p[:, 0]) < 0.25) & (np.abs(p[:, 1]) < 0.375)
    np.testing.assert_array_equal(wm.contains(p), expect)
    # Near and on the edges and corners.
    d = 1e-9
    near = np.array(
        [
            [0.25 - d, 0.0],
            [0.25 + d, 0.0],
            [0.0, -0.375 + d],
            [0.0, -0.375 - d],
            [-0.25 + d, 0.375 - d],
            [-0.25 - d, 0.375],
        ]
    )
    np.testing.assert_array_equal(wm.contains(near), [True, False, True, False, True, False])
    on = np.array([[0.25, 0.0], [0.0, 0.375], [0.25, 0.375], [-0.25, -0.375], [-0.25, 0.1]])
    assert wm.contains(on).all()
    assert not wm.contains(on, include_boundary=False).any()
    assert wm.contains(np.zeros((3, 4, 2))).shape == (3, 4)


def test_contains_nonconvex_matches_winding_number() -> None:
    wm = WallMap.polygon(NONCONVEX[::-1])
    rng = np.random.default_rng(2)
    p = rng.uniform([-0.5, -0.2], [2.4, 2.2], (3000, 2))
    expect = np.array([ref_inside(q, NONCONVEX) for q in p])
    assert 0.2 < expect.mean() < 0.8
    np.testing.assert_array_equal(wm.contains(p), expect)
    # Points just inside / outside the reflex vertex (1.0, 1.3) along its bisector, and a point
    # level with vertex (0, 0) to the left, which a careless crossing count gets wrong.
    np.testing.assert_array_equal(
        wm.contains([[1.0, 1.3 - 1e-9], [1.0, 1.3 + 1e-9], [-1.0, 0.0], [-1.0, 0.6]]),
        [True, False, False, False],
    )
