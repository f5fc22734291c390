"""Rig profiles: the shipped layout and a CANopen-style one map the controller's signals
onto their DBCs; frames round-trip in SI units; integrity checks exist where the profile
says; a bad profile names file:key."""

from __future__ import annotations

import json
import math
from pathlib import Path

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.codec import FrameCodec, FrameError
from drivers.profile import (
    DEFAULT_PROFILE,
    PROFILE_DIR,
    REQUIRED_ROLES,
    ProfileError,
    RoleCodec,
    load_profile,
)
from rigctl.names import PLANT_COLUMNS
from rigctl.params import load_scenario
from rigctl.sim import assemble, report, simulate

from .test_cli import short
from .virtual_bus import run_over_virtual_bus

CANOPEN = PROFILE_DIR / "canopen.toml"
PROFILES = [DEFAULT_PROFILE, CANOPEN]
# the controller's values and what each profile must carry within its resolution
VALUES = {"dp_pa": 1.234e7, "omega_m_rad_per_s": -37.7, "omega_p_rad_per_s": 157.0,
          "u_p_v": -3.141, "u_m_v": 7.5}  # fmt: skip


@pytest.mark.parametrize("path", PROFILES, ids=lambda p: p.stem)
def test_every_role_round_trips_in_si_units(path):
    rc = RoleCodec(load_profile(path))
    for role, value in VALUES.items():
        message = rc.message_of(role)
        values = {m.role: VALUES.get(m.role, 0.0) for m in rc.profile.signals.values()
                  if m.message == message}  # fmt: skip
        frame, roles = rc.decode(rc.encode(message, values))
        assert frame.name == message
        q = rc.quantiser(role)
        assert roles[role] == pytest.approx(q(value), rel=1e-12, abs=1e-12)
        assert abs(roles[role] - value) <= 0.002 * abs(value)  # within the resolution


def test_the_shipped_profile_is_the_shipped_codec_bit_for_bit():
    """The default layout as a profile: the same frames as the codec built from the DBC
    alone."""
    plain, rc = FrameCodec(), RoleCodec(load_profile())
    a = plain.encode("DP_SENSOR", {"DP_PA": 1.234e7})
    b = rc.encode("DP_SENSOR", {"dp_pa": 1.234e7})
    assert (a.arbitration_id, bytes(a.data)) == (b.arbitration_id, bytes(b.data))
    assert plain.owner_ids == rc.codec.owner_ids


def test_canopen_frames_have_no_e2e_header_but_keep_range_checks():
    rc = RoleCodec(load_profile(CANOPEN))
    msg = rc.encode("PT_TPDO1", {"dp_pa": 2.0e7})
    assert msg.arbitration_id == 0x191 and msg.dlc == 5
    # no counter: the same frame twice is two valid samples, not a repeated counter
    assert rc.decode(msg)[1]["dp_pa"] == pytest.approx(2.0e7)
    assert rc.decode(msg)[1]["dp_pa"] == pytest.approx(2.0e7)
    # a value beyond the transducer's range is refused
    raw = int(500 / 0.01).to_bytes(4, "little", signed=True) + b"\0"
    with pytest.raises(FrameError, match=r"DP_BAR = 500\.0 outside"):
        rc.decode(can.Message(arbitration_id=0x191, data=raw, is_extended_id=False))
    # the commands are the controller's frames; the sensors are not
    ids = rc.codec.owner_ids
    assert {0x221, 0x222, 0x181, 0x080} <= ids and 0x191 not in ids


def test_the_shipped_profile_still_checks_crc_and_counter():
    rc = RoleCodec(load_profile())
    msg = rc.encode("DP_SENSOR", {"dp_pa": 1.0e6})
    bad = bytearray(msg.data)
    bad[3] ^= 0x01
    with pytest.raises(FrameError, match="CRC mismatch"):
        rc.decode(can.Message(arbitration_id=msg.arbitration_id, data=bad, is_extended_id=False))
    rc.decode(msg)
    with pytest.raises(FrameError, match="repeated"):
        rc.decode(msg)


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(PROFILES), st.binary(min_size=0, max_size=8), st.integers(0, 0x7FF))
def test_any_frame_is_decoded_or_refused_with_its_id(path, data, fid):
    rc = _codecs[path]
    msg = can.Message(arbitration_id=fid, data=data, is_extended_id=False)
    try:
        frame, roles = rc.decode(msg)
    except FrameError as exc:
        assert exc.frame_id == fid and f"0x{fid:03X}" in str(exc)
    else:
        assert all(math.isfinite(v) for v in roles.values()) and frame.name


_codecs = {p: RoleCodec(load_profile(p)) for p in PROFILES}


@pytest.mark.parametrize(
    ("edit", "problem"),
    [
        (
            ("SPEED_RPM", "SPEED"),
            "signals.omega_m_rad_per_s.signal: 'SPEED' is not a signal of ENC_TPDO1",
        ),
        (('"PT_TPDO1"', '"PT_TPDO9"'), "signals.dp_pa.message: 'PT_TPDO9' is not a message"),
        (("scale = 1.0e5", "scale = 0"), "signals.dp_pa.scale: must not be 0"),
        (("scale = 1.0e5", "scale = 1.0e5, sign = 2"), "signals.dp_pa.sign: 2 is not 1 or -1"),
        (("scale = 1.0e5", "scale = 1.0e5, gain = 2"), "signals.dp_pa.gain: unknown key"),
        (("hb_state = ", "hb_stat = "), "signals.hb_stat: unknown role"),
        (("u_m_v = ", "# u_m_v = "), "signals.u_m_v: missing"),
        (("canopen_rig.dbc", "none.dbc"), "profile.dbc: cannot read"),
    ],
)
def test_a_bad_profile_names_file_and_key(tmp_path, edit, problem):
    path = tmp_path / "p.toml"
    text = CANOPEN.read_text().replace(*edit)
    path.write_text(
        text.replace("../../drivers/", str(PROFILE_DIR.parent.parent / "drivers") + "/")
    )
    with pytest.raises(ProfileError) as err:
        load_profile(path)
    assert f"{path}:{problem}" in str(err.value)


def test_a_crc_must_be_byte_0_and_the_required_roles_are_listed(tmp_path):
    path = tmp_path / "p.toml"
    text = DEFAULT_PROFILE.read_text().replace(
        'DP_SENSOR = { crc = "DP_CRC"', 'DP_SENSOR = { crc = "DP_COUNTER"'
    )
    path.write_text(
        text.replace("../../drivers/", str(PROFILE_DIR.parent.parent / "drivers") + "/")
    )
    with pytest.raises(ProfileError, match=r"frames.DP_SENSOR.crc: DP_COUNTER must be byte 0"):
        load_profile(path)
    assert set(REQUIRED_ROLES) <= set(load_profile(CANOPEN).signals)
    assert Path(load_profile(CANOPEN).dbc).name == "canopen_rig.dbc"


@pytest.mark.parametrize("path", PROFILES, ids=lambda p: p.stem)
def test_the_paper_scenario_meets_its_accuracy_over_the_bus_on_every_profile(paper, path):
    """Controller and virtual rig in lockstep, both speaking the profile: only its frames
    are on the bus, the torque tracks within the paper scenario's 1 %, and every number is
    ``rigctl sim --profile``'s to the last bit (the sim quantises as the profile's frames)."""
    profile = load_profile(path)
    loop, rig, outcome, frames = run_over_virtual_bus(paper, lockstep=True, profile=profile)
    assert outcome.exit_code == 0, outcome
    assert {m.arbitration_id for m in frames} <= {m.frame_id for m in profile.db.messages}
    plant = np.array(rig.log.rows, dtype=float).reshape(-1, len(PLANT_COLUMNS))
    t = loop.trace
    over_bus = assemble(paper, t.control, plant, t.a_closed_loop, t.a_observer_error, 0.0)
    rep = report(over_bus)
    assert rep["torque_rms_error_nm"] <= 0.01 * rep["torque_range_nm"]
    alone = simulate(paper, quantisers=RoleCodec(profile).quantisers())
    np.testing.assert_array_equal(over_bus.trace, alone.trace)


def test_a_recording_decodes_the_frames_by_the_runs_profile(tmp_configs, tmp_path):
    from mcap.reader import make_reader

    from rigctl.recording.reader import read_recording, recorded_profile
    from rigctl.recording.schema import SIGNALS_TOPIC
    from rigctl.recording.writer import McapSink
    from rigctl.replay import replay

    profile = load_profile(CANOPEN)
    sc = load_scenario(short(tmp_configs, 1.0))  # a file: replay rebuilds it from its text
    path = tmp_path / "canopen.mcap"
    sink = McapSink(path, sc, lockstep=True, profile=profile)
    try:
        _, _, outcome, _ = run_over_virtual_bus(sc, sink, lockstep=True, profile=profile)
    finally:
        sink.close()
    assert outcome.exit_code == 0
    with open(path, "rb") as f:
        dp = [json.loads(m.data) for _, _, m in
              make_reader(f).iter_messages(topics=[SIGNALS_TOPIC.format("PT_TPDO1")])]  # fmt: skip
    assert len(dp) >= sc.ticks and {"DP_BAR", "PT_STATUS"} <= set(dp[-1])
    assert 0.0 < abs(dp[-1]["DP_BAR"]) < 450.0  # bar, as the transducer sends it
    # replay rebuilds the profile from the recording alone, and quantises by it
    rec = read_recording(path)
    assert recorded_profile(rec).signals == profile.signals
    result = replay(rec)
    assert result.exit_code == 0, result.report()
    assert result.ticks == sc.ticks and result.frames == 2 * sc.ticks
