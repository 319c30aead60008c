"""The top-level API, ``import diffdrive as dd``: thin names over the package's own functions.

    scn = dd.load("paper-straight-ukf", set=["controller.C2=4"])
    res = dd.simulate(scn)                      # a Result; res.to_dataframe(), res.metrics_frame()
    mc = dd.montecarlo(scn, runs=200, seed=7)   # mc.result, mc.summary
    results = dd.compare("paper-straight-ukf", vary=["estimation.pose_filter=ukf,ekf"], runs=50)
    dd.presets()                                # the shipped presets' names

Each name is the function the CLI calls (no second implementation): ``dd.simulate`` is
:func:`diffdrive.sim.engine.simulate`, ``dd.montecarlo`` is
:func:`diffdrive.studies.montecarlo.run_montecarlo`, ``dd.presets`` is
:func:`diffdrive.scenario.preset_names`; ``dd.load`` and ``dd.compare`` only rename arguments.
``import diffdrive`` itself stays light: this module is imported on first use of one of them.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

from diffdrive.scenario.loader import ScenarioError, load_scenario
from diffdrive.scenario.loader import preset_names as presets
from diffdrive.scenario.schema import Scenario
from diffdrive.sim.engine import Result, simulate
from diffdrive.studies.compare import Variant, build_variants, run_compare
from diffdrive.studies.montecarlo import MonteCarlo
from diffdrive.studies.montecarlo import run_montecarlo as montecarlo

__all__ = ["MonteCarlo", "Result", "Scenario", "ScenarioError", "Variant", "compare", "load",
           "montecarlo", "presets", "simulate"]


def _overrides(set: Sequence[str] | str | None) -> list[str]:
    # a lone "key=value" is one override, not a sequence of one-character ones
    return [set] if isinstance(set, str) else list(set or [])


def load(spec: str | Path, set: Sequence[str] | str | None = None) -> Scenario:  # noqa: A002
    """A validated scenario from a preset name or a TOML file, with ``key.path=value``
    overrides (the CLI's ``--set``), e.g. ``set=["controller.C2=4", "duration=20"]``.

    Raises :class:`ScenarioError` with the one-line message the CLI prints.
    """
    return load_scenario(str(spec), _overrides(set))


def compare(spec: str | Path, vary: Sequence[str] | str, runs: int = 20, seed: int | None = None,
            set: Sequence[str] | str | None = None,  # noqa: A002
            progress: Callable[[str], Callable[[int], None] | None] | None = None
            ) -> list[tuple[Variant, MonteCarlo]]:
    """Every combination of the varied values, run on the same seeds (``diffdrive compare``).

    Args:
        spec: a preset name or a TOML file.
        vary: ``"key.path=a,b[,c]"`` items, e.g. ``["estimation.pose_filter=ukf,ekf"]``.
        runs: runs per variant.
        seed: the base seed of the derived per-run seeds; default the scenario's.
        set: overrides applied to every variant.
        progress: called with a variant's label, returns that variant's progress callback.
    Returns:
        one (variant, Monte Carlo batch) pair per combination, in order.
    """
    variants = build_variants(str(spec), _overrides(vary), _overrides(set))
    base = variants[0].scenario.seed if seed is None else seed
    return run_compare(variants, runs, base, progress=progress)
