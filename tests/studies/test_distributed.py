"""The chunked runner: identical results in-process and on Dask, faults, bad options.

The clusters are started here and shut down after the tests that use them. Worker processes
import diffdrive and load the compiled loop from numba's cache (filled by the test process).
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from diffdrive.cli import main
from diffdrive.scenario import load_scenario
from diffdrive.sim.engine import simulate
from diffdrive.sim.noise import derive_seeds
from diffdrive.studies import distributed as dist
from diffdrive.studies.distributed import BatchSpec, DaskExecutor, run_batches, run_members

distributed = pytest.importorskip("distributed")

MC = ["montecarlo", "paper-straight-ukf", "--runs", "30", "--set", "duration=1", "--quiet",
      "--keep", "3"]
COMPARE = ["compare", "paper-straight-ukf", "--vary",
           "controller.kinematic=backstepping,bioinspired", "--runs", "4", "--set", "duration=1",
           "--quiet"]
SWEEP = ["sweep", "paper-straight", "--grid", "controller.C2=0.5,2", "--grid",
         "robot.initial_pose[1]=3:1:3", "--runs", "9", "--set", "duration=1", "--quiet"]


@pytest.fixture(scope="module")
def cluster():
    """Two worker processes, one thread each, on this machine."""
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=":0") as lc:
        yield lc


def _files(folder: Path, name: str) -> bytes:
    return (folder / name).read_bytes()


def test_chunks_in_process_equal_one_batch_bit_for_bit():
    scn = load_scenario("paper-straight-ukf", ["duration=1"])
    seeds = derive_seeds(3, 40)
    ref = simulate(scn, seeds=seeds, keep=0)
    for chunk in (1, 7, 40):
        m = run_members(scn, seeds, chunk=chunk)
        assert m.metrics.keys() == ref.metrics.keys()
        for k, v in ref.metrics.items():
            assert np.array_equal(v, m.metrics[k], equal_nan=True), (chunk, k)
        assert list(m.status) == list(ref.status)


def test_head_chunk_does_not_depend_on_the_chunking():
    """Envelope and consistency come from runs 0 … H−1 in one chunk, whatever ``chunk`` is."""
    scn = load_scenario("paper-straight-ukf", ["duration=0.5"])
    seeds = derive_seeds(0, 30)
    a = run_members(scn, seeds, chunk=4, keep=2, envelope=True).head
    b = run_members(scn, seeds, chunk=1000, keep=2, envelope=True).head
    assert a is not None and b is not None and a.n == b.n == 30
    assert np.array_equal(a.extras["envelope"], b.extras["envelope"], equal_nan=True)


@pytest.mark.slow
def test_montecarlo_and_sweep_runs_csv_identical_on_two_workers_and_one_with_chunk_7(
        tmp_path, cluster, monkeypatch):
    monkeypatch.setattr(dist, "HEAD_RUNS", 8)  # a head chunk and chunks after it, at 30 runs
    addr = cluster.scheduler_address
    for cmd, files in ((MC, ("runs.csv", "summary.json")), (SWEEP, ("runs.csv", "sweep.csv")),
                       (COMPARE, ("table.csv",))):
        name = cmd[0]
        assert main([*cmd, "--out", str(tmp_path / f"{name}-1")]) == 0
        assert main([*cmd, "--out", str(tmp_path / f"{name}-2"), "--cluster", addr,
                     "--chunk", "4"]) == 0
        if name != "compare":  # compare: variants one after another on the same cluster
            assert main([*cmd, "--out", str(tmp_path / f"{name}-3"), "--workers", "1",
                         "--chunk", "7"]) == 0
        for f in files:
            one = _files(tmp_path / f"{name}-1", f)
            assert one == _files(tmp_path / f"{name}-2", f), (name, f)
            if name != "compare":
                assert one == _files(tmp_path / f"{name}-3", f), (name, f)
    rows = (tmp_path / "sweep-1" / "runs.csv").read_text().splitlines()
    assert len(rows) == 1 + 2 * 3 * 9  # points × runs, in point order
    assert rows[1].startswith("0,0,") and rows[-1].startswith("5,8,")


def _dies_once(scn, chunk, threads=None):
    """A worker that dies (the process exits) the first time it runs chunk 2."""
    marker = Path(os.environ["DIFFDRIVE_TEST_MARKER"])
    if chunk.index == 2 and not marker.exists():
        marker.write_text("died")
        os._exit(1)
    return _REAL_RUN_CHUNK(scn, chunk, threads)


_REAL_RUN_CHUNK = dist.run_chunk


@pytest.mark.slow
def test_a_worker_killed_mid_run_leaves_a_complete_result(tmp_path, monkeypatch):
    import cloudpickle

    marker = tmp_path / "marker"
    monkeypatch.setenv("DIFFDRIVE_TEST_MARKER", str(marker))
    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    scn = load_scenario("paper-straight", ["duration=0.5"])
    seeds = derive_seeds(1, 24)
    ref = simulate(scn, seeds=seeds, keep=0)
    monkeypatch.setattr(dist, "run_chunk", _dies_once)
    try:
        with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                      dashboard_address=":0") as lc, \
                distributed.Client(lc) as client:
            m = run_members(scn, seeds, chunk=4, executor=DaskExecutor(client))
    finally:
        cloudpickle.unregister_pickle_by_value(sys.modules[__name__])
    assert marker.read_text() == "died"  # a worker did die
    assert not m.failures and list(m.status) == ["ok"] * 24
    for k, v in ref.metrics.items():
        assert np.array_equal(v, m.metrics[k], equal_nan=True), k


def test_a_chunk_that_raises_is_named_and_the_other_runs_are_kept(tmp_path, monkeypatch,
                                                                   capsys):
    calls: dict[int, int] = {}

    def flaky(scn, chunk, threads=None):
        calls[chunk.index] = calls.get(chunk.index, 0) + 1
        if chunk.index == 1:  # always: fails twice
            raise ValueError("injected fault")
        if chunk.index == 3 and calls[3] == 1:  # once: the retry succeeds
            raise ValueError("transient")
        return _REAL_RUN_CHUNK(scn, chunk, threads)

    monkeypatch.setattr(dist, "run_chunk", flaky)
    scn = load_scenario("paper-straight", ["duration=0.5"])
    seeds = derive_seeds(0, 30)
    ref = simulate(scn, seeds=seeds, keep=0)
    with distributed.LocalCluster(n_workers=2, processes=False, dashboard_address=":0") as lc, \
            distributed.Client(lc) as client:
        (m,) = run_batches([BatchSpec(scn, seeds)], DaskExecutor(client), chunk=7)
    assert [f.label for f in m.failures] == ["chunk 1 (runs 7–13)"]
    assert "injected fault" in m.failures[0].error
    assert list(m.status[7:14]) == ["error"] * 7
    keep = np.r_[0:7, 14:30]
    assert list(m.status[keep]) == ["ok"] * len(keep)
    for k, v in ref.metrics.items():
        assert np.array_equal(v[keep], m.metrics[k][keep], equal_nan=True), k
        assert np.isnan(m.metrics[k][7:14]).all()

    # the command line: results written, one line per failed chunk naming it, exit code 1
    calls.clear()
    out = tmp_path / "sw"
    rc = main(["sweep", "paper-straight", "--grid", "controller.C2=1,2", "--runs", "30",
               "--set", "duration=0.5", "--chunk", "7", "--quiet", "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and err == [f"diffdrive: error: controller.C2={c}: chunk 1 (runs 7–13) "
                               "failed twice: ValueError: injected fault; its runs have status "
                               "'error'" for c in (1, 2)]
    rows = (out / "runs.csv").read_text().splitlines()
    assert len(rows) == 61 and sum(",error," in r for r in rows) == 14
    assert "Failed chunks" in (out / "findings.md").read_text()


def test_interrupt_cancels_and_writes_nothing(tmp_path, monkeypatch, capsys):
    def interrupted(scn, chunk, threads=None):
        if chunk.batch == 2:  # the third point: two points' rows are in runs.csv by then
            raise KeyboardInterrupt
        return _REAL_RUN_CHUNK(scn, chunk, threads)

    monkeypatch.setattr(dist, "run_chunk", interrupted)
    out = tmp_path / "sw"
    rc = main([*SWEEP, "--chunk", "5", "--out", str(out)])
    assert rc == 130 and "interrupted" in capsys.readouterr().err
    # no results folder and no temporary one; only the checkpoint a rerun resumes from
    assert not out.exists() and [p.name for p in tmp_path.iterdir()] == [".sw.sweep-partial"]


@pytest.mark.parametrize("extra, key", [
    (["--workers", "0"], "--workers 0"),
    (["--chunk", "-3"], "--chunk -3"),
    (["--cluster", "localhost"], "--cluster 'localhost'"),
    (["--workers", "2", "--cluster", "tcp://h:1"], "--workers and --cluster"),
])
def test_bad_distributed_options_are_one_line_exit_2(tmp_path, capsys, extra, key):
    for cmd in (MC, SWEEP):
        assert main([*cmd, "--out", str(tmp_path / "x"), *extra]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and key in err[0], err
    assert not (tmp_path / "x").exists()


def test_missing_dask_is_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)  # import raises ImportError
    assert main([*MC, "--workers", "2", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["diffdrive: error: distributed is not installed: "
                   "pip install 'diffdrive[dask]'"]
    assert not (tmp_path / "x").exists()


def test_ctrl_c_on_the_client_cancels_the_futures(cluster):
    scn = load_scenario("paper-straight", ["duration=0.5"])

    def progress(done: int, total: int) -> None:
        if done == 2:
            raise KeyboardInterrupt

    with distributed.Client(cluster) as client:
        with pytest.raises(KeyboardInterrupt):
            run_batches([BatchSpec(scn, derive_seeds(0, 40))], DaskExecutor(client), chunk=2,
                        progress=progress)
        # nothing of the run is left running or held on the cluster
        def ours(dask_scheduler):
            return [str(k) for k in dask_scheduler.tasks if str(k).startswith("diffdrive-")]

        for _ in range(50):
            if not client.run_on_scheduler(ours):
                break
            time.sleep(0.1)
        assert client.run_on_scheduler(ours) == []


def test_compare_variants_go_through_the_runner_unchanged(tmp_path, monkeypatch):
    monkeypatch.setattr(dist, "HEAD_RUNS", 5)  # the head is the 20 kept runs, 10 more in chunks
    seen: list[int] = []
    real = dist.run_chunk

    def counted(scn, chunk, threads=None):
        seen.append(len(chunk.seeds))
        return real(scn, chunk, threads)

    monkeypatch.setattr(dist, "run_chunk", counted)
    cmd = ["compare", "paper-straight-ukf", "--vary", "estimation.pose_filter=ukf,ekf",
           "--runs", "30", "--set", "duration=0.5", "--quiet"]
    assert main([*cmd, "--out", str(tmp_path / "a")]) == 0
    assert main([*cmd, "--out", str(tmp_path / "b"), "--chunk", "3"]) == 0
    assert _files(tmp_path / "a", "table.csv") == _files(tmp_path / "b", "table.csv")
    assert seen == [20, 10] * 2 + [20, 3, 3, 3, 1] * 2
