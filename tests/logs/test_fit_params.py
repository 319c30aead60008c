"""fit's [fit] table and fitted_params.toml: the model names what to fit; the fitted keys alone,
laid over the model with --overlay, are the fitted scenario."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import pytest

from diffdrive.cli import main
from diffdrive.scenario import ScenarioError, load_scenario, preset_text

PARAMS = ["sensors.ranges.sigma_rel", "sensors.heading.sigma"]


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    from diffdrive.logs import write_csv
    from diffdrive.logs.record import record_log

    d = tmp_path_factory.mktemp("fitparams")
    model = d / "model.toml"
    model.write_text(preset_text("pset-trial-5").replace("duration = ", "duration = 4.0\n#", 1)
                     + f"\n[fit]\nparams = {json.dumps(PARAMS)}\n")
    scn = load_scenario(str(model))
    assert scn.duration == 4.0 and scn.fit is not None
    log = write_csv(record_log(scn), d / "l.csv")
    return model, log


def test_fit_learns_the_model_s_fit_params_and_writes_them_alone(
        files: tuple[Path, Path], tmp_path: Path) -> None:
    model, log = files
    out = tmp_path / "fit"
    assert main(["fit", str(log), "--model", str(model), "--out", str(out), "--quiet"]) == 0
    doc = json.loads((out / "summary.json").read_text())
    assert list(doc["params"]) == PARAMS
    params = tomllib.loads((out / "fitted_params.toml").read_text())
    assert params == {"sensors": {"ranges": {"sigma_rel": doc["fitted_toml_values"][PARAMS[0]]},
                                  "heading": {"sigma": doc["fitted_toml_values"][PARAMS[1]]}}}
    # the model with the fitted keys over it is the fitted scenario, key for key
    laid = load_scenario(str(model), [f"{k}={v!r}" for k, v in (
        ("sensors.ranges.sigma_rel", params["sensors"]["ranges"]["sigma_rel"]),
        ("sensors.heading.sigma", params["sensors"]["heading"]["sigma"]))])
    fitted = load_scenario(str(out / "fitted.toml"))
    assert laid.model_dump() == fitted.model_dump()
    # and so through --overlay: estimate with the overlay equals estimate with fitted.toml
    for name, argv in (("a", ["--model", str(model), "--overlay", str(out / "fitted_params.toml")]),
                       ("b", ["--model", str(out / "fitted.toml")])):
        assert main(["estimate", str(log), *argv, "--out", str(tmp_path / name),
                     "--no-figures", "--quiet"]) == 0
    a, b = (json.loads((tmp_path / n / "summary.json").read_text()) for n in "ab")
    assert a["log_likelihood"] == b["log_likelihood"] == doc["after"][0]["log_likelihood"]


def test_params_given_override_the_table(files: tuple[Path, Path], tmp_path: Path) -> None:
    model, log = files
    out = tmp_path / "fit"
    assert main(["fit", str(log), "--model", str(model), "--params", PARAMS[0], "--out",
                 str(out), "--quiet"]) == 0
    assert list(json.loads((out / "summary.json").read_text())["params"]) == PARAMS[:1]
    assert tomllib.loads((out / "fitted_params.toml").read_text()).keys() == {"sensors"}


def test_no_params_and_bad_params_are_one_line(files: tuple[Path, Path], tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    model, log = files
    assert main(["fit", str(log), "--model", "pset-trial-5", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--params not given and pset-trial-5 has no [fit] params" \
        in err
    bad = tmp_path / "bad.toml"
    bad.write_text(model.read_text().replace('"sensors.heading.sigma"', '"robot.mass"'))
    assert main(["fit", str(log), "--model", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert f"{bad}: key 'fit.params' = 'robot.mass': expected one of" in err
    assert not (tmp_path / "o").exists()
    twice = tmp_path / "twice.toml"
    twice.write_text(model.read_text().replace('"sensors.heading.sigma"',
                                               '"sensors.ranges.sigma_rel"'))
    with pytest.raises(ScenarioError, match="key 'fit.params' = .*each parameter once"):
        load_scenario(str(twice))
