"""rigctl.analysis.compute_bench on a few ticks: sane, finite, JSON-serialisable numbers
(no timing assertions: the machine decides those)."""

import dataclasses
import json
import math
import time

import numpy as np
import pytest

from rigctl.analysis.compute_bench import (
    KINDS,
    bench_dare,
    bench_tick,
    dare_cases,
    replay_ticks_us,
    work_floor,
)
from rigctl.control.dare import residual


@pytest.fixture(scope="module")
def few_ticks(paper):
    return dataclasses.replace(paper, duration_s=40 * paper.t_s_s)


@pytest.fixture(scope="module")
def cases(few_ticks):
    return dare_cases(few_ticks)


def finite_numbers(value):
    if isinstance(value, dict):
        for v in value.values():
            yield from finite_numbers(v)
    elif isinstance(value, (int, float)) and not isinstance(value, bool):
        yield value


def test_cases_are_both_designs_on_every_tick_with_the_runtime_start(cases):
    assert sorted(c.kind for c in cases) == sorted(KINDS * 40)
    for kind, shape in zip(KINDS, ((3, 3), (6, 6)), strict=True):
        mine = [c for c in cases if c.kind == kind]
        assert mine[0].k_warm is None and all(c.k_warm is not None for c in mine[1:])
        assert all(c.a.shape == shape for c in mine)
        for c in mine[1:]:
            sol = c.solve()
            assert sol.warm and residual(c.a, c.b, c.q, c.r, sol.p) <= 1e-9


def test_bench_dare_gives_finite_positive_timings_and_small_residuals(cases):
    out = bench_dare(cases, repeats=1)
    json.dumps(out)
    assert set(out) == set(KINDS)
    for r in out.values():
        assert r["cases"] == 40 and r["cold_fallbacks"] == 0
        for solver in ("ours", "tracker", "scipy", "dlqr"):
            assert 0 < r[f"{solver}_median_us"] <= r[f"{solver}_p99_us"] < math.inf
        assert r["scipy_ratio"] > 0 and r["dlqr_ratio"] > 0
        for solver in ("ours", "scipy", "dlqr"):
            assert 0 <= r[f"{solver}_residual_max"] <= 1e-9
    assert all(math.isfinite(x) for x in finite_numbers(out))


def test_bench_tick_over_the_replayed_run(few_ticks):
    out = bench_tick(few_ticks, per_period_ticks=10)
    json.dumps(out)
    assert out["ticks"] == 40 and out["cold_solves"] == 0
    assert 0 < out["p50_us"] <= out["p99_us"] <= out["max_us"] < math.inf
    assert 0 < out["cpu_p50_us"] <= out["cpu_p99_us"] <= out["cpu_max_us"] < math.inf
    assert 0 < out["floor_p50_us"] <= out["floor_p99_us"] <= out["floor_max_us"] < math.inf
    assert out["per_period_ticks"] == 10 and out["per_period_s"] == few_ticks.t_s_s
    assert 0 < out["per_period_p50_us"] <= out["per_period_p99_us"] < math.inf


@pytest.mark.parametrize(("period_s", "lead_s", "warm"),
                         [(0.0, 0.0, True), (0.004, 0.0, True), (0.004, 0.002, True),
                          (0.004, 0.004, False)])  # fmt: skip
def test_a_timed_replay_is_the_run_and_takes_its_periods(few_ticks, period_s, lead_s, warm):
    """Back to back, once per period, with the second controller's warm-up tick before
    each deadline, and spinning through the period: the replay's trace is the run's
    (checked inside, else RuntimeError), so the warm-up never touches the controller
    measured; once per period, the ticks start one period apart."""
    start = time.perf_counter()
    us = replay_ticks_us(few_ticks, 30, period_s, lead_s, warm)
    elapsed_s = time.perf_counter() - start
    assert len(us) == 30 and np.all(us > 0)
    if period_s:
        assert elapsed_s >= 30 * period_s


@pytest.mark.parametrize("warm", [True, False])
def test_only_a_warmed_replay_makes_a_second_controller(few_ticks, monkeypatch, warm):
    """Spinning before each deadline without the warm-up runs no tick but the measured."""
    import rigctl.analysis.compute_bench as cb

    made = []
    real = cb.scenario_controller
    monkeypatch.setattr(cb, "scenario_controller", lambda sc: made.append(sc) or real(sc))
    replay_ticks_us(few_ticks, 10, 0.004, 0.002, warm)
    assert len(made) == (2 if warm else 1)


def test_a_warm_up_that_reached_the_measured_controller_would_be_caught(few_ticks, monkeypatch):
    """The check behind the test above can fail: a warm-up tick given the measured
    controller (one extra tick a period) makes the replay differ from the run."""
    import rigctl.analysis.compute_bench as cb

    made = []
    real = cb.scenario_controller

    def one_controller(sc):
        made.append(made[0] if made else real(sc))
        return made[-1]

    monkeypatch.setattr(cb, "scenario_controller", one_controller)
    with pytest.raises(RuntimeError, match="differs from the simulated run"):
        replay_ticks_us(few_ticks, 30, 0.004, 0.002)


def test_work_floor_is_sized_by_the_time_asked_for():
    """The floor's work grows with the time it is to take (a ratio in one run, ~4 for 4x:
    its time is linear in its size), and its figures are ordered."""
    short, long = work_floor(50.0, 200), work_floor(200.0, 200)
    assert 2.0 < long["n"] / short["n"] < 8.0
    for out in (short, long):
        assert 0 < out["p50_us"] <= out["p99_us"] <= out["max_us"] < math.inf


def test_a_replay_that_differs_from_the_run_is_refused(few_ticks, monkeypatch):
    """The replay must be the run: a controller made different (here its observer's
    estimate nudged before the first tick) is caught, not measured."""
    import rigctl.analysis.compute_bench as cb

    real = cb.scenario_controller

    def nudged(sc):
        ctrl = real(sc)
        ctrl.observer.x_hat = ctrl.observer.x_hat + np.array([0, 0, 1e3, 0, 0, 0])
        return ctrl

    monkeypatch.setattr(cb, "scenario_controller", nudged)
    with pytest.raises(RuntimeError, match="differs from the simulated run"):
        bench_tick(few_ticks)


def test_the_bench_table_shows_the_tick_back_to_back_and_once_per_period(few_ticks, cases):
    from rigctl import bench

    compute = {"dare": bench_dare(cases, repeats=1),
               "tick": bench_tick(few_ticks, per_period_ticks=5)}  # fmt: skip
    text = bench.table({"compute": compute})
    assert "control_tick p50 / p99 / max µs" in text
    assert f"control_tick once per {few_ticks.t_s_s * 1e3:g} ms: p50 / p99 µs" in text
    assert "(5 ticks)" in text
