"""Hypothesis fuzz of the frame decoder (scripts/fuzz_decoder.py runs >= 100 000 frames)."""

from hypothesis import HealthCheck, given, settings

from .frame_fuzz import Tally, cases, check


def test_decoder_fuzz():
    tally = Tally()

    @settings(max_examples=3000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(cases())
    def prop(case):
        check(case, tally)
        assert not tally.escaped, tally.escaped[0]
        assert tally.invalid_rejected == tally.invalid
        assert tally.valid_round_trips == tally.valid

    prop()
    assert tally.valid > 100 and tally.invalid > 1000 and tally.garbage > 2000
