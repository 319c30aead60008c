"""The loop's compiled EKF over real MRCLAM logs against the FilterPy peer, same run.

    python -m benchmarks.mrclam_speed DATA/MRCLAM_Dataset6 [--robots 1,2] [--fit] [--json PATH]

Per robot (the whole log as ``diffdrive import mrclam`` makes it: odometry rows and camera
readings at their own times): one EKF pass of ``logs.offline.run_filter(keep=False)``, the
innovation likelihood the fit evaluates per candidate (the plan, the readings' layout and the
compiled replay), best of 5 after a warm-up, against the FilterPy peer
(:mod:`diffdrive.studies.mrclam_peer`, with its gate), best of 3, on the same rows. ``--fit``
also times a fit of the imported model's ``[fit] params`` on the logs jointly
(``logs.fit.fit_noise``, whole, intervals included), each log with its own robot's model (its
start pose), as ``study mrclam`` and ``fit`` take them. Wall times on this machine's 2 cores;
the pass runs one member, so one core.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT / "src") not in sys.path:  # run from a checkout without installing
    sys.path.insert(0, str(ROOT / "src"))

from diffdrive.datasets.mrclam_import import import_mrclam  # noqa: E402
from diffdrive.logs.fit import fit_noise  # noqa: E402
from diffdrive.logs.offline import run_filter  # noqa: E402
from diffdrive.studies.mrclam import model_of  # noqa: E402
from diffdrive.studies.mrclam_peer import peer_ekf  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--robots", default="1,2")
    ap.add_argument("--fit", action="store_true", help="also time a fit on the logs jointly")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)
    rows = []
    logs, models = [], []
    for robot in [int(r) for r in a.robots.split(",")]:
        imp = import_mrclam(a.dataset, robot)
        s = model_of(imp)
        log = imp.log
        logs.append(log)
        models.append(s)
        run_filter(log, s, keep=False)  # compiles on a cold cache
        ours = 1e9
        for _ in range(5):
            t0 = time.perf_counter()
            run_filter(log, s, keep=False)
            ours = min(ours, time.perf_counter() - t0)
        lm = {int(r[0]): (r[1], r[2]) for r in s.sensors.landmarks.map}
        peer = min(peer_ekf(log, True, lm)["seconds"] for _ in range(3))
        row = {"robot": robot, "rows": int(log.t.size), "ours_s": ours, "peer_s": peer,
               "ratio": peer / ours, "ours_us_per_row": ours / log.t.size * 1e6,
               "peer_us_per_row": peer / log.t.size * 1e6}
        rows.append(row)
        print(f"robot {robot}: {row['rows']} rows: EKF pass {1e3 * ours:.1f} ms "
              f"({row['ours_us_per_row']:.2f} µs/row), FilterPy peer {1e3 * peer:.0f} ms "
              f"({row['peer_us_per_row']:.1f} µs/row): {row['ratio']:.1f}×", flush=True)
    out: dict[str, object] = {"command": " ".join(["python -m benchmarks.mrclam_speed",
                                                   *(argv if argv is not None else sys.argv[1:])]),
                              "passes": rows}
    if a.fit and models:
        model = models[0]
        params = list(model.fit.params) if model.fit is not None else []
        t0 = time.perf_counter()
        f = fit_noise(logs, models, params)
        secs = time.perf_counter() - t0
        out["fit"] = {"params": params, "logs": len(logs), "seconds": secs,
                      "evaluations": f.evaluations, "optimizer": f.message,
                      "loglik": f.loglik,
                      "values": dict(zip(params, f.value.tolist(), strict=True))}
        print(f"fit of {', '.join(params)} on {len(logs)} logs jointly: {secs:.1f} s "
              f"({f.evaluations} filter evaluations; {f.message})")
    if a.json is not None:
        a.json.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
