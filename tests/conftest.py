"""Shared fixtures, and the compiled loop's entries warmed in parallel on a cold numba cache."""

from __future__ import annotations

import importlib.util
import os
import site
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import pytest

# benchmarks/ is a plain folder beside src/; make it importable for the tests that use it.
ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


@pytest.fixture(scope="session")
def demo_folder(tmp_path_factory: pytest.TempPathFactory
                ) -> tuple[Path, subprocess.CompletedProcess[str]]:
    """``diffdrive demo`` run once from the console script (about a minute), shared by the
    tests of the demo and of its report. Returns (results folder, the finished process)."""
    work = tmp_path_factory.mktemp("demo")
    out = work / "demo"
    p = subprocess.run([sys.executable, "-m", "diffdrive.cli", "demo", "--out", str(out),
                        "--quiet"], capture_output=True, text=True, timeout=600, cwd=work)
    return out, p


# ---------------------------------------------------------------------------------------------
# On an empty numba cache (CI's clean clone, or sim/loop.py just edited) the suite's first
# calls compile the loop's entries one after another, on one core: 155 s of CPU on the
# development machine, most of a cold run's extra time. The two groups below are compiled side
# by side in two processes before the first test (90 s of CPU each: the callees they share are
# compiled by both), and every test then loads them from the cache, as on a warm run. The calls
# are the public API's, so they compile the signatures the tests use; a group is cold when
# numba's index of one of its entries is stale (diffdrive._jit.needs_compile, the CLI's own
# rule). DIFFDRIVE_TEST_WARM=0 turns it off.
WARM_GROUPS: dict[str, tuple[str, ...]] = {
    "loop": ("run_chunk", "run_chunk_online"),            # simulate, with and without detection
    "log": ("stage_pose", "replay_chunk", "smooth_run"),  # record_log's stages, estimate_log
}
WARM_MIN_ITEMS = 200  # a few files' worth of tests are not worth waiting for the whole loop
_LOCK = "DIFFDRIVE_TEST_WARM_LOCK"


def _warm(group: str) -> None:
    """Compile ``group``'s entries by calling them (in a child process of the session)."""
    _lock_cache_files(os.environ[_LOCK])
    from diffdrive.scenario import load_scenario

    if group == "loop":
        from diffdrive.sim.engine import simulate

        for extra in ([], ["estimation.detect.enabled=true"]):
            simulate(load_scenario("paper-straight-ukf", ["duration=0.05", *extra]))
    else:
        from diffdrive.logs.estimate import estimate_log
        from diffdrive.logs.record import record_log

        s = load_scenario("pset-trial-5", ["duration=0.2"])
        estimate_log(record_log(s, 1), s)


def _lock_cache_files(path: str) -> None:
    """numba writes an entry's index, then its data file, and reads them without a lock: two
    processes compiling other signatures of one shared callee could leave an index naming
    the other's data. The warming processes take one file lock around each read and write."""
    import fcntl

    from numba.core.caching import IndexDataCacheFile

    def locked(method: Any) -> Any:
        def call(self: Any, *args: Any) -> Any:
            with open(path, "a") as fh:  # closing it releases the lock
                fcntl.flock(fh, fcntl.LOCK_EX)
                return method(self, *args)
        return call

    IndexDataCacheFile.save = locked(IndexDataCacheFile.save)  # type: ignore[method-assign]
    IndexDataCacheFile.load = locked(IndexDataCacheFile.load)  # type: ignore[method-assign]


def _cold_groups() -> list[str]:
    from diffdrive._jit import needs_compile

    spec = importlib.util.find_spec("diffdrive.sim.loop")
    if spec is None or spec.origin is None:
        return []
    return [g for g, names in WARM_GROUPS.items()
            if any(needs_compile(spec.origin, n) for n in names)]


def pytest_collection_finish(session: pytest.Session) -> None:
    """After collection (whose imports compiled the import-time kernels), before the tests."""
    cores = (len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
             else os.cpu_count() or 1)
    if (os.environ.get("DIFFDRIVE_TEST_WARM", "1") == "0" or session.config.option.collectonly
            or len(session.items) < WARM_MIN_ITEMS or cores < 2 or os.name != "posix"):
        return
    cold = _cold_groups()
    if len(cold) < 2:  # one group alone gains nothing from a second process
        return
    import diffdrive

    tr = session.config.pluginmanager.get_plugin("terminalreporter")
    if tr is not None:
        tr.write_line(f"numba's cache is cold: compiling the loop's entries ({', '.join(cold)}) "
                      "in parallel processes before the tests")
    env = {**os.environ}
    src = str(Path(diffdrive.__file__).resolve().parents[1])  # the diffdrive under test
    # a source tree (not an installed package) goes first on the children's path
    if src not in {str(Path(p).resolve()) for p in site.getsitepackages()}:
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [src, os.environ.get("PYTHONPATH")]))
    with tempfile.TemporaryDirectory() as tmp:
        env[_LOCK] = str(Path(tmp) / "cache.lock")
        # -c: the child's sys.path starts at ROOT, not at tests/ (whose folders are not packages)
        run = f"import runpy; runpy.run_path({__file__!r}, run_name='__main__')"
        logs = {g: (Path(tmp) / f"{g}.err").open("w+") for g in cold}
        procs = {g: subprocess.Popen([sys.executable, "-c", run, g], env=env, cwd=ROOT,
                                     stdout=subprocess.DEVNULL, stderr=logs[g]) for g in cold}
        for g, p in procs.items():
            try:
                p.wait(timeout=1800)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
            logs[g].seek(0)
            last = logs[g].read().strip().splitlines()[-1:]
            logs[g].close()
            if p.returncode != 0 and tr is not None:  # the tests compile them themselves then
                tr.write_line(f"warming the {g} entries failed (exit {p.returncode}; the tests "
                              f"will compile them): {''.join(last)}", yellow=True)


if __name__ == "__main__":
    _warm(sys.argv[1])
