"""The simulation's quantisation is the DBC's encoding, bit for bit."""

import numpy as np
import pytest

from drivers.codec import (
    DP_SIGNAL,
    OMEGA_M_SIGNAL,
    OMEGA_P_SIGNAL,
    U_M_SIGNAL,
    U_P_SIGNAL,
    load_database,
    quantiser,
)


@pytest.mark.parametrize("sig", [DP_SIGNAL, OMEGA_M_SIGNAL, OMEGA_P_SIGNAL, U_P_SIGNAL, U_M_SIGNAL])
def test_quantiser_equals_cantools_round_trip(sig):
    db = load_database()
    msg = db.get_message_by_name(sig[0])
    q = quantiser(sig)
    rng = np.random.default_rng(0)
    span = q.maximum - q.minimum
    for x in rng.uniform(q.minimum - 0.1 * span, q.maximum + 0.1 * span, 500):
        expected = min(max(x, q.minimum), q.maximum)
        data = {s.name: 0 for s in msg.signals} | {sig[1]: expected}
        decoded = db.decode_message(msg.frame_id, db.encode_message(msg.frame_id, data))
        assert q(float(x)) == decoded[sig[1]]
        assert abs(q(float(x)) - expected) <= q.resolution / 2 + 1e-9 * abs(expected)
