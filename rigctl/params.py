"""Typed, validated parameters from ``configs/*.toml``.

Every parameter carries its unit in its name, and beside its declaration the range it may
take (its unit, and why that range): a plausible physical range for a lab HST, narrowed
where the DBC (drivers/hst_rig.dbc) carries the quantity to what its signal can hold.
A parameter belongs to one TOML table (``[pump]``, ``[feedback]``, ...).

Loading checks everything it reads (types, finiteness, ranges, the scenario's references
against the rig's envelope, the fault parameters) and raises one :class:`ConfigError`
listing every problem, each naming ``file:table.key`` and what is allowed
(``configs/rig.toml:hydraulics.c_h_m3_per_pa: 1e-06 is outside the allowed range [1e-14,
1e-10] m³/Pa``).
"""

from __future__ import annotations

import bisect
import dataclasses
import itertools
import json
import math
import re
import tomllib
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from typing import Any, TypeVar, get_type_hints

import numpy as np

from drivers.codec import DP_SIGNAL, OMEGA_M_SIGNAL, OMEGA_P_SIGNAL, U_M_SIGNAL, U_P_SIGNAL
from drivers.codec import signal as dbc_signal
from rigctl.errors import RigctlError
from rigctl.numbers import finite_number
from rigctl.toml_base import read_over_base

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"

T = TypeVar("T")


class ConfigError(RigctlError, ValueError):
    """Configuration files or options are malformed: one problem a line, each naming the
    file and key (or the option) and what is allowed."""

    def __init__(self, *problems: str) -> None:
        super().__init__("\n".join(problems))
        self.problems = problems


class _Problems(list[str]):
    """The problems found in one pass, raised together."""

    def add(self, where: str, text: str) -> None:
        self.append(f"{where}: {text}")

    def take(self, exc: ConfigError) -> None:
        self.extend(exc.problems)

    def raise_any(self) -> None:
        if self:
            raise ConfigError(*self)


def _bounds(
    lo: float, hi: float, unit: str, table: str, *, or_zero: bool = False,
    dbc: tuple[str, str] | None = None, symmetric: bool = False,
) -> Any:  # fmt: skip
    """A parameter in ``[lo, hi]`` (also exactly 0 if ``or_zero``) of TOML table ``table``.
    With ``dbc``, also within that DBC signal's range; ``symmetric``: ±value within it (a
    limit or magnitude)."""
    return field(metadata={"lo": lo, "hi": hi, "unit": unit, "table": table,
                           "or_zero": or_zero, "dbc": dbc, "symmetric": symmetric})  # fmt: skip


def _flag(table: str) -> Any:
    return field(metadata={"table": table})


@dataclass(frozen=True)
class RigParams:
    """Physical parameters of the HST (eq. 1-9), its disturbances (eq. 43) and sensors.

    The controller's design model uses the first block; the disturbance models, sensor
    noise and the load are known to the virtual plant only.
    """

    # pump and motor displacement units, eq. (3) and (5). V~ from 1e-7 to 1e-3 m³/rad is
    # 0.2 to 2000 cm³/rev at ~20°: the smallest axial piston units to large industrial ones
    v_p_m3_per_rad: float = _bounds(1e-7, 1e-3, "m³/rad", "pump")
    # swashplate pumps reach 15-21°; 6-34° leaves margin either side
    alpha_p_max_rad: float = _bounds(0.1, 0.6, "rad", "pump")
    v_m_m3_per_rad: float = _bounds(1e-7, 1e-3, "m³/rad", "motor")
    # bent-axis motors reach 25-45°
    alpha_m_max_rad: float = _bounds(0.1, 0.8, "rad", "motor")
    # actuator lags, eq. (7): servo-valve-driven displacement units take 5 ms to 2 s
    t_up_s: float = _bounds(0.005, 2.0, "s", "pump")
    t_um_s: float = _bounds(0.005, 2.0, "s", "motor")
    # the full normalised angle at 1 to 100 V of servo input
    k_p_per_v: float = _bounds(0.01, 1.0, "1/V", "pump")
    k_m_per_v: float = _bounds(0.01, 1.0, "1/V", "motor")
    # ε_M, the angle bound below eq. (7): a bent-axis motor keeps 0.05-1 of its displacement
    # (ε_M = 0 would leave no torque to control, f_c of eq. 16 vanishing)
    eps_m: float = _bounds(0.05, 1.0, "", "motor")
    # the servo amplifiers' input range (industrial analogue inputs span ±1 to ±10 V), at
    # most what the DBC's command signals carry
    u_p_limit_v: float = _bounds(1.0, 10.0, "V", "pump", dbc=U_P_SIGNAL, symmetric=True)
    u_m_limit_v: float = _bounds(1.0, 10.0, "V", "motor", dbc=U_M_SIGNAL, symmetric=True)
    # pressure dynamics, eq. (6): 0.05-50 L of line per side at a bulk modulus of 0.5-2 GPa
    c_h_m3_per_pa: float = _bounds(1e-14, 1e-10, "m³/Pa", "hydraulics")
    # motor mechanics, eq. (8): a bare small motor (1e-4) up to a load machine with flywheel
    j_v_kg_m2: float = _bounds(1e-4, 20.0, "kg·m²", "mechanics")
    # viscous friction plus a speed-proportional load machine: 10 brakes 100 N·m at 10 rad/s
    d_v_nm_s_per_rad: float = _bounds(0.0, 10.0, "N·m·s/rad", "mechanics")
    # disturbance models of the virtual plant, eq. (43) (which takes 1e-12, 0.1, 7, 0.1):
    # 1e-11 leaks 21 L/min at 35 MPa, about a whole pump's flow; an unmodelled inertia up to
    # the modelled one; Coulomb friction up to the motor's torque; the tanh's speed scale
    leak_m3_per_s_pa: float = _bounds(0.0, 1e-11, "m³/(s·Pa)", "disturbance")
    tau_u_inertia_ratio: float = _bounds(0.0, 1.0, "", "disturbance")
    coulomb_nm: float = _bounds(0.0, 100.0, "N·m", "disturbance")
    coulomb_omega_rad_per_s: float = _bounds(1e-3, 10.0, "rad/s", "disturbance")
    # sensor noise of the virtual plant (standard deviations): up to 2.5 % of a 40 MPa
    # transducer's span, and 10 rad/s for a coarse speed estimate
    dp_noise_pa: float = _bounds(0.0, 1e6, "Pa", "sensors")
    omega_m_noise_rad_per_s: float = _bounds(0.0, 10.0, "rad/s", "sensors")
    # operating envelope: the gridded range for analysis and the plausibility limits, within
    # what the DBC's sensor signals carry (an electric pump drive turns forward, at 1 rad/s
    # or more)
    omega_p_min_rad_per_s: float = _bounds(1.0, 400.0, "rad/s", "envelope", dbc=OMEGA_P_SIGNAL)
    omega_p_max_rad_per_s: float = _bounds(1.0, 400.0, "rad/s", "envelope", dbc=OMEGA_P_SIGNAL)
    omega_m_min_rad_per_s: float = _bounds(-600.0, 600.0, "rad/s", "envelope", dbc=OMEGA_M_SIGNAL)
    omega_m_max_rad_per_s: float = _bounds(-600.0, 600.0, "rad/s", "envelope", dbc=OMEGA_M_SIGNAL)
    # relief settings of HST circuits lie between 1 and 45 MPa
    dp_max_pa: float = _bounds(1e6, 4.5e7, "Pa", "envelope", dbc=DP_SIGNAL, symmetric=True)


def packed(rig: RigParams, fields: tuple[str, ...], what: str) -> np.ndarray:
    """The ``fields`` of ``rig`` as a compiled kernel's parameter sets, float64 (sets,
    len(fields)): one set where they are floats, one per member where a batch's stacked
    RigParams holds 1-D arrays of one length; ValueError naming the ``what`` parameters
    where they are not."""
    values = [np.asarray(getattr(rig, f), dtype=np.float64) for f in fields]
    try:
        columns = np.broadcast_arrays(*values)
    except ValueError as e:
        shapes = {f: v.shape for f, v in zip(fields, values, strict=True) if v.ndim}
        raise ValueError(f"{what} parameters of different lengths: {shapes}") from e
    if columns[0].ndim > 1:
        raise ValueError(f"{what} parameters must be floats or 1-D arrays, not of shape "
                         f"{columns[0].shape}")  # fmt: skip
    return np.ascontiguousarray(np.stack(columns, axis=-1).reshape(-1, len(fields)))


# The observer's process noise (configs/controller.toml [observer]) is given per step of
# this length, the paper's T_s; another T_s scales its variance (q_observer).
OBSERVER_NOISE_STEP_S = 0.05


@dataclass(frozen=True)
class ControllerParams:
    """Weights of the SDRE PI feedback (eq. 22) and of the SDRE observer (eq. 40).

    Both are given by Bryson's rule, as the largest acceptable excursion (feedback) or the
    standard deviation per sampling step (observer) of each quantity, in its own unit:
    Q = diag(1/dev²), R = 1/dev_u², Q_e = diag(σ²), R_e = diag(σ_meas²). The same numbers
    scale the Riccati equations, so they stay well conditioned across the Pa-to-rad range.
    The upper bounds are about twice the range each quantity can take on the rig (the
    normalised angles ±1, Δp ±45 MPa, u ±10 V): a larger weight says "ignore it". The
    lower bounds lie far below any useful weight (below the DBC's resolution, 2 kPa and
    1 mV), where 1/dev² would still be far from overflowing.
    """

    # eq. (22): x_w = [alpha_P, dp, w]
    dev_alpha_p: float = _bounds(1e-4, 2.0, "", "feedback")
    dev_dp_pa: float = _bounds(1.0, 1e8, "Pa", "feedback")
    dev_w_nm_s: float = _bounds(1e-4, 1e4, "N·m·s", "feedback")
    dev_u_fb_v: float = _bounds(1e-4, 20.0, "V", "feedback")
    # the proportional part of eq. (25) on x - x_r, x_r = [0, r/f_c]: not in the paper
    reference_state_feedforward: bool = _flag("feedback")
    # [reference]: the torque reference generator (rigctl/control/reference.py), not in the
    # paper; with reference_state_feedforward only. Off: x_r = [0, r/f_c], no u_r.
    reference_generator: bool = _flag("reference")
    # a share of the swashplate range kept for the feedback (0.9 leaves the reference 10 %);
    # the swashplate rate, from 100 s across its range to what a 5 ms servo lag with ±10 V
    # reaches; the final approach's time constant; the jerk beyond which a reference is a
    # step (1 N·m/s³ is far below any ramp)
    ref_alpha_p_margin: float = _bounds(0.0, 0.9, "", "reference")
    ref_alpha_p_rate_per_s: float = _bounds(0.01, 1e3, "1/s", "reference")
    ref_time_constant_s: float = _bounds(1e-3, 10.0, "s", "reference")
    ref_jerk_max_nm_per_s3: float = _bounds(1.0, 1e9, "N·m/s³", "reference")
    # eq. (40): x_e = [alpha_P, alpha_M, dp, omega_M, q_U, tau_U], y_m = [dp, omega_M]
    sigma_alpha_p: float = _bounds(1e-6, 1.0, "", "observer")
    sigma_alpha_m: float = _bounds(1e-6, 1.0, "", "observer")
    sigma_dp_pa: float = _bounds(1.0, 1e7, "Pa", "observer")
    sigma_omega_m_rad_per_s: float = _bounds(1e-6, 100.0, "rad/s", "observer")
    sigma_q_u_m3_per_s: float = _bounds(1e-12, 1e-3, "m³/s", "observer")
    sigma_tau_u_nm: float = _bounds(1e-6, 100.0, "N·m", "observer")
    sigma_meas_dp_pa: float = _bounds(1.0, 1e7, "Pa", "observer")
    sigma_meas_omega_m_rad_per_s: float = _bounds(1e-6, 100.0, "rad/s", "observer")
    # Riccati solver: relative residual at which an iteration has converged (1e-14: about
    # what double precision can reach)
    dare_tol: float = _bounds(1e-14, 1e-3, "", "riccati")
    dare_max_iter: int = _bounds(1, 1000, "iterations", "riccati")
    # the gain-scheduled PI baseline's tuning rule (rigctl/control/gain_scheduled_pi.py)
    gs_max_sensitivity: float = _bounds(1.05, 10.0, "", "gain_scheduled_pi")
    gs_trim_torque_nm: float = _bounds(0.0, 1e4, "N·m", "gain_scheduled_pi")
    gs_grid_alpha_m: int = _bounds(2, 100, "points", "gain_scheduled_pi")
    gs_grid_omega_p: int = _bounds(2, 100, "points", "gain_scheduled_pi")
    gs_phase_margin_min_deg: float = _bounds(1.0, 89.0, "°", "gain_scheduled_pi")
    gs_phase_margin_max_deg: float = _bounds(1.0, 89.0, "°", "gain_scheduled_pi")
    gs_phase_margin_candidates: int = _bounds(1, 1000, "candidates", "gain_scheduled_pi")
    gs_crossover_candidates: int = _bounds(2, 10000, "candidates", "gain_scheduled_pi")

    def q_feedback(self) -> np.ndarray:
        """Diagonal of Q in eq. (22)."""
        return 1.0 / np.array([self.dev_alpha_p, self.dev_dp_pa, self.dev_w_nm_s]) ** 2

    def r_feedback(self) -> float:
        """R in eq. (22)."""
        return 1.0 / self.dev_u_fb_v**2

    def q_observer(self, t_s_s: float) -> np.ndarray:
        """Diagonal of Q_e in eq. (40) for steps of ``t_s_s``: the σ are given per step of
        OBSERVER_NOISE_STEP_S, and a random walk's variance grows with the time it walks,
        so σ² is scaled by t_s_s / OBSERVER_NOISE_STEP_S (1 at the paper's 20 Hz)."""
        sigma = np.array(
            [
                self.sigma_alpha_p,
                self.sigma_alpha_m,
                self.sigma_dp_pa,
                self.sigma_omega_m_rad_per_s,
                self.sigma_q_u_m3_per_s,
                self.sigma_tau_u_nm,
            ]
        )
        return sigma**2 * (t_s_s / OBSERVER_NOISE_STEP_S)

    def r_observer(self) -> np.ndarray:
        """Diagonal of R_e in eq. (40)."""
        return np.array([self.sigma_meas_dp_pa, self.sigma_meas_omega_m_rad_per_s]) ** 2


@dataclass(frozen=True)
class SafetyParams:
    """The runtime's safety settings: the [safety] table of the controller's file."""

    # a sensor counts as lost after stale_ticks (and at most MAX_BLIND_S, checked with the
    # scenario's T_s); stuck after stuck_frames equal frames (500 is 5 s at the sensors'
    # 10 ms cycle); u_P returns to neutral at once (0) or ramped, from the full ±10 V
    # within 2 s
    stale_ticks: int = _bounds(1, 10, "ticks", "safety")
    stuck_frames: int = _bounds(2, 500, "frames", "safety")
    safe_ramp_u_p_v_per_s: float = _bounds(5.0, 1e3, "V/s", "safety", or_zero=True)
    # arming: frames in a row on its DBC cycle that every sensor must deliver after
    # warm-up (100 is 1 s at the sensors' 10 ms cycle)
    arm_cycles: int = _bounds(2, 100, "frames", "safety")


# A controller blind for longer than this is not watching the rig: five times the servo
# amplifiers' own alive timeout (AliveTimeoutMs 100 in the DBC).
MAX_BLIND_S = 0.5


@dataclass(frozen=True)
class Reference:
    """A trajectory through knots, held between equal values and blended by a quintic
    smoothstep (continuous up to the second derivative) between different ones. The
    smoothstep is monotone, so between two knots the trajectory stays between their values."""

    t_s: tuple[float, ...]
    value: tuple[float, ...]

    @classmethod
    def constant(cls, value: float) -> Reference:
        """A reference held at ``value`` for the whole run."""
        return cls((0.0,), (value,))

    def __call__(self, t: float) -> float:
        knots, values = self.t_s, self.value
        if t <= knots[0]:
            return values[0]
        if t >= knots[-1]:
            return values[-1]
        i = bisect.bisect_right(knots, t) - 1
        s = (t - knots[i]) / (knots[i + 1] - knots[i])
        blend = s * s * s * (10.0 + s * (-15.0 + 6.0 * s))
        return values[i] + (values[i + 1] - values[i]) * blend


FAULTS = (
    "drop", "delay", "freeze", "corrupt_crc", "corrupt_payload", "out_of_range", "stuck",
    "babble", "bus_loss",
)  # fmt: skip
# the sensor frames a fault may act on, with the signal each carries
FAULT_TARGETS = {"DP_SENSOR": DP_SIGNAL, "OMEGA_M_SENSOR": OMEGA_M_SIGNAL,
                 "PUMP_DRIVE_SPEED": OMEGA_P_SIGNAL}  # fmt: skip


@dataclass(frozen=True)
class FaultParam:
    """The ``param`` of a fault: its unit, its allowed range and its default."""

    unit: str
    lo: float
    hi: float
    default: float
    open_lo: bool = False

    def allows(self, value: float) -> bool:
        return (self.lo < value if self.open_lo else self.lo <= value) and value <= self.hi

    def text(self) -> str:
        return _interval(self.lo, self.hi, self.unit, self.open_lo)


# delay: up to 10 s, beyond which a held frame is as good as dropped (and the frames held
# stay bounded, 1000 per sensor at its 10 ms cycle). babble: a 1 Mbit/s CAN bus carries
# at most ~9 eight-byte frames per ms; at least one frame per 10 ms plant step.
FAULT_PARAMS = {
    "delay": FaultParam("ms", 0.0, 10_000.0, 200.0, open_lo=True),
    "babble": FaultParam("frames/ms", 0.1, 10.0, 2.0),
}
# bus_loss takes the interface down in wall time, outside the rig's clock: at most a minute
MAX_BUS_LOSS_S = 60.0


def out_of_range_values(target: str) -> tuple[tuple[float, float], tuple[float, float], str]:
    """For ``out_of_range`` on ``target``: the DBC's physical range of its signal, what the
    signal's bits hold (the fault sends a value beyond the first, within the second), and
    the unit."""
    sig = dbc_signal(*FAULT_TARGETS[target])
    raw_lo = -(2 ** (sig.length - 1)) if sig.is_signed else 0
    raw_hi = 2 ** (sig.length - 1 if sig.is_signed else sig.length) - 1
    held = (raw_lo * sig.scale + sig.offset, raw_hi * sig.scale + sig.offset)
    return (float(sig.minimum), float(sig.maximum)), held, sig.unit or ""


def fault_problems(
    name: Any, target: Any, start_s: Any, duration_s: Any, param: Any
) -> list[tuple[str, str]]:
    """What is wrong with a fault's fields, as (field, problem) pairs; none if it is valid.
    ``target`` may be empty for bus_loss; ``param`` None takes the fault's default."""
    if name not in FAULTS:
        return [("name", f"unknown fault {_show(name)} (one of {', '.join(FAULTS)})")]
    out: list[tuple[str, str]] = []
    targets = ", ".join(FAULT_TARGETS)
    if not isinstance(target, str):
        out.append(("target", f"expected a frame name ({targets}), got {_show(target)}"))
    elif target not in FAULT_TARGETS and not (name == "bus_loss" and target == ""):
        out.append(("target", f"{target!r} is not one of {targets}"))
    start = finite_number(start_s)
    if start is None or start < 0:
        out.append(("start_s", f"expected a number of seconds in [0, ∞), got {_show(start_s)}"))
    duration = finite_number(duration_s)
    longest = MAX_BUS_LOSS_S if name == "bus_loss" else math.inf
    if duration is None or not 0 < duration <= longest:
        allowed = _interval(0, longest, open_lo=True)
        out.append(("duration_s", f"expected a number of seconds in {allowed}, "
                                  f"got {_show(duration_s)}"))  # fmt: skip
    if param is None:
        return out
    value = finite_number(param)
    if name in FAULT_PARAMS:
        spec = FAULT_PARAMS[name]
        if value is None or not spec.allows(value):
            out.append(("param", f"{name} takes a number in {spec.text()}, got {_show(param)}"))
    elif name != "out_of_range":
        out.append(("param", f"{name} takes no param, got {_show(param)}"))
    elif isinstance(target, str) and target in FAULT_TARGETS:
        (lo, hi), (held_lo, held_hi), unit = out_of_range_values(target)
        if value is None or lo <= value <= hi or not held_lo <= value <= held_hi:
            out.append(("param", f"out_of_range on {target} takes a value outside the DBC's "
                        f"[{lo:g}, {hi:g}] {unit} that its bits hold, within [{held_lo:g}, "
                        f"{held_hi:g}] {unit}; got {_show(param)}"))  # fmt: skip
    return out


@dataclass(frozen=True)
class Fault:
    """A named fault the virtual rig injects on one sensor frame (see virtual_rig/faults.py).

    ``param`` is the fault's parameter in its unit (FAULT_PARAMS; out_of_range: the value
    sent), its default if not given; None for faults without one."""

    name: str
    target: str
    start_s: float
    duration_s: float
    param: float | None = None

    def active(self, now_s: float) -> bool:
        return self.start_s <= now_s < self.start_s + self.duration_s

    def __post_init__(self) -> None:
        problems = fault_problems(self.name, self.target, self.start_s, self.duration_s,
                                  self.param)  # fmt: skip
        if problems:
            raise ValueError("; ".join(f"{key}: {text}" for key, text in problems))
        if self.param is None and self.name in FAULT_PARAMS:
            object.__setattr__(self, "param", FAULT_PARAMS[self.name].default)
        elif self.param is None and self.name == "out_of_range":
            # default: the largest value the signal's bits hold, beyond its physical range
            object.__setattr__(self, "param", out_of_range_values(self.target)[1][1])
        elif self.param is not None:
            object.__setattr__(self, "param", float(self.param))


@dataclass(frozen=True)
class Scenario:
    """A run: references, pump speed, timing, noise seed, and the plant it runs against."""

    name: str
    source: Path
    duration_s: float
    t_s_s: float
    seed: int
    alpha_m_ref: Reference
    tau_m_ref_nm: Reference
    omega_p_rad_per_s: Reference
    model: RigParams  # what the controller is designed with
    plant: RigParams  # what the virtual rig simulates: model plus the scenario's overrides
    controller: ControllerParams
    safety: SafetyParams
    faults: tuple[Fault, ...] = ()  # injected by the virtual rig (virtual_rig/faults.py)
    # [controller] name: one of rigctl.control.registry.CONTROLLERS (checked by preflight)
    controller_name: str = "full"

    @property
    def ticks(self) -> int:
        return round(self.duration_s / self.t_s_s)


# The scenario's own numbers: T_s from 1 ms (1 kHz; a real-time run needs sensors at least
# that fast, which the rig profile's cycles decide: rigctl.preflight.sensor_cycle) to
# MAX_BLIND_S (a longer tick leaves the rig unwatched); a run of at most a day.
T_S_RANGE_S = (0.001, MAX_BLIND_S)
MAX_DURATION_S = 86_400.0


# --------------------------------------------------------------------------- loading


def _interval(lo: float, hi: float, unit: str = "", open_lo: bool = False) -> str:
    right = "∞)" if hi == math.inf else f"{hi:g}]"
    return f"{'(' if open_lo else '['}{lo:g}, {right}" + (f" {unit}" if unit else "")


def _key(key: str) -> str:
    """A key as TOML writes it in a dotted key: bare, or quoted."""
    return key if re.fullmatch(r"[A-Za-z0-9_-]+", key) else json.dumps(key, ensure_ascii=False)


def _show(value: Any) -> str:
    """A value for a message, cut short if long."""
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def read_toml(path: Path) -> dict[str, Any]:
    """A TOML file's tables; ConfigError if it cannot be read, is not UTF-8 or not TOML."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such configuration file") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: a directory, not a configuration file") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror or exc}") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not UTF-8 text (byte 0x{data[exc.start]:02x} at offset "
                          f"{exc.start})") from None  # fmt: skip
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    except RecursionError:  # arrays nested thousands deep
        raise ConfigError(f"{path}: not valid TOML: nested too deeply") from None


def _flatten(table: dict[str, Any], prefix: str = "") -> list[tuple[str, str, Any]]:
    """(parameter name, dotted key, value) of every key, in tables or not; an empty table
    is an item of its own."""
    items: list[tuple[str, str, Any]] = []
    for key, value in table.items():
        if isinstance(value, dict) and value:
            items.extend(_flatten(value, f"{prefix}{_key(key)}."))
        else:
            items.append((key, prefix + _key(key), value))
    return items


@cache
def _field(cls: type, name: str) -> tuple[type, Any]:
    """A parameter's type and metadata."""
    return get_type_hints(cls)[name], {f.name: f for f in dataclasses.fields(cls)}[name].metadata


@cache
def _field_range(cls: type, name: str) -> tuple[float, float, str] | None:
    """(lo, hi, text) of a parameter with a range: its own, narrowed to its DBC signal's;
    the text says both."""
    meta = _field(cls, name)[1]
    if meta.get("lo") is None:
        return None
    lo, hi = meta["lo"], meta["hi"]
    dbc_note = ""
    if meta["dbc"] is not None:
        sig = dbc_signal(*meta["dbc"])
        smin, smax = float(sig.minimum), float(sig.maximum)
        if meta["symmetric"]:
            hi = min(hi, -smin, smax)
        else:
            lo, hi = max(lo, smin), min(hi, smax)
        dbc_note = f" (the DBC's {'.'.join(meta['dbc'])} carries [{smin:g}, {smax:g}])"
    text = _interval(lo, hi, meta["unit"]) + dbc_note
    return lo, hi, ("0 or " if meta["or_zero"] else "") + text


def _check_value(cls: type, name: str, value: Any, where: str, problems: _Problems) -> Any:
    """The value, converted to the parameter's type; None (and a problem) if invalid."""
    kind, meta = _field(cls, name)
    bounds = _field_range(cls, name)
    allowed = f" in {bounds[2]}" if bounds else ""
    if kind is bool:
        if not isinstance(value, bool):
            problems.add(where, f"expected true or false, got {_show(value)}")
            return None
        return value
    if kind is int and (isinstance(value, bool) or not isinstance(value, int)):
        problems.add(where, f"expected an integer{allowed}, got {_show(value)}")
        return None
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            problems.add(where, f"expected a number{allowed}, got {_show(value)}")
            return None
        value = float(value)
        if not math.isfinite(value):
            problems.add(where, f"expected a finite number{allowed}, got {value!r}")
            return None
    if bounds is not None:
        lo, hi, text = bounds
        if not lo <= value <= hi and not (meta.get("or_zero") and value == 0):
            problems.add(where, f"{value!r} is outside the allowed range {text}")
            return None
    return value


def _build(cls: type[T], items: list[tuple[str, str, Any]], path: Path,
           problems: _Problems) -> T | None:  # fmt: skip
    """A parameter dataclass from (name, dotted key, value) items: every unknown,
    misplaced, missing and invalid key is a problem; None if there is any."""
    fields = [f.name for f in dataclasses.fields(cls)]
    table_of = {name: _field(cls, name)[1]["table"] for name in fields}
    values: dict[str, Any] = {}
    seen: set[str] = set()
    for name, dotted, value in items:
        where = f"{path}:{dotted}"
        if value == {}:  # an empty table: a known one lacks keys (reported below)
            if dotted not in table_of.values():
                problems.add(where, f"unknown table for {cls.__name__}")
        elif name not in fields:
            problems.add(where, f"unknown key for {cls.__name__}")
        elif dotted != f"{table_of[name]}.{name}":  # TOML itself refuses a key given twice
            problems.add(where, f"unknown key ({name} belongs in [{table_of[name]}])")
        else:
            seen.add(name)
            checked = _check_value(cls, name, value, where, problems)
            if checked is not None:
                values[name] = checked
    for name in fields:
        if name not in seen:
            kind = _field(cls, name)[0]
            bounds = _field_range(cls, name)
            what = {bool: "true or false", float: "a number", int: "an integer"}[kind]
            allowed = f" in {bounds[2]}" if bounds else ""
            problems.add(f"{path}:{table_of[name]}.{name}", f"missing ({what}{allowed})")
    return cls(**values) if len(values) == len(fields) else None


def _rig_consistent(rig: RigParams, where: str, problems: _Problems) -> bool:
    """The envelope's minimum below its maximum (``where`` is file:table.)."""
    ok = True
    for lo, hi in (("omega_p_min_rad_per_s", "omega_p_max_rad_per_s"),
                   ("omega_m_min_rad_per_s", "omega_m_max_rad_per_s")):  # fmt: skip
        if getattr(rig, lo) >= getattr(rig, hi):
            problems.add(f"{where}{lo}", f"{getattr(rig, lo)!r} must be below {hi} "
                                         f"({getattr(rig, hi)!r})")  # fmt: skip
            ok = False
    return ok


def _load(cls: type[T], path: Path, problems: _Problems) -> T | None:
    try:
        data = read_toml(path)
    except ConfigError as exc:
        problems.take(exc)
        return None
    params = _build(cls, _flatten(data), path, problems)
    if isinstance(params, RigParams) and not _rig_consistent(params, f"{path}:envelope.",
                                                              problems):  # fmt: skip
        return None
    return params


def load_rig(path: Path) -> RigParams:
    problems = _Problems()
    rig = _load(RigParams, path, problems)
    problems.raise_any()
    assert rig is not None
    return rig


def _load_controller_file(
    path: Path, problems: _Problems
) -> tuple[ControllerParams | None, SafetyParams | None]:
    """The weights and the [safety] table of a controller file, checked together."""
    try:
        data = read_toml(path)
    except ConfigError as exc:
        problems.take(exc)
        return None, None
    # a key goes to the class that has it (a misplaced one is told where it belongs);
    # an unknown one in [safety] to SafetyParams, every other to ControllerParams
    safety_fields = {f.name for f in dataclasses.fields(SafetyParams)}
    weight_fields = {f.name for f in dataclasses.fields(ControllerParams)}
    safety, weights = [], []
    for item in _flatten(data):
        name, dotted, _ = item
        table = dotted.split(".")[0]
        own = name in safety_fields or (table == "safety" and name not in weight_fields)
        (safety if own else weights).append(item)
    controller = _build(ControllerParams, weights, path, problems)
    if controller is not None:
        lo, hi = controller.gs_phase_margin_min_deg, controller.gs_phase_margin_max_deg
        if lo > hi:
            problems.add(f"{path}:gain_scheduled_pi.gs_phase_margin_min_deg",
                         f"{lo!r} must not exceed gs_phase_margin_max_deg ({hi!r})")  # fmt: skip
            controller = None
    return controller, _build(SafetyParams, safety, path, problems)


def load_controller_file(path: Path) -> tuple[ControllerParams, SafetyParams]:
    """The controller file's weights and its [safety] table; ConfigError for any problem
    in the file."""
    problems = _Problems()
    controller, safety = _load_controller_file(path, problems)
    problems.raise_any()
    assert controller is not None and safety is not None
    return controller, safety


def load_controller(path: Path) -> ControllerParams:
    """The controller file's weights (its [safety] table is checked too)."""
    return load_controller_file(path)[0]


def _number_list(value: Any, where: str, what: str, problems: _Problems) -> list[float] | None:
    if not isinstance(value, list) or not value:
        problems.add(where, f"expected a non-empty list of {what}, got {_show(value)}")
        return None
    bad = [i for i, x in enumerate(value) if finite_number(x) is None]
    if bad:
        problems.add(f"{where}[{bad[0]}]", f"expected a finite number ({what}), got "
                                           f"{_show(value[bad[0]])}")  # fmt: skip
        return None
    return [float(x) for x in value]


def _reference(table: Any, where: str, unit: str, problems: _Problems) -> Reference | None:
    if not isinstance(table, dict):
        problems.add(where, f"expected a table with the lists t_s and value, got {_show(table)}")
        return None
    for key in sorted(table.keys() - {"t_s", "value"}):
        problems.add(f"{where}.{_key(key)}", "unknown key (a reference has t_s and value)")
    for key in ("t_s", "value"):
        if key not in table:
            problems.add(f"{where}.{key}", "missing (a list of numbers)")
    if not {"t_s", "value"} <= table.keys():
        return None
    t = _number_list(table["t_s"], f"{where}.t_s", "knot times in s", problems)
    v = _number_list(table["value"], f"{where}.value", f"values in {unit}", problems)
    if t is None or v is None:
        return None
    if len(t) != len(v):
        problems.add(f"{where}.value", f"{len(v)} values for {len(t)} knot times in t_s")
        return None
    bad = next((i for i, (a, b) in enumerate(itertools.pairwise(t)) if b <= a), None)
    if bad is not None:
        problems.add(f"{where}.t_s[{bad + 1}]", "knot times must increase strictly")
        return None
    return Reference(tuple(t), tuple(v))


def _check_knots(ref: Reference, where: str, lo: float, hi: float, text: str,
                 problems: _Problems) -> bool:  # fmt: skip
    """Every knot value in [lo, hi]: the smoothstep between knots stays between them."""
    bad = next((i for i, x in enumerate(ref.value) if not lo <= x <= hi), None)
    if bad is not None:
        problems.add(f"{where}.value[{bad}]", f"{ref.value[bad]!r} is outside {text}")
    return bad is None


def _check_torque(alpha: Reference, tau: Reference, model: RigParams, end_s: float,
                  where: str, problems: _Problems) -> None:  # fmt: skip
    """|τ_M,d(t)| <= f_c(α_M,d(t)) Δp_max over the whole reference (f_c of eq. 16): no
    higher torque exists at that angle. Sampled at every knot of both and 16 points between."""
    edges = np.unique(np.concatenate([alpha.t_s, tau.t_s, [0.0, end_s]]))
    t = np.unique(np.concatenate([np.linspace(a, b, 17) for a, b in itertools.pairwise(edges)]
                                 or [edges]))  # fmt: skip
    a = np.array([alpha(x) for x in t])
    tau_max = model.v_m_m3_per_rad * np.sin(model.alpha_m_max_rad * a) * model.dp_max_pa
    torque = np.array([tau(x) for x in t])
    over = np.flatnonzero(np.abs(torque) > tau_max * (1 + 1e-9))
    if over.size:
        i = over[0]
        problems.add(where, f"{torque[i]:g} N·m at t = {t[i]:g} s is beyond the motor's "
                     f"±{tau_max[i]:.4g} N·m there (V_M sin(α_Mmax α_M) Δp_max at α_M = "
                     f"{a[i]:g}, eq. 16)")  # fmt: skip


_SCENARIO_KEYS = {"name", "duration_s", "t_s_s", "seed", "rig", "controller", "base"}
_SECTIONS = {"scenario": dict, "reference": dict, "plant": dict, "fault": list, "controller": dict,
             "safety": dict}  # fmt: skip
_REFERENCES = {"alpha_m": "", "tau_m_nm": "N·m", "omega_p_rad_per_s": "rad/s"}


def _merge_scenario_tables(merged: dict[str, Any], data: dict[str, Any]) -> dict[str, Any]:
    """Tables key by key (a key given here replaces the base's); anything else replaced."""
    for section, table in data.items():
        if isinstance(table, dict) and isinstance(merged.get(section), dict):
            merged[section] = {**merged[section], **table}
        else:
            merged[section] = table
    return merged


def _read_scenario_tables(path: Path) -> dict[str, Any]:
    """The scenario's tables, merged over those of its ``scenario.base`` file if it names one
    (tables are merged key by key; a key given here replaces the base's)."""
    return read_over_base(path, "scenario", read_toml, _merge_scenario_tables, ConfigError)


def _file_name(head: dict[str, Any], key: str, default: str, path: Path,
               problems: _Problems) -> Path | None:  # fmt: skip
    """The file ``[scenario] key`` names, relative to the scenario at ``path``; a missing
    one is told at that key (a scenario copied elsewhere loses its default's file)."""
    where, name = f"{path}:scenario.{key}", head.get(key, default)
    if not isinstance(name, str) or not name:
        problems.add(where, f"expected a file name, got {_show(name)}")
        return None
    file = path.parent / name
    if not file.exists():
        implicit = f" (not given: the default {default}, relative to the scenario)"
        problems.add(where, f"{file}: no such configuration file{'' if key in head else implicit}")
        return None
    return file


def _head(head: dict[str, Any], where: str, problems: _Problems,
          present: bool) -> tuple[Any, float | None, float | None, Any]:  # fmt: skip
    """name, T_s, duration and seed of ``[scenario]``; a malformed section (not
    ``present``) has its own problem, not one for every key it lacks."""
    for key in sorted(head.keys() - _SCENARIO_KEYS):
        problems.add(f"{where}.{_key(key)}", "unknown key")
    if not present:
        return None, None, None, None
    name = head.get("name")
    if not isinstance(name, str) or not name:
        problems.add(f"{where}.name", f"expected a non-empty string, got {_show(name)}"
                     if "name" in head else "missing (a non-empty string)")  # fmt: skip
    t_s = _scenario_number(head, "t_s_s", *T_S_RANGE_S, where, problems)
    duration = _scenario_number(head, "duration_s", t_s or T_S_RANGE_S[0], MAX_DURATION_S,
                                where, problems, low="one tick")  # fmt: skip
    seed = head.get("seed")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        problems.add(f"{where}.seed", "missing (an integer >= 0)" if "seed" not in head
                     else f"expected an integer >= 0, got {_show(seed)}")  # fmt: skip
    return name, t_s, duration, seed


def _references(refs: dict[str, Any] | None, path: Path,
                problems: _Problems) -> list[Reference | None]:  # fmt: skip
    """α_M, τ_M and ω_P references of ``[reference]`` (None: malformed or missing)."""
    if refs is None:
        return [None] * len(_REFERENCES)
    for key in sorted(refs.keys() - _REFERENCES.keys()):
        problems.add(
            f"{path}:reference.{_key(key)}", f"unknown reference ({', '.join(_REFERENCES)})"
        )
    out: list[Reference | None] = []
    for key, unit in _REFERENCES.items():
        if key not in refs:
            problems.add(f"{path}:reference.{key}", "missing (a table with t_s and value)")
        out.append(_reference(refs[key], f"{path}:reference.{key}", unit, problems)
                   if key in refs else None)  # fmt: skip
    return out


def load_scenario(path: Path | str) -> Scenario:
    """Read a scenario file; ``rig``, ``controller`` and ``base`` are relative to it. Every
    problem of the scenario, its rig and its controller file is reported at once."""
    path = Path(path)
    data = _read_scenario_tables(path)
    problems = _Problems()
    for section, value in data.items():
        if section not in _SECTIONS:
            problems.add(
                f"{path}:{_key(section)}",
                f"unknown section ({', '.join(_SECTIONS)})",
            )
        elif not isinstance(value, _SECTIONS[section]):
            shape = "[[fault]] tables" if section == "fault" else f"a [{section}] table"
            problems.add(f"{path}:{section}", f"expected {shape}, got {_show(value)}")
    # a section left out is empty; one of the wrong kind is None (its problem is reported)
    section = {s: data.get(s, kind()) if isinstance(data.get(s, kind()), kind) else None
               for s, kind in _SECTIONS.items()}  # fmt: skip
    head, where = section["scenario"] or {}, f"{path}:scenario"
    name, t_s, duration, seed = _head(head, where, problems, section["scenario"] is not None)
    rig_path, ctl_path = (_file_name(head, key, default, path, problems)
                          for key, default in (("rig", "../rig.toml"),
                                               ("controller", "../controller.toml")))  # fmt: skip
    model = _load(RigParams, rig_path, problems) if rig_path else None
    controller, safety = _load_controller_file(ctl_path, problems) if ctl_path else (None, None)
    alpha, tau, omega_p = _references(section["reference"], path, problems)
    plant = _plant(section["plant"] or {}, model, path, problems)
    own_safety = section["safety"] or {}
    safety = _overrides(SafetyParams, "safety", own_safety, safety, path, problems)
    faults = tuple(_fault(f, f"{path}:fault[{i}]", duration, problems)
                   for i, f in enumerate(section["fault"] or []))  # fmt: skip
    controller_name = _controller_name(section["controller"] or {}, path, problems)
    if safety is not None and t_s is not None:
        blind_file = path if "stale_ticks" in own_safety else ctl_path
        _check_blind_time(safety, t_s, f"{blind_file}:safety.", problems)
    if model is not None:
        if t_s is not None:
            _check_sampling(model, t_s, where, problems)
        _check_references(model, alpha, tau, omega_p, duration, path, problems)
    problems.raise_any()
    assert (
        model
        and plant
        and controller
        and safety
        and alpha
        and tau
        and omega_p
        and isinstance(seed, int)
    )
    assert duration is not None and t_s is not None
    return Scenario(
        name=str(name),
        source=path,
        duration_s=duration,
        t_s_s=t_s,
        seed=seed,
        alpha_m_ref=alpha,
        tau_m_ref_nm=tau,
        omega_p_rad_per_s=omega_p,
        model=model,
        plant=plant,
        controller=controller,
        safety=safety,
        faults=faults,
        controller_name=controller_name,
    )


def _controller_name(table: dict[str, Any], path: Path, problems: _Problems) -> str:
    """``[controller] name`` of a scenario (default "full"); whether it names a controller
    is checked against the registry by rigctl.preflight."""
    for key in sorted(table.keys() - {"name"}):
        problems.add(f"{path}:controller.{_key(key)}", "unknown key (the table holds name)")
    name = table.get("name", "full")
    if not isinstance(name, str) or not name:
        problems.add(f"{path}:controller.name", f"expected a controller name, got {_show(name)}")
        return "full"
    return name


def _check_blind_time(safety: SafetyParams, t_s: float, where: str,
                      problems: _Problems) -> None:  # fmt: skip
    """stale_ticks ticks of T_s at most MAX_BLIND_S (``where`` is file:safety.)."""
    blind = safety.stale_ticks * t_s
    if blind > MAX_BLIND_S + 1e-12:
        problems.add(f"{where}stale_ticks",
                     f"{safety.stale_ticks} ticks of {t_s:g} s leave the rig unwatched "
                     f"for {blind:g} s; at most {MAX_BLIND_S:g} s "
                     f"(stale_ticks <= {math.floor(MAX_BLIND_S / t_s + 1e-9)})")  # fmt: skip


def _check_references(model: RigParams, alpha: Reference | None, tau: Reference | None,
                      omega_p: Reference | None, duration: float | None, path: Path,
                      problems: _Problems) -> None:  # fmt: skip
    """The references within the rig's envelope: α_M in [ε_M, what the servo reaches],
    ω_P within the envelope, τ_M within what the motor gives at α_M."""
    reach = min(1.0, model.k_m_per_v * model.u_m_limit_v)
    alpha_ok = alpha is not None and _check_knots(
        alpha, f"{path}:reference.alpha_m", model.eps_m, reach,
        f"[ε_M, min(1, k_M u_M,limit)] = {_interval(model.eps_m, reach)} (the motor's "
        "angle range, eq. 7)", problems,
    )  # fmt: skip
    if omega_p is not None:
        lo, hi = model.omega_p_min_rad_per_s, model.omega_p_max_rad_per_s
        _check_knots(omega_p, f"{path}:reference.omega_p_rad_per_s", lo, hi,
                     f"the rig's envelope {_interval(lo, hi, 'rad/s')}", problems)  # fmt: skip
    if alpha_ok and alpha is not None and tau is not None:
        _check_torque(alpha, tau, model, duration or 0.0, f"{path}:reference.tau_m_nm",
                      problems)  # fmt: skip


def _scenario_number(head: dict[str, Any], key: str, lo: float, hi: float, where: str,
                     problems: _Problems, low: str = "") -> float | None:  # fmt: skip
    allowed = _interval(lo, hi, "s") + (f" (at least {low})" if low else "")
    if key not in head:
        problems.add(f"{where}.{key}", f"missing (a number in {allowed})")
        return None
    value = finite_number(head[key])
    if value is None or not lo <= value <= hi:
        problems.add(f"{where}.{key}", f"expected a number in {allowed}, got {_show(head[key])}")
        return None
    return value


def _check_sampling(model: RigParams, t_s: float, where: str, problems: _Problems) -> None:
    """T_s below 2 min(T_uP, T_uM): beyond, the explicit Euler step of the servo lags,
    eq. (7), has its pole 1 - T_s/T_u outside the unit circle and the design diverges."""
    limit = 2.0 * min(model.t_up_s, model.t_um_s)
    if t_s >= limit:
        problems.add(f"{where}.t_s_s", f"{t_s:g} s: must be below 2 min(T_uP, T_uM) = "
                     f"{limit:g} s (beyond, Euler's servo pole is unstable)")  # fmt: skip


def _overrides(cls: type[T], section: str, table: dict[str, Any], base: T | None, path: Path,
               problems: _Problems) -> T | None:  # fmt: skip
    """``base`` with the scenario's ``[section]`` overrides (flat keys of ``cls``, each
    checked as in its own file); None if any is invalid or there is no base."""
    names = {f.name for f in dataclasses.fields(cls)}
    overrides: dict[str, Any] = {}
    for key, value in table.items():
        where = f"{path}:{section}.{_key(key)}"
        if key not in names:
            problems.add(where, f"unknown {section} parameter")
        elif (checked := _check_value(cls, key, value, where, problems)) is not None:
            overrides[key] = checked
    if base is None or len(overrides) != len(table):
        return None
    return dataclasses.replace(base, **overrides)


def _plant(table: dict[str, Any], model: RigParams | None, path: Path,
           problems: _Problems) -> RigParams | None:  # fmt: skip
    """The model with the scenario's ``[plant]`` overrides (flat keys of RigParams)."""
    plant = _overrides(RigParams, "plant", table, model, path, problems)
    return (
        plant if plant is not None and _rig_consistent(plant, f"{path}:plant.", problems) else None
    )


_FAULT_KEYS = {"name", "target", "start_s", "duration_s", "param"}


def _fault(table: Any, where: str, end_s: float | None, problems: _Problems) -> Fault | None:
    if not isinstance(table, dict):
        problems.add(where, f"expected a [[fault]] table, got {_show(table)}")
        return None
    bad = [(f"{where}.{_key(k)}", "unknown key") for k in sorted(table.keys() - _FAULT_KEYS)]
    bad += [(f"{where}.{k}", "missing") for k in ("name", "start_s", "duration_s")
            if k not in table]  # fmt: skip
    if not bad:
        bad = [(f"{where}.{key}", text) for key, text in fault_problems(
            table["name"], table.get("target", ""), table["start_s"], table["duration_s"],
            table.get("param"))]  # fmt: skip
    for key, text in bad:
        problems.add(key, text)
    if bad:
        return None
    fault = Fault(table["name"], table.get("target", ""), float(table["start_s"]),
                  float(table["duration_s"]), table.get("param"))  # fmt: skip
    if end_s is not None and fault.start_s >= end_s:
        problems.add(f"{where}.start_s", f"{fault.start_s:g} s is not before the scenario's "
                     f"end at {end_s:g} s: the fault would never act")  # fmt: skip
    return fault
