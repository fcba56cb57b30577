"""One evaluation path: ``run``, ``campaign`` and the conformance kit calibrate with the same function
(masfdi.evaluation.calibration), so on the same spec and seeds they set the same thresholds, with the margin rule
and with a false-alarm target (the order-statistic rule) alike; and the engines of the registry agree."""
from __future__ import annotations

import numpy as np
import pytest

from masfdi.evaluation.calibration import calibrate
from masfdi.campaign.runner import run_campaign
from masfdi.conformance.kit import export_kit
from masfdi.design.synthesis import design_network
from masfdi.engines.reference import numpy_arguments
from masfdi.engines.registry import check_engine, cosimulate
from masfdi.errors import InputError
from masfdi.network import run_parameters
from masfdi.model.spec import parse_spec
from masfdi.jobs.workflow import run_scenario

SEEDS = 4   # enough for the order-statistic rule at the target below (3 runs)


def small_spec(target: bool):
    rng = np.random.default_rng(11)

    def agent(i, n, neighbors):
        M = rng.standard_normal((n, n))
        A = M - (max(np.linalg.eigvals(M).real.max(), 0.0) + 1.0) * np.eye(n)
        return {"id": i, "neighbors": neighbors, "A": A.tolist(), "B": rng.standard_normal((n, 1)).tolist(),
                "C": rng.standard_normal((1, n)).tolist(), "Bf": rng.standard_normal((n, 1)).tolist(),
                "Bd": (0.3 * rng.standard_normal((n, 1))).tolist(), "Df": [[0.0]],
                "Dd": (0.3 * rng.standard_normal((1, 1))).tolist(), "x0": [0.1] * n, "u": [0.5]}

    data = {"name": "small", "simulation": {"step": 0.01, "stop_time": 8.0, "seed": 3},
            "evaluation": {"t_skip": 2.0, "tail": 1.0},
            "agents": [agent(1, 1, [2]), agent(2, 2, [1, 3]), agent(3, 1, [2])],
            "faults": [{"agent": 2, "kind": "actuator", "amplitude": 1.0, "start": 4.0, "stop": 6.0}]}
    if target:
        data["evaluation"].update(threshold_rule="order-statistic", false_alarm_rate=0.3, false_alarm_confidence=0.6)
    return parse_spec(data, "small.toml")


@pytest.mark.slow
@pytest.mark.parametrize("target", [False, True], ids=["margin", "false-alarm-target"])
def test_run_campaign_and_conformance_set_the_same_thresholds(target, tmp_path):
    spec = small_spec(target)
    report = run_scenario(spec, "actuator", tmp_path / "run", seeds=SEEDS, plots=False, backend="native")
    ran = {int(i): v for i, v in report["thresholds"].items()}
    design = design_network(spec.for_scenario("actuator"))
    campaign = run_campaign(spec, tmp_path / "campaign", scenario="actuator", seeds=SEEDS, amplitudes=(1.0,),
                            engine="fmpy", backend="native", workers=1, design=design, plots=False)
    assert {int(i): v for i, v in campaign.summary["thresholds"].items()} == ran   # same FMUs: bit for bit
    numpy_campaign = run_campaign(spec, tmp_path / "campaign_np", scenario="actuator", seeds=SEEDS,
                                  amplitudes=(1.0,), engine="numpy", workers=1, design=design, plots=False)
    kit = export_kit(design, tmp_path / "kit", seeds=SEEDS, stop_time=8.0)
    for thresholds in ({int(i): v for i, v in numpy_campaign.summary["thresholds"].items()}, kit.thresholds):
        assert thresholds.keys() == ran.keys()
        for i in ran:  # the numpy reference equals the FMUs to rounding
            assert thresholds[i] == pytest.approx(ran[i], rel=1e-9, abs=0)
    rule = report["calibration"]["threshold_rule"]
    assert rule == ("order-statistic" if target else "margin") and rule in kit.threshold_source + campaign.summary["thresholds_from"]


def test_the_calibration_validates_on_its_own_maxima(paper_design):
    """False alarms are counted from the maxima of the validation runs: a run has one at J_th exactly when
    its maximum is above J_th."""
    cal = calibrate(paper_design("actuator"), 3, engine="batch", validate=True, workers=1)
    assert len(cal.seeds) == len(cal.validation_seeds) == 3 and not set(cal.seeds) & set(cal.validation_seeds)
    for i, c in cal.choices.items():
        assert c.threshold == pytest.approx(1.2 * cal.maxima[i].max())
        assert cal.false_alarm_runs[i] == int(np.sum(cal.validation_maxima[i] > c.threshold))
    assert cal.false_alarm_rate == sum(cal.false_alarm_runs.values()) / 12


def test_numpy_engine_takes_the_fmus_run_parameters_and_refuses_the_rest(paper_design):
    design = paper_design("actuator")
    params = run_parameters(design, seed=9, thresholds={1: 0.1, 2: 0.2, 3: 0.3, 4: 0.4},
                            fault_amplitudes={1: np.array([2.5])})
    args = numpy_arguments(design, params)
    assert args["seed"] == 9 and args["thresholds"] == {1: 0.1, 2: 0.2, 3: 0.3, 4: 0.4}
    assert [float(v[0]) for v in args["fault_amplitudes"].values()] == [0.0, 2.5, 0.0]
    res = cosimulate("numpy", design=design, parameters=params, stop_time=1.0, record=[("agent1_observer", "J[1]")])
    assert list(res.signals) == ["agent1_observer.J[1]"]
    with pytest.raises(InputError, match="agent1_observer.window: the numpy reference cannot set this"):
        numpy_arguments(design, {"agent1_observer": {"window": 2.0}})
    with pytest.raises(InputError, match="draws every agent's noise from one seed"):
        numpy_arguments(design, {"agent1_plant": {"noise_seed": 1}, "agent2_plant": {"noise_seed": 2}})
    with pytest.raises(InputError, match="--engine: warp: unknown engine; expected one of fmpy, libcosim, numpy"):
        check_engine("warp")
