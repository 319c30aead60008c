"""The ``diffdrive`` command line: a thin layer over the library.

Exit codes: 0 success, 2 invalid input (one line on stderr naming the file and key) or a run
refused by the budget (one line naming --no-budget), 1 failure; 130 Ctrl-C, 128 + the signal's
number for SIGTERM (143) and SIGHUP (129), with nothing written. ``--debug`` (before or after
the command) prints the traceback behind such a line, then the line.
"""

from __future__ import annotations

import argparse
import inspect
import json
import re
import shutil
import signal
import sys
import time
import warnings
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any, NoReturn

from diffdrive import __version__
from diffdrive._extras import MissingExtra
from diffdrive.components import ComponentError, allowing
from diffdrive.logs.format import LogError, LogWarning
from diffdrive.scenario import ScenarioError, load_scenario, preset_names, theory_warnings
from diffdrive.sim.budget import BudgetError, Work, work_for
from diffdrive.sim.budget import check as check_budget
from diffdrive.sim.output import OutputExistsError, release_claim, safe_name
from diffdrive.studies.registry import STUDIES


class UsageError(Exception):
    """Bad command-line input; exit code 2."""


class Stopped(KeyboardInterrupt):
    """SIGTERM or SIGHUP (what ``timeout``, SLURM, ``docker stop`` and a closed terminal send),
    raised where the run is, so that it ends as Ctrl-C ends it: the temporary folders and the
    claims removed on the way out (``sim.output.atomic_output``), one line, and the exit status
    128 + the signal's number."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


STOP_SIGNALS = (signal.SIGTERM, signal.SIGHUP)


@contextmanager
def _stop_on_signals() -> Iterator[None]:
    """SIGTERM and SIGHUP raise :class:`Stopped` in the main thread while the command runs; a
    second one while the first unwinds is ignored, so that the clean-up finishes."""

    from diffdrive.sim.output import note_stop

    def stop(signum: int, frame: object) -> None:
        for s in STOP_SIGNALS:
            signal.signal(s, signal.SIG_IGN)
        exc = Stopped(signum)
        note_stop(exc)  # raised again before results are committed, if it lands in a callback
        raise exc

    def interrupt(signum: int, frame: object) -> None:
        exc = KeyboardInterrupt()
        note_stop(exc)
        raise exc

    default_hook = sys.unraisablehook

    def quiet(u: Any) -> None:  # the dropped interrupt is raised again; it is not an error
        if not isinstance(u.exc_value, KeyboardInterrupt):
            default_hook(u)

    try:
        old = {s: signal.signal(s, stop) for s in STOP_SIGNALS}
        old[signal.SIGINT] = signal.signal(signal.SIGINT, interrupt)
        sys.unraisablehook = quiet
    except ValueError:  # not the main thread (main() called from a worker thread)
        yield
        return
    try:
        yield
    finally:
        sys.unraisablehook = default_hook
        for s, h in old.items():
            signal.signal(s, h)


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        # one line, not a usage dump, like every other input error
        raise UsageError(f"{self.prog}: {message}")


def default_out(name: str) -> Path:
    """A fresh results folder: results/<name>-<timestamp>, the name made a safe folder name
    (:func:`~diffdrive.sim.output.safe_name`: a scenario's name is a name, never a path)."""
    return Path("results") / f"{safe_name(name)}-{time.strftime('%Y%m%d-%H%M%S')}"


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, default=None, help="results folder (default results/…)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing results folder")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--json", action="store_true", help="print machine-readable output")


def _seed_arg(p: argparse.ArgumentParser, what: str = "base seed") -> None:
    p.add_argument("--seed", type=int, default=None,
                   help=f"{what} (default the scenario's; --set seed=N does the same)")


def _figures_arg(p: argparse.ArgumentParser, what: str = "skip the figures and the report"
                 ) -> None:
    p.add_argument("--no-figures", action="store_true", help=what)


def _debug_arg(p: argparse.ArgumentParser, top: bool = False) -> None:
    # on the top parser and on every command, so that it goes before or after the command;
    # a command's default is SUPPRESS, so it does not undo a --debug given before it
    p.add_argument("--debug", action="store_true", default=False if top else argparse.SUPPRESS,
                   help="on an error, print its traceback too, then the one line")


def _budget_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--no-budget", action="store_true",
                   help="run even if the estimated memory, disk or time is over the budget "
                        "(available memory, free disk, one day)")


def _dask_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("distributed (Dask; pip install 'diffdrive[dask]')")
    g.add_argument("--workers", type=int, default=None, metavar="N",
                   help="run chunks on a local Dask cluster of N worker processes")
    g.add_argument("--cluster", default=None, metavar="tcp://HOST:PORT",
                   help="run chunks on an existing Dask scheduler")
    g.add_argument("--chunk", type=int, default=None, metavar="M",
                   help="runs per chunk (default 2000); results do not depend on it")


def _scenario_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="a preset name (see `diffdrive presets`) or a TOML file")
    _overlay_arg(p)
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   metavar="KEY=VALUE", help="override a scenario key, e.g. controller.C2=4")
    _allow_arg(p)


def _allow_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--allow-code", dest="allow_code", action="append", default=[],
                   metavar="MODULE",
                   help="let the scenario run components of MODULE (a module outside "
                        "diffdrive, or the stem of a ./FILE.py of the scenario's folder); "
                        "repeatable; also DIFFDRIVE_ALLOW_CODE=A,B (docs/api.md, Trust)")


def _overlay_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--overlay", dest="overlays", action="append", default=[], type=Path,
                   metavar="FILE", help="a TOML file of scenario keys laid over the scenario "
                   "before --set, key by key (e.g. fit's fitted_params.toml); repeatable")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="diffdrive", description=__doc__.splitlines()[0] if __doc__ else "")
    parser.add_argument("--version", action="version", version=f"diffdrive {__version__}",
                        help="print the version and exit")
    _debug_arg(parser, top=True)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("run", help="run one scenario and write metrics, trajectory, figures")
    _scenario_args(p)
    _common(p)
    _seed_arg(p, "the run's seed")
    _figures_arg(p)
    p.add_argument("--animate", action="store_true", help="also write animation.gif")
    _budget_arg(p)

    p = sub.add_parser("montecarlo", help="N runs at once through the batched loop")
    _scenario_args(p)
    _common(p)
    p.add_argument("--runs", type=int, default=100, help="number of runs (default 100)")
    _seed_arg(p)
    _figures_arg(p)
    p.add_argument("--keep", type=int, default=50, help="runs whose trajectories are kept")
    _budget_arg(p)
    _dask_args(p)

    p = sub.add_parser("compare", help="run variants of a scenario on the same seeds")
    _scenario_args(p)
    _common(p)
    p.add_argument("--vary", action="append", required=True, metavar="KEY=A,B[,C]",
                   help="a key and its values, e.g. controller.kinematic=backstepping,bioinspired")
    p.add_argument("--runs", type=int, default=20, help="runs per variant (default 20)")
    _seed_arg(p)
    _figures_arg(p)
    p.add_argument("--baseline", default=None, metavar="NAME",
                   help="the variant the others are paired against, by its value (e.g. "
                        "backstepping) or KEY=VALUE (default the first)")
    _budget_arg(p)
    _dask_args(p)

    p = sub.add_parser("sweep", help="a grid of settings, R runs per point on the same seeds")
    _scenario_args(p)
    _common(p)
    p.add_argument("--grid", action="append", required=True, metavar="KEY=SPEC",
                   help="a swept key: key=a:b:n (linear), key=a..b:n:log, key=v1,v2,...; "
                        "an element of a list as key[i], e.g. robot.initial_pose[1]=3:0:7")
    p.add_argument("--runs", type=int, default=20, help="runs per point (default 20)")
    _seed_arg(p)
    _figures_arg(p)
    p.add_argument("--metric", default="final_position_error_m",
                   help="the metric summarised per point (default final_position_error_m)")
    p.add_argument("--stat", default="p95", help="its statistic: mean, std, p5, p50, p95, max")
    p.add_argument("--format", choices=("csv", "parquet"), default="csv",
                   help="runs.csv (default) or runs.parquet: a row per run")
    _budget_arg(p)
    _dask_args(p)

    p = sub.add_parser("tune", help="tune gains with Optuna against an objective")
    _scenario_args(p)
    _common(p)
    p.add_argument("--param", action="append", required=True, metavar="KEY=LO..HI[:log]",
                   help="a tuned key and its range, e.g. controller.C2=0.5..20:log")
    p.add_argument("--objective", default="p95:final_position_error_m",
                   help="STAT:METRIC terms with numbers and + - * /, e.g. "
                        "'p95:final_position_error_m + 0.01*max:max_abs_torque'")
    p.add_argument("--trials", type=int, default=60, help="trials in all (default 60); "
                   "those already in --storage count")
    p.add_argument("--runs", type=int, default=20, help="runs per trial (default 20)")
    p.add_argument("--holdout", type=int, default=None,
                   help="held-out runs for the final check (default --runs)")
    _seed_arg(p)
    _figures_arg(p)
    p.add_argument("--sampler", default="tpe", help="tpe (default) or cmaes")
    p.add_argument("--storage", type=Path, default=None,
                   help="the study's SQLite file (default results/<scenario>-tune.db); "
                        "run again with the same file to resume")
    _budget_arg(p)
    _dask_args(p)

    p = sub.add_parser("study", help="the papers' studies: speed-jump, paper, pset-trials; "
                       "plant-gap (the model plant against MuJoCo); mrclam (real robots)")
    p.add_argument("name", choices=sorted(STUDIES), help="which study")
    p.add_argument("data", nargs="*", type=Path, default=[],
                   help="mrclam: one MRCLAM dataset folder (fit on each log's first --split "
                        "seconds, test on the rest) or two (fit on the first, test on the "
                        "second)")
    p.add_argument("--robots", default=None, help="mrclam: comma-separated robots (default "
                   "1–5)")
    p.add_argument("--split", type=float, default=None,
                   help="mrclam: seconds of each log to fit on (default 450)")
    _common(p)
    p.add_argument("--runs", type=int, default=None, help="Monte Carlo runs where it applies")
    _seed_arg(p, "base seed of the study's runs (not mrclam, which replays logs)")
    _figures_arg(p, "skip the figures and the report (not mrclam)")
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   metavar="KEY=VALUE", help="override a scenario key of the study's scenarios")
    _allow_arg(p)
    p.add_argument("--animate", action="store_true",
                   help="pset-trials: animation.gif of trial 5 with walls and beams")
    p.add_argument("--particles", type=int, default=None,
                   help="pset-trials: particles per run of the reference particle filter "
                        "(default 2000; 0: no particle filter)")
    _budget_arg(p)
    _dask_args(p)

    p = sub.add_parser("demo", help="the paper, speed-jump and pset-trials studies, one report")
    _common(p)
    _seed_arg(p, "base seed of every study's runs")
    _figures_arg(p, "skip the figures, the animations and the report (the numbers only)")
    _budget_arg(p)

    p = sub.add_parser("report", help="write DIR/report.html for a results folder")
    p.add_argument("folder", type=Path, help="a results folder written by diffdrive")
    p.add_argument("--title", default=None, help="the page title (default from the folder)")

    p = sub.add_parser("record", help="run a scenario (one member) and write its log "
                       "(inputs, every sensor's readings, truth; docs/logs.md)")
    _scenario_args(p)
    p.add_argument("--out", type=Path, required=True,
                   help="the log: a .csv or .parquet file, or a ROS 2 bag folder with "
                        "--format bag")
    p.add_argument("--format", choices=("csv", "parquet", "bag"), default=None,
                   help="csv (docs/logs.md), parquet (the same layout; needs "
                        "diffdrive[parquet]) or a ROS 2 bag (needs diffdrive[ros]); default "
                        "parquet for an --out ending in .parquet, else csv")
    _seed_arg(p, "the member's seed")
    _figures_arg(p, "accepted for scripts that pass it to every command: record writes a "
                 "log, no figures")
    p.add_argument("--overwrite", action="store_true", help="replace an existing log")
    _budget_arg(p)

    p = sub.add_parser("estimate", help="filter and smooth a log offline with a scenario's "
                       "model: estimates, NIS, NEES, figures, report")
    p.add_argument("log", type=Path, help="a log: .csv or .parquet (docs/logs.md) or a ROS 2 "
                   "bag folder")
    p.add_argument("--mapping", default=None,
                   help="a bag's topic mapping (TOML; default the bag's diffdrive.toml)")
    p.add_argument("--model", required=True, help="the scenario whose model and noise to use")
    _overlay_arg(p)
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   metavar="KEY=VALUE", help="override a key of the model's scenario")
    _allow_arg(p)
    _common(p)
    p.add_argument("--no-figures", action="store_true", help="skip the figures and the report")

    p = sub.add_parser("fit", help="fit noise σ's to logs by maximum innovation likelihood")
    p.add_argument("logs", type=Path, nargs="+", help="one or more logs (.csv, .parquet or "
                   "ROS 2 bag folders), fitted jointly")
    p.add_argument("--mapping", default=None, help="the bags' topic mapping (TOML)")
    p.add_argument("--model", required=True, action="append",
                   help="the scenario whose model to fit: once for all the logs, or once per "
                        "log in the logs' order (each log's own map and start; the fitted "
                        "parameters shared)")
    _overlay_arg(p)
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   metavar="KEY=VALUE", help="override a key of the model's scenario")
    _allow_arg(p)
    p.add_argument("--params", default=None,
                   help="comma-separated noise parameters, e.g. "
                        "robot.slip_std,sensors.heading.sigma (default the model's [fit] "
                        "params)")
    p.add_argument("--start-scale", type=float, default=1.0,
                   help="start from the model's σ's times this factor")
    p.add_argument("--surface", default=None, metavar="A,B",
                   help="two fitted parameters whose likelihood surface to draw (default the "
                        "first two)")
    p.add_argument("--grid", type=int, default=15, help="surface grid size per axis")
    p.add_argument("--method", choices=("newton", "lbfgs", "cmaes"), default="newton",
                   help="newton (default: one Hessian batch per iteration, few passes over "
                        "the log; L-BFGS-B takes over where it stalls), lbfgs (scipy's "
                        "L-BFGS-B alone) or cmaes (CMA-ES, a population per pass, then "
                        "Newton; the fit extra)")
    p.add_argument("--intervals", choices=("profile", "curvature"), default="profile",
                   help="95 %% intervals from the likelihood ratio (profile, default; a side "
                        "the logs do not bound stays open) or from the curvature at the optimum")
    p.add_argument("--correlated-readings", action=argparse.BooleanOptionalAction,
                   default=None,
                   help="scale the fitted reading sigmas by the square root of their "
                        "innovations' integrated autocorrelation time, for readings whose "
                        "errors persist (default the model's [fit] correlated_readings)")
    _common(p)

    p = sub.add_parser("import", help="a dataset's robot as a log and a scenario "
                       "(docs/logs.md)")
    datasets = p.add_subparsers(dest="dataset_kind", required=True, parser_class=_Parser)
    p = datasets.add_parser("mrclam", help="one robot of a UTIAS MRCLAM dataset: "
                            "FOLDER/log.parquet and FOLDER/scenario.toml")
    p.add_argument("dataset", type=Path, help="an MRCLAM_DatasetN folder")
    p.add_argument("--robot", type=int, required=True, help="the robot's number (1-5)")
    p.add_argument("--start", type=float, default=None,
                   help="seconds from the robot's first odometry row (default its start)")
    p.add_argument("--end", type=float, default=None,
                   help="seconds from the robot's first odometry row (default its end)")
    p.add_argument("--out", type=Path, required=True, help="the folder to write")
    p.add_argument("--overwrite", action="store_true", help="replace an existing folder")
    p.add_argument("--max-gap", type=float, default=None, metavar="SECONDS",
                   help="the longest odometry gap to hold the input over (default 5 s)")
    p.add_argument("--no-truth", action="store_true",
                   help="no Vicon truth columns; keeps the odometry outside the Vicon span")
    p.add_argument("--json", action="store_true", help="print machine-readable output")

    sub.add_parser("presets", help="list the shipped presets")

    p = sub.add_parser("show", help="print a preset's TOML")
    p.add_argument("name", help="a preset name (see `diffdrive presets`)")
    for command in _parsers(parser):
        if command is not parser:
            _debug_arg(command)
    return parser


def _parsers(parser: argparse.ArgumentParser) -> Iterator[argparse.ArgumentParser]:
    """The parser and every (sub)command's parser under it."""
    yield parser
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            for p in dict.fromkeys(a.choices.values()):  # an alias would list one twice
                yield from _parsers(p)


def _warn_theory(scn: Any) -> None:
    for w in theory_warnings(scn):
        print(f"diffdrive: warning: {w}", file=sys.stderr)


# Above this many rows a run streams its trajectory to disk and keeps a decimated copy.
STREAM_ROWS = 100_000
FIGURE_ROWS = 20_000


def _num(value: float | None, spec: str, scale: float = 1.0) -> str:
    """A metric for the summary line; a value that does not exist (a diverged run's) is '–'."""
    return "–" if value is None else format(value * scale, spec)


def _run_decimation(rows: int) -> int:
    """Rows of a run kept in memory: all, or about FIGURE_ROWS when it streams to disk."""
    return -(-rows // FIGURE_ROWS) if rows > STREAM_ROWS else 1


def cmd_run(args: argparse.Namespace) -> int:
    from diffdrive.sim.engine import simulate
    from diffdrive.sim.output import atomic_output, write_run
    from diffdrive.sim.progress import progress_bar

    _non_negative("seed", args.seed)
    scn = load_scenario(args.scenario, [*args.overrides, *_seed_set(args)])
    rows = scn.steps + 1
    check_budget([work_for(scn, 1, decimate=_run_decimation(rows))], not args.no_budget, args.out)
    _warn_theory(scn)
    out = _prepare_out(args, scn.name)
    with atomic_output(out, overwrite=args.overwrite) as tmp:
        stream = tmp / "trajectory.csv" if rows > STREAM_ROWS else None
        decimate = _run_decimation(rows)
        with progress_bar(rows, f"run {scn.name}", disable=args.quiet) as bar:
            res = simulate(scn, progress=bar, stream_to=stream, decimate=decimate)
        metrics = res.member_metrics(0)
        traj = res.member_trajectory(0)
        fig_fn = None
        from diffdrive.sim.build import build_arena

        arena = build_arena(scn)
        walls = None if arena is None else arena.vertices  # drawn on the path and animation
        if not args.no_figures:
            from diffdrive.viz.figures import run_figures

            def fig_fn(folder: Path) -> Any:
                return run_figures(traj, folder, scn.name, walls)

        write_run(tmp, metrics, None if stream is not None else traj,
                  scn.model_dump(mode="json"), fig_fn)
        if args.animate and scn.robot.plant == "mujoco":
            from diffdrive.viz.mujoco_render import animate_mujoco

            note = animate_mujoco(scn, traj, tmp / "animation.gif", title=scn.name)
            if note:
                print(f"note: {note}", file=sys.stderr)
        elif args.animate:
            from diffdrive.sim.engine import robot_params
            from diffdrive.viz.animation import animate

            p = robot_params(scn)
            animate(traj, tmp / "animation.gif", half_track=p.l, wheel_radius=p.r,
                    walls=walls, title=scn.name)
        if not args.no_figures:
            from diffdrive.report import write_report

            write_report(tmp, title=f"diffdrive run: {scn.name}")
    if args.json:
        _print_json({"out": str(out), "metrics": metrics})
    else:
        print(f"{scn.name}: status {metrics['status']}, "
              f"final position error {_num(metrics['final_position_error_m'], '.3f', 1000)} mm, "
              f"RMSE {_num(metrics['rmse_position_error_m'], '.4f')} m, "
              f"max |v_cmd| {_num(metrics['max_abs_v_cmd'], '.3f')} m/s, "
              f"max |tau| {_num(metrics['max_abs_torque'], '.2f')} N m")
        if metrics.get("engine_reason"):
            print(f"engine: {metrics['engine']} ({metrics['engine_reason']})")
        for w in metrics.get("warnings", []):
            print(f"warning: {w}")
        print(f"results: {out.resolve()}")
    return 0


def cmd_presets(args: argparse.Namespace) -> int:
    for name in preset_names():
        scn = load_scenario(name)
        print(f"{name:<20} {scn.description}")
    return 0


def cmd_show(args: argparse.Namespace) -> int:
    from diffdrive.scenario import preset_text
    from diffdrive.scenario.loader import no_such_preset

    if args.name not in preset_names():
        raise no_such_preset(args.name)
    print(preset_text(args.name), end="")
    return 0


def _seed_set(args: argparse.Namespace) -> list[str]:
    """``--seed S`` as the override ``seed=S`` (recorded in scenario.json with the rest)."""
    return [] if args.seed is None else [f"seed={args.seed}"]


def _positive(name: str, value: int) -> None:
    if value < 1:
        raise UsageError(f"--{name} {value}: expected a positive whole number")


def _non_negative(name: str, value: int | None) -> None:
    if value is not None and value < 0:
        raise UsageError(f"--{name} {value}: expected a whole number >= 0")


def _prepare_out(args: argparse.Namespace, name: str) -> Path:
    """Claim the results folder before any work: a default name gets a free suffix, an --out
    that exists or another run is writing is refused (unless --overwrite)."""
    from diffdrive.sim.output import claim_output

    if args.out is None:
        return claim_output(default_out(name), unique=True)
    return claim_output(args.out, overwrite=args.overwrite)


_CLUSTER = re.compile(r"^(tcp|tls|ucx|inproc)://\S+$")


def _check_dask(args: argparse.Namespace) -> None:
    if args.workers is not None:
        _positive("workers", args.workers)
    if args.chunk is not None:
        _positive("chunk", args.chunk)
    if args.cluster is not None and not _CLUSTER.match(args.cluster):
        raise UsageError(f"--cluster {args.cluster!r}: expected a scheduler address such as "
                         "tcp://HOST:8786")
    if args.cluster is not None and args.workers is not None:
        raise UsageError("--workers and --cluster: expected one of them, not both")


@contextmanager
def _executor(args: argparse.Namespace) -> Iterator[Any]:
    """The chunks' executor for --workers / --cluster (in-process without either)."""
    from diffdrive.studies.distributed import distributed_executor

    try:
        ctx = distributed_executor(args.workers, args.cluster)
        ex = ctx.__enter__()
    except OSError as exc:  # includes the scheduler's connection timeout
        raise UsageError(f"--cluster {args.cluster}: cannot reach the scheduler ({exc})"
                         ) from None
    try:
        yield ex
    except BaseException:
        if not ctx.__exit__(*sys.exc_info()):
            raise
    else:
        ctx.__exit__(None, None, None)


def _report_failures(failures: Sequence[Any], names: Sequence[str] | None = None) -> int:
    """One line per chunk that failed twice; exit code 1 if any (the results are written)."""
    for f in failures:
        print(f"diffdrive: error: {f.line(names)}; its runs have status 'error'",
              file=sys.stderr)
    return 1 if failures else 0


def _print_json(doc: dict[str, Any]) -> None:
    """``--json``: strict JSON on stdout (a NaN or inf is null, as in the files)."""
    from diffdrive.sim.output import json_ready

    print(json.dumps(json_ready(doc), indent=2, default=str, allow_nan=False))


def _finish(args: argparse.Namespace, out: Path, doc: dict[str, Any], text: str) -> None:
    if args.json:
        _print_json({"out": str(out), **doc})
    else:
        print(text, end="" if text.endswith("\n") else "\n")
        print(f"results: {out.resolve()}")


def cmd_montecarlo(args: argparse.Namespace) -> int:
    from diffdrive.sim.output import atomic_output
    from diffdrive.sim.progress import chunk_bar
    from diffdrive.studies.montecarlo import run_montecarlo
    from diffdrive.studies.outputs import montecarlo_text, write_montecarlo

    _positive("runs", args.runs)
    _non_negative("keep", args.keep)
    _non_negative("seed", args.seed)
    _check_dask(args)
    scn = load_scenario(args.scenario, args.overrides)
    check_budget([work_for(scn, args.runs, keep=min(args.keep, args.runs))], not args.no_budget,
                 args.out)
    _warn_theory(scn)
    out = _prepare_out(args, f"{scn.name}-mc")
    with _executor(args) as ex, chunk_bar(f"montecarlo {scn.name} x{args.runs}",
                                          disable=args.quiet) as bar:
        mc = run_montecarlo(scn, args.runs, args.seed, keep=args.keep, progress=bar,
                            executor=ex, chunk=args.chunk)
    with atomic_output(out, overwrite=args.overwrite) as tmp:
        write_montecarlo(tmp, mc, figures=not args.no_figures)
    _finish(args, out, {"summary": mc.summary}, montecarlo_text(mc))
    return _report_failures(mc.failures)


def cmd_compare(args: argparse.Namespace) -> int:
    from diffdrive.sim.output import atomic_output
    from diffdrive.sim.progress import progress_bar
    from diffdrive.studies.compare import build_variants, pick_baseline, run_compare
    from diffdrive.studies.outputs import compare_text, write_compare

    _positive("runs", args.runs)
    _non_negative("seed", args.seed)
    _check_dask(args)
    variants = build_variants(args.scenario, args.vary, args.overrides)
    baseline = pick_baseline(variants, args.baseline)
    check_budget([work_for(v.scenario, args.runs, keep=min(args.runs, 20)) for v in variants],
                 not args.no_budget, args.out)
    for v in variants:
        _warn_theory(v.scenario)
    base = variants[0].scenario
    seed = base.seed if args.seed is None else args.seed
    out = _prepare_out(args, f"{base.name}-compare")
    with progress_bar(len(variants), f"compare {base.name}", disable=args.quiet,
                      unit="variant") as bar, _executor(args) as ex:
        done = [0]

        def per_variant(label: str) -> Any:
            done[0] += 1
            n = done[0]

            def chunks(k: int, total: int) -> None:
                if k == total:
                    bar(n)
            return chunks

        results = run_compare(variants, args.runs, seed, progress=per_variant, executor=ex,
                              chunk=args.chunk)
    with atomic_output(out, overwrite=args.overwrite) as tmp:
        doc = write_compare(tmp, results, args.scenario, baseline=baseline,
                            figures=not args.no_figures)
    _finish(args, out, doc, compare_text(results, baseline))
    return _report_failures([f for _, mc in results for f in mc.failures],
                            [v.label for v, _ in results])


def cmd_sweep(args: argparse.Namespace) -> int:
    from diffdrive.sim.output import atomic_output
    from diffdrive.sim.progress import chunk_bar
    from diffdrive.studies.objective import STATS, metric_names
    from diffdrive.studies.sweep import build_points, parse_grid, run_sweep
    from diffdrive.studies.sweep_outputs import sweep_text, write_sweep

    _positive("runs", args.runs)
    _non_negative("seed", args.seed)
    _check_dask(args)
    if args.stat not in STATS:
        raise UsageError(f"--stat {args.stat!r}: expected one of {', '.join(STATS)}")
    if args.format == "parquet":
        from diffdrive._extras import require

        require("pyarrow", "parquet")
    axes = [parse_grid(g) for g in args.grid]
    points = build_points(args.scenario, axes, args.overrides)
    scn = points[0].scenario
    names = metric_names(scn)
    if args.metric not in names:
        raise UsageError(f"--metric {args.metric!r}: expected one of {', '.join(names)}")
    check_budget([work_for(scn, args.runs * len(points), keep=0)], not args.no_budget, args.out)
    out = _prepare_out(args, f"{scn.name}-sweep")
    # with --out, completed points are kept beside the results folder until it is written:
    # the same command run again after a crash or Ctrl-C resumes from them
    partial = out.with_name(f".{out.name}.sweep-partial") if args.out is not None else None
    with atomic_output(out, overwrite=args.overwrite) as tmp:
        with _executor(args) as ex, chunk_bar(f"sweep {scn.name}: {len(points)} points",
                                              disable=args.quiet) as bar:
            sw = run_sweep(args.scenario, axes, args.overrides, args.runs, args.seed,
                           args.metric, args.stat, tmp / f"runs.{args.format}", ex, args.chunk,
                           bar, points, checkpoint=partial)
        doc = write_sweep(tmp, sw, figures=not args.no_figures)
    if partial is not None:
        shutil.rmtree(partial, ignore_errors=True)
    _finish(args, out, doc, sweep_text(sw))
    return _report_failures(sw.failures, [", ".join(f"{a.key}={v}" for a, v in
                                                    zip(axes, p.values, strict=True))
                                          for p in points])


def cmd_tune(args: argparse.Namespace) -> int:
    from diffdrive.sim.output import atomic_output
    from diffdrive.sim.progress import chunk_bar
    from diffdrive.studies.objective import Objective, metric_names
    from diffdrive.studies.tune import SAMPLERS, parse_param, run_tune
    from diffdrive.studies.tune_outputs import tune_text, write_tune

    _positive("runs", args.runs)
    _positive("trials", args.trials)
    _non_negative("holdout", args.holdout)
    _non_negative("seed", args.seed)
    _check_dask(args)
    if args.sampler not in SAMPLERS:
        raise UsageError(f"--sampler {args.sampler!r}: expected one of {', '.join(SAMPLERS)}")
    from diffdrive._extras import require

    require("optuna", "tune")
    params = [parse_param(p) for p in args.param]
    if len({p.key for p in params}) != len(params):
        raise UsageError("--param: a key is given twice")
    scn = load_scenario(args.scenario, args.overrides)
    for p in params:  # every key must exist: a trial at the range's middle validates
        load_scenario(args.scenario, [*args.overrides, f"{p.key}={(p.lo + p.hi) / 2!r}"])
    names = metric_names(scn)
    try:
        Objective.parse(args.objective, dict.fromkeys(names))
    except ValueError as exc:
        raise UsageError(f"--objective {exc}") from None
    holdout = args.runs if args.holdout is None else args.holdout
    check_budget([work_for(scn, args.runs * args.trials + 2 * holdout + args.runs, keep=0)],
                 not args.no_budget, args.out)
    storage = args.storage or Path("results") / f"{safe_name(scn.name)}-tune.db"
    storage.parent.mkdir(parents=True, exist_ok=True)
    out = _prepare_out(args, f"{scn.name}-tune")
    with _executor(args) as ex, chunk_bar(f"tune {scn.name}", disable=args.quiet,
                                                   unit="trial") as bar:
        tn = run_tune(args.scenario, params, args.objective, args.trials, args.runs, storage,
                      args.overrides, args.seed, args.sampler, holdout, ex, args.chunk, bar,
                      names)
    with atomic_output(out, overwrite=args.overwrite) as tmp:
        doc = write_tune(tmp, tn, figures=not args.no_figures)
    _finish(args, out, {**doc, "storage": str(storage)},
            tune_text(tn) + f"study: {storage.resolve()} (run again to resume or extend)")
    return 0


# What the studies run, for the budget; the defaults mirror diffdrive.studies.registry.
PAPER_RUNS, PAPER_KEEP = 20, 20
SPEED_JUMP_POINTS = 12  # run_speed_jump's default sweep of initial errors
PSET_RUNS = 50
DEMO_PARTICLES = 500
DEMO_TITLE = "diffdrive demo: a differential-drive robot tracking a path"
# what the demo is about, before any number: its report's and its printout's first sentence
DEMO_INTRO = ("A differential-drive robot tracks a reference path, a straight line and a "
              "circle, with bioinspired backstepping (Xu, Yang & Gadsden 2020) against "
              "conventional backstepping, fed the true state or KF+UKF estimates from noisy "
              "sensors. It then shows the speed jump that a large initial error asks of the "
              "conventional law and not of the bioinspired one, and a UKF, an EKF and a "
              "particle filter locating a small robot in a walled arena from two range "
              "finders and a heading sensor, against the Cramér–Rao bound.")


def _study_work(name: str, args: argparse.Namespace, prepared: Any) -> list[Work]:
    """The batches ``diffdrive study NAME`` will run."""
    if name == "paper":
        runs = args.runs or PAPER_RUNS
        return [work_for(v.scenario, runs, keep=min(runs, PAPER_KEEP))
                for variants in prepared.values() for v in variants]
    if name == "speed-jump":
        from diffdrive.studies.speed_jump import LAWS, run_speed_jump

        duration = inspect.signature(run_speed_jump).parameters["duration"].default
        scn = load_scenario("speed-jump", [f"duration={duration}", *args.overrides])
        return [work_for(scn, SPEED_JUMP_POINTS, keep=SPEED_JUMP_POINTS)] * len(LAWS)
    if name == "pset-trials":
        from diffdrive.studies.pset import FILTERS, TRIALS, trial_scenario

        runs = args.runs or PSET_RUNS
        return [work_for(trial_scenario(t), runs, keep=runs) for t in TRIALS] * len(FILTERS)
    if name == "plant-gap":
        runs = args.runs or 5
        return [work_for(scn, runs, keep=runs) for scns in prepared.values()
                for scn in scns.values()]
    return []


def cmd_study(args: argparse.Namespace) -> int:
    from diffdrive.sim.output import atomic_output
    from diffdrive.sim.progress import progress_bar

    if args.runs is not None:
        _positive("runs", args.runs)
    _check_dask(args)
    study = STUDIES[args.name]
    if args.name != "mrclam" and (args.data or args.robots is not None
                                  or args.split is not None):
        raise UsageError(f"study {args.name}: dataset folders, --robots and --split are the "
                         "mrclam study's; expected none")
    _non_negative("seed", args.seed)
    if not study.simulates and (args.seed is not None or args.no_figures):
        flag = "--seed" if args.seed is not None else "--no-figures"
        raise UsageError(f"study {args.name}: {flag}: this study replays recorded logs (no "
                         "random numbers to seed) and its figures are its findings; expected "
                         f"no {flag}")
    if not study.distributed and (args.workers is not None or args.cluster is not None):
        flag = "--workers" if args.workers is not None else "--cluster"
        names = ", ".join(n for n, st in STUDIES.items() if st.distributed)
        raise UsageError(f"study {args.name}: {flag}: this study runs in one process; expected "
                         f"no {flag} (studies that distribute their runs: {names})")
    out = _prepare_out(args, args.name)
    try:
        prepared = study.prepare(args)
    except ValueError as exc:
        if args.name != "mrclam":
            raise
        raise UsageError(str(exc)) from None
    check_budget(_study_work(args.name, args, prepared), not args.no_budget, args.out)
    with progress_bar(2, f"study {args.name}", disable=args.quiet, unit="stage") as bar:
        with _executor(args) as ex:
            args.executor = ex  # the paper study's Monte Carlo batches run on it
            result = study.run(prepared, args)
        bar(1)
        with atomic_output(out, overwrite=args.overwrite) as tmp:
            doc = study.write(tmp, result, figures=not args.no_figures)
        bar(2)
    _finish(args, out, doc, study.text(result))
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    """The README's main job: the studies on their shipped defaults and one report."""
    from diffdrive.report import write_report
    from diffdrive.sim.engine import robot_params, simulate
    from diffdrive.sim.output import atomic_output, write_run
    from diffdrive.sim.progress import progress_bar
    from diffdrive.viz.animation import animate
    from diffdrive.viz.figures import run_figures

    _non_negative("seed", args.seed)
    figures = not args.no_figures
    out = _prepare_out(args, "demo")
    # the demo's reference particle filter is smaller than the study's (docs/api.md)
    plain = argparse.Namespace(runs=None, overrides=[], quiet=args.quiet, animate=figures,
                               particles=DEMO_PARTICLES, seed=args.seed)
    parts = [("paper", "paper"), ("speed-jump", "speed-jump"), ("pset-trials", "pset-trials")]
    prepared = {name: STUDIES[name].prepare(plain) for name, _ in parts}
    scn = load_scenario("paper-straight-ukf", _seed_set(args))
    check_budget([work_for(scn, 1)] + [w for name, _ in parts
                                       for w in _study_work(name, plain, prepared[name])],
                 not args.no_budget, args.out)
    texts = [DEMO_INTRO]
    t0 = time.perf_counter()
    with atomic_output(out, overwrite=args.overwrite) as tmp:
        # one run of the paper's scheme, with its animation
        res = simulate(scn)
        traj = res.member_trajectory(0)
        run_dir = tmp / "run-paper-straight-ukf"
        run_dir.mkdir()
        write_run(run_dir, res.member_metrics(0), traj, scn.model_dump(mode="json"),
                  (lambda f: run_figures(traj, f, scn.name)) if figures else None)
        if figures:
            p = robot_params(scn)
            animate(traj, run_dir / "animation.gif", half_track=p.l, wheel_radius=p.r,
                    title=scn.name)
        with progress_bar(len(parts) + 1, "demo", disable=args.quiet, unit="study") as bar:
            for i, (name, folder) in enumerate(parts):
                study = STUDIES[name]
                result = study.run(prepared[name], plain)
                sub = tmp / folder
                sub.mkdir()
                study.write(sub, result, figures=figures)
                texts.append(f"== {name} ==\n{study.text(result)}")
                bar(i + 1)
            report = write_report(tmp, title=DEMO_TITLE, intro=DEMO_INTRO) if figures else None
            bar(len(parts) + 1)
    elapsed = time.perf_counter() - t0
    page = None if report is None else (out / report.name).resolve()
    doc = {"report": None if page is None else str(page), "seconds": elapsed}
    _finish(args, out, doc, "\n".join(texts) + f"\ndemo finished in {elapsed:.1f} s"
            + ("" if page is None else f"\nreport: {page}"))
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from diffdrive.report import write_report

    if not args.folder.is_dir():
        raise UsageError(f"report: {args.folder}: no such results folder")
    path = write_report(args.folder, title=args.title)
    print(f"report: {path.resolve()}")
    return 0


def _read_log(path: Path, mapping: str | None = None) -> Any:
    from diffdrive.logs import read

    return read(str(path), mapping)


def cmd_record(args: argparse.Namespace) -> int:
    from diffdrive.logs import PARQUET_SUFFIX, write_csv
    from diffdrive.logs.record import record_log

    parquet_out = args.out.suffix.lower() == PARQUET_SUFFIX
    fmt = args.format or ("parquet" if parquet_out else "csv")
    if (fmt == "parquet") != parquet_out and fmt != "bag":
        # logs are read by their suffix: a .parquet name must hold Parquet, and only it
        raise UsageError(f"record: --out {args.out}: expected a name ending in "
                         f"{PARQUET_SUFFIX} for --format parquet, and only then")
    if fmt == "parquet":
        from diffdrive._extras import require

        require("pyarrow", "parquet")  # before the run, not after it
    scn = load_scenario(args.scenario, args.overrides)
    if not scn.estimation.enabled:
        raise UsageError(f"record: {args.scenario}: key 'estimation.enabled' = false: the loop "
                         "reads no sensors; expected true")
    from diffdrive.sim.output import atomic_file, atomic_output, claim_output

    claim_output(args.out, overwrite=args.overwrite)  # before the run, as every command
    check_budget([work_for(scn, 1)], not args.no_budget, args.out)
    ended: list[str] = []
    log = record_log(scn, args.seed, ended=ended)
    if fmt == "bag":
        from diffdrive.logs.bag import write_bag

        with atomic_output(args.out, overwrite=args.overwrite) as tmp_dir:
            tmp_dir.rmdir()  # rosbags creates the bag folder itself
            write_bag(log, tmp_dir, name=args.out.name)
    else:
        from diffdrive.logs.parquet import write_parquet

        with atomic_file(args.out, overwrite=args.overwrite) as tmp:
            (write_parquet if fmt == "parquet" else write_csv)(log, tmp)
    print(f"record: {log.steps} steps of {scn.name}, sensors "
          f"{', '.join(log.readings) or 'none'}: {args.out.resolve()}")
    if log.steps < scn.steps:
        print(f"warning: the run stopped at step {log.steps} of {scn.steps} (t = "
              f"{log.steps * scn.dt:g} s, status {ended[0] if ended else 'unknown'}): the log "
              "holds the steps before it")
    return 0


def cmd_estimate(args: argparse.Namespace) -> int:
    from diffdrive.logs.estimate import check_finite, estimate_log, write_estimate
    from diffdrive.sim.output import atomic_output

    log = _read_log(args.log, args.mapping)
    scn = load_scenario(args.model, args.overrides)
    out = _prepare_out(args, f"estimate-{args.log.stem}")
    est = estimate_log(log, scn)
    check_finite(est)
    with atomic_output(out, overwrite=args.overwrite) as tmp:
        write_estimate(est, log, tmp, figures=not args.no_figures)
    s = est.summary
    if args.json:
        _print_json({"out": str(out), "summary": s})
        return 0
    print(f"estimate: {log.steps} steps, log-likelihood {s['log_likelihood']:.2f}")
    if s["rmse_position_filter_m"] is not None:
        print(f"position RMSE: filter {s['rmse_position_filter_m']:.4f} m, smoother "
              f"{s['rmse_position_smoother_m']:.4f} m; NEES filter {s['nees_mean_filter']:.2f}"
              f", smoother {s['nees_mean_smoother']:.2f} (95 % band of a consistent filter "
              f"{s['nees_band_95'][0]:.2f} … {s['nees_band_95'][1]:.2f}, for "
              f"{s['nees_effective_steps']:.0f} effective steps)")
    for kind, v in s["nis"].items():
        if v["mean"] is not None:
            print(f"NIS {kind}: {v['mean']:.2f} over {v['updates']} updates "
                  f"(band {v['band_95'][0]:.2f} … {v['band_95'][1]:.2f})")
    if "adapted_sigma_ratio" in s:  # estimation.adaptive: the σ's the readings were learnt to have
        learnt = ", ".join(f"{k} {v:.3g}" for k, v in s["adapted_sigma_ratio"].items())
        print(f"learnt σ over the model's: {learnt}")
    print(f"results: {out.resolve()}")
    return 0


def cmd_fit(args: argparse.Namespace) -> int:
    import numpy as np

    from diffdrive.logs.estimate import estimate_log, write_estimate
    from diffdrive.logs.fit import (
        decorrelated,
        fit_noise,
        fitted_overrides,
        fitted_params_toml,
        likelihood_surface,
        models_of,
        written_values,
    )
    from diffdrive.logs.offline import NOISE_PARAMS, scenario_noise
    from diffdrive.logs.toml_out import to_toml
    from diffdrive.report.fmt import OPEN_SIDES
    from diffdrive.sim.output import atomic_output, write_json

    specs: list[str] = args.model
    if len(specs) not in (1, len(args.logs)):
        raise UsageError(f"fit: {len(specs)} --model for {len(args.logs)} logs: expected one "
                         "--model for all the logs, or one per log in their order")
    logs = [_read_log(p, args.mapping) for p in args.logs]
    models = [load_scenario(m, args.overrides) for m in specs]
    scn = models[0]
    if args.params is not None:
        names, where = [n.strip() for n in args.params.split(",") if n.strip()], "--params"
    elif scn.fit is not None and scn.fit.params:
        names, where = list(scn.fit.params), f"{specs[0]}: key 'fit.params' ="
    else:
        raise UsageError(f"fit: --params not given and {specs[0]} has no [fit] params: "
                         "expected --params A,B or a [fit] table with params = [\"A\", \"B\"]")
    for n in names:
        if n not in NOISE_PARAMS:
            raise UsageError(f"fit: {where} {n!r}: expected one of {', '.join(NOISE_PARAMS)}")
    out = _prepare_out(args, f"fit-{scn.name}")
    base = scenario_noise(scn)
    start = {n: base[n] * args.start_scale for n in names}
    per_log = models_of(logs, models)
    before = [estimate_log(lg, m, start).summary for lg, m in zip(logs, per_log, strict=True)]
    fit = fit_noise(logs, per_log, names, start, method=args.method, intervals=args.intervals)
    if not (np.isfinite(fit.loglik) and np.isfinite(fit.value).all()):
        raise LogError(f"fit: {', '.join(str(p) for p in args.logs)}: the log-likelihood at the "
                       f"end is {fit.loglik!r}, expected a finite number; no fitted.toml "
                       "written")
    correlated = args.correlated_readings
    if correlated is None:
        correlated = scn.fit is not None and scn.fit.correlated_readings
    ml_fit = fit  # the likelihood's own optimum, for the surface
    if correlated:
        fit = decorrelated(fit, logs, per_log)
    over = fitted_overrides(fit, scn)
    fitted_set = [f"{k}={json.dumps(v)}" for k, v in over.items()]
    fitted_models = models_of(logs, [load_scenario(m, args.overrides + fitted_set)
                                     for m in specs])
    fitted = fitted_models[0]  # fitted.toml: the first model with the fitted values
    after_est = [estimate_log(lg, m) for lg, m in zip(logs, fitted_models, strict=True)]
    written = written_values(fit, base)

    def kept(n: str, w: float) -> str:
        return (f"fitted.toml keeps the model's {w:.3g}" if w == base[n] else
                f"fitted.toml takes {w:.3g}, the end of the interval nearest the model's "
                f"{base[n]:.3g}")

    warnings = [f"{n} is not bounded {OPEN_SIDES[o]} by these logs (95 % CI {lo:.3g} … {hi:.3g}): "
                f"its estimate is where the optimiser stopped, not a measurement; {kept(n, w)}; "
                "leave it out of --params, or fit more logs that excite it"
                for n, o, lo, hi, w in zip(names,
                                           fit.extra.get("interval_open", [""] * len(names)),
                                           fit.lower, fit.upper, written, strict=True) if o]
    doc: dict[str, Any] = {"study": "fit", "params": fit.table(), "log_likelihood": fit.loglik,
           "evaluations":
           fit.evaluations, "optimizer": fit.message, **fit.extra, "warnings": warnings,
           "fitted_toml_values": dict(zip(names, written.tolist(), strict=True)),
           "logs": [str(p) for p in args.logs],
           "skipped_readings": {lg.source: dict(lg.skipped) for lg in logs if lg.skipped},
           "before": before, "after": [e.summary for e in after_est]}
    with atomic_output(out, overwrite=args.overwrite) as tmp:
        write_json(tmp / "summary.json", doc)
        (tmp / "fitted.toml").write_text(to_toml(fitted.model_dump(mode="json")))
        (tmp / "fitted_params.toml").write_text(fitted_params_toml(over, fit.names))
        surf = args.surface.split(",") if args.surface else names[:2]
        if len(names) >= 2 and len(surf) == 2 and set(surf) <= set(names):
            from diffdrive.viz.logs import surface_figure

            a, b, L = likelihood_surface(logs, per_log, ml_fit, (surf[0], surf[1]), args.grid)
            i, j = names.index(surf[0]), names.index(surf[1])
            surface_figure(a, b, L, (surf[0], surf[1]), (ml_fit.value[i], ml_fit.value[j]), None,
                           tmp / "likelihood_surface.png")
        write_json(tmp / "summary.json", doc)
        write_estimate(after_est[0], logs[0], tmp, figures=True,
                       title=f"diffdrive fit: {scn.name} on {len(logs)} log(s)",
                       summary="fitted_estimate.json")  # the first log, fitted noise
    if args.json:
        _print_json({"out": str(out), **doc})
        return 0
    factors = fit.extra.get("correlation_factor", {})
    for n, v in fit.table().items():
        tau = (f"; ×√{factors[n]:.3g} for correlated readings"
               if factors.get(n, 1.0) > 1.0 else "")
        print(f"{n}: {v['value']:.6g} (95 % CI {v['ci95_low']:.6g} … {v['ci95_high']:.6g}; "
              f"start {v['start']:.6g}{tau})")
    for w in warnings:
        print(f"warning: {w}")
    print(f"log-likelihood {fit.loglik:.2f} after {fit.evaluations} filter evaluations")
    for i, (was, now) in enumerate(zip(before, doc["after"], strict=True)):
        nis = ", ".join(f"{k} {was['nis'][k]['mean']:.2f} → {now['nis'][k]['mean']:.2f}"
                        for k in now["nis"] if now["nis"][k]["mean"] is not None)
        nees = (f"NEES {was['nees_mean_filter']:.2f} → {now['nees_mean_filter']:.2f}; "
                if now["nees_mean_filter"] is not None else "")
        print(f"log {i}: {nees}NIS {nis}")
    print(f"fitted scenario: {(out / 'fitted.toml').resolve()}")
    print(f"fitted keys (--overlay): {(out / 'fitted_params.toml').resolve()}")
    return 0


def cmd_import(args: argparse.Namespace) -> int:
    from diffdrive._extras import require
    from diffdrive.datasets.mrclam import MrclamError
    from diffdrive.datasets.mrclam_import import (
        DEFAULT_MAX_GAP,
        import_mrclam,
        import_summary,
        write_import,
    )
    from diffdrive.sim.output import atomic_output, claim_output

    require("pyarrow", "parquet")  # log.parquet: before the work, not after it
    claim_output(args.out, overwrite=args.overwrite)
    try:
        imp = import_mrclam(args.dataset, args.robot, args.start, args.end,
                            max_gap=DEFAULT_MAX_GAP if args.max_gap is None else args.max_gap,
                            truth=not args.no_truth)
    except MrclamError as exc:
        raise UsageError(str(exc)) from None
    with atomic_output(args.out, overwrite=args.overwrite) as tmp:
        write_import(imp, tmp)
    if args.json:
        _print_json({"out": str(args.out), **import_summary(imp)})
        return 0
    print(f"import mrclam: {imp.summary_line()}")
    print(imp.skip_line())
    print(f"log: {(args.out / 'log.parquet').resolve()}")
    print(f"scenario: {(args.out / 'scenario.toml').resolve()}")
    return 0


def _lay_overlays(args: argparse.Namespace) -> None:
    """--overlay FILE …: their keys go before --set's (each overlay checked on its own)."""
    paths = getattr(args, "overlays", None)
    if paths:
        from diffdrive.scenario.overlay import check_overlays

        spec = args.model if hasattr(args, "model") else args.scenario
        spec = spec[0] if isinstance(spec, list) else spec  # fit: the first --model
        args.overrides = [*check_overlays(spec, paths), *args.overrides]


COMMANDS = {"run": cmd_run, "record": cmd_record, "estimate": cmd_estimate, "fit": cmd_fit,
            "import": cmd_import,
            "demo": cmd_demo, "report": cmd_report,
            "montecarlo": cmd_montecarlo, "compare": cmd_compare, "study": cmd_study,
            "sweep": cmd_sweep, "tune": cmd_tune,
            "presets": cmd_presets, "show": cmd_show}


def _one_line_warnings() -> None:
    """Show a diffdrive warning (a log's skipped readings) as one line on stderr, others as
    before (inside ``warnings.catch_warnings``, which restores the hook)."""
    shown = warnings.showwarning

    def show(message: Warning | str, category: type[Warning], filename: str, lineno: int,
             file: Any = None, line: str | None = None) -> None:
        if issubclass(category, LogWarning):
            print(f"diffdrive: warning: {message}", file=sys.stderr)
        else:
            shown(message, category, filename, lineno, file, line)

    warnings.showwarning = show


#: the compiled loop's entry each command's first call compiles (docs/performance.md, cold start)
COMPILED_ENTRY = {**dict.fromkeys(("run", "montecarlo", "compare", "sweep", "tune", "record",
                                   "demo", "study"), "run_chunk"),
                  **dict.fromkeys(("estimate", "fit"), "replay_chunk")}


def _compiling_line(args: argparse.Namespace) -> None:
    """One line on stderr when the command's compiled loop is not in numba's cache yet: the
    first run on a machine compiles it for minutes, silently otherwise."""
    from diffdrive._jit import needs_compile
    from diffdrive.sim import loop

    name = COMPILED_ENTRY.get(args.command)
    if name is None or getattr(args, "quiet", False) or getattr(args, "json", False):
        return
    if args.command == "study" and args.name == "mrclam":
        name = "replay_chunk"
    if needs_compile(loop.__file__, name):
        print("diffdrive: compiling the loop for this machine: this happens once, and takes a "
              "few minutes; later runs start in seconds", file=sys.stderr, flush=True)


def _traceback(exc: BaseException) -> None:
    """``--debug``: the traceback of the error behind the one line, on stderr, through every
    exception it was raised from, also those a one-line error hides (``raise … from None``
    keeps them as the context; a user's component's own error is one of them)."""
    import traceback

    chain: list[BaseException] = []
    e: BaseException | None = exc
    while e is not None and all(e is not c for c in chain):
        chain.append(e)
        e = e.__cause__ or e.__context__
    for i, e in enumerate(reversed(chain)):
        if i:
            print("\nwhich led to:\n", file=sys.stderr)
        print("".join(traceback.format_exception(type(e), e, e.__traceback__, chain=False)),
              end="", file=sys.stderr)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``diffdrive`` console script."""
    debug = False

    def fail(exc: BaseException, line: str, code: int = 2) -> int:
        if debug:
            _traceback(exc)
        print(line, file=sys.stderr)
        return code

    try:
        args = build_parser().parse_args(argv)
        debug = bool(getattr(args, "debug", False))
        _lay_overlays(args)
        with warnings.catch_warnings(), _stop_on_signals(), \
                allowing(getattr(args, "allow_code", [])):
            warnings.simplefilter("ignore", category=RuntimeWarning)
            warnings.simplefilter("always", category=LogWarning)
            _one_line_warnings()
            _compiling_line(args)
            return COMMANDS[args.command](args)
    except (ScenarioError, UsageError, LogError) as exc:
        return fail(exc, f"diffdrive: error: {exc}")
    except BudgetError as exc:
        return fail(exc, f"diffdrive: refused: {exc}")
    except ComponentError as exc:  # a user's component that failed during the run
        return fail(exc, f"diffdrive: error: {exc}; no results were written"
                    + ("" if debug else " (--debug prints the traceback)"))
    except OutputExistsError as exc:
        what = "is in use by another run" if "in use" in str(exc) else "exists"
        where = str(exc).split(": in use")[0]
        return fail(exc, f"diffdrive: error: {where}: the output folder {what}; pass "
                    "--overwrite to replace it")
    except KeyboardInterrupt as exc:  # Ctrl-C, or SIGTERM / SIGHUP (Stopped)
        from diffdrive.sim.output import clear_pending_stop

        clear_pending_stop()
        signum = exc.signum if isinstance(exc, Stopped) else signal.SIGINT
        how = ("interrupted" if signum == signal.SIGINT
               else f"stopped by {signal.Signals(signum).name}")
        return fail(exc, f"diffdrive: {how}; no results were written", 128 + int(signum))
    except MissingExtra as exc:
        return fail(exc, f"diffdrive: error: {exc}")
    except MemoryError as exc:  # past the budget with --no-budget, or a machine busy elsewhere
        return fail(exc, "diffdrive: error: out of memory; no results were written", 1)
    except OSError as exc:  # e.g. an output folder that cannot be written
        return fail(exc, f"diffdrive: error: {exc.strerror or exc}: {exc.filename or ''}"
                    .rstrip(": "), 1)
    finally:
        release_claim()  # a run that stopped before writing gives its folder's name back


if __name__ == "__main__":
    sys.exit(main())
