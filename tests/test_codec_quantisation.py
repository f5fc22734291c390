"""The simulation's quantisation is the bus's encoding, bit for bit, on every profile."""

import math

import numpy as np
import pytest

from drivers.profile import COMMAND_ROLES, PROFILE_DIR, SENSOR_ROLES, RoleCodec, load_profile

PROFILES = sorted(PROFILE_DIR.glob("*.toml"))


@pytest.mark.parametrize("path", PROFILES, ids=lambda p: p.stem)
@pytest.mark.parametrize("role", [*SENSOR_ROLES, *COMMAND_ROLES])
def test_quantiser_equals_the_profiles_frame_round_trip(path, role):
    """``rigctl sim`` quantises by Quantisers; the runtime sends and receives frames: the
    two agree to the last bit over the signal's range and beyond it (clipped)."""
    codec = RoleCodec(load_profile(path))
    q = getattr(codec.quantisers(), role)
    m = codec.profile.role(role)
    sig = codec.profile.db.get_message_by_name(m.message).get_signal_by_name(m.signal)
    lo, hi = sorted((m.to_si(sig.minimum), m.to_si(sig.maximum)))
    span = hi - lo
    others = {r.role: 0.0 for r in codec.profile.signals.values() if r.message == m.message}
    edges = [-0.0, 0.0, 1e-300, -1e-300, lo, hi]  # signed zeros: a map that is the identity
    for x in [*np.random.default_rng(0).uniform(lo - 0.1 * span, hi + 0.1 * span, 300), *edges]:
        _, roles = codec.decode(codec.encode(m.message, others | {role: float(x)}))
        assert q(float(x)) == roles[role]
        assert math.copysign(1.0, q(float(x))) == math.copysign(1.0, roles[role])
        expected = min(max(float(x), lo), hi)
        assert abs(q(float(x)) - expected) <= abs(m.scale) * sig.scale / 2 + 1e-9 * abs(expected)
