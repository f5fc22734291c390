"""The compute of a tick, measured: the Riccati solves against SciPy and python-control,
and the whole ``control_tick``. Pure measurement, no CLI (``rigctl bench`` prints it).

Both replay a simulated run of the scenario: ``rigctl.sim.simulate`` gives the samples the
controller got on every tick, and a fresh controller of the scenario is fed them again
through :func:`~rigctl.control.tick.control_tick`. The laws are deterministic, so the
replay is that run tick for tick (checked: its trace rows must equal the run's); the
matrices of the solves are the controller's own, caught by :func:`watch_riccati` from
the compiled ticks that solve them (the same C).

Timings are ``time.perf_counter_ns`` around each call, so they include the machine's
noise; the solvers take the cases in turns of a few dozen, so that each runs hot as in a
loop and a noisy spell spreads over them all. SciPy's solver calls LAPACK on matrices
large enough for OpenBLAS to start threads: run with ``OPENBLAS_NUM_THREADS=1`` (set
before numpy is imported), or on a loaded machine SciPy is slowed ~10x by its own
threads and the ratios flatter ours. The results are plain dicts of floats, ints,
strings and None (JSON as they are).

This module runs the simulation, so it sits in the application layer
(tests/test_imports.py), not with the offline analysis beside it.
"""

from __future__ import annotations

import functools
import gc
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from rigctl.control.dare import DareSolution, DareTracker, residual, solve_dare
from rigctl.control.tick import control_tick, scenario_controller
from rigctl.names import CONTROL_COLUMNS, Measurements
from rigctl.sim import SimResult, simulate

if TYPE_CHECKING:
    from rigctl.control.registry import Controller
    from rigctl.params import Scenario

KINDS = ("pi_3", "observer_6")  # the PI design's DARE (23), the observer's dual (41)
SOLVERS = ("ours", "tracker", "scipy", "dlqr")  # see bench_dare


@dataclass(frozen=True)
class DareCase:
    """One tick's Riccati equation as the controller solved it."""

    kind: str  # one of KINDS
    a: np.ndarray
    b: np.ndarray
    q: np.ndarray
    r: np.ndarray
    k_warm: np.ndarray | None  # the tracker's predicted gain K_0 (None: the first, cold solve)
    definite_near: tuple[np.ndarray, float] | None  # the last solution, which may show P > 0
    tol: float
    max_iter: int

    def solve(self) -> DareSolution:
        """The runtime's solve of this equation: warm from ``k_warm`` (cold without)."""
        return solve_dare(self.a, self.b, self.q, self.r, k0=self.k_warm,
                          definite_near=self.definite_near, tol=self.tol,
                          max_iter=self.max_iter)  # fmt: skip


Watcher = Callable[[str, DareTracker, np.ndarray, np.ndarray], None]


def watch_riccati(ctrl: Controller, before: Watcher, after: Watcher | None = None) -> None:
    """Make ``ctrl``'s Riccati solves (those of KINDS it has) call ``before(kind, tracker,
    a, b)`` with each tick's equation (a, b) before it is solved, and ``after`` likewise
    once it is (the solution then in ``tracker.last``). Both are solved in compiled ticks,
    so each is read from its owner's ``riccati_problem`` with the tick's own arguments:
    the observer's at its ``correct``, the design's at its kernel's ``tick_one``."""
    for kind, owner in _trackers(ctrl):
        tracker = owner.riccati
        if kind == "observer_6":
            correct = owner.correct

            def watched(y_m, omega_p, correct=correct, owner=owner, tracker=tracker, kind=kind):
                a, b = owner.riccati_problem(omega_p)
                before(kind, tracker, a, b)
                out = correct(y_m, omega_p)
                if after is not None:
                    after(kind, tracker, a, b)
                return out

            owner.correct = watched
        elif owner.kernel.trackers is not None:  # a fixed gain solves nothing
            owner.kernel = _WatchedDesign(owner.kernel, kind, tracker, before, after)


class _WatchedDesign:
    """Stands in for a feedback's design kernel (rigctl/control/_feedback.pyx) in
    :func:`watch_riccati`."""

    def __init__(self, kernel: Any, kind: str, tracker: DareTracker, before: Watcher,
                 after: Watcher | None) -> None:  # fmt: skip
        self._kernel, self._kind, self._tracker = kernel, kind, tracker
        self._before, self._after = before, after
        self.trackers = kernel.trackers

    def tick_one(self, f_1: float, f_c: float, params: np.ndarray, compensated: bool) -> Any:
        a, b = self._kernel.riccati_problem(f_1, f_c, params)
        self._before(self._kind, self._tracker, a, b)
        out = self._kernel.tick_one(f_1, f_c, params, compensated)
        if self._after is not None:
            self._after(self._kind, self._tracker, a, b)
        return out


def _trackers(ctrl: Controller) -> Iterator[tuple[str, object]]:
    """(kind, owner) of each Riccati tracker the controller has (``owner.riccati``)."""
    for kind, name in zip(KINDS, ("feedback", "observer"), strict=True):
        owner = getattr(ctrl, name, None)
        if isinstance(getattr(owner, "riccati", None), DareTracker):
            yield kind, owner


@functools.lru_cache(maxsize=1)
def _simulated(sc: Scenario) -> SimResult:
    """The scenario's simulated run, the last one kept: dare_cases and bench_tick's two
    replays (and tick_warmth.py's, round after round) read the same run; nothing here
    changes it."""
    return simulate(sc)


def _replay(
    sc: Scenario,
    setup: Callable[[Controller], None] = lambda ctrl: None,
    *,
    period_s: float = 0.0,
    warm_lead_s: float = 0.0,
    ticks: int | None = None,
    warm: bool = True,
) -> tuple[list[int], list[int]]:
    """Feed the samples of a simulated run of ``sc`` (its first ``ticks``, all by default)
    to a fresh controller of ``sc``, prepared by ``setup``, with the heap collected and
    frozen (as the runtime's loop does after its warm-up); returns the wall and the thread
    CPU nanoseconds of each tick: ``control_tick`` and the commands quantised as the bus
    carries them. Raises RuntimeError if the replay's trace differs from the run's.

    ``period_s`` > 0: tick k starts at its deadline k·``period_s`` from the start, sleeping
    until then, as the real-time loop runs it (0: one tick after the other). With
    ``warm_lead_s`` > 0 as well, a second controller ticks the previous tick's samples that
    long before each deadline, then the replay spins to it: the same code on the same data
    one tick behind, so the caches hold the tick's code when it starts. With ``warm``
    false, the replay only spins for ``warm_lead_s`` before each deadline (the CPU kept
    from halting, the tick's code not run)."""
    run = _simulated(sc)
    columns = ("dp_meas_pa", "omega_m_meas_rad_per_s", "omega_p_meas_rad_per_s")
    samples = [Measurements(*m) for m in zip(*(run.column(c).tolist() for c in columns),
                                             strict=True)][:ticks]  # fmt: skip
    ctrl = scenario_controller(sc)
    setup(ctrl)
    shadow = scenario_controller(sc) if period_s > 0.0 and warm_lead_s > 0.0 and warm else None
    rows = np.empty((len(samples), len(CONTROL_COLUMNS)))
    wall: list[int] = []
    cpu: list[int] = []
    clock, cpu_clock = time.perf_counter_ns, time.thread_time_ns
    start = time.perf_counter() + period_s
    gc.collect()
    gc.freeze()
    try:
        for k, measured in enumerate(samples):
            if period_s > 0.0:
                warm_up = None
                if shadow is not None and k > 0:
                    warm_up = functools.partial(control_tick, shadow, sc, k - 1, samples[k - 1])
                _await_deadline(start + k * period_s, warm_lead_s, warm_up)
            c0 = cpu_clock()
            t0 = clock()
            tick = control_tick(ctrl, sc, k, measured)
            _ = tick.u_p_sent_v, tick.u_m_sent_v
            t1 = clock()
            cpu.append(cpu_clock() - c0)
            wall.append(t1 - t0)
            rows[k] = tick.row()
    finally:
        gc.unfreeze()
    if not np.array_equal(rows, run.trace[: len(samples), : len(CONTROL_COLUMNS)],
                          equal_nan=True):  # fmt: skip
        raise RuntimeError(f"{sc.name}: the replay's trace differs from the simulated run's")
    return wall, cpu


def _await_deadline(deadline_s: float, lead_s: float, warm: Callable[[], Any] | None) -> None:
    """Sleep until ``lead_s`` before ``deadline_s`` (time.perf_counter), call ``warm`` if
    given, then spin to the deadline."""
    time.sleep(max(0.0, deadline_s - lead_s - time.perf_counter()))
    if warm is not None:
        warm()
    while time.perf_counter() < deadline_s:
        pass


def replay_ticks_us(
    sc: Scenario, ticks: int, period_s: float = 0.0, warm_lead_s: float = 0.0, warm: bool = True
) -> np.ndarray:
    """µs of each of the first ``ticks`` ticks of ``sc``'s run replayed as :func:`_replay`
    does with ``period_s``, ``warm_lead_s`` and ``warm`` (scripts/tick_warmth.py)."""
    wall, _ = _replay(sc, period_s=period_s, warm_lead_s=warm_lead_s, ticks=ticks, warm=warm)
    return np.array(wall, dtype=float) / 1e3


def dare_cases(scenario: Scenario) -> list[DareCase]:
    """The Riccati equations of both designs (those the scenario's controller has) on
    every tick of a simulated run of ``scenario``, with the start each solve was given."""
    cases: list[DareCase] = []

    def record(ctrl: Controller) -> None:
        def note(kind: str, t: DareTracker, a: np.ndarray, b: np.ndarray) -> None:
            cases.append(DareCase(kind, a, b, t.q, t.r, t.predict(a), t.definite_near, t.tol,
                                  t.max_iter))  # fmt: skip

        watch_riccati(ctrl, note)

    _replay(scenario, record)
    return cases


def _dlqr() -> Callable[..., Any] | None:
    try:
        import control
    except ImportError:  # the ``test`` extra
        return None
    return control.dlqr


def residual_of(c: DareCase, p: np.ndarray) -> float:
    """The relative residual of P in the case's equation (rigctl.control.dare.residual)."""
    return residual(c.a, c.b, c.q, c.r, p)


CHUNK = 50  # cases each solver takes in turn (see bench_dare)


def _timed(
    solver: Callable[[DareCase], np.ndarray], cases: list[DareCase]
) -> tuple[list[int], list[np.ndarray]]:
    """The nanoseconds and the P of ``solver`` on each case in turn."""
    ns, ps = [], []
    for c in cases:
        t0 = time.perf_counter_ns()
        p = solver(c)
        ns.append(time.perf_counter_ns() - t0)
        ps.append(p)
    return ns, ps


def bench_dare(cases: list[DareCase], repeats: int = 5) -> dict[str, dict[str, Any]]:
    """Per kind of case (KINDS), flat: ``{solver}_median_us`` and ``{solver}_p99_us`` of
    each solver on the same matrices, ``repeats`` times over the cases; ``scipy_ratio``
    and ``dlqr_ratio``, their medians over ours; ``{solver}_residual_max``, the largest
    relative residual (rigctl.control.dare.residual); ``cold_fallbacks``, the warm starts
    ours refused; and ``cases``, ``repeats``, ``openblas_num_threads``.

    ``ours`` is ``solve_dare`` from the case's start, as the runtime solves it (cold on
    the first case); ``tracker`` the whole tracker step that makes the start and learns
    from the solution, replayed in order; ``scipy`` is ``solve_discrete_are`` and ``dlqr``
    python-control's ``dlqr`` (None without python-control). The solvers take the cases
    in turns of CHUNK each: hot in its turn as in a loop, and a noisy spell of the machine
    spread over all of them."""
    from scipy.linalg import solve_discrete_are

    dlqr = _dlqr()
    out: dict[str, dict[str, Any]] = {}
    for kind in KINDS:
        mine = [c for c in cases if c.kind == kind]
        if not mine:
            continue
        times: dict[str, list[int]] = {name: [] for name in SOLVERS}
        worst: dict[str, float] = {}
        for rep in range(repeats):
            c0 = mine[0]
            tracker = DareTracker(c0.q, c0.r, tol=c0.tol, max_iter=c0.max_iter)
            solvers: dict[str, Callable[[DareCase], np.ndarray]] = {
                "ours": lambda c: c.solve().p,
                "tracker": lambda c, t=tracker: t.solve(c.a, c.b).p,
                "scipy": lambda c: solve_discrete_are(c.a, c.b, c.q, c.r),
            }
            if dlqr is not None:
                solvers["dlqr"] = lambda c: dlqr(c.a, c.b, c.q, c.r)[1]
            for i in range(0, len(mine), CHUNK):
                chunk = mine[i : i + CHUNK]
                for name, solver in solvers.items():
                    ns, ps = _timed(solver, chunk)
                    times[name] += ns
                    if rep == 0:
                        worst[name] = max(worst.get(name, 0.0), *map(residual_of, chunk, ps))
        result: dict[str, Any] = {"cases": len(mine), "repeats": repeats}
        for name in SOLVERS:
            us = np.asarray(times[name], dtype=float) / 1e3
            result[f"{name}_median_us"] = float(np.median(us)) if us.size else None
            result[f"{name}_p99_us"] = float(np.percentile(us, 99)) if us.size else None
        ours = result["ours_median_us"]
        result["scipy_ratio"] = result["scipy_median_us"] / ours
        result["dlqr_ratio"] = result["dlqr_median_us"] / ours if dlqr else None
        for name in ("ours", "scipy", "dlqr"):
            result[f"{name}_residual_max"] = worst.get(name)
        result["cold_fallbacks"] = sum(c.k_warm is not None and not c.solve().warm for c in mine)
        result["openblas_num_threads"] = os.environ.get("OPENBLAS_NUM_THREADS")
        out[kind] = result
    return out


# ticks of the once-per-period replay: 10 s of the paper scenario's 50 ms ticks
PER_PERIOD_TICKS = 200


def bench_tick(scenario: Scenario, per_period_ticks: int = PER_PERIOD_TICKS) -> dict[str, Any]:
    """p50, p99 and max µs of ``control_tick`` (the references, the controller's step, the
    commands quantised for the bus) on every tick of a simulated run of ``scenario``,
    replayed on a fresh controller one tick after the other: wall time
    (``perf_counter_ns``), and the thread's CPU time (``thread_time_ns``), which leaves out
    the time the process was preempted and so tells the tick's compute from the machine's
    other load. Also the ticks, and the warm starts the controller had to solve cold.
    ``floor_*``: :func:`work_floor` of the tick's p50, this machine's p99 and max for a
    computation that long. ``per_period_*``: p50 and p99 µs of the first
    ``per_period_ticks`` ticks replayed once per T_s, sleeping in between, as the
    real-time loop runs them (a tick after a sleep finds less of its code in the caches)."""
    held: list[Controller] = []
    wall, cpu = (np.array(ns, dtype=float) / 1e3 for ns in _replay(scenario, held.append))
    floor = work_floor(float(np.median(wall)), len(wall))
    per_period = replay_ticks_us(scenario, per_period_ticks, period_s=scenario.t_s_s)
    return {
        "per_period_s": scenario.t_s_s,
        "per_period_ticks": len(per_period),
        "per_period_p50_us": float(np.median(per_period)),
        "per_period_p99_us": float(np.percentile(per_period, 99)),
        "ticks": len(wall),
        "p50_us": float(np.median(wall)),
        "p99_us": float(np.percentile(wall, 99)),
        "max_us": float(wall.max()),
        "cpu_p50_us": float(np.median(cpu)),
        "cpu_p99_us": float(np.percentile(cpu, 99)),
        "cpu_max_us": float(cpu.max()),
        "cold_solves": int(getattr(held[0], "cold_solves", 0)),
    } | {f"floor_{key}": value for key, value in floor.items()}


def _spin(n: int) -> int:
    """A fixed piece of plain Python: n additions, no allocation, no numpy."""
    total = 0
    for i in range(n):
        total += i
    return total


def work_floor(us: float, count: int) -> dict[str, float]:
    """The machine's floor for a computation of ``us`` µs: :func:`_spin`, sized to take
    ``us`` at its median, timed ``count`` times as the ticks are (gc frozen). What its
    p99 and max add to its p50 is what this machine adds to any computation of that length:
    on this VM an interrupt every 10 ms that costs ~80 µs, which falls on ~1 % of 130 µs
    ticks and so sets the tick's p99. Returns the size, and p50/p99/max µs."""
    clock = time.perf_counter_ns

    def timed(n: int, times: int) -> np.ndarray:
        out = np.empty(times)
        for i in range(times):
            t0 = clock()
            _spin(n)
            out[i] = clock() - t0
        return out / 1e3

    n = 1000
    for _ in range(3):  # the time is linear in n; three rounds settle a noisy first guess
        n = max(1, round(n * us / float(np.median(timed(n, 50)))))
    gc.collect()
    gc.freeze()
    try:
        t = timed(n, count)
    finally:
        gc.unfreeze()
    return {"n": n, "p50_us": float(np.median(t)), "p99_us": float(np.percentile(t, 99)),
            "max_us": float(t.max())}  # fmt: skip
