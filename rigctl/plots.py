"""PNG figures of a simulation: the paper's Figs. 7-13, each estimate with its error below
it, and the loop's own figures that show trouble: the torque against the reference as
given and as shaped, the commands against their limits (saturated ticks marked), Δp and
ω_M against the envelope, and the high-passed torque error (needs the `plot` extra)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from rigctl.sim import (
    HIGHPASS_HZ,
    SimResult,
    highpass,
    settled_mask,
    u_m_saturated,
    u_p_saturated,
)

Line = tuple[str, str, dict[str, Any]]  # column, label, matplotlib style


def write_figures(result: SimResult, out_dir: Path) -> list[Path]:
    plt = _pyplot()
    out_dir.mkdir(parents=True, exist_ok=True)
    r = result
    t = r.column("t_s")
    dashed = {"ls": "--"}
    simple: list[tuple[str, str, str, list[Line]]] = [
        ("fig07_alpha_m_reference", "Desired motor bent-axis angle (Fig. 7)", "α_M,d [-]",
         [("alpha_m_ref", "α_M,d", {})]),
        ("fig08_torque_reference", "Desired motor torque (Fig. 8)", "τ_M,d [N·m]",
         [("tau_ref_nm", "τ_M,d", {})]),
        ("fig09_pump_speed", "Pump angular velocity (Fig. 9)", "ω_P [rad/s]",
         [("omega_p_rad_per_s", "ω_P", {})]),
    ]  # fmt: skip
    estimates: list[tuple[str, str, str, str, str, float]] = [
        # stem, title, unit label, estimate, truth, display scale
        ("fig10_alpha_p", "Simulated and estimated α_P (Fig. 10)", "α_P [-]",
         "alpha_p_est", "alpha_p_true", 1.0),
        ("fig11_q_u", "Simulated and estimated q_U (Fig. 11)", "q_U [cm³/s]",
         "q_u_est_m3_per_s", "q_u_true_m3_per_s", 1e6),
        ("fig12_alpha_m", "Simulated and estimated α_M (Fig. 12)", "α_M [-]",
         "alpha_m_est", "alpha_m_true", 1.0),
        ("tau_u", "Simulated and estimated τ_U", "τ_U [N·m]",
         "tau_u_est_nm", "tau_u_true_nm", 1.0),
    ]  # fmt: skip
    written = []
    for stem, title, ylabel, lines in simple:
        fig, ax = plt.subplots(figsize=(9, 3.2))
        for column, label, style in lines:
            ax.plot(t, r.column(column), label=label, **style)
        _axes(ax, title, ylabel)
        written.append(_save(fig, out_dir / f"{stem}.png"))

    for stem, title, ylabel, est, true, scale in estimates:
        fig, (ax, ax_err) = plt.subplots(
            2, 1, figsize=(9, 5), sharex=True, gridspec_kw={"height_ratios": [2, 1]}
        )
        if stem == "fig12_alpha_m":
            ax.plot(t, r.column("alpha_m_ref"), ":", color="k", label="desired")
        ax.plot(t, scale * r.column(true), label="simulated")
        ax.plot(t, scale * r.column(est), label="estimated", **dashed)
        _axes(ax, title, ylabel, xlabel=False)
        ax_err.plot(t, scale * (r.column(est) - r.column(true)), color="C3", lw=0.8)
        unit = ylabel[ylabel.index("[") :]
        _axes(ax_err, None, f"est. − sim. {unit}")
        written.append(_save(fig, out_dir / f"{stem}.png"))

    error = r.column("tau_true_nm") - r.column("tau_ref_nm")
    fig, ax = plt.subplots(figsize=(9, 3.2))
    ax.plot(t, error, lw=0.8)
    _shade_unsettled(ax, t, settled_mask(r))
    _axes(ax, "Tracking error of the motor torque (Fig. 13)", "τ_M - τ_M,d [N·m]")
    written.append(_save(fig, out_dir / "fig13_torque_error.png"))

    written.append(_torque_figure(plt, r, t, error, out_dir))
    written.append(_command_figure(plt, r, t, out_dir))
    written.append(_state_figure(plt, r, t, out_dir))
    return written


def _torque_figure(plt: Any, r: SimResult, t: np.ndarray, error: np.ndarray, out: Path) -> Path:
    """τ against τ_ref (as given) and τ_s (as shaped); the error; its high-passed part."""
    fig, (ax, ax_err, ax_hp) = plt.subplots(
        3, 1, figsize=(10, 7), sharex=True, gridspec_kw={"height_ratios": [2, 1, 1]}
    )
    ax.plot(t, r.column("tau_ref_nm"), color="k", lw=1.0, label="τ_ref (as given)")
    ax.plot(t, r.column("tau_ref_shaped_nm"), ":", color="C1", lw=1.2, label="τ_s (shaped)")
    ax.plot(t, r.column("tau_true_nm"), color="C0", lw=1.0, label="τ (plant)")
    _axes(ax, f"Motor torque: {r.scenario.name}", "τ [N·m]", xlabel=False)
    settled = settled_mask(r)
    ax_err.plot(t, error, lw=0.8, color="C3")
    _shade_unsettled(ax_err, t, settled)
    bound = np.abs(error[settled]).max(initial=0.5)
    ax_err.set_ylim(-1.5 * bound, 1.5 * bound)  # the transients after steps clip; shaded
    _axes(ax_err, None, "τ - τ_ref [N·m]", xlabel=False)
    hp = highpass(error, r.scenario.t_s_s)
    ax_hp.plot(t, hp, lw=0.8, color="C4")
    _shade_unsettled(ax_hp, t, settled)
    bound = np.abs(hp[settled]).max(initial=0.1)
    ax_hp.set_ylim(-1.5 * bound, 1.5 * bound)
    _axes(ax_hp, None, f"high-passed\n> {HIGHPASS_HZ:g} Hz [N·m]")
    return _save(fig, out / "loop_torque.png")


def _command_figure(plt: Any, r: SimResult, t: np.ndarray, out: Path) -> Path:
    """u_P and u_M with their limits; ticks at a limit marked."""
    p = r.scenario.model
    fig, axes = plt.subplots(2, 1, figsize=(10, 5.5), sharex=True)
    rows = (
        ("u_p_v", p.u_p_limit_v, u_p_saturated(r), "u_P [V]", "pump servo u_P"),
        ("u_m_v", p.u_m_limit_v, u_m_saturated(r), "u_M [V]", "motor servo u_M"),
    )
    for ax, (column, limit, saturated, ylabel, name) in zip(axes, rows, strict=True):
        u = r.column(column)
        ax.plot(t, u, lw=0.9, label=name)
        if column == "u_p_v":
            ax.plot(t, r.column("u_fb_v") + r.column("u_dc_v"), lw=0.6, alpha=0.6,
                    color="C2", label="u_FB + u_DC before the limit")  # fmt: skip
        for sign in (-1.0, 1.0):
            ax.axhline(sign * limit, color="k", ls="--", lw=0.8)
        ax.plot(t[saturated], u[saturated], "x", color="C3", ms=4,
                label=f"at the limit: {int(saturated.sum())} ticks")  # fmt: skip
        ax.set_ylim(-1.15 * limit, 1.15 * limit)
        _axes(ax, None, ylabel, xlabel=ax is axes[-1])
    axes[0].set_title(f"Servo commands and their ±limits: {r.scenario.name}")
    return _save(fig, out / "loop_commands.png")


def _state_figure(plt: Any, r: SimResult, t: np.ndarray, out: Path) -> Path:
    """Δp and ω_M, plant and estimate, against the plausibility envelope."""
    p = r.scenario.model
    fig, (ax_dp, ax_om) = plt.subplots(2, 1, figsize=(10, 5.5), sharex=True)
    ax_dp.plot(t, 1e-6 * r.column("dp_true_pa"), label="plant")
    ax_dp.plot(t, 1e-6 * r.column("dp_est_pa"), "--", lw=0.8, label="estimated")
    ax_dp.axhline(1e-6 * p.dp_max_pa, color="k", ls="--", lw=0.8, label="Δp_max")
    _axes(ax_dp, f"Pressure and motor speed: {r.scenario.name}", "Δp [MPa]", xlabel=False)
    ax_om.plot(t, r.column("omega_m_true_rad_per_s"), label="ω_M plant")
    ax_om.plot(t, r.column("omega_p_rad_per_s"), ":", color="k", label="ω_P (pump)")
    ax_om.axhline(p.omega_m_max_rad_per_s, color="k", ls="--", lw=0.8, label="ω_M,max")
    _axes(ax_om, None, "ω [rad/s]")
    return _save(fig, out / "loop_states.png")


def _shade_unsettled(ax: Any, t: np.ndarray, settled: np.ndarray) -> None:
    """Grey over the ticks left out of the settled metrics (1 s after start and steps)."""
    ax.fill_between(t, 0, 1, where=~settled, transform=ax.get_xaxis_transform(),
                    color="0.85", lw=0, label="left out of 'settled'")  # fmt: skip


def _axes(ax: Any, title: str | None, ylabel: str, xlabel: bool = True) -> None:
    if title:
        ax.set_title(title)
    if xlabel:
        ax.set_xlabel("t [s]")
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    if len(ax.get_legend_handles_labels()[0]) > 1:
        ax.legend(loc="best", fontsize=8)


def _save(fig: Any, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")  # files only: these machines have no screen
    import matplotlib.pyplot as plt

    return plt


def write_overlay(results: dict[str, SimResult], path: Path) -> Path:
    """One scenario under several controllers (``rigctl compare``): the true torque of each
    against the reference, the torque error, and u_P."""
    plt = _pyplot()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, (ax, ax_err, ax_u) = plt.subplots(
        3, 1, figsize=(10, 8), sharex=True, gridspec_kw={"height_ratios": [2, 1.5, 1]}
    )
    first = next(iter(results.values()))
    t = first.column("t_s")
    ax.plot(t, first.column("tau_ref_nm"), color="k", lw=1.2, label="τ_ref")
    for name, r in results.items():
        ax.plot(t, r.column("tau_true_nm"), lw=0.9, label=name)
        ax_err.plot(t, r.column("tau_true_nm") - r.column("tau_ref_nm"), lw=0.8, label=name)
        ax_u.plot(t, r.column("u_p_v"), lw=0.8, label=name)
    _axes(ax, f"Controllers compared: {first.scenario.name}", "τ [N·m]", xlabel=False)
    _axes(ax_err, None, "τ - τ_ref [N·m]", xlabel=False)
    _axes(ax_u, None, "u_P [V]")
    return _save(fig, path)


def write_histograms(values: dict[str, np.ndarray], title: str, xlabel: str, path: Path) -> Path:
    """Histograms of one figure per controller on shared log-spaced bins (``rigctl
    campaign``); non-finite values (failed runs) are left out and counted in the legend."""
    plt = _pyplot()
    finite = np.concatenate([v[np.isfinite(v) & (v > 0)] for v in values.values()] or [[]])
    lo, hi = (finite.min(), finite.max()) if finite.size else (1e-3, 1.0)
    bins = np.geomspace(lo, hi * 1.0001, 30) if hi > lo else 10
    fig, ax = plt.subplots(figsize=(9, 4))
    for name, v in values.items():
        ok = v[np.isfinite(v) & (v > 0)]
        missing = len(v) - len(ok)
        ax.hist(ok, bins=bins, histtype="step", lw=1.4,
                label=name + (f" ({missing} failed)" if missing else ""))  # fmt: skip
    if finite.size and hi > lo:
        ax.set_xscale("log")
    _axes(ax, title, "runs")
    ax.set_xlabel(xlabel)
    return _save(fig, path)
