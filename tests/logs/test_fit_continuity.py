"""The fit's likelihood is continuous in the σ's with the soft gate (docs/logs.md, "Outliers
in a fit"): on the committed MRCLAM excerpt (tests/data/mrclam/MRCLAM_Dataset6_excerpt: the
first 120 s of robot 1 of dataset 6, Leung et al., IJRR 30(8):969–974, 2011; 183 landmark
readings), each of the importer's five σ's over e^±1 of its start on a grid of 201 points
(0.01 apart in log σ), the others held. A jump J between two neighbours leaves a point J/2
off the chord of its neighbours; a smooth ℓ leaves δ²|ℓ''|/2 (δ = 0.01). The hard gate's
likelihood, on the same grid, jumps by nats where a reading crosses its gate."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

from diffdrive.datasets.mrclam_import import START_NOISE, import_mrclam
from diffdrive.logs.fit import log_likelihood
from diffdrive.scenario.loader import validate
from diffdrive.scenario.schema import Scenario

EXCERPT = Path(__file__).resolve().parents[1] / "data" / "mrclam" / "MRCLAM_Dataset6_excerpt"
NAMES = list(START_NOISE)
#: the largest distance of a grid point from its neighbours' chord the soft gate's likelihood
#: may show (nats): a jump of at most twice this; measured 0.006, the smooth part's δ²|ℓ''|/2
BOUND = 0.02


def _model(text: str, soft: bool) -> Scenario:
    d = tomllib.loads(text)
    e = d["estimation"]
    e.pop("gate_prob", None)
    e.pop("soft_gate", None)
    if soft:
        e["soft_gate"] = True
    else:
        e["gate_prob"] = 0.99
    return validate(d, f"{EXCERPT.name} robot 1")


@pytest.fixture(scope="module")
def chord_gaps() -> dict[bool, np.ndarray]:
    """soft → (5,) the largest |ℓ_k − (ℓ_k−1 + ℓ_k+1)/2| along each σ's grid."""
    imp = import_mrclam(EXCERPT, 1)
    x0 = np.array([START_NOISE[n] for n in NAMES])
    g = np.exp(np.linspace(-1.0, 1.0, 201))
    out = {}
    for soft in (True, False):
        m = _model(imp.scenario, soft)
        gaps = []
        for j in range(len(NAMES)):
            sig = np.tile(x0, (g.size, 1))
            sig[:, j] *= g
            L = log_likelihood([imp.log], m, NAMES, sig)
            assert np.all(np.isfinite(L))
            gaps.append(float(np.max(np.abs(L[1:-1] - 0.5 * (L[:-2] + L[2:])))))
        out[soft] = np.array(gaps)
    return out


def test_the_soft_gate_s_likelihood_has_no_jump(chord_gaps: dict[bool, np.ndarray]) -> None:
    assert np.all(chord_gaps[True] <= BOUND), dict(zip(NAMES, chord_gaps[True], strict=True))


def test_the_hard_gate_s_likelihood_jumps_on_the_same_grid(
        chord_gaps: dict[bool, np.ndarray]) -> None:
    """What the bound tells apart: the 99 % gate's ℓ jumps where a reading crosses the gate
    (a reading used or not, and the trajectory after it), by more than a nat."""
    assert np.max(chord_gaps[False]) > 25 * BOUND, dict(zip(NAMES, chord_gaps[False],
                                                             strict=True))
