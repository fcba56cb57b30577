"""One step-grid rule (masfdi.runtime.first_step) for every "from t0 on" of a run.

The reference, the pythonfmu FMUs and the native FMUs arm their flags at t_skip, switch a fault
pulse on at its start and off at its stop, on the same step, also when those times and the RMS
window are not whole numbers of steps: then the three agree to 1e-10 and their flags are identical.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from masfdi.build_fmus.builder import build_network
from masfdi.network import run_parameters
from masfdi.orchestrator.master import run_network
from masfdi.runtime import first_step, window_samples
from masfdi.engines.reference import simulate
from native_support import need_compiler

H = 0.01
STOP = 16.0
THRESHOLDS = {1: 0.012, 2: 0.007, 3: 0.008, 4: 0.008}


def test_first_step_is_the_first_grid_point_at_or_after_t0():
    assert first_step(0.0, H) == 0
    assert first_step(5.0, H) == 500            # on the grid
    assert first_step(5.0 + 1e-13, H) == 500    # on the grid, within rounding
    assert first_step(5.004, H) == 501          # off the grid: the next grid point
    assert first_step(4.996, H) == 500
    assert first_step(-1.0, H) == 0
    # k*h for the k found has reached t0 (up to the tolerance), k - 1 has not
    for t0 in np.linspace(0.0, 3.0, 301) + 0.0037:
        k = first_step(t0, H)
        assert k * H >= t0 - 1e-9 * max(1.0, t0 / H) * H and (k - 1) * H < t0
    assert window_samples(1.005, H) == 100 and window_samples(1.006, H) == 101


@pytest.fixture(scope="module")
def off_grid(paper_design):
    """The paper's actuator design with t_skip, window and the first fault's edges off the grid."""
    design = paper_design("actuator")
    spec = design.spec
    first = replace(spec.faults[0], start=10.003, stop=14.996)
    spec = replace(spec, evaluation=replace(spec.evaluation, t_skip=5.004, window=1.006),
                   faults=(first,) + spec.faults[1:])
    return replace(design, spec=spec)


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["pythonfmu", "native"])
def test_reference_and_fmus_agree_off_the_grid(off_grid, backend, tmp_path):
    if backend == "native":
        need_compiler()
    network = build_network(off_grid, tmp_path / backend, backend=backend)
    params = run_parameters(off_grid, seed=5, thresholds=THRESHOLDS)
    res = run_network(network, stop_time=STOP, parameters=params)
    ref = simulate(off_grid, thresholds=THRESHOLDS, seed=5, stop_time=STOP)
    np.testing.assert_array_equal(res.time, ref.time)
    for name, values in ref.signals.items():
        if ".flag[" in name or name.endswith(".decision"):
            assert np.array_equal(res.signals[name], values), name
        else:
            np.testing.assert_allclose(res.signals[name], values, rtol=0, atol=1e-10, err_msg=name)
    f = res.signals["agent1_stimulus.f[1]"]
    on = np.flatnonzero(f != 0)
    assert on[0] == first_step(10.003, H) and on[-1] == first_step(14.996, H) - 1
    # flags are held at 0 before step first_step(t_skip) = 501 and some fire after it
    flags = np.column_stack([v for n, v in res.signals.items() if ".flag[" in n])
    armed = first_step(5.004, H)
    assert not flags[:armed + 1].any() and flags[armed + 1:].any()
