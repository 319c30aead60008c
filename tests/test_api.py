"""The top level, ``import diffdrive as dd``: light to import, and the package's own functions."""

from __future__ import annotations

import subprocess
import sys

import pytest

import diffdrive as dd


def test_import_diffdrive_is_light_and_loads_the_api_on_first_use():
    code = ("import sys, diffdrive as dd\n"
            "heavy = ('numba', 'matplotlib', 'pandas', 'scipy', 'pydantic')\n"
            "assert not [m for m in heavy if m in sys.modules], sys.modules.keys()\n"
            "assert 'load' in dir(dd)\n"
            "dd.load('paper-straight')\n"
            "assert 'numba' in sys.modules and 'matplotlib' not in sys.modules\n")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_the_names_are_the_package_s_functions():
    from diffdrive.scenario import preset_names
    from diffdrive.sim.engine import Result, simulate
    from diffdrive.studies.montecarlo import run_montecarlo

    assert dd.simulate is simulate and dd.montecarlo is run_montecarlo
    assert dd.presets is preset_names and dd.Result is Result
    with pytest.raises(AttributeError, match="no attribute 'simulat'"):
        dd.simulat  # noqa: B018


def test_load_takes_overrides_like_set():
    from diffdrive.scenario import load_scenario

    sets = ["controller.C2=4", "duration=2"]
    assert dd.load("paper-straight", set=sets) == load_scenario("paper-straight", sets)
    assert dd.load("paper-straight", set="duration=2").duration == 2.0  # one override
    with pytest.raises(dd.ScenarioError, match="robot.m"):
        dd.load("paper-straight", set=["robot.mass=3"])


def test_compare_runs_the_variants_on_the_same_seeds():
    pairs = dd.compare("paper-straight", vary=["controller.kinematic=bioinspired,backstepping"],
                       runs=3, set=["duration=0.5"])
    assert [v.label for v, _ in pairs] == ["bioinspired", "backstepping"]
    (_, a), (_, b) = pairs
    assert a.result.seeds == b.result.seeds and a.seed == 0  # the scenario's seed
    assert a.result.scenario.duration == 0.5
    assert (a.result.metrics["max_abs_v_cmd"] != b.result.metrics["max_abs_v_cmd"]).all()
