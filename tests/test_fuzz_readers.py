"""Fuzzed readers: the paper's spec and a built network.json, each changed at one place Hypothesis picks
(a value replaced by any JSON or TOML value, a field removed, an unknown one added, an entry of a list
dropped or repeated). Every result is accepted, or refused with an InputError each of whose lines is
``file: field: problem``; never another exception (a traceback at the command line)."""
from __future__ import annotations

import json
import os
import re
import shutil
import tomllib
from importlib import resources
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from masfdi.errors import InputError
from masfdi.model.spec import parse_spec

# A small budget, the same examples every run (derandomized): the file runs in seconds in the suite.
# MASFDI_FUZZ_EXAMPLES=2000 hunts with fresh examples.
_HUNT = int(os.environ.get("MASFDI_FUZZ_EXAMPLES", "0"))
FUZZ = settings(max_examples=_HUNT or 40, deadline=None, derandomize=not _HUNT, database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])

# Values a file may hold where another was meant: every JSON and TOML kind, and the edges of each.
SCALARS = st.one_of(
    st.none(), st.booleans(),
    st.integers(), st.sampled_from([0, -1, 1, 2 ** 31 - 1, 2 ** 31, -2 ** 31 - 1, 2 ** 63, 10 ** 30]),
    st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([0.0, -0.0, 1e-300, 1e300, 5e-324]),
    st.text(max_size=12), st.sampled_from(["", " ", "\0", "~nosuchuser/x.fmu", "../x", "agent1_plant", "u[1]"]),
)
VALUES = st.recursive(SCALARS, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                       st.dictionaries(st.text(max_size=6), inner, max_size=3)),
                      max_leaves=8)


def mutated(data, draw):
    """``data`` (a copy) changed at one place: walk down from the top, at each container either go on into
    one of its entries or change that entry."""
    data = json.loads(json.dumps(data))
    node = data
    while True:
        keys = list(node) if isinstance(node, dict) else list(range(len(node)))
        if not keys:
            action = "add"
        else:
            key = draw(st.sampled_from(keys))
            child = node[key]
            if isinstance(child, (dict, list)) and child and draw(st.integers(0, 3)) > 0:
                node = child
                continue
            action = draw(st.sampled_from(["replace", "replace", "delete", "add", "repeat"]))
        if action == "replace":
            node[key] = draw(VALUES)
        elif action == "delete":
            del node[key]
        elif action == "add":
            if isinstance(node, dict):
                node[draw(st.text(max_size=8))] = draw(VALUES)
            else:
                node.append(draw(VALUES))
        elif isinstance(node, list):
            node.insert(key, json.loads(json.dumps(node[key])))
        else:
            node[key] = [node[key], node[key]]
        return data


def assert_one_line_per_problem(exc: InputError, source: str) -> None:
    lines = str(exc).splitlines()
    assert lines and lines == exc.problems, str(exc)
    for line in lines:
        # file: field: problem, the field never empty (a line the user can act on)
        assert line.startswith(f"{source}: "), line
        field, sep, problem = line[len(source) + 2:].partition(": ")
        assert sep and field.strip() and problem.strip(), line


# --------------------------------------------------------------------------- the spec

PAPER = tomllib.loads(resources.files("masfdi").joinpath("data/paper.toml").read_text(encoding="utf-8"))


@FUZZ
@given(st.data())
def test_a_mutated_spec_is_accepted_or_refused_in_file_field_problem_lines(data):
    spec_data = mutated(PAPER, data.draw)
    try:
        spec = parse_spec(spec_data, "paper.toml")
        for scenario in ("actuator", "sensor"):
            spec.for_scenario(scenario)
    except InputError as exc:
        assert_one_line_per_problem(exc, "paper.toml")
        assert len(exc.problems) == 1, str(exc)   # the spec reader stops at its first problem


def test_the_spec_fuzz_reaches_the_refusals():
    """Not a vacuous property: a mutation the strategy makes is refused in the form asserted above."""
    with pytest.raises(InputError) as err:
        parse_spec({**PAPER, "evaluation": {**PAPER["evaluation"], "window": [1.0]}}, "paper.toml")
    assert_one_line_per_problem(err.value, "paper.toml")
    with pytest.raises(AssertionError):
        assert_one_line_per_problem(InputError.collected(["paper.toml: a line without a field"]), "paper.toml")
    # a key a file may hold (empty, or a control character) still gives one line that names a field
    assert_one_line_per_problem(InputError("paper.toml", "", "x"), "paper.toml")
    assert str(InputError("paper.toml", "simulation.\r", "a\nb")) == "paper.toml: simulation.\\r: a\\nb"
    # found by the network fuzz: a key "\x1e" (a line break to str.splitlines) in a validator's collected lines
    assert str(InputError.collected(["n.json: parameters.p.\x1e: bad"])).splitlines() == ["n.json: parameters.p.\\x1e: bad"]


# --------------------------------------------------------------------------- network.json

@pytest.fixture(scope="module")
def fuzz_network(built_network, tmp_path_factory):
    """A copy of the built paper network, whose network.json each example rewrites (its FMUs stay)."""
    folder = Path(shutil.copytree(built_network("actuator"), tmp_path_factory.mktemp("fuzz") / "net"))
    return folder, json.loads((folder / "network.json").read_text())


class Accepted(Exception):
    """Every check of masfdi cosim passed: the co-simulation would start."""


@FUZZ
@given(st.data())
def test_a_mutated_network_json_is_accepted_or_refused_in_file_field_problem_lines(fuzz_network, tmp_path,
                                                                                   monkeypatch, data):
    """read_network, then the checks masfdi cosim makes of the FMUs' model descriptions, the step grid and
    the parameters against network.json (the co-simulation itself is not run: ``Accepted``)."""
    from masfdi.jobs import cosim

    monkeypatch.setattr(cosim, "_cosimulate", lambda *a, **k: (_ for _ in ()).throw(Accepted()))
    folder, original = fuzz_network
    where = str(folder / "network.json")
    (folder / "network.json").write_text(json.dumps(mutated(original, data.draw)))
    out = tmp_path / "out"
    shutil.rmtree(out, ignore_errors=True)
    try:
        cosim.cosimulate(folder, out, out_option="--out")
    except Accepted:
        return
    except InputError as exc:
        sources = {line.split(": ", 1)[0] for line in exc.problems}
        assert_one_line_per_problem(exc, where if sources == {where} else next(iter(sources)))
        # what a refusal names: network.json itself, or one of its FMUs
        assert all(s == where or re.match(rf"^{re.escape(str(folder))}/.+\.fmu$", s) for s in sources), str(exc)
