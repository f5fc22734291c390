"""rigctl.sim.step_floor: the torque error at each reference step's first tick, which no
controller fed r(k) at tick k avoids, and its RMS, under every controller's."""

import dataclasses
import functools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rigctl.compare import FLOOR_KEYS, floor_ratios, run_metrics
from rigctl.control.registry import CONTROLLERS
from rigctl.names import COL, TRACE_COLUMNS
from rigctl.params import load_scenario
from rigctl.sim import SimResult, report, simulate, step_floor

from .conftest import SCENARIOS


def held_then_exact(paper, levels: list[float], holds: list[int], tau0: float) -> SimResult:
    """A trace of the loop the floor describes: the torque at tick k is the reference of
    tick k-1 (it held the old level until the step, then was exact), tau0 at tick 0."""
    ref = np.repeat(levels, holds)
    trace = np.zeros((ref.size, len(TRACE_COLUMNS)))
    trace[:, COL["t_s"]] = paper.t_s_s * np.arange(ref.size)
    trace[:, COL["tau_ref_nm"]] = ref
    trace[:, COL["tau_true_nm"]] = np.r_[tau0, ref[:-1]]
    trace[:, COL["alpha_m_ref"]] = 0.8
    eye = np.broadcast_to(np.eye(3), (ref.size, 3, 3)), np.broadcast_to(np.eye(6), (ref.size, 6, 6))
    return SimResult(paper, trace, *eye, 1.0)


@settings(max_examples=200, deadline=None)
@given(
    steps=st.lists(
        # levels 0.5 N·m apart at least: a change of under 1e-9 N·m is no step
        st.tuples(st.integers(0, 120).map(lambda n: 0.5 * n), st.integers(2, 60)),
        min_size=1,
        max_size=12,
    ),
    tau0=st.floats(-5.0, 5.0, allow_nan=False),
)
def test_the_floor_is_the_error_of_a_loop_exact_from_the_tick_after_each_step(paper, steps, tau0):
    levels, holds = zip(*steps, strict=True)
    result = held_then_exact(paper, list(levels), list(holds), tau0)
    error = result.column("tau_true_nm") - result.column("tau_ref_nm")
    np.testing.assert_array_equal(step_floor(result), error)


def test_a_ramp_adds_nothing_to_the_floor(paper):
    """A reference that moves on consecutive ticks can be extrapolated: only the start's
    error and the steps count."""
    ref = np.r_[np.full(10, 5.0), np.linspace(5.0, 30.0, 20), np.full(10, 30.0), np.full(10, 12.0)]
    result = held_then_exact(paper, list(ref), [1] * ref.size, 0.0)
    floor = step_floor(result)
    assert floor[0] == -5.0
    assert floor[40] == 30.0 - 12.0
    assert np.count_nonzero(floor) == 2


@functools.cache
def steps_run(name: str) -> SimResult:
    sc = load_scenario(SCENARIOS / "steps.toml")
    return simulate(dataclasses.replace(sc, controller_name=name, duration_s=13.0))


@pytest.mark.slow
@pytest.mark.parametrize("name", list(CONTROLLERS))
def test_no_controller_beats_the_floor_on_steps(name):
    """Every controller's error jumps by the step's size at its first tick (its torque
    there was set before the step was known: it moves by a few N·m a tick at most), and
    its RMS is at least the floor's in both windows."""
    result = steps_run(name)
    rep = report(result)
    error = result.column("tau_true_nm") - result.column("tau_ref_nm")
    floor = step_floor(result)
    at_steps = np.flatnonzero(floor[1:]) + 1
    assert at_steps.size == 4  # 10 -> 15 -> 30 -> 10 -> 45 N·m within 13 s
    np.testing.assert_allclose(error[at_steps] - error[at_steps - 1], floor[at_steps], atol=3.0)
    for window, floor_key in FLOOR_KEYS.items():
        assert rep[floor_key] > 0.0
        assert rep[window] >= rep[floor_key], (window, rep[window], rep[floor_key])


@pytest.mark.slow
def test_the_floor_ratio_is_the_floor_over_the_pi_and_the_same_for_every_controller():
    table = {name: {"steps": run_metrics(steps_run(name))} for name in ("full", "gs_pi")}
    for floor_key in FLOOR_KEYS.values():
        assert table["full"]["steps"][floor_key] == table["gs_pi"]["steps"][floor_key]
    ratio = floor_ratios(table, "steps")
    pi = table["gs_pi"]["steps"]
    assert ratio.keys() == FLOOR_KEYS.keys()
    for window, floor_key in FLOOR_KEYS.items():
        assert ratio[window] == pi[floor_key] / pi[window]
        assert 0.0 < ratio[window] < 1.0
    assert floor_ratios({"full": table["full"]}, "steps") == {}
