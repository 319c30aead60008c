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
