"""A run budget: refuse, before any work, a command that cannot finish.

A scenario can pass every check of the schema and still be impossible to run: dt = 1e-300, a
duration of a century, ``--runs 10**12``. Before a command simulates anything it lists the
batches it will run (:class:`Work`), and :func:`check` estimates

- the memory: per-member state, the kept trajectories (K members × rows × channels × 8 bytes),
  the per-step arrays (envelope, NEES/NIS sums) and one chunk of noise (N × chunk × D × 8
  bytes), summed over the batches as if all were held at once, against the machine's available
  memory (``MemAvailable`` of /proc/meminfo, else ``os.sysconf``); and
- the time: robot-steps (N × steps) at a conservative cost per robot-step per core, on
  ``os.cpu_count()`` cores, against one day.

Over either limit, :class:`BudgetError` carries one line with the estimate and the option that
overrides it (``--no-budget``). The estimates are deliberately rough and on the safe side: they
exist to stop values that could never finish, not to predict run times.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass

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

#: Bytes of state per member, metrics and random generators included (conservative: 10⁴
#: members with estimation add about 78 MB of peak RSS, one 64 MB chunk of normals included).
MEMBER_BYTES_ESTIMATION = 8192
MEMBER_BYTES_TRUE_STATE = 4096

#: Channels of a kept trajectory (trajectory.csv's columns).
CHANNELS_ESTIMATION = 34
CHANNELS_TRUE_STATE = 20

#: Per-step arrays over the batch: envelope (3), t, NEES/NIS sums and counts (4), spare.
STEP_BYTES = 9 * 8

#: Noise: normals per member and step (plant and sensors, at most), and the chunk of steps
#: drawn at once (see :class:`diffdrive.sim.noise.NoiseStream`).
NOISE_DIM = 25
NOISE_CHUNK_STEPS = 500
NOISE_CHUNK_BYTES = 64 * 2**20

#: Members whose trajectories the engine keeps when the caller does not say.
DEFAULT_KEEP = 64

# the particle filter (pose_filter = "pf"): bytes per particle of a member (its pose and
# log-weight), and seconds per particle-step on one core (pset-trial-5: 2 range beams, the
# heading proposal; measured about 2e-7 s)
PF_PARTICLE_BYTES = 32
PF_COST_PARTICLE_S = 2.5e-7


class BudgetError(Exception):
    """A command refused by the budget; ``str()`` is the one-line message for the user."""


@dataclass(frozen=True)
class Work:
    """One batch a command will run: ``members`` robots for ``steps`` steps.

    ``member_bytes`` and ``cost_s`` default to the engine's; a study that keeps more (every
    step of every run) passes its own.
    """

    members: int
    steps: int
    estimation: bool = False
    kept: int = DEFAULT_KEEP
    decimate: int = 1
    member_bytes: int | None = None
    cost_s: float | None = None

    @property
    def robot_steps(self) -> int:
        return self.members * self.steps

    def memory_bytes(self) -> int:
        n, steps = self.members, self.steps
        member = self.member_bytes if self.member_bytes is not None else (
            MEMBER_BYTES_ESTIMATION if self.estimation else MEMBER_BYTES_TRUE_STATE)
        channels = CHANNELS_ESTIMATION if self.estimation else CHANNELS_TRUE_STATE
        k = max(0, min(n, self.kept))
        dec = max(1, self.decimate)
        rows = -(-(steps + 1) // dec) + 1
        per_step = max(1, n) * NOISE_DIM * 8
        chunk = max(1, min(steps + 1, NOISE_CHUNK_STEPS, NOISE_CHUNK_BYTES // per_step))
        return (n * member + k * rows * channels * 8 + (steps + 1) * STEP_BYTES
                + 2 * chunk * per_step)  # the chunk is stacked from per-member draws

    def seconds_core(self) -> float:
        cost = self.cost_s if self.cost_s is not None else (
            COST_ESTIMATION_S if self.estimation else COST_TRUE_STATE_S)
        return float(self.robot_steps) * cost


def work_for(scenario: Scenario, members: int, keep: int | None = None,
             decimate: int = 1) -> Work:
    """The :class:`Work` of ``simulate(scenario, seeds=<members seeds>, keep=keep, ...)``."""
    kept = min(members, DEFAULT_KEEP if keep is None else keep)
    e = scenario.estimation
    if e.enabled and e.pose_filter == "pf":  # the particles (X, log-weights) and their work
        return Work(members, scenario.steps, True, kept, decimate,
                    MEMBER_BYTES_ESTIMATION + PF_PARTICLE_BYTES * e.particles,
                    COST_ESTIMATION_S + PF_COST_PARTICLE_S * e.particles)
    return Work(members, scenario.steps, bool(scenario.estimation.enabled), kept, decimate)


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
    mem = sum(w.memory_bytes() for w in works)
    sec = sum(w.seconds_core() for w in works) / cores()
    return mem, sec


def check(works: Sequence[Work], enabled: bool = True,
          memory: int | None = None) -> None:
    """Raise :class:`BudgetError` if the batches need more memory than is available or more
    than a day; ``enabled=False`` (``--no-budget``) skips the check."""
    if not enabled or not works:
        return
    mem, sec = estimate(works)
    avail = available_memory() if memory is None else memory
    over = []
    if sec > TIME_LIMIT_S:
        n = cores()
        over.append(f"about {fmt_duration(sec)} on {n} core{'s' if n != 1 else ''} "
                    f"(limit: one day)")
    if mem > avail:
        over.append(f"about {fmt_bytes(mem)} of memory ({fmt_bytes(avail)} available)")
    if over:
        raise BudgetError(f"{_what(works)}, {' and '.join(over)}; pass {OPTION} to run anyway")
