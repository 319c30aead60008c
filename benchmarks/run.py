"""Benchmark of the batched closed loop against the FilterPy baseline.

``python -m benchmarks.run [--quick] [--json PATH] [--sizes 1,10,100,1000,10000]``

In one run: the FilterPy loop (µs per robot-step), the engine on ``paper-straight-ukf`` for
every batch size N and every engine ``simulate`` offers, the pose UKF alone, the latency of a
single run, and the peak memory of 10⁴ runs × 1000 steps. Every engine measurement runs in a
fresh child process (``--one N ENGINE``), so that its peak RSS is its own. Times are medians
of repeats on a shared machine; the benchmark measures and always exits 0.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import inspect
import json
import math
import os
import platform
import resource
import shlex
import statistics
import subprocess
import sys
import tempfile
import textwrap
import time
import tracemalloc
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = "paper-straight-ukf"
DEFAULT_JSON = ROOT / "benchmarks" / "results.json"
FULL_SIZES = (1, 10, 100, 1000, 10000)
QUICK_SIZES = (1, 100, 1000)
UKF_SIZES = (1, 100, 10000)
QUICK_UKF_SIZES = (1, 100)
MARK = "BENCH-JSON "  # prefix of the child's result line on stdout
MB = 2.0**20

# Targets (µs per robot-step, × FilterPy, ms, µs per filter-step, bytes).
LOOP_US, LOOP_X, LOOP_US_STRETCH, LOOP_X_STRETCH = 3.0, 100.0, 1.0, 300.0
SINGLE_MS = 50.0
UKF_US = 1.0
MEMORY_BYTES = 2.0**30
MEMORY_N, MEMORY_KEEP = 10000, 50
WARMUP_N = 256
LIKE_FOR_LIKE = "sensors.pose.rate_hz=100"  # pose UKF update every step, as in the baseline

RSS_METHOD = (
    "RSS: peak resident set (VmHWM) of the child process minus its resident set just before "
    "the timed runs, with the high-water mark reset through /proc/self/clear_refs after import "
    "and warm-up (falls back to the monotone ru_maxrss if the reset is refused). "
    "tracemalloc: peak of Python/numpy allocations during one extra run (numba's own "
    "allocations are not traced, so for the fast engine only the RSS figure is complete)."
)


# ----------------------------------------------------------------------------- engine access


def _has_engine_arg() -> bool:
    from diffdrive.sim.engine import simulate

    return "engine" in inspect.signature(simulate).parameters


def _simulate_fast() -> Callable[..., Any] | None:
    """``diffdrive.sim.fast.simulate_fast`` if the module exists (before ``engine=`` does)."""
    try:
        from diffdrive.sim.fast import simulate_fast
    except ImportError:
        return None
    return simulate_fast


def engines_available() -> list[str]:
    """numpy always; fast when ``simulate`` has ``engine=`` or ``diffdrive.sim.fast`` exists."""
    return ["numpy", "fast"] if _has_engine_arg() or _simulate_fast() else ["numpy"]


def _runner(engine: str) -> Callable[[Any, list[int], int | None], Any]:
    """``run(scenario, seeds, keep)`` for one engine: ``simulate(..., engine=)`` if it exists."""
    from diffdrive.sim.engine import simulate as _simulate

    simulate: Callable[..., Any] = _simulate  # engine= may not exist yet
    if _has_engine_arg():
        return lambda sc, seeds, keep: simulate(sc, seeds=seeds, keep=keep, engine=engine)
    if engine == "numpy":
        return lambda sc, seeds, keep: simulate(sc, seeds=seeds, keep=keep)
    fast = _simulate_fast()
    if engine != "fast" or fast is None:
        raise SystemExit(f"engine {engine!r} not available")
    return lambda sc, seeds, keep: fast(sc, seeds=seeds, keep=keep)


def _scenario(duration: float | None, overrides: Sequence[str] = ()) -> Any:
    from diffdrive.scenario import load_scenario

    sets = [f"duration={duration:g}"] if duration else []
    return load_scenario(SCENARIO, [*sets, *overrides] or None)


# ----------------------------------------------------------------------------- memory probes


def _status_kb(key: str) -> int | None:
    """A ``kB`` field of /proc/self/status (VmRSS, VmHWM), None where unavailable."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1])
    except OSError:
        pass
    return None


def _reset_hwm() -> bool:
    """Reset the peak-RSS mark to the current RSS (Linux ≥ 4.0); False if refused."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def _peak_rss_kb() -> int:
    hwm = _status_kb("VmHWM")
    return hwm if hwm is not None else int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)


class RssProbe:
    """Peak RSS of a block of work, and its growth over the RSS at the start."""

    def __enter__(self) -> RssProbe:
        self.reset = _reset_hwm()
        self.start_kb = _status_kb("VmRSS") if self.reset else _peak_rss_kb()
        return self

    def __exit__(self, *exc: object) -> None:
        self.peak_kb = _peak_rss_kb()
        self.growth_kb = max(0, self.peak_kb - (self.start_kb or 0))


# ----------------------------------------------------------------------------- child side


def measure_closed_loop(n: int, engine: str, repeats: int, duration: float | None,
                        keep: int, trace: bool = True,
                        overrides: Sequence[str] = ()) -> dict[str, Any]:
    """Time ``repeats`` runs of N members after a warm-up, and their peak memory.

    With ``trace``, one more run under tracemalloc (not timed: tracing slows allocations).
    """
    from diffdrive.sim.noise import derive_seeds

    run = _runner(engine)
    scen = _scenario(duration, overrides)
    seeds = derive_seeds(0, n)
    t0 = time.perf_counter()
    # Warm-up (JIT compile or cache load, first-call costs); up to WARMUP_N members, so that a
    # kernel kept for large batches (threaded) is loaded too.
    run(scen, seeds[:WARMUP_N], keep)
    warmup_s = time.perf_counter() - t0
    samples: list[float] = []
    with RssProbe() as rss:
        for _ in range(repeats):
            t0 = time.perf_counter()
            res = run(scen, seeds, keep)
            samples.append(time.perf_counter() - t0)
    alive_ok = int(np.sum(np.asarray(res.status) == "ok"))
    traced_peak = None
    if trace:
        tracemalloc.start()
        run(scen, seeds, keep)
        traced_peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    return {
        "engine": engine, "n": n, "steps": int(scen.steps), "keep": keep, "repeats": repeats,
        "duration_s": float(scen.duration) if hasattr(scen, "duration") else None,
        "samples_s": samples, "median_s": statistics.median(samples), "warmup_s": warmup_s,
        "members_ok": alive_ok, "tracemalloc_peak_bytes": traced_peak,
        "rss_peak_bytes": rss.peak_kb * 1024, "rss_growth_bytes": rss.growth_kb * 1024,
        "rss_reset": rss.reset, "overrides": list(overrides),
    }


def measure_latency(engine: str, repeats: int, duration: float | None) -> dict[str, Any]:
    """A single run (N = 1, default keep): cold first call in this process, then warm median."""
    t0 = time.perf_counter()
    run = _runner(engine)
    scen = _scenario(duration)
    import_s = time.perf_counter() - t0
    seeds = [int(scen.seed)]
    t0 = time.perf_counter()
    run(scen, seeds, None)
    cold = time.perf_counter() - t0
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        run(scen, seeds, None)
        samples.append(time.perf_counter() - t0)
    return {"engine": engine, "steps": int(scen.steps), "import_s": import_s, "cold_s": cold,
            "samples_s": samples, "median_s": statistics.median(samples)}


def child_main(args: argparse.Namespace) -> int:
    n_text, engine = args.one
    if n_text == "latency":
        out = measure_latency(engine, args.repeats, args.duration)
    else:
        out = measure_closed_loop(int(n_text), engine, args.repeats, args.duration, args.keep,
                                  not args.no_trace, args.set)
    print(MARK + json.dumps(out), flush=True)
    return 0


# ----------------------------------------------------------------------------- parent side


def run_child(spec: Sequence[str], repeats: int, duration: float | None = None,
              keep: int = 0, trace: bool = True, overrides: Sequence[str] = (),
              env: dict[str, str] | None = None, timeout: float = 3600.0) -> dict[str, Any]:
    """Run ``--one`` in a fresh interpreter; its result dict, or ``{"error": ...}``.

    ``env``: variables added to the inherited environment (which is otherwise passed as is).
    """
    cmd = [sys.executable, "-m", "benchmarks.run", "--one", *spec, "--repeats", str(repeats),
           "--keep", str(keep)]
    if not trace:
        cmd.append("--no-trace")
    for o in overrides:
        cmd += ["--set", o]
    if duration:
        cmd += ["--duration", f"{duration:g}"]
    try:
        proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout,
                              check=False, env={**os.environ, **(env or {})})
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout:.0f} s"}
    for line in reversed(proc.stdout.splitlines()):
        if line.startswith(MARK):
            return dict(json.loads(line[len(MARK):]))
    lines = [ln.strip() for ln in (proc.stderr or proc.stdout).splitlines()]
    lines = [ln for ln in lines if ln.strip("^~ ")]  # drop traceback carets
    return {"error": f"exit {proc.returncode}: " + (lines[-1] if lines else "no output")}


def _fx_pose(s: np.ndarray, dt: float, u: np.ndarray) -> np.ndarray:
    """Euler unicycle step for sigma points (N, S, 3) driven by u = (v, ω), (N, 2)."""
    v, w = u[:, None, 0], u[:, None, 1]
    th = s[..., 2]
    return np.stack([s[..., 0] + dt * v * np.cos(th), s[..., 1] + dt * v * np.sin(th),
                     th + dt * w], axis=-1)


def _hx_pose(s: np.ndarray) -> np.ndarray:
    return s


def ukf_alone_ours(n: int, steps: int, repeats: int) -> float:
    """Median µs per filter-step (predict + update) of the batched 3-state pose UKF.

    The same problem as ``ukf_alone_filterpy``: V̂ = (1, 0.1), Q = 1e-6 I, the default pose
    sensor R, circular mean and wrapped residual on θ, measurements generated beforehand.
    """
    from benchmarks.baseline_filterpy import DEFAULT_NOISE
    from diffdrive.estimation import (
        MerweScaledSigmaPoints,
        angle_residual,
        circular_mean,
        ukf_predict,
        ukf_update,
    )

    dt = 0.01
    sp, spt = DEFAULT_NOISE["sigma_p"], DEFAULT_NOISE["sigma_p_theta"]
    R = np.diag([sp**2, sp**2, spt**2])
    Q = np.broadcast_to(np.eye(3) * 1e-6, (n, 3, 3)).copy()
    u = np.tile([1.0, 0.1], (n, 1))
    points = MerweScaledSigmaPoints(3, alpha=1e-3, beta=2.0, kappa=0.0)
    mean, res = circular_mean(2), angle_residual(2)
    rng = np.random.default_rng(0)
    p = np.array([0.0, 3.0, 0.0])
    truth = np.empty((steps, 3))
    for k in range(steps):
        p = p + dt * np.array([math.cos(p[2]), math.sin(p[2]), 0.1])
        truth[k] = p
    zs = truth[:, None, :] + rng.standard_normal((steps, n, 3)) * np.array([sp, sp, spt])
    samples = []
    for _ in range(repeats):
        x = np.tile([0.0, 3.0, 0.0], (n, 1))
        P = np.tile(np.eye(3) * 1e-4, (n, 1, 1))
        t0 = time.perf_counter()
        for k in range(steps):
            pr = ukf_predict(x, P, _fx_pose, points, dt, Q, fx_args={"u": u}, x_mean_fn=mean,
                             residual_x=res)
            up = ukf_update(pr.x, pr.P, zs[k], _hx_pose, points, R, z_mean_fn=mean,
                            residual_x=res, residual_z=res)
            x, P = up.x, up.P
        samples.append((time.perf_counter() - t0) / (steps * n) * 1e6)
    return statistics.median(samples)


def fast_ukf_kernel() -> str | None:
    """Name of a batched pose-UKF step in ``diffdrive.sim.fast``, if the module offers one."""
    try:
        from diffdrive.sim import fast  # type: ignore[attr-defined]
    except ImportError:
        return None
    names = [k for k in dir(fast) if "ukf" in k.lower() and callable(getattr(fast, k))
             and not k.startswith("_")]
    return names[0] if names else None


def machine_info() -> dict[str, Any]:
    """Platform, CPU, cores, library versions and thread settings (read, never changed)."""
    cpu = "unknown"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    info: dict[str, Any] = {
        "platform": platform.platform(), "python": platform.python_version(), "cpu": cpu,
        "cores": os.cpu_count(),
        "cores_usable": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
        else None,
        "numpy": np.__version__,
    }
    for mod in ("numba", "filterpy"):
        try:
            info[mod] = __import__(mod).__version__
        except ImportError:
            info[mod] = None
    try:
        import numba

        info["numba_threads"] = int(numba.config.NUMBA_NUM_THREADS)  # type: ignore[attr-defined]
    except ImportError:
        pass
    try:
        from threadpoolctl import threadpool_info

        info["blas_threads"] = [{"api": p.get("internal_api"), "threads": p.get("num_threads")}
                                for p in threadpool_info()]
    except ImportError:
        info["blas_threads"] = "threadpoolctl not installed (skipped)"
    info["env"] = {k: os.environ[k] for k in ("OPENBLAS_CORETYPE", "OPENBLAS_NUM_THREADS",
                                              "OMP_NUM_THREADS", "MKL_NUM_THREADS",
                                              "NUMBA_NUM_THREADS") if k in os.environ}
    return info


# ----------------------------------------------------------------------------- plan


def loop_plan(n: int, engine: str, quick: bool) -> tuple[int, float | None]:
    """(repeats, duration override) for one table row."""
    if quick:
        return (2, 2.0)
    if n >= 10000:
        return (3, 2.0) if engine == "numpy" else (3, None)
    return (5, None) if n <= 100 else (3, None)


def ukf_plan(n: int, quick: bool) -> tuple[int, int]:
    """(steps, repeats) of the UKF-alone timing at N."""
    if quick:
        return (100, 3)
    return (100, 5) if n >= 10000 else (500, 5)


# ----------------------------------------------------------------------------- report


def table(headers: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """Fixed-width text table, right-aligned."""
    w = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h)
         for i, h in enumerate(headers)]
    line = "  ".join(h.rjust(w[i]) for i, h in enumerate(headers))
    out = [line, "-" * len(line)]
    out += ["  ".join(c.rjust(w[i]) for i, c in enumerate(r)) for r in rows]
    return "\n".join(out)


def _f(x: float | None, fmt: str = ".2f") -> str:
    return "-" if x is None or not math.isfinite(x) else format(x, fmt)


def verdict(name: str, ok: bool, text: str) -> dict[str, Any]:
    return {"target": name, "pass": ok, "text": f"VERDICT {name}: {text} -> "
            + ("PASS" if ok else "FAIL")}


def build_verdicts(res: dict[str, Any], quick: bool) -> list[dict[str, Any]]:
    """One verdict per target and engine; quick runs say that they are off the target size."""
    out: list[dict[str, Any]] = []
    tag = " (quick run: reduced size)" if quick else ""
    for eng in res["engines"]:
        rows = [r for r in res["closed_loop"] if r["engine"] == eng and "error" not in r]
        if rows:
            r = max(rows, key=lambda r: r["n"])
            us, x = r["us_per_robot_step"], r["speedup"]
            size = f"N={r['n']}{' x ' + str(r['steps']) + ' steps' if r['scaled'] else ''}"
            out.append(verdict(
                f"closed-loop [{eng}]", us <= LOOP_US and x >= LOOP_X,
                f"{size}{tag}: {us:.2f} us/robot-step, {x:.0f}x FilterPy "
                f"(target <= {LOOP_US:g} us and >= {LOOP_X:g}x)"))
            out.append(verdict(
                f"closed-loop stretch [{eng}]", us <= LOOP_US_STRETCH and x >= LOOP_X_STRETCH,
                f"{size}{tag}: {us:.2f} us/robot-step, {x:.0f}x "
                f"(stretch <= {LOOP_US_STRETCH:g} us and >= {LOOP_X_STRETCH:g}x)"))
        lat = [r for r in res["latency"] if r["engine"] == eng and "error" not in r
               and r.get("numba_cache") != "empty"]
        for r in lat:
            ms = r["median_s"] * 1e3
            out.append(verdict(f"single run [{eng}]", ms <= SINGLE_MS,
                               f"N=1 x {r['steps']} steps: {ms:.1f} ms warm median, first call "
                               f"in the process {r['cold_s'] * 1e3:.0f} ms "
                               f"(target <= {SINGLE_MS:g} ms warm)"))
        mem = [r for r in res["memory"] if r["engine"] == eng and "error" not in r]
        for r in mem:
            mb = r["rss_peak_bytes"] / MB
            out.append(verdict(f"memory [{eng}]", r["rss_peak_bytes"] < MEMORY_BYTES,
                               f"N={r['n']} x {r['steps']} steps, keep={r['keep']}{tag}: "
                               f"child peak RSS {mb:.0f} MB (target < 1024 MB)"))
    ukf = [r for r in res["ukf_alone"]["rows"] if r.get("us_per_filter_step")]
    if ukf:
        big = max(r["n"] for r in ukf)
        best = min((r for r in ukf if r["n"] == big), key=lambda r: r["us_per_filter_step"])
        us = best["us_per_filter_step"]
        out.append(verdict("UKF alone", us <= UKF_US,
                           f"N={big} [{best['impl']}]{tag}: {us:.3f} us/filter-step "
                           f"(target <= {UKF_US:g} us)"))
    return out


def render(res: dict[str, Any]) -> str:
    b = res["baseline"]["us_per_robot_step"]
    parts = [f"Benchmark of diffdrive, scenario {SCENARIO} (medians of repeats)", ""]
    parts.append(f"FilterPy baseline (one robot, Python loop): {b:.1f} us per robot-step "
                 f"(median of {res['baseline']['repeats']} x {res['baseline']['steps']} steps)")
    parts += ["", "Closed loop (* = fewer steps than the scenario's 1000, "
              "cost scaled per robot-step)"]
    rows = []
    for r in res["closed_loop"]:
        if "error" in r:
            rows.append([r["engine"], str(r["n"]), "-", "pending", "-", "-", "-", "-"])
            continue
        rows.append([r["engine"], str(r["n"]), f"{r['steps']}{'*' if r['scaled'] else ''}",
                     _f(r["us_per_robot_step"], ".3f"), _f(r["robot_steps_per_s"], ".3g"),
                     _f(r["speedup"], ".1f"), _f(r["tracemalloc_peak_mb"], ".1f"),
                     _f(r["rss_growth_mb"], ".1f")])
    parts.append(table(["engine", "N", "steps", "us/robot-step", "robot-steps/s",
                        "x FilterPy", "tracemalloc MB", "RSS growth MB"], rows))
    parts += ["", textwrap.fill("Memory: " + RSS_METHOD, 100)]
    errs = [f"  {r['engine']} N={r['n']}: {r['error']}" for r in res["closed_loop"]
            if "error" in r]
    if errs:
        parts += ["Pending (engine failed or missing):", *errs]

    parts += ["", f"Like for like, largest N with {LIKE_FOR_LIKE}: the pose UKF updates every",
              "step, as in the baseline (the preset's pose sensor runs at 10 Hz)"]
    rows = [[r["engine"], str(r["n"]), "-", "pending", "-"] if "error" in r else
            [r["engine"], str(r["n"]), f"{r['steps']}{'*' if r['scaled'] else ''}",
             _f(r["us_per_robot_step"], ".3f"), _f(r["speedup"], ".1f")]
            for r in res["like_for_like"]]
    parts.append(table(["engine", "N", "steps", "us/robot-step", "x FilterPy"], rows))

    u = res["ukf_alone"]
    parts += ["", f"UKF alone (3-state pose, predict + 3-d update): FilterPy "
              f"{u['filterpy_us']:.1f} us per filter-step"]
    rows = [[r["impl"], str(r["n"]), str(r["steps"]), _f(r.get("us_per_filter_step"), ".3f"),
             _f(r.get("ratio"), ".1f")] for r in u["rows"]]
    parts.append(table(["impl", "N", "steps", "us/filter-step", "x FilterPy"], rows))
    if not u["fast_kernel"]:
        parts.append("(diffdrive.sim.fast has no public UKF-alone function: the numpy "
                     "ukf_predict/ukf_update are timed)")
    else:
        parts.append(f"(diffdrive.sim.fast.{u['fast_kernel']} exists but is not timed here: "
                     "only the numpy ukf_predict/ukf_update are)")

    parts += ["", "Single run (N=1, trajectory kept), fresh process: import, first call, "
              "then the median of warm calls"]
    rows = [[r["engine"], "-", "-", "-", "-", r["error"][:60]] if "error" in r else
            [r["engine"], str(r["steps"]), _f(r["import_s"] * 1e3, ".0f"),
             _f(r["cold_s"] * 1e3, ".1f"), _f(r["median_s"] * 1e3, ".1f"),
             "" if r["engine"] == "numpy" else f"numba cache {r['numba_cache']}"]
            for r in res["latency"]]
    parts.append(table(["engine", "steps", "import ms", "cold first call ms", "warm median ms",
                        "note"], rows))

    parts += ["", "Memory check (one run, fresh process)"]
    rows = [[r["engine"], "-", "-", "-", "-", "-", r["error"][:60]] if "error" in r else
            [r["engine"], str(r["n"]), str(r["steps"]), str(r["keep"]),
             _f(r["rss_peak_bytes"] / MB, ".0f"), _f(r["rss_growth_bytes"] / MB, ".0f"),
             _f(r["median_s"] / (r["n"] * r["steps"]) * 1e6, ".3f")] for r in res["memory"]]
    parts.append(table(["engine", "N", "steps", "keep", "peak RSS MB", "RSS growth MB",
                        "us/robot-step"], rows))
    parts.append("(peak RSS: the whole child process, interpreter and libraries included)")

    m = res["machine"]
    parts += ["", f"Machine: {m['platform']}, Python {m['python']}", f"CPU: {m['cpu']}, "
              f"{m['cores']} cores ({m['cores_usable']} usable); numpy {m['numpy']}, "
              f"numba {m['numba']}, filterpy {m['filterpy']}",
              f"BLAS threads: {m['blas_threads']}; env: {m['env']}",
              f"Command: {res['command']}", f"Date: {res['date']}", ""]
    parts += [v["text"] for v in res["verdicts"]]
    return "\n".join(parts)


# ----------------------------------------------------------------------------- main


def _loop_row(r: dict[str, Any], baseline_us: float) -> dict[str, Any]:
    if "error" in r:
        return r
    us = r["median_s"] / (r["n"] * r["steps"]) * 1e6
    r.update(us_per_robot_step=us, robot_steps_per_s=1e6 / us, speedup=baseline_us / us,
             scaled=r["steps"] < FULL_STEPS,
             tracemalloc_peak_mb=(r["tracemalloc_peak_bytes"] or 0) / MB,
             rss_growth_mb=r["rss_growth_bytes"] / MB, rss_peak_mb=r["rss_peak_bytes"] / MB)
    return r


FULL_STEPS = 1000  # steps of paper-straight-ukf (10 s at dt = 0.01)


def say(msg: str) -> None:
    """Progress on stderr (the tables go to stdout)."""
    print(msg, file=sys.stderr, flush=True)


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.run", description=__doc__.split(
        "\n")[0])
    ap.add_argument("--quick", action="store_true", help="reduced set for the smoke test")
    ap.add_argument("--json", type=Path, default=DEFAULT_JSON, help="results file")
    ap.add_argument("--sizes", help="comma-separated batch sizes")
    ap.add_argument("--engines", help="comma-separated subset of the available engines")
    ap.add_argument("--one", nargs=2, metavar=("N", "ENGINE"), help=argparse.SUPPRESS)
    ap.add_argument("--repeats", type=int, default=3, help=argparse.SUPPRESS)
    ap.add_argument("--duration", type=float, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--keep", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--no-trace", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--set", action="append", default=[], help=argparse.SUPPRESS)
    return ap.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    if args.one:
        return child_main(args)
    from benchmarks.baseline_filterpy import time_baseline, ukf_alone_filterpy

    quick = bool(args.quick)
    sizes = ([int(s) for s in args.sizes.split(",")] if args.sizes
             else list(QUICK_SIZES if quick else FULL_SIZES))
    engines = engines_available()
    if args.engines:
        engines = [e for e in args.engines.split(",") if e in engines]
    res: dict[str, Any] = {
        "scenario": SCENARIO, "quick": quick, "engines": engines, "sizes": sizes,
        "command": "python -m benchmarks.run" + "".join(
            " " + shlex.quote(a) for a in (sys.argv[1:] if argv is None else argv)),
        "date": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "machine": machine_info(), "memory_method": RSS_METHOD,
    }

    b_steps, b_rep = (200, 3) if quick else (FULL_STEPS, 5)
    say(f"FilterPy baseline: {b_rep} x {b_steps} steps")
    base = time_baseline(steps=b_steps, repeats=b_rep)
    res["baseline"] = {"us_per_robot_step": base, "steps": b_steps, "repeats": b_rep}

    res["closed_loop"] = []
    for eng in engines:
        for n in sizes:
            rep, dur = loop_plan(n, eng, quick)
            say(f"closed loop: {eng} N={n} ({rep} repeats{f', duration={dur:g}' if dur else ''})")
            row = run_child([str(n), eng], rep, dur)
            res["closed_loop"].append(_loop_row(row | {"engine": eng, "n": n}, base))

    # Like for like: the preset's pose sensor runs at 10 Hz, the baseline's UKF updates
    # every step; the same row with the pose sensor at 100 Hz.
    res["like_for_like"] = []
    big = max(sizes)
    for eng in engines:
        rep, dur = loop_plan(big, eng, quick)
        say(f"like for like: {eng} N={big}, {LIKE_FOR_LIKE}")
        row = run_child([str(big), eng], rep, dur, trace=False, overrides=[LIKE_FOR_LIKE])
        res["like_for_like"].append(_loop_row(row | {"engine": eng, "n": big}, base))

    u_steps, u_rep = (200, 3) if quick else (2000, 5)
    say("UKF alone")
    fp = ukf_alone_filterpy(steps=u_steps, repeats=u_rep)
    kernel = fast_ukf_kernel()
    rows = []
    for n in (QUICK_UKF_SIZES if quick else UKF_SIZES):
        steps, rep = ukf_plan(n, quick)
        us = ukf_alone_ours(n, steps, rep)
        rows.append({"impl": "numpy", "n": n, "steps": steps, "repeats": rep,
                     "us_per_filter_step": us, "ratio": fp / us})
    res["ukf_alone"] = {"filterpy_us": fp, "filterpy_steps": u_steps, "rows": rows,
                        "fast_kernel": kernel}

    res["latency"] = []
    for eng in engines:
        say(f"single run: {eng}")
        r = run_child(["latency", eng], 3 if quick else 7, 2.0 if quick else None)
        res["latency"].append(r | {"engine": eng, "numba_cache": "as found"})
        if eng == "fast" and not quick:  # the first call ever: compile into an empty cache
            say("single run: fast, empty numba cache (JIT compile)")
            with tempfile.TemporaryDirectory() as tmp:
                r = run_child(["latency", eng], 3, env={"NUMBA_CACHE_DIR": tmp})
            res["latency"].append(r | {"engine": eng, "numba_cache": "empty"})

    res["memory"] = []
    mem_n, mem_dur = (1000, 2.0) if quick else (MEMORY_N, None)
    for eng in engines:
        say(f"memory check: {eng} N={mem_n}")
        r = run_child([str(mem_n), eng], 1, mem_dur, keep=MEMORY_KEEP, trace=False)
        res["memory"].append(r | {"engine": eng, "n": mem_n})

    res["verdicts"] = build_verdicts(res, quick)
    print(render(res))
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(res, indent=2) + "\n")
    print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
