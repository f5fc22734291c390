"""PNG figures of a simulation that mirror the paper's Figs. 7-13 (needs the `plot` extra)."""

from __future__ import annotations

from pathlib import Path

from rigctl.sim import SimResult


def write_figures(result: SimResult, out_dir: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")  # files only: these machines have no screen
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    r = result
    t = r.column("t_s")
    figures = [
        ("fig07_alpha_m_reference", "Desired motor bent-axis angle (Fig. 7)", "α_M,d [-]",
         [("alpha_m_ref", "α_M,d", {})]),
        ("fig08_torque_reference", "Desired motor torque (Fig. 8)", "τ_M,d [N·m]",
         [("tau_ref_nm", "τ_M,d", {})]),
        ("fig09_pump_speed", "Pump angular velocity (Fig. 9)", "ω_P [rad/s]",
         [("omega_p_rad_per_s", "ω_P", {})]),
        ("fig10_alpha_p", "Simulated and estimated α_P (Fig. 10)", "α_P [-]",
         [("alpha_p_true", "simulated", {}), ("alpha_p_est", "estimated", {"ls": "--"})]),
        ("fig11_q_u", "Simulated and estimated q_U (Fig. 11)", "q_U [m³/s]",
         [("q_u_true_m3_per_s", "simulated", {}), ("q_u_est_m3_per_s", "estimated", {"ls": "--"})]),
        ("fig12_alpha_m", "Simulated and estimated α_M (Fig. 12)", "α_M [-]",
         [("alpha_m_ref", "desired", {"ls": ":"}), ("alpha_m_true", "simulated", {}),
          ("alpha_m_est", "estimated", {"ls": "--"})]),
        ("tau_u", "Simulated and estimated τ_U", "τ_U [N·m]",
         [("tau_u_true_nm", "simulated", {}), ("tau_u_est_nm", "estimated", {"ls": "--"})]),
    ]  # fmt: skip
    written = []
    for stem, title, ylabel, lines in figures:
        fig, ax = plt.subplots(figsize=(8, 3.2))
        for column, label, style in lines:
            ax.plot(t, r.column(column), label=label, **style)
        if len(lines) > 1:
            ax.legend()
        written.append(_finish(fig, ax, title, ylabel, out_dir / f"{stem}.png"))

    fig, ax = plt.subplots(figsize=(8, 3.2))
    ax.plot(t, r.column("tau_true_nm") - r.column("tau_ref_nm"))
    written.append(
        _finish(
            fig,
            ax,
            "Tracking error of the motor torque (Fig. 13)",
            "τ_M - τ_M,d [N·m]",
            out_dir / "fig13_torque_error.png",
        )
    )
    return written


def _finish(fig, ax, title: str, ylabel: str, path: Path) -> Path:
    import matplotlib.pyplot as plt

    ax.set_title(title)
    ax.set_xlabel("t [s]")
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
