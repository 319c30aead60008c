"""Cut the test excerpt of one MRCLAM robot: the first ``--seconds`` of its logs.

    python benchmarks/mrclam_excerpt.py /work/shared/data/mrclam/MRCLAM_Dataset6 \
        tests/data/mrclam/MRCLAM_Dataset6_excerpt --robot 1 --seconds 120

Lines are copied verbatim (headers, tabs and number formatting unchanged), so that the
reader reads the excerpt exactly as it reads the published files. With t0 the robot's first
odometry time, the odometry and measurement files keep the data lines with t <= t0 + seconds,
the Vicon file the lines with t <= t0 + seconds + 1 (one second more, so that the truth
spans every kept odometry row); Barcodes.dat and Landmark_Groundtruth.dat are copied whole.
Dataset: Leung, Halpern, Barfoot and Liu, IJRR 30(8):969–974, 2011.
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path


def _cut(src: Path, dst: Path, t_max: float) -> int:
    """Copy the header and the data lines with time <= t_max; returns the data lines kept."""
    kept = 0
    with src.open(encoding="utf-8") as f, dst.open("w", encoding="utf-8", newline="") as g:
        for line in f:
            body = line.split("#", 1)[0].strip()
            if body and float(body.split()[0]) > t_max:
                break  # the published files are in time order
            g.write(line)
            kept += bool(body)
    return kept


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("src", type=Path)
    p.add_argument("dst", type=Path)
    p.add_argument("--robot", type=int, default=1)
    p.add_argument("--seconds", type=float, default=120.0)
    a = p.parse_args(argv)
    a.dst.mkdir(parents=True, exist_ok=True)
    odo = a.src / f"Robot{a.robot}_Odometry.dat"
    with odo.open(encoding="utf-8") as f:
        t0 = next(float(b.split()[0]) for b in (ln.split("#", 1)[0].strip() for ln in f) if b)
    for kind, extra in (("Odometry", 0.0), ("Measurement", 0.0), ("Groundtruth", 1.0)):
        name = f"Robot{a.robot}_{kind}.dat"
        n = _cut(a.src / name, a.dst / name, t0 + a.seconds + extra)
        print(f"{name}: {n} data lines")
    for name in ("Barcodes.dat", "Landmark_Groundtruth.dat"):
        shutil.copyfile(a.src / name, a.dst / name)
        print(f"{name}: copied whole")


if __name__ == "__main__":
    main()
