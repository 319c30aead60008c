"""Benchmark of the compiled closed loop against the FilterPy and JAX baselines.

``python -m benchmarks.run [--quick] [--json PATH] [--sizes 1,100,1000,10000] [--no-jax]``

In one run, each measurement in a fresh child process (``--child KIND``, printed with every
row, so that a row can be rerun alone):

1. the FilterPy loop (``baseline_filterpy.py``), µs per robot-step, in this process;
2. the headline, **like for like**: ``paper-straight-ukf`` with the pose sensor at 100 Hz
   (``--set sensors.pose.rate_hz=100``, so the pose UKF updates every step as the FilterPy
   loop's does), µs per robot-step on **one thread** (``numba.set_num_threads(1)``) and on
   all threads, for N in the sweep, and the ratio to the FilterPy loop;
3. the JAX loop (``baseline_jax.py``) on the same sweep, one core (the child pins itself to
   CPU 0 with ``sched_setaffinity``, as ``taskset -c 0`` does) and all cores, when jax is
   importable;
4. a scenario with every feature on (the preset ``every-feature``): one warm single run
   and µs per robot-step at N = 10 000;
5. ``diffdrive study pset-trials --runs 50``, whole-process wall time;
6. cold start: import and the first ``simulate`` call with an empty numba cache
   (``NUMBA_CACHE_DIR`` set to a fresh temporary folder);
7. memory: peak RSS (``resource.getrusage``) of a child running 10⁴ runs × 1000 steps.

Times are medians of repeats on a shared machine. Every row that could not be measured
carries an ``"error"``; the benchmark prints PASS/FAIL verdicts and always exits 0.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import importlib.util
import json
import math
import os
import platform
import resource
import shlex
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = "paper-straight-ukf"
LIKE_FOR_LIKE = "sensors.pose.rate_hz=100"  # pose UKF update every step, as in the baseline
EVERY_FEATURE = "every-feature"  # the shipped preset
DEFAULT_JSON = ROOT / "benchmarks" / "results.json"
FULL_SIZES = (1, 100, 1000, 10000)
QUICK_SIZES = (1, 100, 1000)
FULL_STEPS = 1000  # steps of paper-straight-ukf (10 s at dt = 0.01)
QUICK_DURATION = 2.0  # s, 200 steps
MARK = "BENCH-JSON "  # prefix of the child's result line on stdout
MB = 2.0**20
WARMUP_N = 256  # members of the untimed warm-up call (loads the threaded kernel too)
MEMORY_N, MEMORY_KEEP = 10000, 50
PSET_RUNS = 50
TIME_BUDGET_S = 40.0  # per row: no further repeats once the timed calls took this long
QUICK_PSET_RUNS = 10

# Targets
HEADLINE_US, HEADLINE_X = 0.7, 300.0  # like for like, 1 thread, N = 10 000
EVERY_SINGLE_MS, EVERY_US = 20.0, 2.0  # every-feature scenario
PSET_BEFORE_S, PSET_FACTOR = 3.3, 5.0  # pset-trials --runs 50: >= 5x faster than 3.3 s
COLD_S = 10.0
MEMORY_BYTES = 2.0**30


def say(msg: str) -> None:
    """Progress on stderr (the tables go to stdout)."""
    print(msg, file=sys.stderr, flush=True)


# ----------------------------------------------------------------------------- child side


def _threads_all() -> int:
    import numba

    return int(numba.config.NUMBA_NUM_THREADS)  # type: ignore[attr-defined]


def _set_threads(spec: str) -> int:
    """``"1"`` or ``"all"`` → numba.set_num_threads; the count in force."""
    import numba

    numba.set_num_threads(1 if spec == "1" else _threads_all())
    return int(numba.get_num_threads())


def _scenario(spec: str, duration: float | None, overrides: Sequence[str] = ()) -> Any:
    from diffdrive.scenario import load_scenario

    sets = [f"duration={duration:g}"] if duration else []
    path = ROOT / spec
    return load_scenario(str(path) if path.suffix == ".toml" else spec,
                         [*sets, *overrides] or None)


def _timed(fn: Any, repeats: int, budget_s: float = TIME_BUDGET_S
           ) -> tuple[list[float], float, Any]:
    """Wall times of up to ``repeats`` calls, process CPU time over wall time (≈ the threads
    busy), and the last call's result. Stops early once the calls took ``budget_s`` (a slow
    row gets fewer repeats; the row's ``repeats`` says how many)."""
    samples: list[float] = []
    cpu, out = 0.0, None
    for _ in range(repeats):
        if samples and sum(samples) > budget_s:
            break
        c0, t0 = time.process_time(), time.perf_counter()
        out = fn()
        samples.append(time.perf_counter() - t0)
        cpu += time.process_time() - c0
    return samples, cpu / max(sum(samples), 1e-12), out


def _repeats(n: int, repeats: int) -> int:
    """More repeats of the small, fast rows (they are the noisiest)."""
    return max(repeats, 11) if n <= 1 else max(repeats, 5) if n <= 100 else repeats


def child_loop(a: argparse.Namespace) -> dict[str, Any]:
    """µs per robot-step of ``simulate`` (keep=0) for each N and thread setting."""
    from diffdrive.sim.engine import simulate
    from diffdrive.sim.noise import derive_seeds

    scen = _scenario(a.scenario, a.duration, a.set)
    sizes = [int(s) for s in a.sizes.split(",")]
    seeds = derive_seeds(0, max(sizes))
    t0 = time.perf_counter()
    res = simulate(scen, seeds=seeds[:WARMUP_N], keep=0)
    warmup_s = time.perf_counter() - t0
    rows = []
    for n in sizes:
        for th in a.threads.split(","):
            used = _set_threads(th)
            rep = _repeats(n, a.repeats)
            samples, ratio, res = _timed(lambda n=n: simulate(scen, seeds=seeds[:n], keep=0),
                                         rep)
            med = statistics.median(samples)
            rows.append({
                "n": n, "threads": th, "numba_threads": used, "steps": int(scen.steps),
                "repeats": len(samples), "samples_s": samples, "median_s": med,
                "us_per_robot_step": med / (n * scen.steps) * 1e6, "cpu_over_wall": ratio,
                "members_ok": int(sum(str(x) == "ok" for x in res.status)),
                "engine": str(getattr(res, "engine", "unknown")),
            })
    return {"scenario": a.scenario, "overrides": list(a.set), "steps": int(scen.steps),
            "warmup_s": warmup_s, "rows": rows}


def child_single(a: argparse.Namespace) -> dict[str, Any]:
    """A single run as a user makes it (one seed, default keep): first call, warm median."""
    from diffdrive.sim.engine import simulate

    scen = _scenario(a.scenario, a.duration, a.set)
    _set_threads("all")
    t0 = time.perf_counter()
    res = simulate(scen)
    first = time.perf_counter() - t0
    samples, ratio, _ = _timed(lambda: simulate(scen), max(a.repeats, 7))
    return {"scenario": a.scenario, "steps": int(scen.steps), "first_call_s": first,
            "samples_s": samples, "median_s": statistics.median(samples),
            "cpu_over_wall": ratio, "status": str(res.status[0]),
            "engine": str(getattr(res, "engine", "unknown"))}


def child_cold(a: argparse.Namespace) -> dict[str, Any]:
    """Import and the first ``simulate`` call, then one warm call (run with a fresh cache)."""
    t0 = time.perf_counter()
    from diffdrive.sim.engine import simulate

    scen = _scenario(a.scenario, a.duration, a.set)
    t1 = time.perf_counter()
    res = simulate(scen)
    t2 = time.perf_counter()
    simulate(scen)
    t3 = time.perf_counter()
    return {"scenario": a.scenario, "steps": int(scen.steps), "import_s": t1 - t0,
            "first_call_s": t2 - t1, "import_and_first_s": t2 - t0, "warm_s": t3 - t2,
            "numba_cache_dir": os.environ.get("NUMBA_CACHE_DIR"),
            "status": str(res.status[0])}


def child_memory(a: argparse.Namespace) -> dict[str, Any]:
    """Peak RSS of one run of N members (``ru_maxrss``, the whole process)."""
    from diffdrive.sim.engine import simulate
    from diffdrive.sim.noise import derive_seeds

    scen = _scenario(a.scenario, a.duration, a.set)
    n = int(a.sizes)
    seeds = derive_seeds(0, n)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    t0 = time.perf_counter()
    res = simulate(scen, seeds=seeds, keep=a.keep)
    wall = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    return {"n": n, "steps": int(scen.steps), "keep": a.keep, "median_s": wall,
            "us_per_robot_step": wall / (n * scen.steps) * 1e6, "rss_peak_bytes": peak,
            "rss_before_run_bytes": before,
            "members_ok": int(sum(str(x) == "ok" for x in res.status))}


def child_jax(a: argparse.Namespace) -> dict[str, Any]:
    """The JAX loop on the sweep. ``--threads 1`` pins this process to CPU 0 before jax loads.

    XLA's ``--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1`` was tried and
    does not hold XLA:CPU to one core here (CPU/wall stays ≈ 1.8 at N = 10 000); the affinity
    mask does (CPU/wall = 1.0), so that is what the 1-thread rows use.
    """
    if a.threads == "1" and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    from benchmarks.baseline_jax import jax_info, time_jax

    sizes = [int(s) for s in a.sizes.split(",")]
    steps = int(round((a.duration or FULL_STEPS * 0.01) / 0.01))
    rows = time_jax(sizes, steps=steps, repeats=a.repeats, pose_rate_hz=100.0,
                    chunk=min(250, steps))
    for r in rows:
        r["threads"] = a.threads
    return {"info": jax_info(), "rows": rows}


CHILDREN = {"loop": child_loop, "single": child_single, "cold": child_cold,
            "memory": child_memory, "jax": child_jax}


# ----------------------------------------------------------------------------- parent side


def child_cmd(kind: str, scenario: str = SCENARIO, overrides: Sequence[str] = (),
              sizes: str | None = None, threads: str | None = None, repeats: int = 3,
              duration: float | None = None, keep: int = 0) -> list[str]:
    cmd = ["-m", "benchmarks.run", "--child", kind, "--scenario", scenario]
    for o in overrides:
        cmd += ["--set", o]
    if sizes:
        cmd += ["--sizes", sizes]
    if threads:
        cmd += ["--threads", threads]
    cmd += ["--repeats", str(repeats), "--keep", str(keep)]
    if duration:
        cmd += ["--duration", f"{duration:g}"]
    return cmd


def shell(cmd: Sequence[str], env: dict[str, str] | None = None) -> str:
    """The command as one would type it from the repository root."""
    pre = "".join(f"{k}={shlex.quote(v)} " for k, v in (env or {}).items())
    words = ["python" if c == sys.executable else c for c in cmd]
    return pre + " ".join(shlex.quote(w) for w in words)


def run_child(cmd: Sequence[str], env: dict[str, str] | None = None,
              timeout: float = 1800.0, shown_env: dict[str, str] | None = None) -> dict[str, Any]:
    """Run ``python cmd`` from the repository root; its result dict, or ``{"error": ...}``.

    Every result carries ``command`` (to rerun it) and ``process_wall_s``.
    """
    full = [sys.executable, *cmd]
    info = {"command": shell(full, shown_env if shown_env is not None else env)}
    t0 = time.perf_counter()
    try:
        proc = subprocess.run(full, cwd=ROOT, capture_output=True, text=True, timeout=timeout,
                              check=False, env={**os.environ, **(env or {})})
    except subprocess.TimeoutExpired:
        return info | {"error": f"timed out after {timeout:.0f} s"}
    info["process_wall_s"] = time.perf_counter() - t0
    for line in reversed(proc.stdout.splitlines()):
        if line.startswith(MARK):
            return dict(json.loads(line[len(MARK):])) | info
    lines = [ln.strip() for ln in (proc.stderr or proc.stdout).splitlines()]
    lines = [ln for ln in lines if ln.strip("^~ ")]  # drop traceback carets
    return info | {"error": f"exit {proc.returncode}: " + (lines[-1] if lines else "no output")}


def diffdrive_cli() -> list[str]:
    """The ``diffdrive`` command of this interpreter's environment."""
    exe = Path(sys.executable).with_name("diffdrive")
    if exe.exists():
        return [str(exe)]
    return [sys.executable, "-c", "import sys; from diffdrive.cli import main; sys.exit(main())"]


def measure_pset(runs: int, repeats: int, warm: bool) -> dict[str, Any]:
    """Whole-process wall time of ``diffdrive study pset-trials --runs N`` (median)."""
    samples = []
    with tempfile.TemporaryDirectory() as tmp:
        # the loop's study, as first measured: the reference particle filter has its own
        # benchmark (benchmarks/particle_filter.py)
        cmd = [*diffdrive_cli(), "study", "pset-trials", "--runs", str(runs), "--particles",
               "0", "--out", str(Path(tmp) / "out"), "--quiet", "--overwrite"]
        shown = (f"diffdrive study pset-trials --runs {runs} --particles 0 --out /tmp/pset "
                 "--quiet --overwrite")
        for i in range(repeats + (1 if warm else 0)):
            t0 = time.perf_counter()
            proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=1800,
                                  check=False)
            dt = time.perf_counter() - t0
            if proc.returncode != 0:
                lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
                return {"command": shown, "error": f"exit {proc.returncode}: "
                        + (lines[-1] if lines else "no output")}
            if i > 0 or not warm:
                samples.append(dt)
    return {"command": shown, "runs": runs, "repeats": repeats, "samples_s": samples,
            "median_s": statistics.median(samples), "untimed_warmup": warm}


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
    import numpy as np

    info: dict[str, Any] = {
        "platform": platform.platform(), "python": platform.python_version(), "cpu": cpu,
        "cores": os.cpu_count(),
        "cores_usable": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
        else None,
        "numpy": np.__version__,
    }
    for mod in ("numba", "filterpy", "jax"):
        try:
            info[mod] = __import__(mod).__version__ if importlib.util.find_spec(mod) else None
        except ImportError:
            info[mod] = None
    try:
        import numba

        info["numba_threads"] = int(numba.config.NUMBA_NUM_THREADS)  # type: ignore[attr-defined]
    except ImportError:
        pass
    info["env"] = {k: os.environ[k] for k in ("OPENBLAS_CORETYPE", "OPENBLAS_NUM_THREADS",
                                              "OMP_NUM_THREADS", "MKL_NUM_THREADS",
                                              "NUMBA_NUM_THREADS", "XLA_FLAGS")
                   if k in os.environ}
    return info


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


def _row(rows: list[dict[str, Any]], n: int, threads: str) -> dict[str, Any] | None:
    for r in rows:
        if r["n"] == n and r["threads"] == threads:
            return r
    return None


def build_verdicts(res: dict[str, Any], quick: bool) -> list[dict[str, Any]]:
    """One verdict per target; a quick run says that it is off the target size."""
    out: list[dict[str, Any]] = []
    tag = " (quick run: reduced size)" if quick else ""
    loop = res["like_for_like"].get("rows", [])
    if loop:
        big = max(r["n"] for r in loop)
        r = _row(loop, big, "1")
        if r is not None:
            us, x = r["us_per_robot_step"], r["speedup"]
            out.append(verdict("like-for-like per core", us <= HEADLINE_US and x >= HEADLINE_X,
                               f"N={big}, 1 thread{tag}: {us:.3f} us/robot-step, {x:.0f}x "
                               f"FilterPy (target <= {HEADLINE_US:g} us and >= "
                               f"{HEADLINE_X:g}x)"))
    jrows = res["jax"].get("rows", [])
    if jrows:
        for th in ("1", "all"):
            pairs = [(r, j) for j in jrows if j["threads"] == th
                     for r in [_row(loop, j["n"], th)] if r is not None]
            if not pairs:
                continue
            worst = max(pairs, key=lambda p: p[0]["us_per_robot_step"]
                        / p[1]["us_per_robot_step"])
            ok = all(r["us_per_robot_step"] < j["us_per_robot_step"] for r, j in pairs)
            ns = ",".join(str(j["n"]) for _, j in pairs)
            out.append(verdict(f"ahead of JAX [{th} thread{'s' if th != '1' else ''}]", ok,
                               f"N in {{{ns}}}{tag}: least ahead at N={worst[0]['n']}, "
                               f"{worst[0]['us_per_robot_step']:.3f} vs JAX "
                               f"{worst[1]['us_per_robot_step']:.3f} us/robot-step "
                               "(target: faster at every N)"))
    ev = res["every_feature"]
    single = ev.get("single", {})
    if "median_s" in single:
        ms = single["median_s"] * 1e3
        out.append(verdict("every-feature single run", ms <= EVERY_SINGLE_MS,
                           f"N=1 x {single['steps']} steps{tag}: {ms:.2f} ms warm "
                           f"(target <= {EVERY_SINGLE_MS:g} ms)"))
    erows = ev.get("batch", {}).get("rows", [])
    for th in ("1", "all"):
        r = next((r for r in erows if r["threads"] == th), None)
        if r is not None:
            us = r["us_per_robot_step"]
            out.append(verdict(f"every-feature batch [{th} thread{'s' if th != '1' else ''}]",
                               us <= EVERY_US, f"N={r['n']}{tag}: {us:.3f} us/robot-step "
                               f"(target <= {EVERY_US:g} us)"))
    ps = res["pset_trials"]
    if "median_s" in ps:
        goal = PSET_BEFORE_S / PSET_FACTOR
        out.append(verdict("pset-trials", ps["median_s"] <= goal,
                           f"--runs {ps['runs']}{tag}: {ps['median_s']:.2f} s whole process "
                           f"({PSET_BEFORE_S / ps['median_s']:.1f}x faster than "
                           f"{PSET_BEFORE_S:g} s; target <= {goal:.2f} s)"))
    cold = res["cold_start"]
    if "import_and_first_s" in cold:
        out.append(verdict("cold start", cold["import_and_first_s"] <= COLD_S,
                           f"numba cache {cold.get('numba_cache', 'empty')}: import "
                           f"{cold['import_s']:.2f} s + first call "
                           f"{cold['first_call_s']:.2f} s = {cold['import_and_first_s']:.2f} s "
                           f"(target <= {COLD_S:g} s)"))
    mem = res["memory"]
    if "rss_peak_bytes" in mem:
        out.append(verdict("memory", mem["rss_peak_bytes"] < MEMORY_BYTES,
                           f"N={mem['n']} x {mem['steps']} steps, keep={mem['keep']}{tag}: "
                           f"peak RSS {mem['rss_peak_bytes'] / MB:.0f} MB (target < 1024 MB)"))
    return out


def _loop_table(rows: list[dict[str, Any]], jax_rows: list[dict[str, Any]]) -> str:
    out = []
    for r in sorted(rows, key=lambda r: (r["threads"] != "1", r["n"])):
        j = next((j for j in jax_rows if j["n"] == r["n"] and j["threads"] == r["threads"]),
                 None)
        out.append([f"{r['threads']} ({r['numba_threads']})", str(r["n"]), str(r["steps"]),
                    _f(r["us_per_robot_step"], ".3f"), _f(1e6 / r["us_per_robot_step"], ".3g"),
                    _f(r["speedup"], ".0f"), _f(r["cpu_over_wall"], ".2f"),
                    _f(j["us_per_robot_step"], ".3f") if j else "-",
                    _f(j["us_per_robot_step"] / r["us_per_robot_step"], ".2f") if j else "-"])
    return table(["threads", "N", "steps", "us/robot-step", "robot-steps/s", "x FilterPy",
                  "cpu/wall", "JAX us", "x JAX"], out)


def render(res: dict[str, Any]) -> str:
    b = res["baseline"]
    parts = [f"Benchmark of diffdrive ({'quick' if res['quick'] else 'full'} run), "
             "medians of repeats", ""]
    parts.append(f"FilterPy loop (one robot, Python, pose UKF update every step): "
                 f"{b['us_per_robot_step']:.1f} us per robot-step (median of {b['repeats']} x "
                 f"{b['steps']} steps)")

    lf = res["like_for_like"]
    jx = res["jax"]
    jrows = jx.get("rows", [])
    parts += ["", f"Like for like: {SCENARIO} --set {LIKE_FOR_LIKE}, metrics only (keep=0); "
              "threads '1' = numba.set_num_threads(1)"]
    if "error" in lf:
        parts.append(f"  FAILED: {lf['error']}")
        if jrows:
            parts.append(table(["threads", "N", "steps", "JAX us/robot-step", "x FilterPy",
                                "cpu/wall"],
                               [[j["threads"], str(j["n"]), str(j["steps"]),
                                 _f(j["us_per_robot_step"], ".3f"), _f(j["speedup"], ".0f"),
                                 _f(j["cpu_over_wall"], ".2f")] for j in jrows]))
    else:
        parts.append(_loop_table(lf["rows"], jrows))
        parts.append(f"command: {lf['command']}")
    if "skipped" in jx:
        parts.append(f"JAX: {jx['skipped']}")
    elif "error" in jx:
        parts.append(f"JAX FAILED: {jx['error']}")
    else:
        for c in jx.get("commands", []):
            parts.append(f"JAX command: {c}")
        parts.append("JAX 1 thread: the child pins itself to one CPU (sched_setaffinity, as "
                     "taskset -c 0); the XLA flags alone do not hold it to one core")

    if "rows" in res.get("preset", {}):
        parts += ["", f"{SCENARIO} as shipped (pose sensor at 10 Hz)"]
        parts.append(_loop_table(res["preset"]["rows"], []))
        parts.append(f"command: {res['preset']['command']}")
    elif "error" in res.get("preset", {}):
        parts.append(f"{SCENARIO} as shipped FAILED: {res['preset']['error']}")

    ev = res["every_feature"]
    parts += ["", f"Every feature on ({EVERY_FEATURE}): ranges in a polygon arena, gyro, "
              "dropouts, outliers, NIS gate, stuck wheel, slip episode"]
    s = ev["single"]
    if "error" in s:
        parts.append(f"  single run FAILED: {s['error']}")
    else:
        parts.append(f"  single run (N=1, {s['steps']} steps, default keep): warm median "
                     f"{s['median_s'] * 1e3:.2f} ms, first call in the process "
                     f"{s['first_call_s'] * 1e3:.0f} ms, status {s['status']}")
        parts.append(f"  command: {s['command']}")
    bt = ev["batch"]
    if "error" in bt:
        parts.append(f"  batch FAILED: {bt['error']}")
    else:
        parts.append(_loop_table(bt["rows"], []))
        parts.append(f"  command: {bt['command']}")

    ps = res["pset_trials"]
    parts += ["", "diffdrive study pset-trials, whole process (subprocess wall time)"]
    parts.append(f"  FAILED: {ps['error']}" if "error" in ps else
                 f"  --runs {ps['runs']}: median {ps['median_s']:.2f} s of "
                 f"{len(ps['samples_s'])} ({', '.join(f'{x:.2f}' for x in ps['samples_s'])})")
    parts.append(f"  command: {ps['command']}")

    c = res["cold_start"]
    parts += ["", f"Cold start: fresh process, numba cache {c.get('numba_cache', 'empty')}, "
              f"{SCENARIO} N=1"]
    parts.append(f"  FAILED: {c['error']}" if "error" in c else
                 f"  import {c['import_s']:.2f} s + first simulate {c['first_call_s']:.2f} s = "
                 f"{c['import_and_first_s']:.2f} s (then a warm call "
                 f"{c['warm_s'] * 1e3:.1f} ms; whole process {c['process_wall_s']:.2f} s)")
    parts.append(f"  command: {c['command']}")

    m = res["memory"]
    parts += ["", "Memory: one run in a fresh process, peak RSS (ru_maxrss, whole process)"]
    parts.append(f"  FAILED: {m['error']}" if "error" in m else
                 f"  N={m['n']} x {m['steps']} steps, keep={m['keep']}: peak RSS "
                 f"{m['rss_peak_bytes'] / MB:.0f} MB (before the run "
                 f"{m['rss_before_run_bytes'] / MB:.0f} MB), "
                 f"{m['us_per_robot_step']:.3f} us/robot-step")
    parts.append(f"  command: {m['command']}")

    mi = res["machine"]
    parts += ["", f"Machine: {mi['platform']}, Python {mi['python']}", f"CPU: {mi['cpu']}, "
              f"{mi['cores']} cores ({mi['cores_usable']} usable); numpy {mi['numpy']}, "
              f"numba {mi['numba']} ({mi.get('numba_threads')} threads), filterpy "
              f"{mi['filterpy']}, jax {mi['jax']}", f"env: {mi['env']}",
              f"Command: {res['command']}", f"Date: {res['date']}",
              f"Wall time of the benchmark: {res['wall_s']:.0f} s", ""]
    parts += [v["text"] for v in res["verdicts"]]
    return "\n".join(parts)


# ----------------------------------------------------------------------------- main


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.run",
                                 description=(__doc__ or "").split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="reduced set for the smoke test")
    ap.add_argument("--json", type=Path, default=DEFAULT_JSON, help="results file")
    ap.add_argument("--sizes", help="comma-separated batch sizes of the sweep")
    ap.add_argument("--no-jax", action="store_true", help="skip the JAX rows")
    # child side (each row's command shows them)
    ap.add_argument("--child", choices=sorted(CHILDREN), help=argparse.SUPPRESS)
    ap.add_argument("--scenario", default=SCENARIO, help=argparse.SUPPRESS)
    ap.add_argument("--set", action="append", default=[], help=argparse.SUPPRESS)
    ap.add_argument("--threads", default="1,all", help=argparse.SUPPRESS)
    ap.add_argument("--repeats", type=int, default=3, help=argparse.SUPPRESS)
    ap.add_argument("--duration", type=float, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--keep", type=int, default=0, help=argparse.SUPPRESS)
    return ap.parse_args(argv)


def _with_speedup(block: dict[str, Any], base: float) -> dict[str, Any]:
    for r in block.get("rows", []):
        r["speedup"] = base / r["us_per_robot_step"]
    return block


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    if args.child:
        out = CHILDREN[args.child](args)
        print(MARK + json.dumps(out), flush=True)
        return 0
    from benchmarks.baseline_filterpy import time_baseline

    t_start = time.perf_counter()
    quick = bool(args.quick)
    sizes = args.sizes or ",".join(map(str, QUICK_SIZES if quick else FULL_SIZES))
    dur = QUICK_DURATION if quick else None
    rep = 2 if quick else 3
    res: dict[str, Any] = {
        "quick": quick, "sizes": [int(s) for s in sizes.split(",")],
        "command": "python -m benchmarks.run" + "".join(
            " " + shlex.quote(a) for a in (sys.argv[1:] if argv is None else argv)),
        "date": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "machine": machine_info(),
    }

    b_steps, b_rep = (200, 3) if quick else (FULL_STEPS, 5)
    say(f"FilterPy loop: {b_rep} x {b_steps} steps")
    base = time_baseline(steps=b_steps, repeats=b_rep)
    res["baseline"] = {"us_per_robot_step": base, "steps": b_steps, "repeats": b_rep,
                       "command": "python -m benchmarks.baseline_filterpy"}

    say(f"like for like: {SCENARIO} --set {LIKE_FOR_LIKE}, N in {sizes}, 1 and all threads")
    res["like_for_like"] = _with_speedup(run_child(child_cmd(
        "loop", SCENARIO, [LIKE_FOR_LIKE], sizes, "1,all", rep, dur)), base)

    if not quick:
        say(f"{SCENARIO} as shipped (pose 10 Hz), N in {sizes}")
        res["preset"] = _with_speedup(run_child(child_cmd(
            "loop", SCENARIO, [], sizes, "1,all", rep, dur)), base)

    if args.no_jax:
        res["jax"] = {"skipped": "skipped (--no-jax)"}
    elif importlib.util.find_spec("jax") is None:
        res["jax"] = {"skipped": "jax is not importable: JAX rows skipped "
                                 "(pip install -e '.[bench]' installs it)"}
    else:
        res["jax"] = {"rows": [], "commands": []}
        for th in ("1", "all"):
            say(f"JAX loop, {th} thread(s), N in {sizes}")
            r = run_child(child_cmd("jax", SCENARIO, [LIKE_FOR_LIKE], sizes, th, rep, dur))
            res["jax"]["commands"].append(r["command"])
            if "error" in r:
                res["jax"]["error"] = r["error"]
                break
            res["jax"]["info_" + th] = r["info"]
            res["jax"]["rows"] += r["rows"]
        for r in res["jax"]["rows"]:
            r["speedup"] = base / r["us_per_robot_step"]

    say(f"every feature: {EVERY_FEATURE}")
    ev_n = "1000" if quick else "10000"
    res["every_feature"] = {
        "single": run_child(child_cmd("single", EVERY_FEATURE, [], None, None, 7, None)),
        "batch": _with_speedup(run_child(child_cmd("loop", EVERY_FEATURE, [], ev_n, "1,all",
                                                   rep, dur)), base),
    }

    runs = QUICK_PSET_RUNS if quick else PSET_RUNS
    say(f"diffdrive study pset-trials --runs {runs}")
    res["pset_trials"] = measure_pset(runs, 1 if quick else 3, warm=not quick)

    if quick:  # a compile into an empty cache would take most of the smoke test's minute
        say("start with the numba cache as found (quick run)")
        res["cold_start"] = run_child(child_cmd("cold", SCENARIO)) | {"numba_cache": "as found"}
    else:
        say("cold start (empty numba cache)")
        tmp = tempfile.mkdtemp(prefix="numba-cold-")
        try:
            res["cold_start"] = run_child(child_cmd("cold", SCENARIO),
                                          env={"NUMBA_CACHE_DIR": tmp},
                                          shown_env={"NUMBA_CACHE_DIR": "$(mktemp -d)"})
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        res["cold_start"]["numba_cache"] = "empty"

    mem_n, mem_dur = (1000, QUICK_DURATION) if quick else (MEMORY_N, None)
    say(f"memory: N={mem_n}")
    res["memory"] = run_child(child_cmd("memory", SCENARIO, [], str(mem_n), None, 1, mem_dur,
                                        keep=MEMORY_KEEP))

    res["wall_s"] = time.perf_counter() - t_start
    res["verdicts"] = build_verdicts(res, quick)
    res["errors"] = collect_errors(res)
    print(render(res))
    for e in res["errors"]:
        print(f"ERROR {e}")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(res, indent=2) + "\n")
    print(f"\nwrote {args.json}")
    return 0


def collect_errors(res: dict[str, Any]) -> list[str]:
    """Every row that failed, as ``section: message``."""
    out = []

    def walk(x: Any, path: str) -> None:
        if isinstance(x, dict):
            if "error" in x:
                out.append(f"{path}: {x['error']}")
            for k, v in x.items():
                walk(v, f"{path}.{k}" if path else k)
        elif isinstance(x, list):
            for i, v in enumerate(x):
                walk(v, f"{path}[{i}]")

    walk({k: v for k, v in res.items() if k != "errors"}, "")
    return out


if __name__ == "__main__":
    sys.exit(main())
