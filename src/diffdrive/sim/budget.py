"""A run budget: refuse, before any work, a command that cannot finish.

A scenario can pass every check of the schema and still be impossible to run: dt = 1e-300, a
duration of a century, ``--runs 10**12``. Before a command simulates anything it lists the
batches it will run (:class:`Work`), and :func:`check` estimates

- the memory: the process itself (interpreter, numpy, numba, the compiled loop, matplotlib),
  the per-run results of every run, the state of the members simulated at once (a batch runs
  in chunks of :data:`CHUNK_MEMBERS`, or all its members when it keeps them all), the kept
  trajectories (K members × rows × channels × 8 bytes), the per-step arrays and one chunk of
  noise, summed over the batches as if all were held at once, against the machine's available
  memory (``MemAvailable`` of /proc/meminfo, else ``os.sysconf``);
- the disk: what the command writes (a run's full ``trajectory.csv``, rows × channels ×
  :data:`VALUE_BYTES`; a row of ``runs.csv`` per run; figures and the report) against the free
  space where the results folder goes (``shutil.disk_usage`` of its nearest existing folder);
  and
- the time: robot-steps (N × steps) at a conservative cost per robot-step per core, plus a cost
  per run, on ``os.cpu_count()`` cores, against one day.

Over any limit, :class:`BudgetError` carries one line with the estimate and the option that
overrides it (``--no-budget``). The estimates are deliberately rough and on the safe side: they
exist to stop values that could never finish, not to predict run times. The memory constants
are calibrated on the peak RSS of Monte Carlo commands (docs/performance.md, "The run budget").
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from diffdrive.scenario.schema import Scenario

#: The option that turns the check off.
OPTION = "--no-budget"

#: Seconds a command may take by the estimate.
TIME_LIMIT_S = 86_400.0

#: Seconds per robot-step per core (conservative: the compiled loop measures about 1.7 µs per
#: core with estimation and the pose UKF at every step, about 0.2 µs without;
#: docs/performance.md).
COST_ESTIMATION_S = 5e-6
COST_TRUE_STATE_S = 2e-6

#: Seconds per run outside the loop (its seeds, chunk, metrics, its row of runs.csv; a
#: Monte Carlo of 10⁵ runs of one step measures about 45 µs a run more than one of 10³).
COST_RUN_S = 1e-4

#: Bytes of the process before any member: the interpreter, numpy, scipy, numba and the
#: compiled loop, matplotlib and the report (calibrated: docs/performance.md, "The run
#: budget"). Counted once per command, not per batch.
PROCESS_BYTES = 280 * 2**20

#: Bytes kept for every run of a batch until the command ends: its metrics, status, seed and
#: stop step, and the copies the summary and runs.csv make (calibrated, as PROCESS_BYTES).
RESULT_BYTES = 320

#: Bytes of state per member simulated at once, the random generators included (calibrated);
#: a particle filter adds its particles (:data:`PF_PARTICLE_BYTES` each).
MEMBER_BYTES_ESTIMATION = 2048
MEMBER_BYTES_TRUE_STATE = 1024

#: Members simulated at once by the chunked runner (``studies.distributed.DEFAULT_CHUNK``): a
#: batch holds the state of at most this many, or of all the members it keeps.
CHUNK_MEMBERS = 2000

#: Channels of a kept trajectory (trajectory.csv's columns).
CHANNELS_ESTIMATION = 34
CHANNELS_TRUE_STATE = 20

#: Per-step arrays over the batch: envelope (3), NEES/NIS sums and counts (4), spare.
STEP_BYTES = 9 * 8

#: Noise: normals per member and step (plant and sensors; at most about 33, with landmarks),
#: and the most steps and bytes drawn at once (:class:`diffdrive.sim.noise.NoiseStream`).
NOISE_DIM = 25
NOISE_CHUNK_STEPS = 4096
NOISE_CHUNK_BYTES = 64 * 2**20
#: A chunk's per-step statistics: 3 float64 and 3 flag bytes per member and step.
CHUNK_STEP_BYTES = 3 * 9

#: Members whose trajectories the engine keeps when the caller does not say.
DEFAULT_KEEP = 64

# the particle filter (pose_filter = "pf"): bytes per particle of a member (its pose and
# log-weight), and seconds per particle-step on one core (pset-trial-5: 2 range beams, the
# heading proposal; measured about 2e-7 s)
PF_PARTICLE_BYTES = 32
PF_COST_PARTICLE_S = 2.5e-7

#: Bytes of a value in a CSV: ``repr`` of a float64 and its comma (17 to 19 characters for
#: most values, 25 at most; trajectory.csv measures 17.5 to 18.8 bytes a value).
VALUE_BYTES = 20

#: Bytes of a run's row of runs.csv (about 25 metrics; paper-straight-ukf measures 330).
RUN_ROW_BYTES = 400

#: Bytes of the files a batch writes besides its CSVs: figures, report.html (which embeds
#: them), an animation, JSON (a run with --animate measures 1.7 MB, a Monte Carlo 0.55 MB).
FILES_BYTES = 4 * 10**6


class BudgetError(Exception):
    """A command refused by the budget; ``str()`` is the one-line message for the user."""


@dataclass(frozen=True)
class Work:
    """One batch a command will run: ``members`` robots for ``steps`` steps.

    ``member_bytes`` and ``cost_s`` default to the engine's; a study that keeps more (every
    step of every run) passes its own. ``written`` is how many of its members' trajectories
    the command writes to disk at every step (``diffdrive run``'s trajectory.csv).
    """

    members: int
    steps: int
    estimation: bool = False
    kept: int = DEFAULT_KEEP
    decimate: int = 1
    member_bytes: int | None = None
    cost_s: float | None = None
    written: int = 0

    @property
    def robot_steps(self) -> int:
        return self.members * self.steps

    @property
    def channels(self) -> int:
        return CHANNELS_ESTIMATION if self.estimation else CHANNELS_TRUE_STATE

    def memory_bytes(self) -> int:
        """Bytes the batch holds at its peak, the process itself not included."""
        n, steps = self.members, self.steps
        member = self.member_bytes if self.member_bytes is not None else (
            MEMBER_BYTES_ESTIMATION if self.estimation else MEMBER_BYTES_TRUE_STATE)
        k = max(0, min(n, self.kept))
        resident = min(n, max(k, CHUNK_MEMBERS))  # members simulated at once
        dec = max(1, self.decimate)
        rows = -(-(steps + 1) // dec) + 1
        per_step = max(1, resident) * NOISE_DIM * 8
        chunk = max(1, min(steps + 1, NOISE_CHUNK_STEPS, NOISE_CHUNK_BYTES // per_step))
        return (n * RESULT_BYTES + resident * member + k * rows * self.channels * 8
                + (steps + 1) * STEP_BYTES + chunk * per_step
                + (chunk + 1) * resident * CHUNK_STEP_BYTES)

    def disk_bytes(self) -> int:
        """Bytes the batch's results take on disk: its full-rate trajectories, a runs.csv row
        a run, and its figures and report."""
        rows = self.steps + 2  # the steps, the initial row and the header
        return (max(0, self.written) * rows * self.channels * VALUE_BYTES
                + self.members * RUN_ROW_BYTES + FILES_BYTES)

    def seconds_core(self) -> float:
        cost = self.cost_s if self.cost_s is not None else (
            COST_ESTIMATION_S if self.estimation else COST_TRUE_STATE_S)
        return float(self.robot_steps) * cost + float(self.members) * COST_RUN_S


def work_for(scenario: Scenario, members: int, keep: int | None = None,
             decimate: int = 1, written: int | None = None) -> Work:
    """The :class:`Work` of ``simulate(scenario, seeds=<members seeds>, keep=keep, ...)``.

    ``written``: trajectories the command writes at every step; by default a single run's
    (``run``, ``record`` and ``demo`` write theirs), none of a batch of runs.
    """
    kept = min(members, DEFAULT_KEEP if keep is None else keep)
    out = (1 if members == 1 else 0) if written is None else written
    e = scenario.estimation
    if e.enabled and e.pose_filter == "pf":  # the particles (X, log-weights) and their work
        return Work(members, scenario.steps, True, kept, decimate,
                    MEMBER_BYTES_ESTIMATION + PF_PARTICLE_BYTES * e.particles,
                    COST_ESTIMATION_S + PF_COST_PARTICLE_S * e.particles, out)
    return Work(members, scenario.steps, bool(scenario.estimation.enabled), kept, decimate,
                written=out)


def available_memory() -> int:
    """Bytes the machine can give a new process now: MemAvailable, else free physical pages."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (OSError, ValueError, AttributeError):
        return 2**62  # unknown: do not refuse on memory


def results_folder(out: str | Path | None) -> Path:
    """The nearest existing folder of a results folder (or log file) not yet made: where its
    bytes go. ``None``: the default, results/ under the current folder."""
    p = Path("results") if out is None else Path(out)
    p = p.absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def free_disk(out: str | Path | None) -> int:
    """Bytes free for an unprivileged user on the disk the results go to."""
    try:
        return int(shutil.disk_usage(results_folder(out)).free)
    except (OSError, ValueError):
        return 2**62  # unknown: do not refuse on disk


def cores() -> int:
    return max(1, os.cpu_count() or 1)


def fmt_bytes(n: float) -> str:
    for unit in ("bytes", "kB", "MB", "GB", "TB", "PB"):
        if n < 1000 or unit == "PB":
            return f"{n:.0f} {unit}" if unit == "bytes" else f"{n:.3g} {unit}"
        n /= 1000
    raise AssertionError("unreachable")


def fmt_duration(s: float) -> str:
    if s < 120:
        return f"{s:.0f} s"
    if s < 7200:
        return f"{s / 60:.0f} min"
    if s < 2 * 86_400:
        return f"{s / 3600:.0f} h"
    days = s / 86_400
    return f"{days:.0f} days" if days < 1e6 else f"{days:.2g} days"


def _sci(x: float) -> str:
    """1e13, 2.5e7: two significant digits and a plain exponent."""
    mant, _, exp = f"{x:.2g}".partition("e")
    return f"{mant}e{int(exp)}" if exp else mant


def _count(n: int) -> str:
    """Whole numbers as written, up to 10¹²; beyond, in powers of ten."""
    return str(n) if n < 10**12 else _sci(float(n))


def _what(works: Sequence[Work]) -> str:
    """'10000000 runs × 1000000 steps', or '4 batches of …', or '… robot-steps in 6 batches'."""
    total = sum(w.robot_steps for w in works)
    shapes = {(w.members, w.steps) for w in works}
    robot_steps = _sci(float(total)) if total >= 10**6 else str(total)
    if len(shapes) == 1:
        n, steps = next(iter(shapes))
        runs = f"{_count(n)} run{'s' if n != 1 else ''} × {_count(steps)} steps"
        lead = f"{len(works)} batches of {runs}" if len(works) > 1 else runs
        return f"{lead} = {robot_steps} robot-steps"
    members = {w.members for w in works}
    if len(members) == 1:
        n = next(iter(members))
        lo, hi = min(w.steps for w in works), max(w.steps for w in works)
        return (f"{len(works)} batches of {_count(n)} run{'s' if n != 1 else ''} × "
                f"{_count(lo)}–{_count(hi)} steps = {robot_steps} robot-steps")
    return f"{robot_steps} robot-steps in {len(works)} batches"


def estimate(works: Sequence[Work]) -> tuple[int, float]:
    """(bytes, seconds on this machine) for running the batches one after another."""
    mem = PROCESS_BYTES + sum(w.memory_bytes() for w in works)
    sec = sum(w.seconds_core() for w in works) / cores()
    return mem, sec


def estimate_disk(works: Sequence[Work]) -> int:
    """Bytes the batches' results take on disk."""
    return sum(w.disk_bytes() for w in works)


def check(works: Sequence[Work], enabled: bool = True, out: str | Path | None = None,
          memory: int | None = None, disk: int | None = None) -> None:
    """Raise :class:`BudgetError` if the batches need more memory than is available, more disk
    than is free where ``out`` (the results folder, default results/) goes, or more than a
    day; ``enabled=False`` (``--no-budget``) skips the check. ``memory`` and ``disk`` stand
    for the available bytes (tests)."""
    if not enabled or not works:
        return
    mem, sec = estimate(works)
    avail = available_memory() if memory is None else memory
    need = estimate_disk(works)
    free = free_disk(out) if disk is None else disk
    over = []
    if sec > TIME_LIMIT_S:
        n = cores()
        over.append(f"about {fmt_duration(sec)} on {n} core{'s' if n != 1 else ''} "
                    f"(limit: one day)")
    if mem > avail:
        over.append(f"about {fmt_bytes(mem)} of memory ({fmt_bytes(avail)} available)")
    if need > free:
        over.append(f"about {fmt_bytes(need)} of disk at {results_folder(out)} "
                    f"({fmt_bytes(free)} free)")
    if over:
        raise BudgetError(f"{_what(works)}, {' and '.join(over)}; pass {OPTION} to run anyway")
