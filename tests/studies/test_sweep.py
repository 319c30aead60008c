"""Sweeps: the grid syntax, common random numbers, theory's convergence boundary, outputs."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from diffdrive.cli import main
from diffdrive.scenario import ScenarioError, load_scenario
from diffdrive.sim.engine import simulate
from diffdrive.sim.noise import derive_seeds
from diffdrive.studies.objective import Objective, ObjectiveError
from diffdrive.studies.sweep import boundary, build_points, parse_grid, run_sweep


def test_grid_syntax():
    assert parse_grid("controller.C2=1:4:4").values == (1.0, 2.0, 3.0, 4.0)
    log = parse_grid("controller.C2=0.1..10:3:log")
    assert np.allclose(log.values, (0.1, 1.0, 10.0)) and log.log
    assert parse_grid("controller.kinematic=backstepping,bioinspired").values == (
        "backstepping", "bioinspired")
    assert parse_grid("robot.initial_pose[1]=3,2.5").values == (3, 2.5)
    for bad in ("controller.C2", "controller.C2=1:2", "controller.C2=1:2:1",
                "controller.C2=-1..2:3:log", "C2 x=1,2", "controller.C2=5"):
        with pytest.raises(ScenarioError, match="--grid"):
            parse_grid(bad)


def test_points_set_list_elements_and_validate_up_front():
    pts = build_points("paper-straight", [parse_grid("robot.initial_pose[1]=3,2"),
                                          parse_grid("robot.initial_pose[2]=0,0.5")], [])
    assert [list(p.scenario.robot.initial_pose) for p in pts] == [
        [0, 3, 0], [0, 3, 0.5], [0, 2, 0], [0, 2, 0.5]]
    with pytest.raises(ScenarioError, match="kinematic"):
        build_points("paper-straight", [parse_grid("controller.kinematic=backstepping,nope")],
                     [])


def test_points_share_seeds_and_rows_equal_single_runs(tmp_path):
    """Common random numbers: point p's run i is simulate(point p, seed_i) alone."""
    axes = [parse_grid("controller.C2=1,3")]
    sw = run_sweep("paper-straight", axes, ["duration=1"], runs=5, seed=4,
                   runs_path=tmp_path / "runs.csv", chunk=2)
    seeds = derive_seeds(4, 5)
    with (tmp_path / "runs.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    for p, c2 in enumerate((1, 3)):
        ref = simulate(load_scenario("paper-straight", ["duration=1", f"controller.C2={c2}"]),
                       seeds=seeds[2:3], keep=0)
        row = rows[p * 5 + 2]
        assert int(row["seed"]) == seeds[2]
        assert float(row["final_position_error_m"]) == ref.metrics["final_position_error_m"][0]
    vals = [r["value"] for r in sw.rows]
    assert vals == [Objective.parse("p95:final_position_error_m")(
        {"final_position_error_m": np.array([float(r["final_position_error_m"])
                                             for r in rows[p * 5:(p + 1) * 5]])},
        np.array(["ok"] * 5)) for p in range(2)]


def test_convergence_boundary_moves_as_theory_says():
    """On paper-straight, a larger C2 (the lateral-error gain of ω) converges from larger
    lateral errors: the lowest start y (the line is y = 4) from which half of the runs settle
    within the 10 s does not rise with C2, and it falls over the grid."""
    c2 = (0.25, 0.5, 1.0, 2.0)
    ys = (3.75, 3.5, 3.0, 2.0, 0.0, -4.0, -12.0)
    axes = [parse_grid("controller.C2=" + ",".join(map(str, c2))),
            parse_grid("robot.initial_pose[1]=" + ",".join(map(str, ys)))]
    sw = run_sweep("paper-straight", axes, [], runs=4)
    bnd = boundary(sw)
    lowest = [b[0] if b else np.inf for b in bnd]  # the largest lateral error that converges
    assert all(a >= b for a, b in zip(lowest, lowest[1:], strict=False)), lowest
    assert lowest[0] > lowest[-1]
    # and the region converged is connected from the line outwards at every C2
    conv = sw.grid("converged") >= 0.5
    for row in conv:
        assert not np.any(np.diff(row.astype(int)) > 0), conv


def test_sweep_cli_one_key_outputs(tmp_path, capsys):
    out = tmp_path / "sw"
    assert main(["sweep", "paper-straight", "--grid", "controller.C2=0.5..4:4:log", "--runs",
                 "6", "--set", "duration=2", "--metric", "rmse_position_error_m", "--stat",
                 "mean", "--out", str(out), "--quiet", "--format", "parquet"]) == 0
    assert "rmse_position_error_m" in capsys.readouterr().out
    s = json.loads((out / "summary.json").read_text())
    assert s["points"] == 4 and s["metric"] == "rmse_position_error_m" and s["stat"] == "mean"
    assert {p.name for p in out.iterdir()} >= {"sweep.csv", "runs.parquet", "report.html",
                                               "findings.md", "figures"}
    assert (out / "figures" / "rmse_position_error_m.png").exists()
    import pyarrow.parquet as pq

    t = pq.read_table(out / "runs.parquet")
    assert t.num_rows == 24 and t.column("point").to_pylist() == [i // 6 for i in range(24)]
    assert t.column("seed").to_pylist()[:6] == derive_seeds(0, 6)
    assert set(t.column("status").to_pylist()) == {"ok"}


@pytest.mark.parametrize("extra, key", [
    (["--grid", "controller.C2=1:2"], "--grid"),
    (["--grid", "controller.C2=1,2", "--metric", "nope"], "--metric 'nope'"),
    (["--grid", "controller.C2=1,2", "--stat", "p99"], "--stat 'p99'"),
    (["--grid", "controller.C2=1,2", "--runs", "0"], "--runs 0"),
    (["--grid", "controller.C2=1,2", "--grid", "controller.C2=3,4"], "given twice"),
    (["--grid", "controller.nope=1,2"], "nope"),
])
def test_sweep_bad_input_is_one_line_exit_2(tmp_path, capsys, extra, key):
    assert main(["sweep", "paper-straight", *extra, "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and key in err[0], err
    assert not (tmp_path / "x").exists()


def test_objective_expressions():
    m = {"a": np.array([1.0, 2.0, 3.0, np.nan]), "b": np.array([10.0, 20.0, 30.0, 40.0])}
    st = np.array(["ok", "ok", "ok", "diverged"])
    assert Objective.parse("max:a + 0.5*mean:b")(m, st) == 3.0 + 12.5
    assert Objective.parse("(p50:a - 1) ** 2 + failed")(m, st) == 1.0 + 0.25
    for bad in ("p99:a", "__import__('os')", "mean:a +", "abs(mean:a)", "mean:zz"):
        with pytest.raises(ObjectiveError):
            Objective.parse(bad, m)


def test_an_interrupted_sweep_resumes_from_its_completed_points(tmp_path, monkeypatch, capsys):
    from diffdrive.studies import distributed as dist

    # one point per chunk: points otherwise share a batch (the loop's parameters per member)
    # and a checkpoint holds the points of a completed batch
    cmd = ["sweep", "paper-straight", "--grid", "controller.C2=0.5,1,2,4", "--runs", "5",
           "--set", "duration=1", "--quiet", "--chunk", "5"]
    assert main([*cmd, "--out", str(tmp_path / "whole")]) == 0
    assert main([*cmd[:-2], "--out", str(tmp_path / "batched")]) == 0
    for f in ("runs.csv", "sweep.csv"):  # the same results either way
        assert (tmp_path / "batched" / f).read_bytes() == (tmp_path / "whole" / f).read_bytes()
    real = dist.run_chunk
    ran: list[float] = []

    def stop_at_third(scn, chunk, threads=None):
        if scn.controller.C2 == 2 and not ran:
            raise KeyboardInterrupt
        return real(scn, chunk, threads)

    out = tmp_path / "resumed"
    monkeypatch.setattr(dist, "run_chunk", stop_at_third)
    assert main([*cmd, "--out", str(out)]) == 130
    assert not out.exists() and (tmp_path / ".resumed.sweep-partial").is_dir()

    def counted(scn, chunk, threads=None):
        ran.append(scn.controller.C2)
        return real(scn, chunk, threads)

    monkeypatch.setattr(dist, "run_chunk", counted)
    assert main([*cmd, "--out", str(out)]) == 0
    assert ran == [2.0, 4.0]  # the two completed points were not run again
    for f in ("runs.csv", "sweep.csv"):
        assert (out / f).read_bytes() == (tmp_path / "whole" / f).read_bytes()
    assert not (tmp_path / ".resumed.sweep-partial").exists()
    # a checkpoint of another sweep is refused, not mixed in
    (tmp_path / ".other.sweep-partial").mkdir()
    (tmp_path / ".other.sweep-partial" / "setup.sha256").write_text("x")
    capsys.readouterr()
    assert main([*cmd, "--out", str(tmp_path / "other")]) == 2
    assert "checkpoint of a different sweep" in capsys.readouterr().err
