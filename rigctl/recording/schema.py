"""What a recording holds: its channels, their JSON Schemas, and the tick message.

Channels (JSON messages, each with a JSON Schema, so Foxglove and Rerun's MCAP import
read them):

- ``/can/rx``, ``/can/tx``: every CAN frame the runtime received or sent: raw bytes
  (base64), id, bus timestamp, and the loop tick it belongs to (received before, or sent
  during, that tick: the loop says which);
- ``/can/signals/<MESSAGE>``: the frame's signals as the DBC decodes them (CRC and alive
  counter included), for every frame id the DBC knows;
- ``/control/tick``: per tick, the controller's inputs (measured samples, references) and
  outputs (commands as computed and as sent, x̂, w, k_w, k_V, u_FB, u_DC, H): everything
  :mod:`rigctl.replay` reproduces bit for bit;
- ``/scheduler``: per tick, wake-up lateness, compute time, deadline miss, safety state,
  telemetry records dropped so far;
- ``/safety/state``: each safety state transition with its cause;
- ``/log``: the same transitions as ``foxglove.Log`` messages (Foxglove's schema, for its
  Log panel): level WARNING into SAFE_STOP, INFO otherwise.

Metadata (:mod:`rigctl.recording.provenance`): ``rigctl.config``, ``rigctl.run`` and at
close ``rigctl.summary``. Log times: see :mod:`rigctl.recording.writer`.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from rigctl.control.tick import ControlTick
from rigctl.names import X_HAT_NAMES

TICK_TOPIC = "/control/tick"
SCHEDULER_TOPIC = "/scheduler"
STATE_TOPIC = "/safety/state"
FRAME_TOPICS = {"rx": "/can/rx", "tx": "/can/tx"}
SIGNALS_TOPIC = "/can/signals/{}"
LOG_TOPIC = "/log"

_NUMBER = {"type": "number"}


def _schema(title: str, description: str, properties: dict[str, Any]) -> bytes:
    return json.dumps(
        {
            "$schema": "https://json-schema.org/draft/2020-12/schema",
            "title": title,
            "description": description,
            "type": "object",
            "properties": properties,
            "required": list(properties),
        }
    ).encode()


FRAME_SCHEMA = _schema(
    "rigctl.CanFrame",
    "A CAN frame as the runtime received or sent it",
    {
        "direction": {"type": "string", "enum": ["rx", "tx"]},
        "tick": {
            "type": "integer",
            "description": "the loop tick it was received before or sent in",
        },
        "bus_timestamp_s": {"type": "number", "description": "python-can's timestamp (0 if sent)"},
        "arbitration_id": {"type": "integer"},
        "is_extended_id": {"type": "boolean"},
        "is_error_frame": {"type": "boolean"},
        "dlc": {"type": "integer"},
        "data": {"type": "string", "contentEncoding": "base64"},
    },
)

_ARRAY = {"type": "array", "items": _NUMBER}
TICK_SCHEMA = _schema(
    "rigctl.ControlTick",
    "One controller tick: inputs, internals, commands",
    {
        "tick": {"type": "integer"},
        "t_s": {"type": "number", "description": "k·T_s, the scenario's clock"},
        "tau_ref_nm": _NUMBER,
        "alpha_m_ref": _NUMBER,
        "omega_p_rad_per_s": {"type": "number", "description": "measured (DBC-quantised)"},
        "dp_pa": {"type": "number", "description": "measured"},
        "omega_m_rad_per_s": {"type": "number", "description": "measured"},
        "x_hat": {
            "type": "object",
            "description": "x̂(k), the observer's prediction (eq. 39); the laws use it corrected "
            "by this tick's measurement, x̂(k|k)",
            "properties": dict.fromkeys(X_HAT_NAMES, _NUMBER),
        },
        "w_nm_s": {"type": "number", "description": "integral state, eq. (17)"},
        "k_w": {**_ARRAY, "description": "SDRE PI gain, eq. (24), on [α_P, Δp, w]"},
        "k_v": {**_ARRAY, "description": "[k_V1, k_V0], eq. (31)"},
        "u_fb_v": {"type": "number", "description": "eq. (25)"},
        "u_dc_v": {"type": "number", "description": "eq. (31)"},
        "u_p_v": {"type": "number", "description": "u_FB + u_DC, clipped, eq. (32)"},
        "u_m_v": {"type": "number", "description": "eq. (13), clipped"},
        "u_p_sent_v": {"type": "number", "description": "as on the bus (DBC-quantised)"},
        "u_m_sent_v": {"type": "number", "description": "as on the bus (DBC-quantised)"},
        "torque_est_nm": {"type": "number", "description": "f_c(α̂_M) Δp̂"},
        "h": {"type": "array", "items": _ARRAY, "description": "observer gain H (6×2), eq. (42)"},
    },
)

SCHEDULER_SCHEMA = _schema(
    "rigctl.SchedulerTick",
    "Timing and safety state of one tick",
    {
        "tick": {"type": "integer"},
        "wall_s": {"type": "number", "description": "time.time() at the tick's start"},
        "lateness_s": {"type": "number", "description": "wake-up after the deadline (lockstep: 0)"},
        "compute_s": {"type": "number", "description": "read -> write"},
        "deadline_missed": {"type": "boolean", "description": "real time: done after t_(k+1)"},
        "state": {"type": "integer"},
        "state_name": {"type": "string"},
        "telemetry_dropped": {"type": "integer", "description": "records this sink dropped so far"},
    },
)

STATE_SCHEMA = _schema(
    "rigctl.StateChange",
    "A safety state transition",
    {
        "tick": {"type": "integer"},
        "wall_s": _NUMBER,
        "old": {"type": "integer"},
        "new": {"type": "integer"},
        "old_name": {"type": "string"},
        "new_name": {"type": "string"},
        "cause": {"type": "string"},
    },
)


_UINT = {"type": "integer", "minimum": 0}
LOG_SCHEMA = _schema(
    "foxglove.Log",
    "A log message (Foxglove's schema): a safety state transition",
    {
        "timestamp": {"type": "object", "properties": {"sec": _UINT, "nsec": _UINT}},
        "level": {"type": "integer", "minimum": 0, "maximum": 5},  # UNKNOWN .. FATAL
        "message": {"type": "string"},
        "name": {"type": "string"},
        "file": {"type": "string"},
        "line": _UINT,
    },
)
LOG_INFO, LOG_WARNING = 2, 3  # foxglove.LogLevel


def log_message(log_ns: int, old_name: str, new_name: str, cause: str) -> dict[str, Any]:
    """A state transition as foxglove.Log at ``log_ns``."""
    sec, nsec = divmod(log_ns, 1_000_000_000)
    return {
        "timestamp": {"sec": sec, "nsec": nsec},
        "level": LOG_WARNING if new_name == "SAFE_STOP" else LOG_INFO,
        "message": f"{old_name} -> {new_name}: {cause}",
        "name": "rigctl",
        "file": "",
        "line": 0,
    }


def signals_schema(message: Any) -> bytes:
    props: dict[str, Any] = {
        "direction": {"type": "string", "enum": ["rx", "tx"]},
        "tick": {"type": "integer"},
    }
    for sig in message.signals:
        unit = f" [{sig.unit}]" if sig.unit else ""
        props[sig.name] = {"type": "number", "description": f"{sig.comment or sig.name}{unit}"}
    return _schema(f"rigctl.signals.{message.name}", message.comment or message.name, props)


def tick_message(c: ControlTick) -> dict[str, Any]:
    """The ``/control/tick`` message of a tick: its controller inputs and outputs only
    (no timing), so a replay of the same inputs must give the same message."""
    o, m = c.output, c.measured
    return {
        "tick": c.tick,
        "t_s": float(c.t_s),
        "tau_ref_nm": float(c.tau_ref_nm),
        "alpha_m_ref": float(c.alpha_m_ref),
        "omega_p_rad_per_s": float(m.omega_p_rad_per_s),
        "dp_pa": float(m.dp_pa),
        "omega_m_rad_per_s": float(m.omega_m_rad_per_s),
        "x_hat": dict(zip(X_HAT_NAMES, np.asarray(o.x_hat, dtype=float).tolist(), strict=True)),
        "w_nm_s": float(o.w_nm_s),
        "k_w": np.asarray(o.k_w, dtype=float).tolist(),
        "k_v": [float(v) for v in o.k_v],
        "u_fb_v": float(o.u_fb_v),
        "u_dc_v": float(o.u_dc_v),
        "u_p_v": float(o.u_p_v),
        "u_m_v": float(o.u_m_v),
        "u_p_sent_v": float(c.u_p_sent_v),
        "u_m_sent_v": float(c.u_m_sent_v),
        "torque_est_nm": float(o.torque_est_nm),
        "h": np.asarray(o.h, dtype=float).tolist(),
    }
