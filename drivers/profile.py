"""A rig profile: which DBC message and signal carries each of the controller's signals,
with its unit conversion, and which integrity checks each frame has.

``configs/profiles/*.toml``::

    [profile]
    dbc = "../../drivers/hst_rig.dbc"       # relative to the profile file
    description = "..."

    [signals]                               # role = { message, signal, scale, offset, sign }
    dp_pa = { message = "DP_SENSOR", signal = "DP_PA" }
    omega_m_rad_per_s = { message = "ENC_TPDO1", signal = "SPEED_RPM", scale = 0.1047197551 }

    [frames.DP_SENSOR]                      # per message: its E2E header, if it has one
    crc = "DP_CRC"                          # AUTOSAR E2E profile 2 CRC-8 (data id: E2EDataId)
    counter = "DP_COUNTER"                  # 4-bit alive counter 0..14
    cycle_s = 0.01                          # default: the DBC's GenMsgCycleTime

A role's SI value is ``sign * (scale * dbc_value + offset)``; the command roles are written
through the inverse. Staleness, range and stuck checks hold for every sensor frame; the CRC
and the alive counter only where the device sends them.
"""

from __future__ import annotations

import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cantools
from cantools.database.can import Database

from drivers.codec import Frame, FrameCodec, FrameSpec, SignalQuantiser
from rigctl.errors import RigctlError
from rigctl.numbers import finite_number
from rigctl.toml_base import read_over_base

if TYPE_CHECKING:
    import can
    import numpy as np

PROFILE_DIR = Path(__file__).resolve().parent.parent / "configs" / "profiles"
DEFAULT_PROFILE = PROFILE_DIR / "hst_e2e.toml"

# the controller's signals: the sensors it reads, the commands and heartbeat it writes
SENSOR_ROLES = ("dp_pa", "omega_m_rad_per_s", "omega_p_rad_per_s")
COMMAND_ROLES = ("u_p_v", "u_m_v")
HEARTBEAT_ROLES = ("hb_state", "hb_fault", "hb_tick")
# the virtual rig's own frames: lockstep's sync, and its status (a real rig has neither)
RIG_ROLES = ("sync_tick", "rig_tick", "rig_valves_neutral", "rig_fault_active")
REQUIRED_ROLES = (*SENSOR_ROLES, *COMMAND_ROLES, "hb_state")
ROLES = (*SENSOR_ROLES, *COMMAND_ROLES, *HEARTBEAT_ROLES, *RIG_ROLES)
SIGNAL_KEYS = frozenset({"message", "signal", "scale", "offset", "sign", "stuck"})
FRAME_KEYS = frozenset({"crc", "counter", "cycle_s"})


class ProfileError(RigctlError, ValueError):
    """A profile cannot be used; one problem a line, each naming file:key."""

    def __init__(self, *problems: str) -> None:
        super().__init__("\n".join(problems))
        self.problems = problems


@dataclass(frozen=True)
class SignalMap:
    """Where one role travels, and its SI value from the DBC's physical value."""

    role: str
    message: str
    signal: str
    scale: float = 1.0
    offset: float = 0.0
    sign: float = 1.0
    stuck: bool = False  # a sensor whose noise makes a long run of equal values a fault

    def to_si(self, dbc_value: float) -> float:
        return self.sign * (self.scale * dbc_value + self.offset)

    def to_dbc(self, si_value: float) -> float:
        return (self.sign * si_value - self.offset) / self.scale


@dataclass(frozen=True)
class Profile:
    name: str
    source: Path
    dbc: Path
    db: Database
    signals: dict[str, SignalMap]
    frames: dict[str, FrameSpec]

    def role(self, role: str) -> SignalMap:
        return self.signals[role]

    def has(self, role: str) -> bool:
        return role in self.signals

    @property
    def sensor_frames(self) -> list[FrameSpec]:
        """The frames of the sensor roles the profile maps."""
        return [self.frames[self.signals[r].message] for r in SENSOR_ROLES if r in self.signals]

    @property
    def sensor_cycle_s(self) -> float:
        """The fastest sensor frame's cycle [s]: the virtual rig's plant step, on which it
        publishes every sensor."""
        return min(f.cycle_s for f in self.sensor_frames)

    @property
    def slowest_sensor(self) -> FrameSpec:
        """The sensor frame with the longest cycle: a real-time tick shorter than it would
        find that sensor without a new frame."""
        return max(self.sensor_frames, key=lambda f: f.cycle_s)


def _number(table: dict[str, Any], key: str, default: float, where: str,
            problems: list[str]) -> float:  # fmt: skip
    value = finite_number(table.get(key, default))
    if value is None:
        problems.append(f"{where}.{key}: {table[key]!r} is not a finite number")
        return default
    return value


def _signal(
    role: str, table: Any, db: Database, where: str, problems: list[str]
) -> SignalMap | None:
    if not isinstance(table, dict):
        problems.append(f"{where}: expected a table {{ message = ..., signal = ... }}")
        return None
    problems += [f"{where}.{k}: unknown key ({', '.join(sorted(SIGNAL_KEYS))})"
                 for k in sorted(table.keys() - SIGNAL_KEYS)]  # fmt: skip
    message, signal = table.get("message"), table.get("signal")
    try:
        msg = db.get_message_by_name(message)
    except KeyError:
        problems.append(f"{where}.message: {message!r} is not a message of the DBC")
        return None
    if signal not in {s.name for s in msg.signals}:
        problems.append(f"{where}.signal: {signal!r} is not a signal of {message}")
        return None
    scale = _number(table, "scale", 1.0, where, problems)
    if scale == 0.0:
        problems.append(f"{where}.scale: must not be 0")
        scale = 1.0
    sign = _number(table, "sign", 1.0, where, problems)
    if sign not in (-1.0, 1.0):
        problems.append(f"{where}.sign: {sign:g} is not 1 or -1")
        sign = 1.0
    stuck = table.get("stuck", role in ("dp_pa", "omega_m_rad_per_s"))
    if not isinstance(stuck, bool):
        problems.append(f"{where}.stuck: {stuck!r} is not true or false")
        stuck = False
    return SignalMap(role, message, signal, scale, _number(table, "offset", 0.0, where, problems),
                     sign, stuck)  # fmt: skip


def _frame(
    name: str, table: Any, db: Database, where: str, problems: list[str]
) -> FrameSpec | None:
    try:
        msg = db.get_message_by_name(name)
    except KeyError:
        problems.append(f"{where}: {name!r} is not a message of the DBC")
        return None
    if not isinstance(table, dict):
        problems.append(f"{where}: expected a table")
        return None
    problems += [f"{where}.{k}: unknown key ({', '.join(sorted(FRAME_KEYS))})"
                 for k in sorted(table.keys() - FRAME_KEYS)]  # fmt: skip
    have = [s.name for s in msg.signals]
    header: list[str | None] = []
    for key in ("crc", "counter"):
        value = table.get(key)
        if value is not None and value not in have:
            problems.append(f"{where}.{key}: {value!r} is not a signal of {name}")
            value = None
        header.append(value)
    crc, counter = header
    if crc is not None:
        sig = msg.get_signal_by_name(crc)
        if "E2EDataId" not in msg.dbc.attributes:
            problems.append(f"{where}.crc: {name} has no E2EDataId attribute in the DBC")
        if (sig.start, sig.length, sig.byte_order) != (0, 8, "little_endian"):
            problems.append(f"{where}.crc: {crc} must be byte 0 (E2E profile 2)")
    attr = msg.dbc.attributes.get("GenMsgCycleTime")
    cycle = _number(table, "cycle_s", 0.0 if attr is None else 1e-3 * float(attr.value), where,
                    problems)  # fmt: skip
    if cycle < 0.0:
        problems.append(f"{where}.cycle_s: {cycle:g} is negative")
    return FrameSpec(name, crc, counter, max(cycle, 0.0))


PROFILE_TABLES = frozenset({"profile", "signals", "frames"})


def _read_profile_file(path: Path) -> dict[str, Any]:
    """One profile file's tables, its ``profile.dbc`` resolved against it."""
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ProfileError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ProfileError(f"{path}: not a TOML file: {exc}") from None
    for table in PROFILE_TABLES & data.keys():
        if not isinstance(data[table], dict):
            raise ProfileError(f"{path}:{table}: expected a table")
    head = data.setdefault("profile", {})
    if isinstance(head.get("dbc"), str):
        head["dbc"] = (path.parent / head["dbc"]).resolve()
    return data


def _merge_profile_tables(merged: dict[str, Any], data: dict[str, Any]) -> dict[str, Any]:
    """``signals`` role by role, ``frames`` message by message and key by key, ``profile``
    key by key; any other key is carried over for load_profile to tell."""
    for table, entries in data.items():
        below = merged.get(table)
        if table not in PROFILE_TABLES or below is None:
            merged[table] = entries
            continue
        for key, value in entries.items():
            both_tables = isinstance(value, dict) and isinstance(below.get(key), dict)
            below[key] = below[key] | value if table == "frames" and both_tables else value
    return merged


def _read_profile_tables(path: Path) -> dict[str, Any]:
    """The profile's tables over those of its ``profile.base`` file if it names one (a
    profile that differs from another in a few keys says only those), merged by
    :func:`_merge_profile_tables`; ``profile.dbc`` resolved against the file that names it."""
    return read_over_base(path, "profile", _read_profile_file, _merge_profile_tables,
                          ProfileError)  # fmt: skip


def load_profile(path: Path = DEFAULT_PROFILE) -> Profile:
    """Read and check a profile against its DBC; ProfileError listing every problem."""
    path = Path(path)
    data = _read_profile_tables(path)
    problems = [f"{path}:{k}: unknown table (profile, signals, frames)"
                for k in sorted(data.keys() - PROFILE_TABLES)]  # fmt: skip
    dbc = data["profile"].get("dbc")
    if not isinstance(dbc, Path):
        raise ProfileError(*problems, f"{path}:profile.dbc: missing (the DBC file, relative to "
                                      "the profile)")  # fmt: skip
    try:
        db = cantools.database.load_file(str(dbc))
    except (OSError, cantools.database.UnsupportedDatabaseFormatError) as exc:
        raise ProfileError(*problems, f"{path}:profile.dbc: cannot read {dbc}: {exc}") from None
    assert isinstance(db, Database)
    signals: dict[str, SignalMap] = {}
    for role, table in (data.get("signals") or {}).items():
        where = f"{path}:signals.{role}"
        if role not in ROLES:
            problems.append(f"{where}: unknown role (one of {', '.join(ROLES)})")
        elif (m := _signal(role, table, db, where, problems)) is not None:
            signals[role] = m
    problems += [f"{path}:signals.{r}: missing (every profile maps {', '.join(REQUIRED_ROLES)})"
                 for r in REQUIRED_ROLES if r not in signals]  # fmt: skip
    frames: dict[str, FrameSpec] = {}
    for name, table in (data.get("frames") or {}).items():
        if (f := _frame(name, table, db, f"{path}:frames.{name}", problems)) is not None:
            frames[name] = f
    for m in signals.values():  # a message without a [frames] table has no header
        if m.message not in frames:
            spec = _frame(m.message, {}, db, f"{path}:frames.{m.message}", problems)
            if spec is not None:
                frames[m.message] = spec
    for role in SENSOR_ROLES:  # the monitor judges a sensor on its cycle, the rig keeps it
        if role in signals and frames[(message := signals[role].message)].cycle_s <= 0.0:
            problems.append(f"{path}:frames.{message}.cycle_s: the {role} sensor needs its cycle "
                            "time (here or the DBC's GenMsgCycleTime)")  # fmt: skip
    if problems:
        raise ProfileError(*problems)
    return Profile(path.stem, path, dbc, db, signals, frames)


@cache
def shipped_profile() -> Profile:
    return load_profile()


@dataclass(frozen=True)
class Quantisers:
    """What a CAN round trip makes of each value the controller reads or sends, in SI
    units, by one profile's ranges and resolutions: ``rigctl sim`` and a tick's commands
    are quantised as the bus of that profile quantises them."""

    dp_pa: Callable[[float], float]
    omega_m_rad_per_s: Callable[[float], float]
    omega_p_rad_per_s: Callable[[float], float]
    u_p_v: Callable[[float], float]
    u_m_v: Callable[[float], float]


@cache
def shipped_quantisers() -> Quantisers:
    return RoleCodec(shipped_profile()).quantisers()


def default_role_codec() -> RoleCodec:
    """A fresh codec (its own alive counters) of the shipped profile."""
    return RoleCodec(shipped_profile())


class RoleCodec:
    """Frames <-> the controller's signals in SI units, by a profile: the profile's frames
    checked as it says (drivers.codec.FrameCodec), each role converted by its SignalMap.
    A payload signal that no role maps is sent as 0."""

    def __init__(self, profile: Profile) -> None:
        self.profile = profile
        self.codec = FrameCodec(profile.db, profile.frames)
        self._roles_of: dict[str, list[SignalMap]] = {}
        for m in profile.signals.values():
            self._roles_of.setdefault(m.message, []).append(m)
        self._payload = self.codec.payload_signals()

    def message_of(self, role: str) -> str:
        return self.profile.signals[role].message

    def encode(
        self, message: str, values_si: dict[str, float], *, clip: bool = True
    ) -> can.Message:
        """A frame of ``message`` from role values (every role it carries)."""
        dbc = dict.fromkeys(self._payload[message], 0.0)
        for m in self._roles_of.get(message, ()):
            dbc[m.signal] = m.to_dbc(values_si[m.role])
        return self.codec.encode(message, dbc, clip=clip)

    def decode(self, msg: can.Message) -> tuple[Frame, dict[str, float]]:
        """The checked frame and its roles' SI values; raises FrameError."""
        frame = self.codec.decode(msg)
        roles = {m.role: m.to_si(float(frame.values[m.signal]))
                 for m in self._roles_of.get(frame.name, ())}  # fmt: skip
        return frame, roles

    def _signal_quantiser(self, role: str) -> tuple[SignalMap, SignalQuantiser]:
        m = self.profile.signals[role]
        return m, SignalQuantiser(self.profile.db.get_message_by_name(m.message)
                                  .get_signal_by_name(m.signal))  # fmt: skip

    def quantiser(self, role: str) -> Callable[[float], float]:
        """The SI value as a CAN round trip of ``role`` gives it (range and resolution)."""
        m, q = self._signal_quantiser(role)
        if (m.sign, m.scale, m.offset) == (1.0, 1.0, 0.0):
            return q  # the map is the identity (q's values are finite and never -0.0)
        return lambda value: m.to_si(q(m.to_dbc(value)))

    def quantisers(self) -> Quantisers:
        return Quantisers(*(self.quantiser(r) for r in (*SENSOR_ROLES, *COMMAND_ROLES)))

    def array_quantisers(self) -> Quantisers:
        """The quantisers for arrays of values, element for element the same."""
        return Quantisers(*(self._array_quantiser(r) for r in (*SENSOR_ROLES, *COMMAND_ROLES)))

    def _array_quantiser(self, role: str) -> Callable[[np.ndarray], np.ndarray]:
        m, q = self._signal_quantiser(role)
        return lambda values: m.to_si(q.on_array(m.to_dbc(values)))
