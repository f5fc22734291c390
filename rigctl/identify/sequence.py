"""Scripted servo command sequences for commissioning and identification experiments.

A sequence is a list of segments, each a TOML table ``{ s = ..., u_p_v = ..., u_m_v = ...}``:
the commands step to the given levels and hold for ``s`` seconds; a level left out keeps
the previous one; ``ramp = true`` moves linearly to the levels over ``s`` instead;
``chirp_v = A, chirp_hz = [f0, f1]`` adds a linear chirp of amplitude A on u_P (around its
level) sweeping f0 to f1 over the segment. Every command is then limited in amplitude and
in rate (a slew limit per tick), so no sequence can drive a servo beyond its configured
limits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from rigctl.numbers import finite_number
from rigctl.params import ConfigError

SEGMENT_KEYS = frozenset({"s", "u_p_v", "u_m_v", "ramp", "chirp_v", "chirp_hz"})


@dataclass(frozen=True)
class Segment:
    duration_s: float
    u_p_v: float | None = None  # None: keep the previous level
    u_m_v: float | None = None
    ramp: bool = False
    chirp_v: float = 0.0
    chirp_hz: tuple[float, float] = (0.0, 0.0)


@dataclass(frozen=True)
class Limits:
    """What a sequence may command: |u| and |du/dt| per servo."""

    u_p_max_v: float
    u_m_min_v: float
    u_m_max_v: float
    u_p_rate_v_per_s: float
    u_m_rate_v_per_s: float


def number(
    table: dict[str, Any], key: str, where: str, problems: list[str],
    lo: float = -math.inf, hi: float = math.inf, *, required: bool = False,
) -> float | None:  # fmt: skip
    """``table[key]`` as a float in [lo, hi]; None (and a problem naming ``where.key``) if
    it is not one; None without a problem if it is absent and not required."""
    value = table.get(key)
    if value is None and not required:
        return None
    number = finite_number(value)
    if number is None or not lo <= number <= hi:
        problems.append(f"{where}.{key}: {value!r} is not a number in [{lo:g}, {hi:g}]")
        return None
    return number


def parse_segments(items: Any, where: str) -> tuple[Segment, ...]:
    """Segments from a TOML array of tables; ConfigError naming ``where[i].key``."""
    if not isinstance(items, list) or not items:
        raise ConfigError(f"{where}: expected a non-empty array of tables ([[...]])")
    problems: list[str] = []
    segments = []
    for i, table in enumerate(items):
        at = f"{where}[{i}]"
        if not isinstance(table, dict):
            problems.append(f"{at}: expected a table, got {table!r}")
            continue
        problems += [f"{at}.{k}: unknown key ({', '.join(sorted(SEGMENT_KEYS))})"
                     for k in sorted(table.keys() - SEGMENT_KEYS)]  # fmt: skip
        if "s" not in table:
            problems.append(f"{at}.s: missing (the segment's duration in seconds)")
        duration = number(table, "s", at, problems, 1e-3, 3600.0)
        ramp = table.get("ramp", False)
        if not isinstance(ramp, bool):
            problems.append(f"{at}.ramp: {ramp!r} is not true or false")
        hz = table.get("chirp_hz", [0.0, 0.0])
        if not (isinstance(hz, list) and len(hz) == 2
                and all(isinstance(f, int | float) and not isinstance(f, bool) and 0 <= f <= 50
                        for f in hz)):  # fmt: skip
            problems.append(f"{at}.chirp_hz: {hz!r} is not [f0, f1] in Hz within [0, 50]")
            hz = [0.0, 0.0]
        segments.append(Segment(
            duration_s=duration or 0.0,
            u_p_v=number(table, "u_p_v", at, problems, -10.0, 10.0),
            u_m_v=number(table, "u_m_v", at, problems, -10.0, 10.0),
            ramp=ramp is True,
            chirp_v=number(table, "chirp_v", at, problems, 0.0, 10.0) or 0.0,
            chirp_hz=(float(hz[0]), float(hz[1])),
        ))  # fmt: skip
    if problems:
        raise ConfigError(*problems)
    return tuple(segments)


def commands(
    segments: tuple[Segment, ...], t_s: float, limits: Limits, start: tuple[float, float]
) -> np.ndarray:
    """(ticks, 2): u_P and u_M of every tick of the sequence, from ``start`` (the commands
    before it), within the limits' amplitudes and rates."""
    rows = []
    u_p, u_m = start
    for seg in segments:
        n = max(1, round(seg.duration_s / t_s))
        t = np.arange(n) * t_s
        p_to = u_p if seg.u_p_v is None else seg.u_p_v
        m_to = u_m if seg.u_m_v is None else seg.u_m_v
        share = (np.arange(1, n + 1) / n) if seg.ramp else np.ones(n)
        p = u_p + share * (p_to - u_p)
        m = u_m + share * (m_to - u_m)
        if seg.chirp_v:
            f0, f1 = seg.chirp_hz
            # a linear chirp: the phase is the integral of f0 + (f1 - f0) t / T
            phase = 2 * np.pi * (f0 * t + 0.5 * (f1 - f0) * t**2 / (n * t_s))
            p = p + seg.chirp_v * np.sin(phase)
        rows.append(np.column_stack((p, m)))
        u_p, u_m = p_to, m_to
    wanted = np.vstack(rows)
    return limited(wanted, t_s, limits, start)


def limited(
    wanted: np.ndarray, t_s: float, limits: Limits, start: tuple[float, float]
) -> np.ndarray:
    """The commands clipped to the amplitude limits, then slewed at the rate limits."""
    lo = np.array([-limits.u_p_max_v, limits.u_m_min_v])
    hi = np.array([limits.u_p_max_v, limits.u_m_max_v])
    step = np.array([limits.u_p_rate_v_per_s, limits.u_m_rate_v_per_s]) * t_s
    out = np.empty_like(wanted)
    prev = np.clip(np.asarray(start, dtype=float), lo, hi)
    for k, row in enumerate(np.clip(wanted, lo, hi)):
        prev = prev + np.clip(row - prev, -step, step)
        out[k] = prev
    return out
