"""State-dependent coefficient (SDC) functions of the HST model, eq. (16) and (37).

They factor the nonlinear terms of eq. (9) as coefficient × state, so that the SDRE
designs see a linear structure at every operating point (ERRATA 5):
f·α_P is the exact pump-flow term, f_2·α_M the exact motor-flow term, f_3·Δp the exact
motor torque over J_V. f_1 of eq. (37) is f of eq. (16).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

if TYPE_CHECKING:
    from rigctl.params import RigParams


class MathOps(NamedTuple):
    """The functions the laws call, for plain floats (the runtime: FLOATS) or for arrays
    of a batch of runs (rigctl.control.batch: ARRAYS), which give the same bits element
    for element (numpy's sin, cos, tan, exp round as the math module's on the platforms
    tests/test_batch.py passes on; ``min``/``max`` keep Python's ``min(a, b)``: a unless
    b < a). One text of each equation serves both."""

    sin: Callable[[Any], Any]
    cos: Callable[[Any], Any]
    tan: Callable[[Any], Any]
    exp: Callable[[Any], Any]
    sinc: Callable[[Any], Any]
    min: Callable[[Any, Any], Any]
    max: Callable[[Any, Any], Any]
    entries: Callable[[np.ndarray], Any]  # a vector's or matrix's entries: floats, or (B,)


def sinc(x: float) -> float:
    """Unnormalised sinc, sin(x)/x with sinc(0) = 1 (ERRATA 2; not numpy's np.sinc)."""
    return math.sin(x) / x if x != 0.0 else 1.0


def _sinc_array(x: np.ndarray) -> np.ndarray:
    safe = np.where(x != 0.0, x, 1.0)
    return np.where(x != 0.0, np.sin(safe) / safe, 1.0)


def _min_array(a: Any, b: Any) -> np.ndarray:
    return np.where(b < a, b, a)


def _max_array(a: Any, b: Any) -> np.ndarray:
    return np.where(b > a, b, a)


def _entries_stacked(x: np.ndarray) -> np.ndarray:
    """x (B, n) or (B, n, m) as its entries' (B,) arrays, nested as x[0].tolist() is."""
    return np.moveaxis(x, 0, -1)


FLOATS = MathOps(math.sin, math.cos, math.tan, math.exp, sinc, min, max, np.ndarray.tolist)
ARRAYS = MathOps(np.sin, np.cos, np.tan, np.exp, _sinc_array, _min_array, _max_array,
                 _entries_stacked)  # fmt: skip


def f_pump(alpha_p: float, omega_p: float, p: RigParams, ops: MathOps = FLOATS) -> float:
    """f of eq. (16), which is f_1 of eq. (37):

    2 V_P ω_P sinc(α_Pmax α_P) α_Pmax / (C_H cos(α_Pmax α_P)).
    """
    x = p.alpha_p_max_rad * alpha_p
    return (
        2.0
        * p.v_p_m3_per_rad
        * omega_p
        * ops.sinc(x)
        * p.alpha_p_max_rad
        / (p.c_h_m3_per_pa * ops.cos(x))
    )


def f_c(alpha_m: float, p: RigParams, ops: MathOps = FLOATS) -> float:
    """f_c of eq. (16): V_M sin(α_Mmax α_M), the motor torque per unit Δp."""
    return p.v_m_m3_per_rad * ops.sin(p.alpha_m_max_rad * alpha_m)


def f_2(alpha_m: float, omega_m: float, p: RigParams, ops: MathOps = FLOATS) -> float:
    """f_2 of eq. (37): -2 V_M ω_M sinc(α_Mmax α_M) α_Mmax / C_H."""
    return (
        -2.0
        * p.v_m_m3_per_rad
        * omega_m
        * ops.sinc(p.alpha_m_max_rad * alpha_m)
        * p.alpha_m_max_rad
        / p.c_h_m3_per_pa
    )


def f_3(alpha_m: float, p: RigParams, ops: MathOps = FLOATS) -> float:
    """f_3 of eq. (37): V_M sin(α_Mmax α_M) / J_V."""
    return f_c(alpha_m, p, ops) / p.j_v_kg_m2
