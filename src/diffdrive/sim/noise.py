"""Per-member random streams that do not depend on the batch size.

Each member i of a batch owns ``numpy.random.default_rng(seeds[i])``. It first gives a fixed
block of normals for the initial conditions, then, step after step, one row of ``dim`` standard
normals. Drawing in chunks of steps keeps the Python overhead at one call per member per chunk,
and since a generator's normals come out in the same order whatever the request size, member i
sees the same numbers in a batch of 10 000 as in a run of its own.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

INITIAL_DIM = 8  # normals reserved per member for initial conditions (pose 3, estimate 3, 2 spare)


def derive_seeds(seed: int, runs: int) -> list[int]:
    """Per-run seeds for a Monte Carlo study of ``runs`` runs from one seed.

    Run i of the study is reproduced alone by a single run with seed ``derive_seeds(S, n)[i]``
    (the list's prefix does not depend on n).
    """
    return [int(np.random.SeedSequence([seed, i]).generate_state(1, np.uint64)[0] >> np.uint64(1))
            for i in range(runs)]


def fault_seeds(seeds: Sequence[int]) -> list[int]:
    """A second, independent seed per member for its fault stream (docs/step.md)."""
    return [int(np.random.SeedSequence([int(s), 0xFA]).generate_state(1, np.uint64)[0]
                >> np.uint64(1)) for s in seeds]


class NoiseStream:
    """Standard normals for N members: ``initial`` (N, INITIAL_DIM), then ``step()`` (N, dim)."""

    def __init__(self, seeds: Sequence[int], dim: int, steps: int,
                 max_chunk_bytes: int = 64 * 2**20) -> None:
        self.gens = [np.random.default_rng(int(s)) for s in seeds]
        self.dim = dim
        self.steps = steps
        n = len(self.gens)
        self.initial: NDArray[np.float64] = np.stack(
            [g.standard_normal(INITIAL_DIM) for g in self.gens]) if n else np.zeros((0, 8))
        per_step = max(1, n * max(dim, 1) * 8)
        self.chunk = int(max(1, min(steps, max_chunk_bytes // per_step, 4096)))
        self._buf = np.zeros((n, 0, dim))
        self._pos = 0
        self._drawn = 0

    def step(self) -> NDArray[np.float64]:
        """The next step's normals, (N, dim)."""
        if self._pos >= self._buf.shape[1]:
            size = min(self.chunk, max(1, self.steps - self._drawn))
            if self.dim == 0:
                self._buf = np.zeros((len(self.gens), size, 0))
            else:
                self._buf = np.stack([g.standard_normal((size, self.dim)) for g in self.gens])
            self._drawn += size
            self._pos = 0
        out = self._buf[:, self._pos, :]
        self._pos += 1
        return out
