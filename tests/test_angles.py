"""The one angle wrap of the package, diffdrive.angles (−π, π]."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from diffdrive.angles import wrap, wrap_angle


def test_the_edges_of_the_half_open_interval():
    assert wrap(math.pi) == math.pi
    assert wrap(-math.pi) == math.pi  # −π is not in (−π, π]: it maps to +π
    for k in (-7, -3, -1, 1, 3, 7):  # every odd multiple of π lands on +π
        assert wrap(k * math.pi) == math.pi, k
    for k in (-8, -2, 0, 2, 8):
        assert wrap(k * math.pi) == 0.0 or abs(wrap(k * math.pi)) < 1e-14, k
    below = np.nextafter(math.pi, 0.0)
    assert wrap(below) == below
    above = np.nextafter(math.pi, 4.0)  # just past +π: just above −π, never −π itself
    assert -math.pi < wrap(above) < -math.pi + 1e-12
    assert wrap(np.nextafter(-math.pi, 0.0)) == np.nextafter(-math.pi, 0.0)


def test_array_and_scalar_forms_agree_and_keep_shape():
    a = np.linspace(-50.0, 50.0, 4001).reshape(4001, 1)
    w = wrap_angle(a)
    assert w.shape == a.shape
    assert np.array_equal(w[:, 0], np.array([wrap(float(v)) for v in a[:, 0]]))
    assert wrap_angle(3.0).shape == ()
    assert np.isnan(wrap_angle(np.nan)) and np.isnan(wrap(math.inf))


@settings(max_examples=300, deadline=None)
@given(st.floats(-1e6, 1e6, allow_nan=False))
def test_in_range_and_the_same_angle(a):
    """Always in (−π, π], and a multiple of 2π away from the input (checked on sin and cos,
    which do not depend on the wrap's own arithmetic)."""
    w = wrap(a)
    assert -math.pi < w <= math.pi
    assert abs(math.sin(w) - math.sin(a)) < 1e-9 * max(1.0, abs(a))
    assert abs(math.cos(w) - math.cos(a)) < 1e-9 * max(1.0, abs(a))
