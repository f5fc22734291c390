"""Physical values <-> CAN signal values, with ``hst_rig.dbc`` as the single source of scaling.

The simulation quantises its measurements and commands with :class:`SignalQuantiser`,
which uses cantools' own conversion of the DBC signal, so a value that went through the
simulation is bit-for-bit the value that a CAN round trip would give.
"""

from __future__ import annotations

from functools import cache
from pathlib import Path

import cantools
from cantools.database.can import Database, Signal

DEFAULT_DBC = Path(__file__).with_name("hst_rig.dbc")

# Physical signals the control loop exchanges with the rig, by DBC message and signal name.
DP_SIGNAL = ("DP_SENSOR", "DP_PA")
OMEGA_M_SIGNAL = ("OMEGA_M_SENSOR", "OMEGA_M_RAD_PER_S")
OMEGA_P_SIGNAL = ("PUMP_DRIVE_SPEED", "OMEGA_P_RAD_PER_S")
U_P_SIGNAL = ("SERVO_P_CMD", "U_P_V")
U_M_SIGNAL = ("SERVO_M_CMD", "U_M_V")


@cache
def load_database(path: Path = DEFAULT_DBC) -> Database:
    """The rig's frame layout (cached: the DBC is data and never changes at run time)."""
    db = cantools.database.load_file(str(path))
    assert isinstance(db, Database)
    return db


def signal(message: str, name: str, path: Path = DEFAULT_DBC) -> Signal:
    return load_database(path).get_message_by_name(message).get_signal_by_name(name)


class SignalQuantiser:
    """Clip a physical value to the DBC range of a signal, then round it to its resolution.

    Rounding is cantools' ``numeric_scaled_to_raw`` (Python's round-half-to-even), the same
    call ``Database.encode_message`` makes, so ``q(x) == decode(encode(x))``.
    """

    def __init__(self, sig: Signal) -> None:
        if sig.minimum is None or sig.maximum is None:
            raise ValueError(f"DBC signal {sig.name} has no physical range")
        self.name = sig.name
        self.minimum = float(sig.minimum)
        self.maximum = float(sig.maximum)
        self.resolution = float(sig.scale)
        self._conversion = sig.conversion

    def __call__(self, value: float) -> float:
        clipped = min(max(value, self.minimum), self.maximum)
        conv = self._conversion
        return float(conv.raw_to_scaled(conv.numeric_scaled_to_raw(clipped)))


def quantiser(message_and_signal: tuple[str, str], path: Path = DEFAULT_DBC) -> SignalQuantiser:
    return SignalQuantiser(signal(*message_and_signal, path=path))
