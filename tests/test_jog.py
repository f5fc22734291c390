"""rigctl jog: a sequence goes out through the runtime as written and limited, the pump
valve is neutral on every end (the sequence's, a fault, the abort pressure, the deadman),
and the identification experiment run over the bus identifies the plant behind it."""

from __future__ import annotations

import dataclasses
import queue
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.codec import load_database
from drivers.profile import shipped_quantisers
from rigctl.control.jog import SequencePlayer
from rigctl.identify.fit import FITTED
from rigctl.identify.plan import jog_scenario, load_experiment
from rigctl.jog import Deadman
from rigctl.names import CONTROL_COLUMNS
from rigctl.params import Fault, load_rig, load_scenario
from rigctl.recording.reader import read_recording
from rigctl.recording.writer import McapSink
from rigctl.runtime.safety import Cause, SafetyFault

from . import cli_probe
from .conftest import SCENARIOS
from .test_cli import refused
from .test_identify import drawn_plant
from .virtual_bus import run_over_virtual_bus

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
SERVO_CHECK = CONFIGS / "jog" / "servo_check.toml"
PAPER = load_scenario(SCENARIOS / "paper.toml")


def jog(sequence, base=PAPER, **kw):
    """The jog of ``sequence`` (a path or an Experiment) in lockstep over the virtual bus:
    (outcome, commands as planned, u_P of every SERVO_P_CMD frame sent, the loop)."""
    exp = load_experiment(sequence) if isinstance(sequence, Path) else sequence
    sc, commands = jog_scenario(base, exp)
    player = SequencePlayer(sc.model, sc.controller, sc.t_s_s, commands, sc.alpha_m_ref(0.0))
    loop, _, outcome, frames = run_over_virtual_bus(sc, lockstep=True, controller=player,
                                                    dp_abort_pa=exp.dp_abort_pa, **kw)  # fmt: skip
    msg = load_database().get_message_by_name("SERVO_P_CMD")
    u_p = [msg.decode(m.data)["U_P_V"] for m in frames if m.arbitration_id == msg.frame_id]
    return outcome, commands, np.array(u_p), loop


def test_a_jog_sends_its_sequence_and_ends_with_the_pump_valve_neutral():
    outcome, commands, u_p, loop = jog(SERVO_CHECK)
    assert outcome.exit_code == 0, outcome
    assert outcome.ticks == len(commands)
    q = shipped_quantisers()
    planned = [q.u_p_v(u) for u in commands[:, 0]]
    assert list(u_p[: len(planned)]) == planned  # tick by tick, as quantised on the bus
    assert u_p[-1] == 0.0 and len(u_p) == len(planned) + 1  # then the safe values, once
    # u_M as planned too (the recorded trace holds what was sent)
    sent_u_m = loop.trace.control[:, CONTROL_COLUMNS.index("u_m_v")]
    assert list(sent_u_m) == [q.u_m_v(u) for u in commands[:, 1]]


def strong(dp_abort_pa: float):
    """A step of u_P with the motor at its minimum stop: the pressure rises fast."""
    exp = load_experiment(SERVO_CHECK)
    segments = (dataclasses.replace(exp.segments[0], duration_s=1.0),
                dataclasses.replace(exp.segments[0], duration_s=4.0, u_p_v=0.15))  # fmt: skip
    return dataclasses.replace(exp, segments=segments, dp_abort_pa=dp_abort_pa)


def test_a_pressure_beyond_the_abort_limit_stops_the_jog_with_the_valve_neutral():
    free_outcome, _, _, free = jog(strong(4.0e7))
    assert free_outcome.exit_code == 0
    dp = free.trace.control[:, CONTROL_COLUMNS.index("dp_meas_pa")]
    limit = 0.5 * float(np.abs(dp).max())  # reached in the free run, so the jog must stop
    outcome, _, u_p, loop = jog(strong(limit))
    assert outcome.exit_code == Cause.DP_LIMIT, outcome
    assert "beyond the abort limit" in outcome.message
    assert 0 < outcome.ticks < len(dp)
    assert u_p[-1] == 0.0
    seen = loop.trace.control[: outcome.ticks, CONTROL_COLUMNS.index("dp_meas_pa")]
    assert np.abs(seen).max() <= limit  # no tick ran on a pressure beyond it


def test_a_fault_during_a_jog_puts_the_valve_neutral():
    outcome, _, u_p, _ = jog(SERVO_CHECK, faults=[Fault("drop", "DP_SENSOR", 5.0, 1.0)])
    assert outcome.exit_code == Cause.RIG_LOST, outcome
    assert u_p[-1] == 0.0


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(0.0, 3.0), min_size=1, max_size=20), st.floats(0.2, 2.0))
def test_the_deadman_fires_once_when_a_gap_passes_its_timeout(gaps, timeout_s):
    """Confirmations ``gaps`` s apart, each checked just before it comes."""
    now = [0.0]
    deadman = Deadman(timeout_s, clock=lambda: now[0])
    fired, expected, last = [], [], 0.0
    for gap in gaps:
        now[0] += gap
        if now[0] - last > timeout_s and not expected:
            expected.append(now[0])
        try:
            deadman.check()
        except SafetyFault as exc:
            assert exc.cause == Cause.DEADMAN and "no confirmation" in str(exc)
            fired.append(now[0])
        deadman.confirm()
        last = now[0]
    assert fired == expected


def test_lines_on_the_input_are_confirmations():
    now = [0.0]
    q: queue.Queue = queue.Queue()
    deadman = Deadman(1.0, iter(q.get, None), clock=lambda: now[0])
    for i in range(1, 11):
        now[0] += 0.9  # 9 s in all, never 1 s without a line
        q.put("\n")
        wait_until(lambda i=i: deadman.confirmations == i)
        deadman.check()
    q.put(None)  # end of input: no more confirmations
    now[0] += 1.1
    with pytest.raises(SafetyFault, match=r"no confirmation for 1\.1 s"):
        deadman.check()


def wait_until(condition, timeout_s: float = 30.0) -> None:
    """For the reader thread (no timing is asserted: the bound only ends a broken run)."""
    end = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < end, "the deadman's reader thread took no line"
        time.sleep(0.001)


def test_a_jog_without_confirmations_stops_on_the_deadman():
    """In lockstep the sequence would take ~1 s of wall time; no line ever comes."""
    deadman = Deadman(0.2, iter(()))
    outcome, _, u_p, _ = jog(SERVO_CHECK, stop=lambda: deadman.check() or False)
    assert outcome.exit_code == Cause.DEADMAN, outcome
    assert "deadman" in outcome.message
    assert len(u_p) == 0 or u_p[-1] == 0.0


def test_identify_on_the_rig_runs_the_experiment_records_and_fits_it(tmp_path):
    """``rigctl identify --on-rig`` on a virtual rig whose plant is drawn within ±30 %
    (lockstep, unattended on the software bus): configs/identify.toml jogged over the bus,
    recorded, fitted; the rig TOML it writes holds every parameter within 5 %."""
    exp = load_experiment(CONFIGS / "identify.toml")
    true = drawn_plant(7)
    rig_scenario = jog_scenario(dataclasses.replace(PAPER, plant=true), exp)[0]
    channel = cli_probe.new_channel()
    toml, rec = tmp_path / "identified.toml", tmp_path / "experiment.mcap"
    w = cli_probe.rigctl(["identify", "--on-rig", "--bus", f"virtual:{channel}", "--lockstep",
                          "--unattended", "--record", str(rec), "--rig-toml", str(toml)],
                         channel, rig=cli_probe.lockstep_rig(rig_scenario, channel))  # fmt: skip
    assert w.code == 0, w.stderr
    assert f"recorded in {rec}" in w.stdout
    assert read_recording(rec).meta("rigctl.run")["jog"] == str(CONFIGS / "identify.toml")
    identified = load_rig(toml)
    for name in FITTED:
        assert abs(getattr(identified, name) / getattr(true, name) - 1) <= 0.05, name


def test_identify_on_the_rig_is_refused_without_a_recording_and_fits_nothing_after_a_stop(
    tmp_path,
):
    refused(cli_probe.rigctl(["identify", "--on-rig", "--bus", "virtual:x", "--unattended"]),
            "--on-rig: needs --record")  # fmt: skip
    refused(cli_probe.rigctl(["identify", "--simulate", "--record", str(tmp_path / "r.mcap")]),
            "--record: only with --on-rig")  # fmt: skip
    # no rig on the bus: the jog's own exit (no sensor frames: not armed), no fit
    toml = tmp_path / "identified.toml"
    w = cli_probe.rigctl(["identify", "--on-rig", "--bus", "virtual:nobody", "--lockstep",
                          "--unattended", "--rig-timeout", "0.5", "--record",
                          str(tmp_path / "r.mcap"), "--rig-toml", str(toml)])  # fmt: skip
    assert w.code == Cause.RIG_LOST, w
    assert "not armed within 0.5 s" in w.stderr
    assert "did not end normally (exit 3): nothing fitted" in w.stderr
    assert not toml.exists()


def test_a_bad_sequence_is_refused_with_file_and_key(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(SERVO_CHECK.read_text().replace("u_p_max_v = 0.15", "u_p_max_v = -1"))
    refused(cli_probe.rigctl(["jog", str(bad), "--bus", "virtual:x", "--unattended"]),
            f"{bad}:limits.u_p_max_v")  # fmt: skip


def test_unattended_is_refused_on_a_can_adapter():
    refused(cli_probe.rigctl(["jog", str(SERVO_CHECK), "--bus", "pcan:PCAN_USBBUS1",
                              "--unattended"]), "--unattended: not on a CAN adapter")  # fmt: skip


def test_a_jog_recording_is_not_replayed_but_says_why(tmp_path):
    sc, _ = jog_scenario(PAPER, load_experiment(SERVO_CHECK))
    path = tmp_path / "jog.mcap"
    McapSink(path, sc, lockstep=True, run_info={"jog": str(SERVO_CHECK)}).close()
    w = cli_probe.rigctl(["replay", str(path)])
    assert w.code == 2, w
    assert "a jog of" in w.stderr and "nothing to replay" in w.stderr
