"""What the Rerun view shows and where: the entity paths, the series in each, the layout.

Every entity is a :class:`rerun.Scalars` series of one quantity in its SI unit (the unit is
in the series' name), one scalar per series and tick. The controller logs under ``ctl/``,
``sched/`` and ``safety/``; the virtual rig logs its ground truth under ``rig/truth/``, one
entity per column of :data:`rigctl.names.PLANT_COLUMNS`, into the same recording, so each
estimate shares its plot with the truth.
"""

from __future__ import annotations

from dataclasses import dataclass

import rerun.blueprint as rrb

from rigctl.names import PLANT_COLUMNS

Rgb = tuple[int, int, int]

# colour-blind safe (Okabe-Ito); the truth is drawn dark grey in every plot
REFERENCE: Rgb = (230, 159, 0)
ESTIMATE: Rgb = (0, 114, 178)
MEASURED: Rgb = (86, 180, 233)
TRUTH: Rgb = (64, 64, 64)
FEEDBACK: Rgb = (0, 158, 115)
COMPENSATION: Rgb = (204, 121, 167)
SENT: Rgb = (213, 94, 0)


@dataclass(frozen=True)
class Series:
    """One entity: its path and the name and colour of each of its scalars."""

    path: str
    names: tuple[str, ...]
    colors: tuple[Rgb, ...]


TORQUE = Series("ctl/torque", ("τ_M reference [N·m]", "τ_M estimate [N·m]"), (REFERENCE, ESTIMATE))
DP = Series("ctl/dp", ("Δp measured [Pa]", "Δp estimate [Pa]"), (MEASURED, ESTIMATE))
OMEGA_M = Series(
    "ctl/omega_m", ("ω_M measured [rad/s]", "ω_M estimate [rad/s]"), (MEASURED, ESTIMATE)
)
OMEGA_P = Series("ctl/omega_p", ("ω_P measured [rad/s]",), (REFERENCE,))
ALPHA_M = Series("ctl/alpha_m", ("α_M reference", "α_M estimate"), (REFERENCE, ESTIMATE))
ALPHA_P = Series("ctl/alpha_p", ("α_P estimate",), (ESTIMATE,))
Q_U = Series("ctl/q_u", ("q_U estimate [m³/s]",), (ESTIMATE,))
TAU_U = Series("ctl/tau_u", ("τ_U estimate [N·m]",), (ESTIMATE,))
U_P = Series(
    "ctl/u_p",
    ("u_P = u_FB + u_DC [V]", "u_FB [V]", "u_DC [V]", "u_P sent [V]"),
    (ESTIMATE, FEEDBACK, COMPENSATION, SENT),
)
U_M = Series("ctl/u_m", ("u_M [V]", "u_M sent [V]"), (ESTIMATE, SENT))
TIMING = Series("sched/timing", ("lateness [ms]", "compute [ms]"), (COMPENSATION, ESTIMATE))
DROPPED = Series("sched/dropped", ("telemetry records dropped",), (SENT,))
STATE_CODE = Series("safety/code", ("HB_STATE",), (ESTIMATE,))
CONTROLLER_SERIES = (
    TORQUE,
    DP,
    OMEGA_M,
    OMEGA_P,
    ALPHA_M,
    ALPHA_P,
    Q_U,
    TAU_U,
    U_P,
    U_M,
    TIMING,
    DROPPED,
    STATE_CODE,
)

STATE = "safety/state"  # rerun.StateChange at each transition: the lanes of the state view
STATE_LOG = "safety/log"  # rerun.TextLog: each transition with its cause

TRUTH_ROOT = "rig/truth"
TRUTH_SERIES = {c: Series(f"{TRUTH_ROOT}/{c}", (f"{c} (truth)",), (TRUTH,)) for c in PLANT_COLUMNS}


def _truth(column: str) -> str:
    return TRUTH_SERIES[column].path


def _plot(name: str, *paths: str) -> rrb.TimeSeriesView:
    return rrb.TimeSeriesView(name=name, origin="/", contents=list(paths))


def blueprint() -> rrb.Blueprint:
    """Top to bottom as a control engineer reads a run: does the torque track; the
    pressure and speeds behind it; does the observer see the truth; what was commanded;
    did the scheduler keep time and the safety logic stay in RUNNING."""
    return rrb.Blueprint(
        rrb.Vertical(
            _plot(
                "torque tracking: τ_M reference, estimate, truth [N·m]",
                TORQUE.path,
                _truth("tau_true_nm"),
            ),
            rrb.Horizontal(
                _plot("Δp [Pa]", DP.path, _truth("dp_true_pa")),
                _plot(
                    "ω_M, ω_P [rad/s]",
                    OMEGA_M.path,
                    OMEGA_P.path,
                    _truth("omega_m_true_rad_per_s"),
                    _truth("omega_p_rad_per_s"),
                ),
                name="pressure and speeds",
            ),
            rrb.Horizontal(
                _plot("α_P", ALPHA_P.path, _truth("alpha_p_true")),
                _plot("α_M", ALPHA_M.path, _truth("alpha_m_true")),
                _plot("q_U [m³/s]", Q_U.path, _truth("q_u_true_m3_per_s")),
                _plot("τ_U [N·m]", TAU_U.path, _truth("tau_u_true_nm")),
                name="observer estimates vs truth",
            ),
            rrb.Horizontal(
                _plot("u_P = u_FB + u_DC [V]", U_P.path),
                _plot("u_M [V]", U_M.path),
                column_shares=[2, 1],
                name="commands",
            ),
            rrb.Horizontal(
                _plot("scheduler [ms]", TIMING.path),
                _plot("telemetry dropped", DROPPED.path),
                rrb.Vertical(
                    rrb.StateTimelineView(name="safety state", origin=STATE),
                    rrb.TextLogView(name="transitions", origin=STATE_LOG),
                ),
                name="scheduler and safety",
            ),
            row_shares=[3, 2, 2, 2, 2],
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
    )
