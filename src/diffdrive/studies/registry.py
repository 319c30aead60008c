"""The named studies of ``diffdrive study NAME``.

A study has four steps, so that the CLI validates everything before any work and writes all
results atomically: ``prepare(args)`` (validate), ``run(prepared, args)``, ``write(folder,
result, figures) -> dict`` and ``text(result) -> str``. ``args.seed`` (``--seed``), when set,
is the base seed of the study's runs in place of its scenarios' own; ``figures=False``
(``--no-figures``) writes the numbers without the figures and the report.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from diffdrive.scenario import load_scenario
from diffdrive.sim.output import write_json
from diffdrive.studies.tables import text, write_table


class Study(Protocol):
    #: its runs go to --workers / --cluster (the others run in one process)
    distributed: bool
    #: it simulates, so --seed and --no-figures apply (mrclam replays recorded logs)
    simulates: bool

    def prepare(self, args: argparse.Namespace) -> Any: ...
    def run(self, prepared: Any, args: argparse.Namespace) -> Any: ...
    def write(self, folder: Path, result: Any, figures: bool = True) -> dict[str, Any]: ...
    def text(self, result: Any) -> str: ...


def seed_overrides(args: argparse.Namespace) -> list[str]:
    """``--seed S`` as the ``seed=S`` override of a study's scenarios (none without it)."""
    seed = getattr(args, "seed", None)
    return [] if seed is None else [f"seed={int(seed)}"]


class SpeedJumpStudy:
    """Peak |v_cmd|, peak torque and settling time against the initial error, both laws."""

    distributed = False
    simulates = True

    def prepare(self, args: argparse.Namespace) -> Any:
        load_scenario("speed-jump", args.overrides)  # validates the overrides
        return None

    def run(self, prepared: Any, args: argparse.Namespace) -> Any:
        from diffdrive.studies.speed_jump import run_speed_jump

        return run_speed_jump(overrides=[*args.overrides, *seed_overrides(args)])

    def write(self, folder: Path, result: Any, figures: bool = True) -> dict[str, Any]:
        from diffdrive.report import write_report
        from diffdrive.viz.study_figures import plot_overlaid_paths, plot_sweep

        header, rows = result.table()
        write_table(folder, "table", header, rows)
        c = result.scenario.controller
        v_d = result.scenario.reference.speed
        bio_peak = result.results["bioinspired"].metrics["max_abs_v_cmd"]
        conv_peak = result.results["backstepping"].metrics["max_abs_v_cmd"]
        doc = {
            "study": "speed-jump",
            "initial_error_m": result.errors.tolist(),
            "bound_B_plus_v_d": c.B + v_d,
            "bioinspired_within_bound": bool(np.all(bio_peak <= c.B + v_d)),
            "conventional_slope_per_m": float(np.polyfit(result.errors, conv_peak, 1)[0]),
            "laws": {law: {k: r.metrics[k].tolist() for k in
                           ("max_abs_v_cmd", "max_abs_torque", "settling_time_s",
                            "final_position_error_m")} for law, r in result.results.items()},
        }
        write_json(folder / "summary.json", doc)
        write_json(folder / "scenario.json", result.scenario.model_dump(mode="json"))
        if not figures:
            return doc
        figs = folder / "figures"
        figs.mkdir()
        e = result.errors
        plot_sweep(e, {law: r.metrics["max_abs_v_cmd"] for law, r in result.results.items()},
                   figs / "peak_v_cmd.png", "initial error e_D(0) [m]", "peak |v_cmd| [m/s]",
                   "speed jump: peak commanded speed", logy=True,
                   bound=(c.B + v_d, "B + v_d"))
        plot_sweep(e, {law: r.metrics["max_abs_torque"] for law, r in result.results.items()},
                   figs / "peak_torque.png", "initial error e_D(0) [m]", "peak |τ| [N m]",
                   "peak wheel torque", logy=True)
        plot_sweep(e, {law: r.metrics["settling_time_s"] for law, r in result.results.items()},
                   figs / "settling_time.png", "initial error e_D(0) [m]", "settling time [s]",
                   "settling time (position error < 5 cm for good)")
        j = len(e) // 2
        trs = {law: r.member_trajectory(j) for law, r in result.results.items()}
        tr0 = trs["bioinspired"]
        plot_overlaid_paths({law: (tr["x"], tr["y"], tr["theta"]) for law, tr in trs.items()},
                            (tr0["x_ref"], tr0["y_ref"]), figs / "paths.png",
                            f"initial error {e[j]:.2g} m")
        write_report(folder, title="Speed-jump study")
        return doc

    def text(self, result: Any) -> str:
        header, rows = result.table()
        return text(header, rows)


class PsetStudy:
    """The problem set's range-finder UKF (and EKF, PF, PCRLB) in five noise trials."""

    distributed = False
    simulates = True

    def prepare(self, args: argparse.Namespace) -> Any:
        if args.overrides:
            from diffdrive.scenario import ScenarioError

            raise ScenarioError("study pset-trials: --set is not supported; its numbers are "
                                "documented in docs/presets.md")
        return None

    animate = False

    def run(self, prepared: Any, args: argparse.Namespace) -> Any:
        from diffdrive.studies.pset import run_study
        from diffdrive.studies.pset_bound import PF_PARTICLES

        self.animate = bool(getattr(args, "animate", False))
        particles = getattr(args, "particles", None)
        if particles is not None and particles < 0:
            from diffdrive.scenario import ScenarioError

            raise ScenarioError(f"--particles must be 0 or more, got {particles}")
        return run_study(runs=args.runs or 50, seed=getattr(args, "seed", None),
                         particles=PF_PARTICLES if particles is None else particles)

    def write(self, folder: Path, result: Any, figures: bool = True) -> dict[str, Any]:
        from diffdrive.report import write_report
        from diffdrive.studies import pset_outputs

        summary, results = result
        write_json(folder / "summary.json", summary)
        pset_outputs.write(folder, summary, results, animation=self.animate and figures,
                           figures=figures)
        if figures:
            write_report(folder,
                         title="Problem-set trials: range-finder UKF, EKF, PF and the PCRLB")
        return {"summary": summary}

    def text(self, result: Any) -> str:
        from diffdrive.studies.pset_outputs import summary_text

        return summary_text(result[0])


PAPER_SCENARIOS = ("paper-straight-ukf", "paper-circle-ukf")
PAPER_VARY = ("controller.kinematic=backstepping,bioinspired", "estimation.enabled=false,true")
PAPER_LABELS = {"paper-straight-ukf": "Straight line", "paper-circle-ukf": "Circle"}
PAPER_METRICS = ("final_position_error_m", "rmse_position_error_m", "max_abs_v_cmd",
                 "max_abs_torque", "rmse_estimation_position_m", "nees_mean")


class PaperStudy:
    """The paper's experiment (Xu, Yang & Gadsden 2020): {backstepping, bioinspired} ×
    {true state, KF+UKF}, on the straight line and the circle, every variant on the same
    seeds and the same noise."""

    distributed = True
    simulates = True

    def prepare(self, args: argparse.Namespace) -> Any:
        from diffdrive.studies.compare import build_variants

        return {spec: build_variants(spec, PAPER_VARY, args.overrides)
                for spec in PAPER_SCENARIOS}

    def run(self, prepared: Any, args: argparse.Namespace) -> Any:
        from diffdrive.studies.compare import run_compare

        runs = args.runs or 20
        seed = getattr(args, "seed", None)
        return {spec: run_compare(variants, runs,
                                  variants[0].scenario.seed if seed is None else int(seed),
                                  executor=getattr(args, "executor", None),
                                  chunk=getattr(args, "chunk", None))
                for spec, variants in prepared.items()}

    def rows(self, result: Any) -> tuple[list[str], list[list[object]]]:
        from diffdrive.studies.compare import disturbances, feedback_label

        header = ["scenario", "law", "feedback", "plant noise"]
        for m in PAPER_METRICS:
            header += [f"{m} mean", f"{m} p95"]
        rows: list[list[object]] = []
        for spec, res in result.items():
            for v, mc in res:
                law = v.scenario.controller.kinematic
                # what ran: the feedback and the plant's noise, which stays on without the filter
                row: list[object] = [spec.removesuffix("-ukf"), law, feedback_label(v.scenario),
                                     disturbances(v.scenario)]
                for m in PAPER_METRICS:
                    d = mc.summary["metrics"].get(m)
                    row += [d["mean"], d["p95"]] if d else [float("nan")] * 2
                rows.append(row)
        return header, rows

    def write(self, folder: Path, result: Any, figures: bool = True) -> dict[str, Any]:
        from diffdrive.report import write_report
        from diffdrive.studies.compare import disturbances, feedback_label
        from diffdrive.studies.outputs import write_compare

        header, rows = self.rows(result)
        write_table(folder, "table", header, rows)
        scenarios: dict[str, Any] = {}
        for spec, res in result.items():
            sub = folder / spec.removesuffix("-ukf")
            sub.mkdir()
            write_compare(sub, res, spec, report=False, figures=figures)
            scn = res[0][0].scenario
            scenarios[spec] = {
                "label": PAPER_LABELS.get(spec, spec), "folder": sub.name,
                "bound_B_plus_v_d": scn.controller.B + scn.reference.speed,
                "disturbances": disturbances(scn),
                "variants": {v.label: {"law": v.scenario.controller.kinematic,
                                       "estimated": v.scenario.estimation.enabled,
                                       "feedback": feedback_label(v.scenario), **mc.summary}
                             for v, mc in res}}
        doc: dict[str, Any] = {"study": "paper", "scenarios": scenarios}
        write_json(folder / "summary.json", doc)
        if figures:
            write_report(folder,
                         title="Paper study: backstepping vs bioinspired, true state vs KF+UKF")
        return {"summary": doc}

    def text(self, result: Any) -> str:
        header, rows = self.rows(result)
        keep = [0, 1, 2, 3] + [i for i, h in enumerate(header) if h.endswith("mean")]
        return text([header[i] for i in keep], [[r[i] for i in keep] for r in rows])


class PlantGapStudy:
    """The same scenarios on the model plant and on MuJoCo, on common random numbers."""

    distributed = False
    simulates = True

    def prepare(self, args: argparse.Namespace) -> Any:
        from diffdrive.studies.plant_gap import case_scenarios

        return case_scenarios([*args.overrides, *seed_overrides(args)])

    def run(self, prepared: Any, args: argparse.Namespace) -> Any:
        from diffdrive.studies.plant_gap import run_plant_gap

        return run_plant_gap(args.runs or 5, prepared=prepared)

    def write(self, folder: Path, result: Any, figures: bool = True) -> dict[str, Any]:
        from diffdrive.report import write_report
        from diffdrive.studies.plant_gap import summary, table, write_figures

        write_table(folder, "table", *table(result))
        doc = summary(result)
        write_json(folder / "summary.json", doc)
        if figures:
            write_figures(folder, result)
            write_report(folder, title="Plant gap: the model plant against MuJoCo")
        return {"summary": doc}

    def text(self, result: Any) -> str:
        from diffdrive.studies.plant_gap import table

        return text(*table(result))


class MrclamStudy:
    """Real robots: noise fitted on one part of each robot's log (or one dataset), used on the
    rest (or another), scored against Vicon beside the FilterPy peer (studies/mrclam.py)."""

    distributed = False
    simulates = False  # it replays recorded logs: no seed, and its figures are its findings

    def prepare(self, args: argparse.Namespace) -> Any:
        from diffdrive.datasets.mrclam import MrclamError
        from diffdrive.studies.mrclam import ROBOTS, SPLIT_S, prepare

        data = list(getattr(args, "data", None) or [])
        robots = list(ROBOTS)
        if getattr(args, "robots", None):
            try:
                robots = [int(r) for r in args.robots.split(",") if r.strip()]
            except ValueError:
                raise ValueError(f"study mrclam: --robots {args.robots!r}: expected "
                                 "comma-separated robot numbers") from None
        split = SPLIT_S if getattr(args, "split", None) is None else float(args.split)
        try:
            import filterpy  # noqa: F401  (the peer)
        except ImportError:
            raise ValueError("study mrclam: the FilterPy peer needs filterpy; expected it "
                             "installed (pip install 'diffdrive[bench]')") from None
        try:
            prepare(data, robots, split)
        except MrclamError as exc:
            raise ValueError(str(exc)) from None
        return data, robots, split

    def run(self, prepared: Any, args: argparse.Namespace) -> Any:
        from diffdrive.studies.mrclam import run_study

        data, robots, split = prepared
        return run_study(data, robots, split)

    def write(self, folder: Path, result: Any, figures: bool = True) -> dict[str, Any]:
        from diffdrive.studies.mrclam import write

        return write(folder, result)  # figures: the CLI refuses --no-figures here

    def text(self, result: Any) -> str:
        from diffdrive.studies.mrclam import text

        return text(result)


STUDIES: dict[str, Study] = {"speed-jump": SpeedJumpStudy(), "pset-trials": PsetStudy(),
                             "paper": PaperStudy(), "plant-gap": PlantGapStudy(),
                             "mrclam": MrclamStudy()}
