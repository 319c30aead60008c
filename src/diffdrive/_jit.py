"""The one way the package compiles its scalar kernels.

Every layer writes its equations once, as scalar ``@kernel`` functions (``models/kernels.py``,
``control/kernels.py``, ``sensors/kernels.py``, ``estimation/loop.py``). The compiled loop
(``sim/loop.py``) calls them per member, and each layer's batched numpy-facing functions call
the same kernels through a compiled loop over the batch axis.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar, cast

import numba
import numpy as np

F = TypeVar("F", bound=Callable[..., Any])

# the options of every kernel (see kernel)
_KERNEL_OPTIONS: dict[str, Any] = {"cache": True, "error_model": "numpy", "_nrt": False,
                                   "no_cfunc_wrapper": True}


def kernel(f: F) -> F:
    """``numba.njit`` with the on-disk cache and numpy's float semantics (x/0 → inf, no raise),
    and without reference counting: a kernel computes on the arrays it is given, in place, and
    allocates nothing. The atomic increments and decrements of array references that numba
    emits otherwise cost more than the small algebra of one member's step.

    Every kernel keeps its CPython wrapper, so that it can be called from Python too (without
    one, a call from Python crashes the interpreter); the wrappers cost about 3 s of the first
    compile."""
    return cast(F, numba.njit(**_KERNEL_OPTIONS)(f))


def stage_kernel(f: F) -> F:
    """:func:`kernel` inlined into its callers at numba's IR level: the loop's stages
    (sim/loop.py) are written as separate functions, but each takes the run's large tuples of
    parameters and arrays, which a call would pass by value every step."""
    return cast(F, numba.njit(inline="always", **_KERNEL_OPTIONS)(f))


def inline_kernel(f: F) -> F:
    """:func:`kernel` inlined into its callers at numba's IR level, for the small dispatch
    functions called inside the filters' innermost loops (a sensor's h per sigma point or
    particle): a call there passes the sensor's parameters and arrays by value each time,
    which costs more than the branch it dispatches."""
    return cast(F, numba.njit(inline="always", **_KERNEL_OPTIONS)(f))


def typed_kernel(signature: str) -> Callable[[F], F]:
    """:func:`kernel` compiled for one signature only. Without it numba compiles a version for
    every integer constant a caller passes (``Literal[int](3)``, ``Literal[int](2)``, …), which
    multiplies the compile time of the small dense algebra."""

    def deco(f: F) -> F:
        return cast(F, numba.njit(signature, **_KERNEL_OPTIONS)(f))

    return deco


def flat_args(*arrays: Any) -> tuple[tuple[int, ...], list[Any]]:
    """The arguments of a batched kernel loop: broadcast to one shape, then contiguous 1-D
    float64 copies. Returns (the broadcast shape, the flat arrays)."""
    b = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64) for a in arrays))
    return b[0].shape, [np.array(a, dtype=np.float64).reshape(-1) for a in b]


# signature pieces of typed_kernel: C-contiguous float and bool arrays, integers, floats
M2 = "float64[:, ::1]"
M3 = "float64[:, :, ::1]"
V1 = "float64[::1]"
B1 = "boolean[::1]"
I8 = "int64"
F8 = "float64"


def entry(f: F) -> F:
    """:func:`kernel` meant to be called from Python: the batched loops over a layer's
    kernels (the same compilation; the name says what the function is for)."""
    return kernel(f)


def allocating_kernel(f: F) -> F:
    """:func:`kernel` with reference counting, for the few kernels that allocate arrays."""
    return cast(F, numba.njit(cache=True, error_model="numpy")(f))


def kernel_nogil(f: F) -> F:
    """:func:`allocating_kernel` that releases the GIL, so that Python threads can run it side
    by side."""
    return cast(F, numba.njit(cache=True, error_model="numpy", nogil=True)(f))


def _index_stamp(index: Any) -> Any:
    """The source stamp a numba cache index holds (its layout: the numba version pickled, then
    the pickled (stamp, overloads)), or None if it is not that (another numba, a bad file)."""
    import pickle

    try:
        with open(index, "rb") as f:
            version = pickle.load(f)
            stamp, _ = pickle.loads(f.read())
    except Exception:  # noqa: BLE001 - any unreadable index is simply not a warm cache
        return None
    return stamp if version == numba.__version__ else None


def needs_compile(source: str, name: str) -> bool:
    """Whether the compiled function ``name`` of the module file ``source`` has no on-disk
    cache that numba can load, so that its first call compiles: numba keeps
    ``<module>.<name>-<line>.py<ver>.nbi`` beside the source (in ``__pycache__``) or under
    ``NUMBA_CACHE_DIR``, and loads it when the stamp inside matches the source's (numba 0.68:
    the SHA-256 of its bytes, so a reinstall that only renews the file's time keeps the cache).
    An index whose stamp cannot be read counts when it is newer than the source."""
    import hashlib
    import os
    from pathlib import Path

    src = Path(source)
    stem = f"{src.stem}.{name}-*.nbi"
    root = os.environ.get("NUMBA_CACHE_DIR")
    found = list(Path(root).rglob(stem)) if root else list((src.parent / "__pycache__").glob(stem))
    try:
        mtime = src.stat().st_mtime
        digest = hashlib.sha256(src.read_bytes()).digest()
    except OSError:
        return False
    for p in found:
        stamp = _index_stamp(p)
        if stamp == digest or (stamp is None and p.stat().st_mtime >= mtime):
            return False
    return True
