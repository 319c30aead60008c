"""The Parquet log: the CSV's columns and header, exact round trip, the same estimates, bad
logs get the CSV reader's one-line errors and exit 2."""

from pathlib import Path

import numpy as np
import pytest

from diffdrive.cli import main
from diffdrive.logs import Log, LogError, read, read_csv, write, write_csv
from diffdrive.logs.estimate import estimate_log
from diffdrive.logs.record import record_log
from diffdrive.scenario import load_scenario

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")

ARGS = ["duration=3.0"]


@pytest.fixture(scope="module")
def csv_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("csv") / "l.csv"
    return write_csv(record_log(load_scenario("pset-trial-5", ARGS)), path)


def assert_same_log(a: Log, b: Log) -> None:
    assert (a.mode, a.dt) == (b.mode, b.dt)
    ca, cb = a.columns(), b.columns()
    assert [(n, u) for n, u, _ in ca] == [(n, u) for n, u, _ in cb]
    for (n, _, x), (_, _, y) in zip(ca, cb, strict=True):
        assert x.dtype == y.dtype == np.float64, n
        assert np.array_equal(x, y, equal_nan=True), n


def test_csv_parquet_round_trip_is_bit_identical(csv_log: Path, tmp_path: Path) -> None:
    a = read_csv(csv_log)
    path = write(a, tmp_path / "l.parquet")
    assert pq.read_metadata(path).metadata[b"diffdrive.version"] == b"1"
    b = read(path)
    assert_same_log(a, b)
    assert b.source == str(path)
    # blank cells are nulls (not NaN values) in the file
    t = pq.read_table(path)
    assert t.column("heading.theta").null_count == 1  # row 0: no reading yet
    assert t.schema.field("t").type == pa.float64()
    assert t.schema.metadata[b"diffdrive.unit.u_left"] == b"rad/s"
    # and back to CSV: the same text
    assert write_csv(b, tmp_path / "back.csv").read_text() == csv_log.read_text()


def test_parquet_and_csv_give_identical_estimates(csv_log: Path, tmp_path: Path) -> None:
    s = load_scenario("pset-trial-5", ARGS)
    a = read_csv(csv_log)
    b = read(write(a, tmp_path / "l.parquet"))
    ea, eb = estimate_log(a, s), estimate_log(b, s)
    for f in ("x", "P", "xs", "Ps", "nees"):
        assert np.array_equal(getattr(ea, f), getattr(eb, f), equal_nan=True), f
    assert ea.summary["log_likelihood"] == eb.summary["log_likelihood"]


def _rewrite(good: Path, dst: Path, meta: dict[bytes, bytes | None] | None = None,
             rename: tuple[str, str] | None = None, swap_t: int | None = None) -> Path:
    """A copy of ``good`` with metadata keys set (None: removed), a column renamed, or the
    time of rows swap_t and swap_t − 1 swapped."""
    t = pq.read_table(good)
    md = dict(t.schema.metadata)
    for k, v in (meta or {}).items():
        if v is None:
            md.pop(k)
        else:
            md[k] = v
    if rename is not None:
        t = t.rename_columns([rename[1] if n == rename[0] else n for n in t.column_names])
        md[b"diffdrive.unit." + rename[1].encode()] = md[b"diffdrive.unit." + rename[0].encode()]
    if swap_t is not None:
        tt = t.column("t").to_numpy().copy()
        tt[[swap_t - 1, swap_t]] = tt[[swap_t, swap_t - 1]]
        t = t.set_column(0, "t", pa.array(tt))
    pq.write_table(t.replace_schema_metadata(md), dst)
    return dst


def _retype(good: Path, dst: Path, name: str) -> Path:
    """A copy of ``good`` with column ``name`` as strings."""
    t = pq.read_table(good)
    i = t.column_names.index(name)
    t = t.set_column(i, name, t.column(name).cast(pa.string()))
    pq.write_table(t, dst)
    return dst


def test_bad_parquet_logs_one_line_exit_2(csv_log: Path, tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    good = write(read_csv(csv_log), tmp_path / "good.parquet")
    t5 = repr(float(pq.read_table(good).column("t")[5].as_py()))
    not_parquet = tmp_path / "text.parquet"
    not_parquet.write_text(csv_log.read_text())
    cases = [
        (_rewrite(good, tmp_path / "nometa.parquet", {b"diffdrive.format": None}),
         "key 'diffdrive.format' = None in the schema metadata", "expected 'diffdrive-log'"),
        (_rewrite(good, tmp_path / "nover.parquet", {b"diffdrive.version": None}),
         "key 'diffdrive.version': log version '(none)'", "expected 1"),
        (_rewrite(good, tmp_path / "v.parquet", {b"diffdrive.version": b"7"}),
         "key 'diffdrive.version': log version '7'", "expected 1"),
        (_rewrite(good, tmp_path / "u.parquet", {b"diffdrive.unit.u_left": b"rpm"}),
         "column 'u_left': unit 'rpm'", "expected 'rad/s'"),
        (_rewrite(good, tmp_path / "nounit.parquet", {b"diffdrive.unit.ranges.1": None}),
         "column 'ranges.1': key 'diffdrive.unit.ranges.1' missing", "expected its unit"),
        (_rewrite(good, tmp_path / "t.parquet", swap_t=5),
         f"column 't', row 5: {repr(float(pq.read_table(good).column('t')[4].as_py()))} "
         f"after {t5}", "expected increasing time"),
        (_rewrite(good, tmp_path / "col.parquet", rename=("heading.theta", "compass.theta")),
         "column 'compass.theta': unknown column", "docs/logs.md"),
        (_rewrite(good, tmp_path / "mode.parquet", {b"diffdrive.mode": b"hover"}),
         "key 'diffdrive.mode': mode='hover'", "expected kinematic or dynamic"),
        (_retype(good, tmp_path / "str.parquet", "ranges.0"),
         "column 'ranges.0': type string", "expected float64"),
        (not_parquet, "not a Parquet file", "expected a version-1 Parquet log"),
        (tmp_path / "absent.parquet", "cannot read the log", "No such file"),
    ]
    for path, where, what in cases:
        with pytest.raises(LogError) as exc:
            read(path)
        assert str(exc.value).startswith(f"{path}: ") and where in str(exc.value), exc.value
        assert main(["estimate", str(path), "--model", "pset-trial-5",
                     "--out", str(tmp_path / "o")]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and str(path) in err, err
        assert where in err and what in err, err
        assert not (tmp_path / "o").exists()


def test_a_truncated_parquet_file_is_one_line(csv_log: Path, tmp_path: Path) -> None:
    good = write(read_csv(csv_log), tmp_path / "good.parquet")
    cut = tmp_path / "cut.parquet"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(LogError, match="not a Parquet file") as exc:
        read(cut)
    assert len(str(exc.value).splitlines()) == 1


def test_record_parquet_and_estimate_fit_accept_it(tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    args = ["pset-trial-5", "--set", "duration=1.0"]
    assert main(["record", *args, "--out", str(tmp_path / "a.parquet")]) == 0
    assert main(["record", *args, "--out", str(tmp_path / "b.parquet"),
                 "--format", "parquet"]) == 0
    assert main(["record", *args, "--out", str(tmp_path / "c.csv")]) == 0
    a, b, c = (read(tmp_path / n) for n in ("a.parquet", "b.parquet", "c.csv"))
    assert_same_log(a, c)
    assert_same_log(b, c)
    capsys.readouterr()
    # the suffix decides how a log is read: a mismatched name is refused before the run
    assert main(["record", *args, "--out", str(tmp_path / "d.csv"), "--format", "parquet"]) == 2
    assert main(["record", *args, "--out", str(tmp_path / "d.parquet"), "--format", "csv"]) == 2
    err = capsys.readouterr().err
    assert "expected a name ending in .parquet for --format parquet, and only then" in err
    assert not (tmp_path / "d.csv").exists() and not (tmp_path / "d.parquet").exists()
    p = str(tmp_path / "a.parquet")
    assert main(["estimate", p, "--model", "pset-trial-5", "--set", "duration=1.0",
                 "--out", str(tmp_path / "e"), "--no-figures", "--quiet"]) == 0
    assert (tmp_path / "e" / "estimates.csv").is_file()
    assert main(["fit", p, "--model", "pset-trial-5", "--set", "duration=1.0",
                 "--params", "sensors.heading.sigma", "--out", str(tmp_path / "f"),
                 "--quiet"]) == 0
    assert (tmp_path / "f" / "fitted.toml").is_file()


def test_a_negative_range_in_parquet_is_a_counted_skip(csv_log: Path, tmp_path: Path) -> None:
    """The Parquet reader screens the readings as the CSV reader does (one implementation)."""
    from diffdrive.logs.format import LogWarning

    log = read_csv(csv_log)
    k = int(np.flatnonzero(np.isfinite(log.readings["ranges"][:, 1]))[0])
    log.readings["ranges"][k, 1] = -1.0
    path = write(log, tmp_path / "neg.parquet")
    with pytest.warns(LogWarning, match=rf"{path}: column 'ranges.1': 1 reading skipped"):
        back = read(path)
    assert back.skipped == {"ranges.1": 1} and np.isnan(back.readings["ranges"][k, 1])
