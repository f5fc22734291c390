"""The compiled plant (virtual_rig/_plant.pyx): a batch member gets its own plant's bits,
inputs broadcast as documented, and bad inputs are refused by name."""

import dataclasses
import math
import pickle

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rigctl.control.batch import stack
from virtual_rig.plant import (
    PlantParams,
    derivative,
    disturbances,
    integrate,
    torque_nm,
    vector_field,
)

FACTORS = ("c_h_m3_per_pa", "k_m_per_v", "k_p_per_v", "t_up_s", "t_um_s", "coulomb_nm",
           "d_v_nm_s_per_rad", "j_v_kg_m2", "leak_m3_per_s_pa")  # fmt: skip


def states(rig):
    return st.tuples(
        st.floats(-1.0, 1.0),
        st.floats(rig.eps_m, 1.0),
        st.floats(-rig.dp_max_pa, rig.dp_max_pa),
        st.floats(-400.0, 400.0),
    )


def drawn_plants(rig, seeds, scale=0.25):
    """Plants with each FACTORS field scaled within ±scale, one per seed."""
    plants = []
    for seed in seeds:
        rng = np.random.default_rng(seed)
        plants.append(
            dataclasses.replace(
                rig, **{f: getattr(rig, f) * rng.uniform(1 - scale, 1 + scale) for f in FACTORS}
            )
        )
    return plants


@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_a_batch_member_is_its_own_plant_to_the_bit(rig, data):
    """Every function on a batch of parameter sets and states gives, member by member, the
    floats of the one-plant call."""
    n = data.draw(st.integers(1, 6))
    plants = drawn_plants(rig, data.draw(st.lists(st.integers(0, 2**32 - 1), min_size=n,
                                                   max_size=n)))  # fmt: skip
    xs = [data.draw(states(rig)) for _ in range(n)]
    u_p = data.draw(st.lists(st.floats(-12.0, 12.0), min_size=n, max_size=n))
    u_m = data.draw(st.lists(st.floats(-12.0, 12.0), min_size=n, max_size=n))
    omega_p = data.draw(st.floats(0.0, 250.0))
    dt = data.draw(st.sampled_from([0.001, 0.013, 0.05, 0.1]))
    batch = PlantParams(stack(plants))
    x = tuple(np.array(c) for c in zip(*xs, strict=True))
    u = (np.array(u_p), np.array(u_m), omega_p)
    together = (
        integrate(x, *u, dt, batch),
        derivative(x, *u, batch),
        vector_field(x, *u, 1e-5, 3.0, batch),
        disturbances(x, omega_p, batch),
    )
    torques = torque_nm(x, batch)
    for i, (p, xi) in enumerate(zip(plants, xs, strict=True)):
        ui = (u_p[i], u_m[i], omega_p)
        alone = (
            integrate(xi, *ui, dt, p),
            derivative(xi, *ui, p),
            vector_field(xi, *ui, 1e-5, 3.0, p),
            disturbances(xi, omega_p, p),
        )
        for got, want in zip(together, alone, strict=True):
            assert [float(c[i]) for c in got] == list(want)
            assert all(type(v) is float for v in want)
        assert float(torques[i]) == torque_nm(xi, p)


def test_inputs_broadcast_against_the_parameter_sets(rig):
    """One parameter set with many states, many sets with one state: each row is the
    one-plant call."""
    x = (np.array([0.1, 0.5]), 0.8, np.array([1e7, -2e6]), 30.0)
    got = integrate(x, 3.0, np.array([5.0, 9.0]), 150.0, 0.05, rig)
    for i in range(2):
        xi = (float(x[0][i]), 0.8, float(x[2][i]), 30.0)
        assert [float(c[i]) for c in got] == list(integrate(xi, 3.0, (5.0, 9.0)[i], 150.0,
                                                            0.05, rig))  # fmt: skip
    plants = drawn_plants(rig, [1, 2, 3])
    batch = PlantParams(stack(plants))
    got = integrate((0.2, 0.7, 5e6, 40.0), 2.0, 6.0, 140.0, 0.05, batch)
    assert got[0].shape == (3,)
    for i, p in enumerate(plants):
        assert [float(c[i]) for c in got] == list(integrate((0.2, 0.7, 5e6, 40.0), 2.0, 6.0,
                                                            140.0, 0.05, p))  # fmt: skip


def test_end_stops_hold_and_nan_propagates(rig):
    """The angles stay within their stops whatever the command; a NaN input gives a NaN
    state, not an exception or a clipped number (the caller's checks see it)."""
    x = integrate((0.99, rig.eps_m + 0.01, 0.0, 0.0), 50.0, -50.0, 150.0, 0.5, rig)
    assert x[0] == 1.0 and x[1] == rig.eps_m
    x = integrate((0.0, 0.5, math.nan, 0.0), 1.0, 1.0, 150.0, 0.05, rig)
    assert math.isnan(x[2]) and math.isnan(x[3])
    x = integrate((math.nan, 0.5, 0.0, 0.0), 1.0, 1.0, 150.0, 0.05, rig)
    assert math.isnan(x[0])


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda r: integrate((0.0, 0.5, 0.0), 1.0, 1.0, 150.0, 0.05, r), "4 components"),
        (lambda r: torque_nm((0.0,) * 5, r), "4 components"),
        (lambda r: integrate((0.0, 0.5, 0.0, 0.0), 1.0, 1.0, 150.0, math.nan, r), "dt = nan"),
        (lambda r: integrate((0.0, 0.5, 0.0, 0.0), 1.0, 1.0, 150.0, -0.05, r), "dt = -0.05"),
        (lambda r: integrate((0.0, 0.5, 0.0, 0.0), 1.0, 1.0, 150.0, math.inf, r), "dt = inf"),
        (lambda r: integrate((0.0, 0.5, 0.0, 0.0), 1.0, 1.0, 150.0, 0.05, r, 0.0), "substep = 0.0"),
        (
            lambda r: integrate((0.0, 0.5, 0.0, 0.0), 1.0, 1.0, 150.0, 1e5, r, 1e-3),
            "over 1e6 substeps",
        ),
        (
            lambda r: derivative((np.zeros(2), 0.5, 0.0, 0.0), np.zeros(3), 1.0, 1.0, r),
            "plant inputs of shapes",
        ),
        (lambda r: derivative((np.zeros((2, 2)), 0.5, 0.0, 0.0), 1.0, 1.0, 1.0, r), "1-D arrays"),
        (
            lambda r: derivative(
                (np.zeros(2), 0.5, 0.0, 0.0),
                1.0,
                1.0,
                1.0,
                PlantParams(stack(drawn_plants(r, [1, 2, 3]))),
            ),
            "3 parameter sets",
        ),
        (
            lambda r: PlantParams(
                dataclasses.replace(r, c_h_m3_per_pa=np.ones(2), k_m_per_v=np.ones(3))
            ),
            "plant parameters of different lengths",
        ),
        (
            lambda r: PlantParams(dataclasses.replace(r, c_h_m3_per_pa=np.ones((2, 2)))),
            "floats or 1-D arrays",
        ),
    ],
)
def test_bad_inputs_are_refused_by_name(rig, call, message):
    with pytest.raises(ValueError, match=message):
        call(rig)


def test_packed_parameters_pickle(rig):
    """A packed plant crosses a process boundary (a Dask worker) with its numbers."""
    for p in (PlantParams(rig), PlantParams(stack(drawn_plants(rig, [4, 5])))):
        back = pickle.loads(pickle.dumps(p))
        assert back.size == p.size
        x = (np.array([0.1, 0.2]), 0.6, 2e6, 10.0)
        for a, b in zip(integrate(x, 1.0, 2.0, 150.0, 0.05, p),
                        integrate(x, 1.0, 2.0, 150.0, 0.05, back), strict=True):  # fmt: skip
            assert np.array_equal(a, b)
