"""The batch of runs (rigctl.sim.simulate_batch, rigctl.control.batch) against the runs one
by one: every controller, on the campaign's draws, on scenarios that lock and unlock the
reference generator and saturate u_P, with one design model or one per member, every
number of the trace and of the eigenvalue maps equal to the last bit."""

import dataclasses
import math

import numpy as np
import pytest

import rigctl.sim
from rigctl.campaign import drawn_plant, drawn_scenario, draws, load_uncertainty, run_batch, run_one
from rigctl.control.registry import CONTROLLERS
from rigctl.params import load_scenario
from rigctl.sim import simulate, simulate_batch

from .conftest import SCENARIOS

MEMBERS = 4


def assert_same_runs(scenarios):
    for alone, batched in zip((simulate(s) for s in scenarios), simulate_batch(scenarios),
                              strict=True):  # fmt: skip
        for name in ("trace", "a_closed_loop", "a_observer_error"):
            a, b = getattr(alone, name), getattr(batched, name)
            same = (a == b) | (np.isnan(a) & np.isnan(b))
            assert same.all(), (alone.scenario.name, name, np.argwhere(~same)[:3])


def members(sc, controller, seed=5, own_model=False):
    return [drawn_scenario(sc, d, controller, drawn_plant(sc, d) if own_model else None)
            for d in draws(load_uncertainty(), MEMBERS, seed=seed)]  # fmt: skip


@pytest.mark.parametrize("controller", list(CONTROLLERS))
def test_batch_of_draws_equals_each_run_alone(paper, controller):
    assert_same_runs(members(dataclasses.replace(paper, duration_s=20.0), controller))


@pytest.mark.parametrize("controller", list(CONTROLLERS))
@pytest.mark.parametrize("name", ["steps", "saturation"])
def test_batch_equals_the_runs_through_steps_and_saturation(controller, name):
    """Steps unlock the reference generator and re-lock it; saturation clips u_P for
    seconds (the anti-windup holds the integral)."""
    runs = members(load_scenario(SCENARIOS / f"{name}.toml"), controller, 9)
    if name == "saturation":
        assert sum(rigctl.sim.u_p_saturated(r).any() for r in simulate_batch(runs)) >= 3
    assert_same_runs(runs)


@pytest.mark.parametrize("controller", list(CONTROLLERS))
def test_batch_with_a_design_model_per_member(paper, controller):
    """Each member's controller designed on its own plant (as ``campaign --identify``
    designs on each fitted model): the parameters become arrays in the batch."""
    assert_same_runs(members(dataclasses.replace(paper, duration_s=8.0), controller, 3, True))


@pytest.mark.parametrize("order", ["grouped", "interleaved"])
def test_a_batch_of_every_controller_equals_each_run_alone(order):
    """A campaign's task: every controller on the same draws, one observer over all of
    them and each law on its own members, whether they come grouped by controller or
    interleaved (the laws then take copies of their rows, not views)."""
    sc = load_scenario(SCENARIOS / "steps.toml")
    runs = [r for c in CONTROLLERS for r in members(sc, c, 4, own_model=True)[:2]]
    if order == "interleaved":
        runs = runs[::2] + runs[1::2]
    assert len({r.controller_name for r in runs[:4]}) == (2 if order == "grouped" else 4)
    assert_same_runs(runs)


@pytest.mark.parametrize("name", ["sin", "cos", "tan", "exp"])
def test_the_ufuncs_the_batch_calls_round_as_the_math_module(name):
    """The batch's premise on this platform: where the laws call math.f, np.f gives the
    same bits (numpy's tanh does not: the plant's batch runs the compiled plant, libm's tanh)."""
    x = np.random.default_rng(1).uniform(-8.0, 8.0, 200_000)
    x[:1000] *= 1e-6  # near zero, where sinc lives
    scalar = np.array([getattr(math, name)(v) for v in x.tolist()])
    assert np.array_equal(getattr(np, name)(x), scalar)


def test_a_batch_refuses_scenarios_that_differ_in_more_than_the_plant(paper):
    other = dataclasses.replace(paper, duration_s=paper.duration_s - 1.0)
    with pytest.raises(ValueError, match="differs in \\['duration_s'\\]"):
        simulate_batch([paper, other])


@pytest.fixture(scope="module")
def tiny(paper):
    return dataclasses.replace(paper, name="tiny", duration_s=2.5)


def test_batch_rows_are_run_ones(tiny):
    """A campaign's task: every controller on a chunk of draws, the rows in that order."""
    chunk = draws(load_uncertainty(), 3, seed=2)
    assert run_batch(tiny, list(CONTROLLERS), chunk, [None] * 3) == [
        run_one(tiny, c, d) for c in CONTROLLERS for d in chunk
    ]


def test_a_batch_that_raises_runs_one_by_one_and_fails_only_the_run_that_raises(tiny, monkeypatch):
    chunk = draws(load_uncertainty(), 3, seed=2)
    plain = simulate

    def batch_raises(scenarios, codec=None):
        raise FloatingPointError("one member went non-finite")

    def draw_1_raises(sc, *args, **kwargs):
        if sc.seed == chunk[1].noise_seed:
            raise FloatingPointError("draw 1 went non-finite")
        return plain(sc, *args, **kwargs)

    monkeypatch.setattr(rigctl.sim, "simulate_batch", batch_raises)
    monkeypatch.setattr(rigctl.sim, "simulate", draw_1_raises)
    rows = run_batch(tiny, ["full"], chunk, [None] * 3)
    assert [r["status"] for r in rows] == ["ok", "failed", "ok"]
    assert "FloatingPointError: draw 1 went non-finite" in rows[1]["error"]
    assert math.isnan(rows[1]["torque_rms_error_nm"])
    assert rows[0] == run_one(tiny, "full", chunk[0])
