"""A design file is checked before it is trusted: one line naming the file, the field and the problem."""
import json

import numpy as np
import pytest

from masfdi.design.synthesis import load_design, save_design
from masfdi.errors import DesignFileError


@pytest.fixture(scope="module")
def saved(paper_design, tmp_path_factory):
    path = tmp_path_factory.mktemp("design") / "d.json"
    save_design(paper_design("actuator"), path)
    return json.loads(path.read_text())


def _broken(tmp_path, data):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data) if not isinstance(data, bytes) else "")
    if isinstance(data, bytes):
        path.write_bytes(data)
    return path


def _edit(saved, fn):
    data = json.loads(json.dumps(saved))
    fn(data)
    return data


def _set_gain(k, value, key="gain"):
    def fn(d):
        d["agents"][k][key] = value
    return fn


CASES = [
    ("binary", b"\x89PNG\r\n\x1a\n\x00\xff", r"\(file\): is not a readable design file"),
    ("no spec", lambda d: d.pop("spec"), r"spec: missing"),
    ("no scenario", lambda d: d.pop("scenario"), r"scenario: missing"),
    ("no agents", lambda d: d.pop("agents"), r"agents: missing"),
    ("unknown scenario", lambda d: d.update(scenario="thermal"), r"scenario: unknown scenario 'thermal'"),
    ("no L0", lambda d: d["agents"][1].pop("L0"), r"agents\[1\]\.L0: missing"),
    ("gain abc", _set_gain(0, "abc"), r"agents\[0\]\.gain: must be a matrix of numbers|expected shape 11x6"),
    ("gain of strings", _set_gain(0, [["abc"] * 6] * 11), r"agents\[0\]\.gain: must be a matrix of numbers"),
    ("gain NaN", _set_gain(2, [[float("nan")] * 4] * 8), r"agents\[2\]\.gain: has NaN or infinite entries"),
    ("two of four agents", lambda d: d.update(agents=d["agents"][:2]),
     r"agents: has designs for agents \[1, 2\], but its spec has agents \[1, 2, 3, 4\]"),
    ("bad spec inside", lambda d: d["spec"]["agents"][0].update(A=[[1.0, 2.0]]), r"spec\.agents\[0\]\.A: must be square"),
]


@pytest.mark.parametrize("label, change, words", CASES, ids=[c[0] for c in CASES])
def test_malformed_design_files(saved, tmp_path, label, change, words):
    data = change if isinstance(change, bytes) else _edit(saved, change)
    path = _broken(tmp_path, data)
    with pytest.raises(DesignFileError, match=words) as err:
        load_design(path)
    assert str(err.value).startswith(f"{path}: ") and "\n" not in str(err.value)


def test_a_gain_scaled_into_instability_is_refused(saved, tmp_path):
    L = np.array(saved["agents"][0]["gain"]) * -1e6   # the observer A - L C̄ then has huge positive modes
    path = _broken(tmp_path, _edit(saved, _set_gain(0, L.tolist())))
    with pytest.raises(DesignFileError, match=r"agents\[0\]\.gain: the observer of agent 1 with this gain is unstable"):
        load_design(path)


def test_a_saved_design_loads_back_equal(paper_design, saved, tmp_path):
    path = _broken(tmp_path, saved)
    back, original = load_design(path), paper_design("actuator")
    assert back.spec.scenario == "actuator"
    for a, b in zip(back.agents, original.agents):
        assert np.array_equal(a.L, b.L) and np.array_equal(a.L0, b.L0) and a.model.members == b.model.members


@pytest.mark.slow
def test_the_design_cache_gives_the_design_byte_for_byte(tmp_path, monkeypatch):
    """$MASFDI_DESIGN_CACHE (the test suite sets it): a cached design is the fresh one, byte for byte in its
    file and in its summary, carries the caller's spec (its messages name the user's file); another spec
    misses; a damaged entry is designed again and replaced."""
    import json
    from dataclasses import replace
    from masfdi.design.synthesis import CACHE_VARIABLE, design_network, design_summary, save_design
    from test_one_path import small_spec   # three agents of order 1 and 2: three designs in seconds
    monkeypatch.setenv(CACHE_VARIABLE, str(tmp_path / "cache"))
    spec = replace(small_spec(False), source="mine.toml").for_scenario("sensor")
    fresh = design_network(spec)
    (entry,) = (tmp_path / "cache").iterdir()
    cached = design_network(spec)
    assert cached.spec is spec and cached.spec.source == "mine.toml"
    assert save_design(cached, tmp_path / "a.json").read_bytes() == save_design(fresh, tmp_path / "b.json").read_bytes()
    assert json.dumps(design_summary(cached)) == json.dumps(design_summary(fresh))
    other = replace(spec, design=replace(spec.design, noise_weight=2.0))
    assert save_design(design_network(other), tmp_path / "o.json").read_bytes() != (tmp_path / "b.json").read_bytes()
    assert len(list((tmp_path / "cache").iterdir())) == 2
    entry.write_text("{ damaged")
    again = design_network(spec)
    assert save_design(again, tmp_path / "c.json").read_bytes() == (tmp_path / "b.json").read_bytes()
    assert json.loads(entry.read_text())["format"]
