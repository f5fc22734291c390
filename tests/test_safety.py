"""The safety decisions as plain objects, in milliseconds: the state-transition table, the
numerical and envelope checks of a tick's output, the safe-stop commands, and the loop's
stale / stuck / re-arm decisions on a bus that records frames (no process, no sleeping;
the time is passed in). The monitor's own decisions: tests/test_monitor.py."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.codec import FrameCodec
from drivers.profile import shipped_quantisers
from rigctl.control.tick import control_tick, scenario_controller
from rigctl.names import ALPHA_M, ALPHA_P, DP, OMEGA_M, Measurements
from rigctl.runtime.loop import ControlLoop
from rigctl.runtime.rig_io import RigInterface
from rigctl.runtime.safety import (
    TRANSITIONS,
    Cause,
    SafeStop,
    SafetyFault,
    SafetyState,
    TransitionError,
    check_transition,
    numerical_error,
)

S = SafetyState


# ------------------------------------------------------------------ the transition table


@pytest.mark.parametrize("old", list(S), ids=lambda s: s.name)
@pytest.mark.parametrize("new", list(S), ids=lambda s: s.name)
def test_a_transition_is_allowed_exactly_when_the_table_lists_it(old, new):
    if new in TRANSITIONS[old]:
        check_transition(old, new)
    else:
        with pytest.raises(TransitionError, match=f"{old.name} -> {new.name}"):
            check_transition(old, new)


def test_every_state_is_entered_and_the_safe_stop_reached_from_each():
    reached, frontier = {S.INIT}, [S.INIT]
    while frontier:
        for new in TRANSITIONS[frontier.pop()] - reached:
            reached.add(new)
            frontier.append(new)
    assert reached == set(S)
    assert all(S.SAFE_STOP in TRANSITIONS[s] for s in S)


def test_running_is_entered_only_through_armed():
    assert [s for s in S if S.RUNNING in TRANSITIONS[s]] == [S.ARMED]


# ------------------------------------------------------------------ a tick's output


@pytest.fixture(scope="module")
def output(paper):
    ctrl = scenario_controller(paper)
    return control_tick(ctrl, paper, 0, Measurements(0.0, 0.0, paper.omega_p_rad_per_s(0.0))).output


def with_x_hat(out, index, value):
    x = np.array(out.x_hat)
    x[index] = value
    return out._replace(x_hat=x)


def test_a_tick_inside_the_envelope_passes(paper, output):
    assert numerical_error(output, paper.model) is None


@pytest.mark.parametrize(
    ("index", "value", "name"),
    [(ALPHA_P, 1.26, "α_P"), (ALPHA_P, -1.26, "α_P"), (ALPHA_M, 1.26, "α_M"),
     (DP, 1.3 * 4.5e7, "Δp"), (OMEGA_M, 1e4, "ω_M")],
)  # fmt: skip
def test_an_estimate_out_of_range_is_numerical(paper, output, index, value, name):
    out = with_x_hat(output, index, value)
    assert numerical_error(out, paper.model).startswith(f"estimated {name} = ")


def test_the_envelope_is_25_percent_beyond_the_rigs_limits(paper, output):
    limit = 1.25 * paper.model.dp_max_pa
    assert numerical_error(with_x_hat(output, DP, limit), paper.model) is None
    assert numerical_error(with_x_hat(output, DP, math.nextafter(limit, 2 * limit)), paper.model)


@pytest.mark.parametrize(
    ("change", "text"),
    [({"u_p_v": math.nan}, "non-finite command or gain"),
     ({"u_m_v": math.inf}, "non-finite command or gain"),
     ({"k_w": np.array([0.0, math.nan, 0.0])}, "non-finite command or gain")],
)  # fmt: skip
def test_a_non_finite_command_or_gain_is_numerical(paper, output, change, text):
    assert numerical_error(output._replace(**change), paper.model).startswith(text)


def test_a_non_finite_estimate_is_named_first(paper, output):
    out = with_x_hat(output, OMEGA_M, math.nan)._replace(u_p_v=math.nan)
    assert numerical_error(out, paper.model).startswith("estimate not finite")


# the physical envelope of the estimate (25 % beyond the rig's limits), stated again, for
# the generated outputs below
def envelope_of(p):
    span = p.omega_m_max_rad_per_s - p.omega_m_min_rad_per_s
    return {ALPHA_P: ("α_P", -1.25, 1.25), ALPHA_M: ("α_M", p.eps_m - 0.25, 1.25),
            DP: ("Δp", -1.25 * p.dp_max_pa, 1.25 * p.dp_max_pa),
            OMEGA_M: ("ω_M", p.omega_m_min_rad_per_s - 0.25 * span,
                      p.omega_m_max_rad_per_s + 0.25 * span)}  # fmt: skip


NOT_FINITE = (math.nan, math.inf, -math.inf)
# the output's 11 numbers: x̂ (6), u_P, u_M, k_w (3)
POSITIONS = 11


@st.composite
def tick_outputs(draw, envelope):
    """x̂, u_P, u_M and k_w: every number valid but for a few (0-3) drawn at an edge of
    the envelope (on it, the next float beyond, 1 % beyond), far beyond, or not finite."""
    # the envelope's four entries drawn three times as often: each has edges to find
    weighted = (*envelope, *envelope, *range(POSITIONS))
    faulty = set(draw(st.lists(st.sampled_from(weighted), max_size=3)))
    values = []
    for i in range(POSITIONS):
        lo, hi = envelope[i][1:] if i in envelope else (-1e3, 1e3)
        if i not in faulty:
            values.append(draw(st.floats(lo, hi)))
            continue
        edges = (lo, hi, math.nextafter(lo, -math.inf), math.nextafter(hi, math.inf),
                 lo - 0.01 * (hi - lo), hi + 0.01 * (hi - lo), -1e12, 1e12)  # fmt: skip
        values.append(draw(st.sampled_from((*edges, *NOT_FINITE) if i in envelope
                                           else NOT_FINITE)))  # fmt: skip
    return np.array(values[:6]), values[6], values[7], np.array(values[8:])


@given(st.data())
@settings(max_examples=1500, deadline=None)
def test_the_check_refuses_exactly_what_is_not_finite_or_outside_the_envelope(paper, output, data):
    """Over generated estimates, commands and gains: the message gives the rule's first
    reason, in its order: an estimate not finite, an estimate outside the envelope (the
    first of α_P, α_M, Δp, ω_M; its edges inside), a command or gain not finite; None only
    when none holds."""
    envelope = envelope_of(paper.model)
    x, u_p, u_m, k_w = data.draw(tick_outputs(envelope))
    out = output._replace(x_hat=x, u_p_v=u_p, u_m_v=u_m, k_w=k_w)
    outside = [name for index, (name, lo, hi) in envelope.items() if not lo <= x[index] <= hi]
    if not np.isfinite(x).all():
        expected = "estimate not finite"
    elif outside:
        expected = f"estimated {outside[0]} = "
    elif not np.isfinite([u_p, u_m, *k_w]).all():
        expected = "non-finite command or gain"
    else:
        expected = None
    error = numerical_error(out, paper.model)
    if expected is None:
        assert error is None
    else:
        assert error is not None and error.startswith(expected), (error, expected)


# ------------------------------------------------------------------ the safe-stop commands


def test_u_p_ramps_to_zero_one_step_a_tick_and_u_m_holds_the_estimate():
    stop = SafeStop(ramp_u_p_v_per_s=50.0, t_s_s=0.05, k_m_per_v=0.1, alpha_m=0.8)
    stop.plausible(0.9)
    stop.sent(6.0)
    sent = [stop.commands(k) for k in range(5)]
    assert [u_p for u_p, _ in sent] == [3.5, 1.0, 0.0, 0.0, 0.0]
    assert {u_m for _, u_m in sent} == {shipped_quantisers().u_m_v(0.9 / 0.1)}
    assert stop.at_zero


def test_a_negative_u_p_ramps_up_and_zero_ramp_is_at_once():
    ramped = SafeStop(50.0, 0.05, 0.1, 0.8)
    ramped.sent(-3.0)
    assert [ramped.commands(k)[0] for k in range(2)] == [-0.5, 0.0]
    at_once = SafeStop(0.0, 0.05, 0.1, 0.8)
    at_once.sent(-3.0)
    assert at_once.commands(0)[0] == 0.0


def test_the_safe_commands_go_out_once_a_tick_unless_released_to_zero():
    stop = SafeStop(50.0, 0.05, 0.1, 0.8)
    stop.sent(6.0)
    assert stop.commands(7)[0] == 3.5
    assert stop.commands(7) is None  # the same tick: nothing more to send
    stop.release()  # leaving the loop: 0 V now, even within the tick
    assert stop.commands(7)[0] == 0.0
    assert stop.commands(7) is None
    assert stop.commands(8)[0] == 0.0  # the next tick sends again


# ------------------------------------------------------------------ the loop's decisions


class RecordingBus:
    """Frames sent are kept, decoded; nothing is ever received."""

    channel_info = "recording bus"

    def __init__(self):
        self.codec = FrameCodec()  # a receiver's: it checks the alive counters
        self.sent = []

    def send(self, msg, timeout=None):
        frame = self.codec.decode(msg)
        self.sent.append((frame.name, frame.values))

    def recv(self, timeout=None):
        return None

    def commands(self, name):
        return [values for sent, values in self.sent if sent == name]


class Clock:
    def __init__(self, now_s=100.0):
        self.now_s = now_s

    def __call__(self):
        return self.now_s


def loop_in_safe_stop(paper, cause=Cause.RIG_LOST):
    bus, clock = RecordingBus(), Clock()
    loop = ControlLoop(RigInterface(bus, clock=clock), paper, wait_rearm=True)
    loop._enter_safe_stop(SafetyFault(cause, "test"), 0)
    return loop, bus, clock


def deliver(loop, now_s, dp_pa=2e6, omega_m=50.0, omega_p=150.0):
    for name, value in (("DP_SENSOR", dp_pa), ("OMEGA_M_SENSOR", omega_m),
                        ("PUMP_DRIVE_SPEED", omega_p)):  # fmt: skip
        loop.monitor.observe(name, value, now_s)


def test_a_sensor_without_frames_for_stale_ticks_is_rig_lost(paper):
    loop = ControlLoop(RigInterface(RecordingBus(), clock=Clock()), paper)
    deliver(loop, 100.0)
    assert loop._read(100.0 + (paper.safety.stale_ticks - 0.01) * paper.t_s_s)
    with pytest.raises(SafetyFault) as err:
        loop._read(100.0 + (paper.safety.stale_ticks + 0.01) * paper.t_s_s)
    assert err.value.cause == Cause.RIG_LOST


def test_a_transducer_stuck_for_stuck_frames_is_sensor_stuck(paper):
    loop = ControlLoop(RigInterface(RecordingBus(), clock=Clock()), paper)
    for i in range(paper.safety.stuck_frames - 1):
        deliver(loop, 100.0 + 0.01 * i, omega_m=50.0 + i)  # Δp alone repeats
    assert loop._read(100.0 + 0.01 * i)
    deliver(loop, 100.0 + 0.01 * (i + 1), omega_m=0.0)
    with pytest.raises(SafetyFault, match=r"DP_SENSOR .* stuck") as err:
        loop._read(100.0 + 0.01 * (i + 1))
    assert err.value.cause == Cause.SENSOR_STUCK


def test_the_read_gives_the_measurements_in_the_steps_order(paper):
    loop = ControlLoop(RigInterface(RecordingBus(), clock=Clock()), paper)
    deliver(loop, 100.0, dp_pa=1e6, omega_m=20.0, omega_p=150.0)
    assert loop._read(100.0) == Measurements(dp_pa=1e6, omega_m_rad_per_s=20.0,
                                             omega_p_rad_per_s=150.0)  # fmt: skip


def test_without_a_request_safe_stop_sends_the_safe_values_each_tick(paper):
    loop, bus, clock = loop_in_safe_stop(paper)
    deliver(loop, clock.now_s)
    assert loop._safe_tick(1, clock.now_s, rearm=lambda: False) is None
    assert loop.state == S.SAFE_STOP
    assert [v["U_P_V"] for v in bus.commands("SERVO_P_CMD")] == [0.0, 0.0]  # ticks 0 and 1
    assert bus.commands("RIGCTL_HEARTBEAT")[-1]["HB_STATE"] == S.SAFE_STOP


def test_a_rearm_with_a_stale_sensor_is_refused(paper):
    loop, bus, clock = loop_in_safe_stop(paper)
    deliver(loop, clock.now_s)
    late = clock.now_s + (paper.safety.stale_ticks + 0.01) * paper.t_s_s
    assert loop._safe_tick(3, late, rearm=lambda: True) is None
    assert loop.state == S.SAFE_STOP
    assert loop.transitions[-1].cause.startswith("re-arm refused: DP_SENSOR")
    assert loop.cause == Cause.RIG_LOST
    assert bus.commands("SERVO_P_CMD")[-1]["U_P_V"] == 0.0


def test_a_rearm_with_fresh_sensors_runs_a_new_controller_from_the_measurements(paper):
    loop, bus, clock = loop_in_safe_stop(paper)
    old = loop.controller
    deliver(loop, clock.now_s, dp_pa=2e6, omega_m=50.0)
    record = loop._safe_tick(40, clock.now_s, rearm=lambda: True)
    assert [c.new for c in loop.transitions[-2:]] == [S.ARMED, S.RUNNING]
    assert loop.state == S.RUNNING and loop.cause == Cause.NONE
    assert loop.controller is not old
    tick = record(0.0, 0.0, 0.0).control
    assert tick.tick == 40 and tick.measured == Measurements(2e6, 50.0, 150.0)
    # x̂ starts from what was measured, α_M from the last plausible estimate
    assert tick.output.x_hat[DP] == 2e6 and tick.output.x_hat[OMEGA_M] == 50.0
    assert tick.output.x_hat[ALPHA_M] == paper.alpha_m_ref(0.0)
    assert bus.commands("SERVO_P_CMD")[-1]["U_P_V"] == tick.u_p_sent_v
    assert bus.commands("RIGCTL_HEARTBEAT")[-1]["HB_STATE"] == S.RUNNING
