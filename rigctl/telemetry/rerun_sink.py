"""The controller's live traces in Rerun (the modes, the viewer and the shared
recording: :mod:`rigctl.telemetry.rerun_link`)."""

from __future__ import annotations

from collections.abc import Mapping

import can
import rerun as rr

from rigctl.names import ALPHA_M, ALPHA_P, DP, OMEGA_M, Q_U, TAU_U
from rigctl.params import Scenario
from rigctl.telemetry import blueprint as bp
from rigctl.telemetry.queue import TelemetryQueue
from rigctl.telemetry.record import StateChange, TickRecord, state_name
from rigctl.telemetry.rerun_link import (
    RerunMode,
    StreamWriter,
    disable_analytics,
    open_stream,
    style_series,
)

_WARNING_STATES = frozenset({"SAFE_STOP"})


def _tick_rows(r: TickRecord, dropped: int) -> dict[str, tuple[float, ...]]:
    """The controller's entities at one tick (the order of each Series' names)."""
    c = r.control
    o, m, x = c.output, c.measured, c.output.x_hat
    return {
        bp.TORQUE.path: (c.tau_ref_nm, o.torque_est_nm),
        bp.DP.path: (m.dp_pa, float(x[DP])),
        bp.OMEGA_M.path: (m.omega_m_rad_per_s, float(x[OMEGA_M])),
        bp.OMEGA_P.path: (m.omega_p_rad_per_s,),
        bp.ALPHA_M.path: (c.alpha_m_ref, float(x[ALPHA_M])),
        bp.ALPHA_P.path: (float(x[ALPHA_P]),),
        bp.Q_U.path: (float(x[Q_U]),),
        bp.TAU_U.path: (float(x[TAU_U]),),
        bp.U_P.path: (o.u_p_v, o.u_fb_v, o.u_dc_v, c.u_p_sent_v),
        bp.U_M.path: (o.u_m_v, c.u_m_sent_v),
        bp.TIMING.path: (1e3 * r.lateness_s, 1e3 * r.compute_s),
        bp.DROPPED.path: (float(dropped),),
        bp.STATE_CODE.path: (float(r.state),),
    }


class _SinkWriter(StreamWriter):
    """The controller's stream: tick records and state changes."""

    def __init__(self, rec: rr.RecordingStream, t_s_s: float, flush_s: float) -> None:
        super().__init__(rec, flush_s)
        self.t_s_s = t_s_s

    def _take(self, item: TickRecord | StateChange, dropped: Mapping[str, int]) -> None:
        if isinstance(item, TickRecord):
            lost = sum(dropped.values())
            for path, values in _tick_rows(item, lost).items():
                self._columns.add(path, item.control.tick, item.control.t_s, values)
        else:
            self._state(item)

    def _state(self, change: StateChange) -> None:
        old, new = state_name(change.old), state_name(change.new)
        self.rec.set_time("tick", sequence=change.tick)
        self.rec.set_time("time", duration=change.tick * self.t_s_s)
        self.rec.log(bp.STATE, rr.StateChange(state=new))
        level = "WARN" if new in _WARNING_STATES else "INFO"
        self.rec.log(bp.STATE_LOG, rr.TextLog(f"{old} → {new}: {change.cause}", level=level))


class RerunSink:
    """A :class:`~rigctl.telemetry.record.Sink` showing the controller's ticks live in Rerun
    (the entities and layout of :mod:`rigctl.telemetry.blueprint`). CAN frames are not
    plotted (the MCAP sink records them)."""

    def __init__(
        self,
        mode: RerunMode,
        recording_id: str,
        scenario: Scenario,
        *,
        capacity: int = 1 << 16,
    ) -> None:
        disable_analytics()
        self.mode = mode
        self.recording_id = recording_id
        rec = open_stream(mode, recording_id, bp.blueprint())
        rec.send_recording_name(f"{scenario.name} ({recording_id})")
        style_series(rec, bp.CONTROLLER_SERIES)
        self._queue = TelemetryQueue(
            _SinkWriter(rec, scenario.t_s_s, mode.flush_s), name=f"rerun {mode}", capacity=capacity
        )

    @property
    def dropped(self) -> Mapping[str, int]:
        return self._queue.dropped

    def frame(self, direction: str, msg: can.Message, tick: int) -> None:
        pass

    def tick(self, record: TickRecord | None) -> None:
        if record is not None:  # a tick without a record (a safe stop) shows nothing
            self._queue.put("tick", record, wake=True)

    def state(self, change: StateChange) -> None:
        self._queue.put("state", change, wake=True, keep=True)

    def close(self) -> None:
        self._queue.close()
