"""The FilterPy EKF peer on MRCLAM robots (diffdrive.studies.mrclam_peer), from a checkout:

    python benchmarks/mrclam_peer.py DATA/MRCLAM_Dataset6 [--robots 1,2] [--gate] [--json PATH]
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT / "src") not in sys.path:  # run from a checkout without installing
    sys.path.insert(0, str(ROOT / "src"))

from diffdrive.studies.mrclam_peer import main  # noqa: E402

if __name__ == "__main__":
    raise SystemExit(main())
