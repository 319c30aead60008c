"""Scenario hygiene: input that would run but not as written is refused, in one line."""

from __future__ import annotations

import pytest

from diffdrive.cli import main
from diffdrive.scenario import ScenarioError, load_scenario

LINE = """
duration = 0.1
[robot]
initial_pose = [0.0, 3.0, 0.0]
[reference]
kind = "line"
start = [0.0, 4.0]
"""

# (name, TOML text, words the one-line message must hold: the key, the value, the remedy)
REFUSED = [
    # keys for a sensor that is off by default used to be dropped silently
    ("heading-keys-without-enabled", LINE + "[sensors.heading]\nsigma = 0.01\n",
     ["sensors.heading.sigma", "0.01", "sensors.heading.enabled = true"]),
    ("gyro-faults-without-enabled", LINE + "[sensors.gyro.faults]\ndropout_prob = 0.1\n",
     ["sensors.gyro.faults", "sensors.gyro.enabled = true"]),
    ("ranges-keys-without-enabled", LINE + "[sensors.ranges]\nmax_range = 4.0\n",
     ["sensors.ranges.max_range", "4.0", "sensors.ranges.enabled = true"]),
    # vertices beside a rectangle used to be ignored
    ("vertices-with-rectangle", LINE + '[arena]\nkind = "rectangle"\nwidth = 20.0\n'
     "height = 20.0\nvertices = [[0, 0], [1, 0], [1, 1]]\n",
     ["arena.vertices", "[[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]]", 'kind = "polygon"']),
    ("vertices-default-kind", LINE + "[arena]\nwidth = 20.0\nheight = 20.0\n"
     "vertices = [[0, 0], [1, 0], [1, 1]]\n", ["arena.vertices", 'kind = "polygon"']),
    # a start outside the walls used to run one step and exit 0 with "left_arena"
    ("start-outside-rectangle", LINE, ["robot.initial_pose", "(0, 3)", "0.5 x 0.75 m rectangle"]),
    ("start-outside-polygon", LINE + '[arena]\nkind = "polygon"\n'
     "vertices = [[0, 0], [1, 0], [1, 1]]\n", ["robot.initial_pose", "(0, 3)", "polygon"]),
]
REFUSED[5] = (REFUSED[5][0], LINE + "[arena]\n", REFUSED[5][2])


@pytest.mark.parametrize(("name", "text", "words"), REFUSED, ids=[r[0] for r in REFUSED])
def test_refused_in_one_line_naming_file_key_and_value(tmp_path, capsys, name, text, words):
    f = tmp_path / f"{name}.toml"
    f.write_text(text)
    out = tmp_path / "out"
    assert main(["run", str(f), "--out", str(out), "--quiet", "--no-figures"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert err.startswith(f"diffdrive: error: {f}: "), err
    for word in words:
        assert word in err, (word, err)
    assert not out.exists()


KIDNAP = LINE + "[[robot.faults.kidnap]]\n"
PF_ON = LINE + '[estimation]\nenabled = true\npose_filter = "pf"\n'
# (name, TOML text, words the one-line message must hold): the kidnap fault and augmented MCL
BAD_VALUES = [
    ("kidnap-negative-t", KIDNAP + "t = -1.0\ndx = 1.0\ndy = 0.0\n",
     ["robot.faults.kidnap.0.t", "-1.0", "greater than or equal to 0"]),
    ("kidnap-nan", KIDNAP + "t = 0.05\ndx = nan\ndy = 0.0\n",
     ["robot.faults.kidnap", "dx", "nan", "finite"]),
    ("kidnap-inf", KIDNAP + "t = 0.05\ndx = 0.0\ndy = inf\n",
     ["robot.faults.kidnap", "dy", "inf", "finite"]),
    ("kidnap-missing-dy", KIDNAP + "t = 0.05\ndx = 1.0\n",
     ["robot.faults.kidnap.0.dy", "missing"]),
    ("kidnap-after-the-run", KIDNAP + "t = 0.1\ndx = 1.0\ndy = 0.0\n",
     ["robot.faults.kidnap[0].t", "0.1", "0.09 s", "t ≤ duration − dt"]),
    ("kidnap-unknown-key", KIDNAP + "t = 0.05\ndx = 1.0\ndy = 0.0\ndz = 1.0\n",
     ["robot.faults.kidnap.0.dz"]),
    ("mcl-rates-inverted", PF_ON + "[estimation.pf]\nalpha_slow = 0.3\nalpha_fast = 0.01\n",
     ["alpha_slow = 0.3", "alpha_fast = 0.01", "0 < alpha_slow < alpha_fast < 1"]),
    ("mcl-one-rate", PF_ON + "[estimation.pf]\nalpha_fast = 0.3\n",
     ["alpha_slow = 0.0", "alpha_fast = 0.3", "or both 0"]),
    ("mcl-rate-one", PF_ON + "[estimation.pf]\nalpha_slow = 0.1\nalpha_fast = 1.0\n",
     ["estimation.pf.alpha_fast", "1.0", "less than 1"]),
    ("mcl-rate-negative", PF_ON + "[estimation.pf]\nalpha_slow = -0.1\nalpha_fast = 0.3\n",
     ["estimation.pf.alpha_slow", "-0.1", "greater than or equal to 0"]),
    ("mcl-nothing-to-draw-from", PF_ON.replace("[estimation]", "[sensors.pose]\nenabled = "
                                               "false\n[estimation]")
     + "[estimation.pf]\nalpha_slow = 0.01\nalpha_fast = 0.3\n",
     ["estimation.pf.alpha_fast = 0.3", "sensors.pose.enabled = true", "[arena]"]),
]


@pytest.mark.parametrize(("name", "text", "words"), BAD_VALUES, ids=[r[0] for r in BAD_VALUES])
def test_bad_kidnap_and_mcl_values_are_one_line(tmp_path, capsys, name, text, words):
    test_refused_in_one_line_naming_file_key_and_value(tmp_path, capsys, name, text, words)


@pytest.mark.parametrize("sets", [
    ["sensors.heading.enabled=true", "sensors.heading.sigma=0.01"],
    ["sensors.heading.enabled=false", "sensors.heading.sigma=0.01"],  # off on purpose
    ["sensors.pose.sigma_xy=0.1"],                                    # on by default
    ["arena.width=20", "arena.height=20"],
    ["arena.kind=polygon", "arena.vertices=[[-1, 2], [5, 2], [5, 5], [-1, 5]]"],
    ["arena.width=2", "arena.height=2", "arena.center=[0, 3.9]"],     # start 0.1 m from a wall
])
def test_the_same_keys_written_as_meant_load(sets):
    """They load, and each key holds the value it was given (TOML-parsed, as --set reads it)."""
    from diffdrive.scenario.loader import parse_value

    dumped = load_scenario("paper-straight", sets).model_dump()
    for kv in sets:
        key, raw = kv.split("=", 1)
        got = dumped
        for part in key.split("."):
            got = got[part]
        assert _lists(got) == parse_value(raw), (key, got)


def _lists(v: object) -> object:
    """Tuples as lists, as TOML writes arrays."""
    return [_lists(x) for x in v] if isinstance(v, tuple | list) else v


def test_a_dumped_scenario_validates_again():
    """A scenario with every key written out (scenario.json) passes these checks again: sensors
    explicitly off, arenas of both kinds."""
    from diffdrive.scenario import Scenario

    for name in ("paper-straight", "every-feature", "pset-trial-5"):
        s = load_scenario(name)
        assert Scenario.model_validate(s.model_dump()) == s


def test_the_sensor_check_covers_override_sources():
    with pytest.raises(ScenarioError, match=r"sensors\.wheel_rates\.sigma = 0\.1 is set"):
        load_scenario("paper-straight", ["sensors.wheel_rates.sigma=0.1"])
