"""The laws' matrices from their entries (rigctl/control/_entries.pyx): numpy's own array
of the same nested tuples, to the bit, and refused shapes named."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from rigctl.control import _entries

array = _entries.array

NUMBERS = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-(2**53), 2**53))


@given(st.integers(0, 7).flatmap(lambda n: st.lists(NUMBERS, min_size=n, max_size=n)))
def test_a_vector_is_numpys(entries):
    got, want = array(tuple(entries)), np.array(entries, dtype=float)
    assert got.dtype == np.float64 and got.shape == want.shape
    assert got.tobytes() == want.tobytes()


@given(st.integers(1, 7), st.integers(1, 7), st.data())
def test_a_matrix_is_numpys(rows, cols, data):
    entries = tuple(tuple(data.draw(st.lists(NUMBERS, min_size=cols, max_size=cols)))
                    for _ in range(rows))  # fmt: skip
    got, want = array(entries), np.array(entries, dtype=float)
    assert got.shape == (rows, cols) and got.flags.c_contiguous
    assert got.tobytes() == want.tobytes()


def test_numpy_floats_are_numbers():
    assert array((np.float64(0.1), 2)).tolist() == [0.1, 2.0]


def test_refused():
    with pytest.raises(ValueError, match="row 1 has 1 entries, row 0 2"):
        array(((1.0, 2.0), (3.0,)))
    with pytest.raises(TypeError):
        array((1.0, "2"))
    with pytest.raises(TypeError):
        array(((1.0, None),))
