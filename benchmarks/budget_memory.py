"""The run budget's memory estimate against the peak RSS of real Monte Carlo commands.

    python -m benchmarks.budget_memory [--only NAME ...] [--scenario PRESET] [--json]

Each size is ``diffdrive montecarlo paper-straight-ukf`` (or ``--scenario``) run as its own child
process (``--no-budget --quiet``, into a temporary folder); its peak RSS is ``ru_maxrss``
(``os.wait4``: the whole process, interpreter, imports and compiled code included). The
estimate is ``diffdrive.sim.budget.estimate`` of the same work the CLI checks. The sizes span
the estimate's terms: many runs with few kept (the per-run results and a chunk of members),
and as many kept as run (the kept trajectories and the members' state).
docs/performance.md ("The run budget") has the measured table.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SCENARIO = "paper-straight-ukf"
# name: (runs, kept, duration s at dt = 0.01)
SIZES: dict[str, tuple[int, int, float]] = {
    "1e4-runs": (10_000, 50, 10.0),
    "2000-kept": (2_000, 2_000, 10.0),
    "5000-kept": (5_000, 5_000, 10.0),
    "1e5-short": (100_000, 50, 1.0),
}
CLI = "from diffdrive.cli import main; raise SystemExit(main())"


def command(scenario: str, runs: int, keep: int, duration: float, out: Path) -> list[str]:
    return ["diffdrive", "montecarlo", scenario, "--runs", str(runs), "--keep", str(keep),
            "--set", f"duration={duration}", "--out", str(out), "--quiet", "--no-budget"]


def measure(runs: int, keep: int, duration: float, scenario: str = SCENARIO
            ) -> dict[str, float | str]:
    from diffdrive.scenario import load_scenario
    from diffdrive.sim.budget import estimate, work_for

    scn = load_scenario(scenario, [f"duration={duration}"])
    est, _ = estimate([work_for(scn, runs, keep=min(keep, runs))])
    with tempfile.TemporaryDirectory() as tmp:
        argv = command(scenario, runs, keep, duration, Path(tmp) / "mc")
        t0 = time.perf_counter()
        proc = subprocess.Popen([sys.executable, "-c", CLI, *argv[1:]],
                                stdout=subprocess.DEVNULL)
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - t0
    if status:
        raise SystemExit(f"{' '.join(argv)}: exit status {status}")
    peak = usage.ru_maxrss * 1024  # kB on Linux
    return {"runs": runs, "keep": keep, "steps": scn.steps, "estimate_bytes": est,
            "peak_rss_bytes": peak, "ratio": est / peak, "wall_s": wall,
            "command": " ".join(argv)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--only", nargs="*", choices=sorted(SIZES), default=None)
    ap.add_argument("--scenario", default=SCENARIO)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    rows = {name: measure(*SIZES[name], scenario=a.scenario) for name in (a.only or SIZES)}
    if a.json:
        print(json.dumps(rows, indent=2))
        return
    print(f"{'size':<10} {'runs':>7} {'kept':>5} {'steps':>5} {'estimate MB':>11} "
          f"{'peak RSS MB':>11} {'est/peak':>8} {'wall s':>6}")
    for name, r in rows.items():
        print(f"{name:<10} {r['runs']:>7} {r['keep']:>5} {r['steps']:>5} "
              f"{r['estimate_bytes'] / 1e6:>11.0f} {r['peak_rss_bytes'] / 1e6:>11.0f} "
              f"{r['ratio']:>8.3f} {r['wall_s']:>6.1f}")
        print(f"  {r['command']}")


if __name__ == "__main__":
    main()
