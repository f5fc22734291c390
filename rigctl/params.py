"""Typed, validated parameters from ``configs/*.toml``.

Every parameter carries its unit in its name. TOML tables only group keys for the reader:
a parameter's name is unique within its file, and an error names the file and the dotted
key (``configs/rig.toml:hydraulics.c_h_m3_per_pa``).
"""

from __future__ import annotations

import bisect
import dataclasses
import itertools
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar, get_type_hints

import numpy as np

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"

T = TypeVar("T")


class ConfigError(ValueError):
    """A configuration file is malformed; the message names the file and key."""


def _bounds(lo: float, hi: float, *, open_lo: bool = False) -> Any:
    return field(metadata={"lo": lo, "hi": hi, "open_lo": open_lo})


def _positive(hi: float = math.inf) -> Any:
    return _bounds(0.0, hi, open_lo=True)


@dataclass(frozen=True)
class RigParams:
    """Physical parameters of the HST (eq. 1-9), its disturbances (eq. 43) and sensors.

    The controller's design model uses the first block; the disturbance models, sensor
    noise and the load are known to the virtual plant only.
    """

    # pump and motor displacement units, eq. (3) and (5)
    v_p_m3_per_rad: float = _positive(1e-3)
    alpha_p_max_rad: float = _bounds(0.0, math.pi / 2, open_lo=True)
    v_m_m3_per_rad: float = _positive(1e-3)
    alpha_m_max_rad: float = _bounds(0.0, math.pi / 2, open_lo=True)
    # actuator lags, eq. (7), and the angle bounds below eq. (7)
    t_up_s: float = _positive(10.0)
    t_um_s: float = _positive(10.0)
    k_p_per_v: float = _positive(10.0)
    k_m_per_v: float = _positive(10.0)
    eps_m: float = _bounds(0.0, 1.0, open_lo=True)
    u_p_limit_v: float = _positive(100.0)
    u_m_limit_v: float = _positive(100.0)
    # pressure dynamics, eq. (6), and motor mechanics, eq. (8)
    c_h_m3_per_pa: float = _positive(1e-9)
    j_v_kg_m2: float = _positive(1e3)
    d_v_nm_s_per_rad: float = _bounds(0.0, 100.0)
    # disturbance models of the virtual plant, eq. (43)
    leak_m3_per_s_pa: float = _bounds(0.0, 1e-9)
    tau_u_inertia_ratio: float = _bounds(0.0, 10.0)
    coulomb_nm: float = _bounds(0.0, 1e3)
    coulomb_omega_rad_per_s: float = _positive(100.0)
    # sensor noise of the virtual plant (standard deviations)
    dp_noise_pa: float = _bounds(0.0, 1e7)
    omega_m_noise_rad_per_s: float = _bounds(0.0, 100.0)
    # operating envelope: the gridded range for analysis and the plausibility limits
    omega_p_min_rad_per_s: float = _positive(1e4)
    omega_p_max_rad_per_s: float = _positive(1e4)
    omega_m_min_rad_per_s: float = _bounds(-1e4, 1e4)
    omega_m_max_rad_per_s: float = _bounds(-1e4, 1e4)
    dp_max_pa: float = _positive(1e9)


@dataclass(frozen=True)
class ControllerParams:
    """Weights of the SDRE PI feedback (eq. 22) and of the SDRE observer (eq. 40).

    Both are given by Bryson's rule, as the largest acceptable excursion (feedback) or the
    standard deviation per sampling step (observer) of each quantity, in its own unit:
    Q = diag(1/dev²), R = 1/dev_u², Q_e = diag(σ²), R_e = diag(σ_meas²). The same numbers
    scale the Riccati equations, so they stay well conditioned across the Pa-to-rad range.
    """

    # eq. (22): x_w = [alpha_P, dp, w]
    dev_alpha_p: float = _positive(10.0)
    dev_dp_pa: float = _positive(1e9)
    dev_w_nm_s: float = _positive(1e6)
    dev_u_fb_v: float = _positive(100.0)
    # the proportional part of eq. (25) on x - x_r, x_r = [0, r/f_c]: not in the paper
    reference_state_feedforward: bool
    # [reference]: the torque reference generator (rigctl/control/reference.py), not in the
    # paper; with reference_state_feedforward only. Off: x_r = [0, r/f_c], no u_r.
    reference_generator: bool
    ref_alpha_p_margin: float = _bounds(0.0, 0.9)
    ref_alpha_p_rate_per_s: float = _positive(1e3)
    ref_time_constant_s: float = _positive(10.0)
    ref_jerk_max_nm_per_s3: float = _positive(1e9)
    # eq. (40): x_e = [alpha_P, alpha_M, dp, omega_M, q_U, tau_U], y_m = [dp, omega_M]
    sigma_alpha_p: float = _positive(10.0)
    sigma_alpha_m: float = _positive(10.0)
    sigma_dp_pa: float = _positive(1e9)
    sigma_omega_m_rad_per_s: float = _positive(1e4)
    sigma_q_u_m3_per_s: float = _positive(1.0)
    sigma_tau_u_nm: float = _positive(1e4)
    sigma_meas_dp_pa: float = _positive(1e9)
    sigma_meas_omega_m_rad_per_s: float = _positive(1e4)
    # Riccati solver: relative residual at which an iteration has converged
    dare_tol: float = _bounds(0.0, 1e-3, open_lo=True)
    dare_max_iter: int = _bounds(1, 1000)
    # runtime safety: when a sensor counts as lost or stuck, how u_P returns to neutral
    stale_ticks: int = _bounds(1, 100)
    stuck_frames: int = _bounds(2, 10_000)
    safe_ramp_u_p_v_per_s: float = _bounds(0.0, 1e3)
    # arming: frames in a row on its DBC cycle that every sensor must deliver after warm-up
    arm_cycles: int = _bounds(2, 100)

    def q_feedback(self) -> np.ndarray:
        """Diagonal of Q in eq. (22)."""
        return 1.0 / np.array([self.dev_alpha_p, self.dev_dp_pa, self.dev_w_nm_s]) ** 2

    def r_feedback(self) -> float:
        """R in eq. (22)."""
        return 1.0 / self.dev_u_fb_v**2

    def q_observer(self) -> np.ndarray:
        """Diagonal of Q_e in eq. (40)."""
        return (
            np.array(
                [
                    self.sigma_alpha_p,
                    self.sigma_alpha_m,
                    self.sigma_dp_pa,
                    self.sigma_omega_m_rad_per_s,
                    self.sigma_q_u_m3_per_s,
                    self.sigma_tau_u_nm,
                ]
            )
            ** 2
        )

    def r_observer(self) -> np.ndarray:
        """Diagonal of R_e in eq. (40)."""
        return np.array([self.sigma_meas_dp_pa, self.sigma_meas_omega_m_rad_per_s]) ** 2


@dataclass(frozen=True)
class Reference:
    """A trajectory through knots, held between equal values and blended by a quintic
    smoothstep (continuous up to the second derivative) between different ones."""

    t_s: tuple[float, ...]
    value: tuple[float, ...]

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
FAULT_TARGETS = ("DP_SENSOR", "OMEGA_M_SENSOR", "PUMP_DRIVE_SPEED")


@dataclass(frozen=True)
class Fault:
    """A named fault the virtual rig injects on one sensor frame (see virtual_rig/faults.py)."""

    name: str
    target: str
    start_s: float
    duration_s: float
    param: float | None = None

    def active(self, now_s: float) -> bool:
        return self.start_s <= now_s < self.start_s + self.duration_s

    def __post_init__(self) -> None:
        if self.name not in FAULTS:
            raise ValueError(f"unknown fault '{self.name}' (one of {', '.join(FAULTS)})")
        if self.name != "bus_loss" and self.target not in FAULT_TARGETS:
            raise ValueError(f"fault {self.name}: target must be one of {', '.join(FAULT_TARGETS)}")
        if self.start_s < 0 or self.duration_s <= 0:
            raise ValueError(f"fault {self.name}: start must be >= 0 and duration > 0")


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
    faults: tuple[Fault, ...] = ()  # injected by the virtual rig (virtual_rig/faults.py)

    @property
    def ticks(self) -> int:
        return round(self.duration_s / self.t_s_s)


# --------------------------------------------------------------------------- loading


def read_toml(path: Path) -> dict[str, Any]:
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such configuration file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None


def _flatten(table: dict[str, Any], where: str, prefix: str = "") -> dict[str, tuple[str, Any]]:
    """Parameter name -> (dotted key, value), tables being only groups."""
    flat: dict[str, tuple[str, Any]] = {}
    for key, value in table.items():
        dotted = prefix + key
        items = (
            _flatten(value, where, dotted + ".")
            if isinstance(value, dict)
            else {key: (dotted, value)}
        )
        for name, item in items.items():
            if name in flat:
                raise ConfigError(f"{where}:{item[0]}: '{name}' already given as {flat[name][0]}")
            flat[name] = item
    return flat


def _check_value(cls: type, name: str, value: Any, where: str) -> Any:
    spec = {f.name: f for f in dataclasses.fields(cls)}[name]
    kind = get_type_hints(cls)[name]
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(f"{where}: must be finite, got {value!r}")
    elif kind is bool and not isinstance(value, bool):
        raise ConfigError(f"{where}: expected true or false, got {value!r}")
    elif kind is int and (isinstance(value, bool) or not isinstance(value, int)):
        raise ConfigError(f"{where}: expected an integer, got {value!r}")
    lo, hi = spec.metadata.get("lo"), spec.metadata.get("hi")
    if lo is not None and (value < lo or (spec.metadata["open_lo"] and value == lo) or value > hi):
        bracket = "(" if spec.metadata["open_lo"] else "["
        raise ConfigError(f"{where}: {value!r} is outside the allowed range {bracket}{lo}, {hi}]")
    return value


def build_params(cls: type[T], flat: dict[str, tuple[str, Any]], path: Path) -> T:
    """Instantiate a parameter dataclass, rejecting unknown, missing and invalid keys."""
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    for name, (dotted, _) in flat.items():
        if name not in names:
            raise ConfigError(f"{path}:{dotted}: unknown key for {cls.__name__}")
    missing = sorted(names - flat.keys())
    if missing:
        raise ConfigError(f"{path}: missing key(s) {', '.join(missing)}")
    values = {n: _check_value(cls, n, v, f"{path}:{k}") for n, (k, v) in flat.items()}
    return cls(**values)


def _check_rig(rig: RigParams, path: Path) -> RigParams:
    if rig.omega_p_min_rad_per_s >= rig.omega_p_max_rad_per_s:
        raise ConfigError(f"{path}: omega_p_min_rad_per_s must be below omega_p_max_rad_per_s")
    if rig.omega_m_min_rad_per_s >= rig.omega_m_max_rad_per_s:
        raise ConfigError(f"{path}: omega_m_min_rad_per_s must be below omega_m_max_rad_per_s")
    return rig


def load_rig(path: Path) -> RigParams:
    return _check_rig(build_params(RigParams, _flatten(read_toml(path), str(path)), path), path)


def load_controller(path: Path) -> ControllerParams:
    return build_params(ControllerParams, _flatten(read_toml(path), str(path)), path)


def _reference(table: Any, where: str) -> Reference:
    if not isinstance(table, dict) or set(table) != {"t_s", "value"}:
        raise ConfigError(f"{where}: expected a table with exactly the keys t_s and value")
    t, v = table["t_s"], table["value"]
    ok = all(isinstance(x, int | float) and not isinstance(x, bool) for x in (*t, *v))
    if not (isinstance(t, list) and isinstance(v, list) and ok and len(t) == len(v) >= 1):
        raise ConfigError(f"{where}: t_s and value must be number lists of equal length")
    if any(b <= a for a, b in itertools.pairwise(t)):
        raise ConfigError(f"{where}.t_s: knot times must increase strictly")
    return Reference(tuple(map(float, t)), tuple(map(float, v)))


_SCENARIO_KEYS = {"name", "duration_s", "t_s_s", "seed", "rig", "controller", "base"}
_REFERENCES = ("alpha_m", "tau_m_nm", "omega_p_rad_per_s")


def _read_scenario_tables(path: Path, seen: tuple[Path, ...] = ()) -> dict[str, Any]:
    """The scenario's tables, merged over those of its ``scenario.base`` file if it names one
    (tables are merged key by key; a key given here replaces the base's)."""
    if path.resolve() in seen:
        raise ConfigError(f"{path}:scenario.base: circular base")
    data = read_toml(path)
    base = data.get("scenario", {}).get("base")
    if base is None:
        return data
    if not isinstance(base, str):
        raise ConfigError(f"{path}:scenario.base: expected a file name")
    merged = _read_scenario_tables(path.parent / base, (*seen, path.resolve()))
    for section, table in data.items():
        if isinstance(table, dict) and isinstance(merged.get(section), dict):
            merged[section] = {**merged[section], **table}
        else:
            merged[section] = table
    merged["scenario"].pop("base", None)
    return merged


def load_scenario(path: Path | str) -> Scenario:
    """Read a scenario file; ``rig``, ``controller`` and ``base`` are relative to it."""
    path = Path(path)
    data = _read_scenario_tables(path)
    for section in data:
        if section not in {"scenario", "reference", "plant", "fault"}:
            raise ConfigError(f"{path}:{section}: unknown section")
    head = data.get("scenario", {})
    for key in head:
        if key not in _SCENARIO_KEYS:
            raise ConfigError(f"{path}:scenario.{key}: unknown key")
    for key in ("name", "duration_s", "t_s_s", "seed"):
        if key not in head:
            raise ConfigError(f"{path}:scenario.{key}: missing")
    duration, t_s, seed = head["duration_s"], head["t_s_s"], head["seed"]
    if not isinstance(duration, int | float) or duration <= 0:
        raise ConfigError(f"{path}:scenario.duration_s: must be a positive number")
    if not isinstance(t_s, int | float) or not 0 < t_s <= 1:
        raise ConfigError(f"{path}:scenario.t_s_s: must be in (0, 1] s")
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise ConfigError(f"{path}:scenario.seed: must be a non-negative integer")

    refs = data.get("reference", {})
    for key in refs:
        if key not in _REFERENCES:
            raise ConfigError(f"{path}:reference.{key}: unknown reference")
    for key in _REFERENCES:
        if key not in refs:
            raise ConfigError(f"{path}:reference.{key}: missing")

    rig_path = path.parent / head.get("rig", "../rig.toml")
    model = load_rig(rig_path)
    overrides = _flatten(data.get("plant", {}), str(path), "plant.")
    base = {f.name: (f.name, getattr(model, f.name)) for f in dataclasses.fields(RigParams)}
    for name, (dotted, _) in overrides.items():
        if name not in base:
            raise ConfigError(f"{path}:{dotted}: unknown plant parameter")
    plant = _check_rig(build_params(RigParams, base | overrides, path), path)
    controller = load_controller(path.parent / head.get("controller", "../controller.toml"))
    faults = tuple(_fault(f, f"{path}:fault[{i}]") for i, f in enumerate(data.get("fault", [])))
    return Scenario(
        name=str(head["name"]),
        source=path,
        duration_s=float(duration),
        t_s_s=float(t_s),
        seed=seed,
        alpha_m_ref=_reference(refs["alpha_m"], f"{path}:reference.alpha_m"),
        tau_m_ref_nm=_reference(refs["tau_m_nm"], f"{path}:reference.tau_m_nm"),
        omega_p_rad_per_s=_reference(refs["omega_p_rad_per_s"], f"{path}:reference.omega_p"),
        model=model,
        plant=plant,
        controller=controller,
        faults=faults,
    )


def _fault(table: Any, where: str) -> Fault:
    keys = {"name", "target", "start_s", "duration_s", "param"}
    if not isinstance(table, dict) or not {"name", "start_s", "duration_s"} <= table.keys() <= keys:
        raise ConfigError(f"{where}: expected name, start_s, duration_s and optional target, param")
    try:
        return Fault(str(table["name"]), str(table.get("target", "")), float(table["start_s"]),
                     float(table["duration_s"]), table.get("param"))  # fmt: skip
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from None
