"""Progress bars (tqdm) that the library reports to through a plain callable."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager

from tqdm import tqdm


@contextmanager
def progress_bar(total: int, desc: str, disable: bool = False,
                 unit: str = "step") -> Iterator[Callable[[int], None]]:
    """Yield ``update(done)``; the bar shows only when the job takes more than a second."""
    bar = tqdm(total=total, desc=desc, disable=disable, mininterval=0.5, delay=1.0,
               leave=False, unit=unit)
    last = 0

    def update(done: int) -> None:
        nonlocal last
        bar.update(done - last)
        last = done

    try:
        yield update
    finally:
        bar.close()


@contextmanager
def chunk_bar(desc: str, disable: bool = False,
              unit: str = "chunk") -> Iterator[Callable[[int, int], None]]:
    """Yield ``update(done, total)`` for a job counted in chunks (total known once it starts)."""
    bar: tqdm | None = None

    def update(done: int, total: int) -> None:
        nonlocal bar
        if bar is None:
            bar = tqdm(total=total, desc=desc, disable=disable, mininterval=0.5, delay=1.0,
                       leave=False, unit=unit)
        bar.update(done - bar.n)

    try:
        yield update
    finally:
        if bar is not None:
            bar.close()
