"""benchmarks/mrclam_peer.peer_ekf, the FilterPy peer as a function a study calls: on the
reader's record, and on the log `import mrclam` writes (the rows the engine filters), where it
gives the same estimates at the odometry rows."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from diffdrive.datasets import read_mrclam

pytest.importorskip("filterpy")
from diffdrive.studies import mrclam_peer as peer  # noqa: E402

EXCERPT = Path(__file__).resolve().parents[1] / "data" / "mrclam" / "MRCLAM_Dataset6_excerpt"


def test_peer_ekf_is_the_peer_s_run_and_score() -> None:
    rec = read_mrclam(EXCERPT, 1, end=60.0)
    for gate in (False, True):
        d = peer.peer_ekf(rec, gate=gate)
        x, p, info = peer.run_peer(rec, gate=gate)
        s = peer.score(rec, x, p)
        for k in ("position_rmse", "heading_rmse", "mean_nees", "scored_rows"):
            assert d[k] == s[k]
        assert d["applied"] == info["applied"] and d["gated"] == info["gated"]
        assert d["rows"] == rec.t_odometry.size and d["seconds"] > 0


def test_peer_ekf_on_the_imported_log_is_the_peer_on_the_files() -> None:
    from diffdrive.datasets.mrclam_import import import_mrclam

    imp = import_mrclam(EXCERPT, 1, end=60.0)
    rec = imp.record
    lm = {i: v[:2] for i, v in rec.landmarks.items()}
    d = peer.peer_ekf(imp.log, landmarks=lm)
    assert d["readings"] == rec.t_meas.size and d["rows"] == imp.log.t.size
    x_log, _, _ = peer.run_peer(peer._record_of_log(imp.log, lm))
    x_rec, _, _ = peer.run_peer(rec)
    first = {}
    for k, tk in enumerate(imp.log.t.tolist()):
        first.setdefault(tk, k)
    rows = [first[t] for t in rec.t_odometry.tolist()]
    np.testing.assert_allclose(x_log[rows], x_rec, rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="landmarks="):
        peer.peer_ekf(imp.log)
