"""The spec format: the embedded default, the presets and every bad-input case."""
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from masfdi.model.spec import SpecError, default_spec, load_spec, parse_spec, spec_to_dict

GOOD = textwrap.dedent("""
    name = "pair"
    [[agents]]
    id = 1
    neighbors = [2]
    A = [[-1.0]]
    B = [[1.0]]
    C = [[1.0]]
    Bf = [[1.0]]
    Bd = [[0.1]]
    Df = [[0.0]]
    Dd = [[0.1]]
    [[agents]]
    id = 2
    neighbors = [1]
    A = [[-2.0]]
    B = [[1.0]]
    C = [[1.0]]
    Bf = [[1.0]]
    Bd = [[0.1]]
    Df = [[0.0]]
    Dd = [[0.1]]
    [[faults]]
    agent = 1
    kind = "actuator"
    amplitude = 0.5
    start = 6.0
    stop = 7.0
""")


def write(tmp_path, text, name="net.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_default_is_the_paper_network():
    spec = default_spec()
    assert spec.ids == (1, 2, 3, 4)
    assert [a.neighbors for a in spec.agents] == [(2, 3, 4), (1, 3), (1, 2), (1,)]
    assert [a.n for a in spec.agents] == [2, 2, 4, 3]
    assert [float(a.u[0]) for a in spec.agents] == [0.1, 0.5, 1.0, -1.0]
    np.testing.assert_array_equal(spec.agent(3).A[3], [-2, -10, -13, -9])
    act = spec.for_scenario("actuator")
    assert [(f.agent, f.amplitude[0], f.start, f.stop) for f in act.faults] == [
        (1, -0.25, 10.0, 20.0), (4, 0.5, 30.0, 40.0), (3, 0.15, 60.0, 70.0)]


def test_presets():
    spec = default_spec()
    act, sen, given = (spec.for_scenario(s) for s in ("actuator", "sensor", "as-given"))
    for a, b, c, orig in zip(act.agents, sen.agents, given.agents, spec.agents):
        np.testing.assert_array_equal(a.Bf, orig.B)
        assert not a.Df.any() and not a.Dd.any()
        assert not b.Bf.any()
        np.testing.assert_array_equal(b.Df, np.eye(orig.ny))
        np.testing.assert_array_equal(b.Dd, orig.Dd)
        np.testing.assert_array_equal(c.Df, orig.Df)
    assert {f.kind for f in sen.faults} == {"sensor"}
    # as-given: the paper's faults once each, not once per kind
    assert [(f.agent, f.start) for f in given.faults] == [(1, 10.0), (4, 30.0), (3, 60.0)]


def test_round_trip_through_dict():
    spec = default_spec().for_scenario("sensor")
    again = parse_spec(spec_to_dict(spec), "again")
    for a, b in zip(spec.agents, again.agents):
        for key in ("A", "B", "C", "Bf", "Bd", "Df", "Dd", "x0", "u"):
            np.testing.assert_array_equal(getattr(a, key), getattr(b, key))
    assert again.faults == spec.faults


def test_good_file_loads(tmp_path):
    spec = load_spec(write(tmp_path, GOOD))
    assert spec.name == "pair" and spec.ids == (1, 2)
    assert spec.simulation.step == 0.01  # default


BAD = [
    ("missing agents", GOOD.split("[[agents]]")[0], "agents: missing"),
    ("unknown top-level field", "colour = 1\n" + GOOD, "colour: unknown field"),
    ("unknown agent field", GOOD.replace("id = 1\n", "id = 1\nE = [[1.0]]\n", 1), r"agents\[0\]\.E: unknown field"),
    ("missing matrix", GOOD.replace("Bd = [[0.1]]\n", "", 1), r"agents\[0\]\.Bd: missing"),
    ("non-square A", GOOD.replace("A = [[-1.0]]", "A = [[-1.0, 0.0]]", 1), r"agents\[0\]\.A: must be square"),
    ("B rows mismatch", GOOD.replace("B = [[1.0]]", "B = [[1.0], [2.0]]", 1), r"agents\[0\]\.B: expected shape 1x1 but found 2x1"),
    ("ragged matrix", GOOD.replace("A = [[-1.0]]", "A = [[-1.0], [1.0, 2.0]]", 1), r"agents\[0\]\.A: rows have different"),
    ("non-numeric entry", GOOD.replace("C = [[1.0]]", 'C = [["one"]]', 1), r"agents\[0\]\.C: entries must be finite numbers"),
    ("neighbour not an agent", GOOD.replace("neighbors = [2]", "neighbors = [2, 7]", 1), r"agents\[0\]\.neighbors: neighbour 7 is not an agent"),
    ("self-loop", GOOD.replace("neighbors = [2]", "neighbors = [2, 1]", 1), r"agents\[0\]\.neighbors: agent 1 lists itself"),
    ("isolated agent", GOOD.replace("neighbors = [2]", "neighbors = []", 1), r"agents\[0\]\.neighbors: agent 1 is isolated"),
    ("duplicate id", GOOD.replace("id = 2\nneighbors = [1]", "id = 1\nneighbors = [2]"), r"agents\[1\]\.id: agent id 1 is used twice"),
    ("fault of unknown agent", GOOD.replace("agent = 1", "agent = 9"), r"faults\[0\]\.agent: agent 9 is not in the network"),
    ("fault kind", GOOD.replace('kind = "actuator"', 'kind = "process"'), r"faults\[0\]\.kind: must be one of"),
    ("fault stop before start", GOOD.replace("stop = 7.0", "stop = 5.5"), r"faults\[0\]\.stop: must be after start"),
    ("negative seed", GOOD + "[simulation]\nseed = -1\n", r"simulation\.seed: must be in \[0, 2147463\]"),
    ("seed whose calibration seeds overflow int32", GOOD + "[simulation]\nseed = 2147484\n",
     r"simulation\.seed: must be in \[0, 2147463\].*32-bit"),
    ("window longer than the run", GOOD + "[simulation]\nstop_time = 10.0\n[evaluation]\nwindow = 10.0\n",
     r"evaluation\.window: 10 s is not shorter than the run"),
    ("fault before t_skip", GOOD.replace("start = 6.0", "start = 1.0"),
     r"faults\[0\]\.start: 1 s is before evaluation\.t_skip \(5 s\)"),
    ("huge fault amplitude", GOOD.replace("amplitude = 0.5", "amplitude = 1e200"), r"faults\[0\]\.amplitude: must be at most 1e\+12"),
    ("huge initial state", GOOD.replace("Dd = [[0.1]]\n", "Dd = [[0.1]]\nx0 = [1e300]\n", 1), r"agents\[0\]\.x0: entries must be at most"),
    ("violently unstable plant", GOOD.replace("A = [[-1.0]]", "A = [[5.0]]", 1),
     r"agents\[0\]\.A: agent 1's plant is unstable and grows by e\^400"),
    ("negative step", GOOD + "[simulation]\nstep = -0.1\n", r"simulation\.step: must be > 0"),
    ("window not a multiple of the step", GOOD + "[evaluation]\nwindow = 0.015\n", r"evaluation\.window: must be a whole multiple"),
    ("not TOML", "agents = [[[", r"\(file\): is not valid TOML"),
]


@pytest.mark.parametrize("label,text,message", BAD, ids=[b[0] for b in BAD])
def test_bad_input_names_file_field_problem(tmp_path, label, text, message):
    path = write(tmp_path, text)
    with pytest.raises(SpecError, match=message) as err:
        load_spec(path)
    assert str(err.value).startswith(str(path) + ": ")
    assert "\n" not in str(err.value)


def test_asymmetric_graph(tmp_path):
    text = GOOD.replace("neighbors = [1]", "neighbors = [1, 3]").replace(
        "[[faults]]", textwrap.dedent("""
        [[agents]]
        id = 3
        neighbors = [1]
        A = [[-1.0]]
        B = [[1.0]]
        C = [[1.0]]
        Bf = [[1.0]]
        Bd = [[0.1]]
        Df = [[0.0]]
        Dd = [[0.1]]
        [[faults]]"""))
    with pytest.raises(SpecError, match="not symmetric"):
        load_spec(write(tmp_path, text))


def test_missing_file(tmp_path):
    with pytest.raises(SpecError, match="no such file"):
        load_spec(tmp_path / "nope.toml")


def test_cli_bad_input_is_one_line_exit_2(tmp_path):
    path = write(tmp_path, GOOD.replace("A = [[-1.0]]", "A = [[-1.0, 0.0]]", 1))
    proc = subprocess.run([sys.executable, "-m", "masfdi", "design", str(path)], capture_output=True, text=True,
                          cwd=tmp_path)
    assert proc.returncode == 2
    assert proc.stdout == ""
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and str(path) in lines[0] and "agents[0].A" in lines[0]
    assert not list(tmp_path.glob("design_*.json"))  # nothing half-written
