"""Stability certificates: the complete loop as it runs, and the design-model LMIs of
eq. (26), Figs. 4-5.

The complete loop (full_loop.py): plant, observer, compensation, SDRE PI with its integrator
and feedforward, linearised at trim points over the envelope, for the nominal plant and for
±25 % mismatches of the plant against the controller's model. Certified when the spectral
radius of every trim's controlled modes is at most RHO_MAX: local exponential stability at
each of those trims. The load's own mode is reported beside it (full_loop docstring).

The design-model LMIs below certify something narrower: the two halves of the loop on
the Euler design model, each with true states.

The controller loop. With the SDC factorisation of eq. (15)-(16) the Euler design model
under the law (25) is exactly x_w(k+1) = A_c(θ(k)) x_w(k), A_c = A_wd - b_wd k_w', for r = 0,
v = 0. Its matrix depends on the operating point (α_P, ω_P, α_M) only through
θ = (f, f_c) of eq. (16), and so does the SDRE gain k_w(θ), a function of A_wd(θ). As k_w is
not affine in θ, A_c(θ) is not the convex combination of the 4 matrices at the extreme
values of (f, f_c) that the paper's eq. (26) takes as vertices. What is certified instead:

* the gridded operating range: the exact A_c(θ_i), each with its own SDRE gain, at every
  grid node; a Lyapunov function for all of them proves exponential stability with decay
  rate γ for any sequence θ(k) of grid nodes, however fast the operating point moves.
  First as eq. (26) with one P_0, which also covers every convex combination of the grid
  matrices; if that is infeasible, with V(x, θ) = x' P(θ) x, P affine in θ (lmi.py), which
  asks less: the Lyapunov function may change with the operating point;
* between the grid nodes, the same Lyapunov function is checked (numpy) at random
  operating points: evidence by density, not a proof;
* the paper's own 2² vertices, the extreme (f, f_c) each with the gain at that vertex, are
  reported beside it as eq. (26) states them; they do not bound A_c(θ) and do not decide.

The observer likewise: the error dynamics x̃_e(k+1) = (A_ed - H C_m) x̃_e(k) of eq. (39)
with A_ed and H of eq. (36)-(42) at θ = (f_1, f_2, f_3) of eq. (37), with 2³ paper vertices.
Δp, q_U and τ_U enter no SDC matrix, so only α_P, ω_P, α_M and ω_M are gridded.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from rigctl.analysis import full_loop
from rigctl.analysis.full_loop import STATE_NAMES, CaseMap, FullLoopMap, full_loop_map
from rigctl.analysis.lmi import LmiResult, check_lyapunov, lyapunov_lmi
from rigctl.control.observer import C_M, SdreObserver, observer_model
from rigctl.control.sdc import f_2, f_3, f_c, f_pump
from rigctl.control.sdre_pi import SdrePiFeedback, design_model
from rigctl.errors import writing
from rigctl.params import CONFIG_DIR, ConfigError

if TYPE_CHECKING:
    from rigctl.params import ControllerParams, RigParams

# Grid nodes per variable, in the order of OperatingRange.box: (α_P, ω_P, α_M[, ω_M]).
# Nodes with equal θ (±α_P: f is even) are merged, leaving 5·5·9 = 225 controller and
# 4·3·7·5 = 420 observer matrices, which Clarabel solves in seconds.
CONTROLLER_NODES = (9, 5, 9)
OBSERVER_NODES = (7, 3, 7, 5)

FULL_LOOP_COVERED = (
    "the complete discrete loop as it runs (HstController.step on HstPlant.step: nonlinear "
    "plant over T_s with its servo lags, SDRE observer, compensation with v(k-1), SDRE PI "
    "with its integrator, feedforward), linearised at the trim of every grid point: "
    "locally exponentially stable there if its controlled modes have ρ <= rho_max",
    "the nominal plant and each ±25 % mismatch of the plant against the controller's model "
    "(cases: one-sign groups, and the box corners that scripts/mismatch_corners.py found "
    "worst), the model's gains evaluated where the loop actually settles",
)
FULL_LOOP_NOT_COVERED = (
    "operating points between the grid's trims, and the load's own mode (a zero of the "
    "torque path, exp(-T_s (d_V + τ_f') / (1.1 J_V)): reported, not the controller's)",
    "large signals: moving references, transitions between trims, saturation of u_P, u_M "
    "and the end stops (a trim keeps ALPHA_P_HEADROOM of the swashplate in reserve)",
    "sensor noise and quantisation (off), and mismatches other than the cases: the other "
    "corners of the ±25 % box (scripts/mismatch_corners.py scans all 512 offline: evidence, "
    "not this certificate) and its inside (ρ is not convex in the parameters)",
)
COVERED = (
    "design model, true states: the controller loop x_w(k+1) = A_c(θ(k)) x_w(k) of the "
    "Euler design model (eq. 21, 25, r = 0, v = 0) and the observer error "
    "x̃_e(k+1) = (A_ed - H C_m)(θ(k)) x̃_e(k) (eq. 38-39), each exponentially stable "
    "with the decay rate γ per step for every sequence of grid operating points θ(k), "
    "however fast it varies",
    "with a common P_0 (eq. 26) also every convex combination of the grid matrices; with a "
    "parameter-dependent P(θ) switching among the grid matrices only",
)
NOT_COVERED = (
    "operating points between grid nodes: only the grid's density and the check of the "
    "same Lyapunov function at the random sample points (sample_rate_per_step)",
    "the paper's vertex LMIs (paper_vertices) pair the extreme SDC values each with its own "
    "gain; as the SDRE gain is not affine in them, they do not bound A_c and do not decide",
    "the reference, the reference state feedforward and the disturbance compensation "
    "(eq. 27-31) as inputs to the loop, and actuator saturation",
    "the interconnection of observer and controller (the gain runs on the estimate; the "
    "separation principle does not hold for the nonlinear loop): see the full loop",
    "the observer's nonlinear error term (A_ed(x) - A_ed(x̂)) x: A_ed - H C_m is frozen at "
    "one operating point per step, as in the paper",
    "the design model only: not a scenario's [plant] overrides, not the continuous plant "
    "the Euler model approximates, not operating points outside the gridded envelope",
)


@dataclass(frozen=True)
class OperatingRange:
    """The gridded envelope: α_P as asked, the rest from the rig's [envelope] and ε_M."""

    alpha_p: tuple[float, float]
    omega_p_rad_per_s: tuple[float, float]
    alpha_m: tuple[float, float]
    omega_m_rad_per_s: tuple[float, float]
    dp_pa: tuple[float, float]  # enters no SDC matrix: recorded, not gridded

    def box(self) -> tuple[tuple[float, float], ...]:
        return (self.alpha_p, self.omega_p_rad_per_s, self.alpha_m, self.omega_m_rad_per_s)


def operating_range(
    model: RigParams, alpha_p_range: tuple[float, float] = (-1.0, 1.0)
) -> OperatingRange:
    lo, hi = alpha_p_range
    if not -1.0 <= lo < hi <= 1.0:
        raise ConfigError(f"alpha_p range [{lo}, {hi}] must satisfy -1 <= lo < hi <= 1")
    return OperatingRange(
        alpha_p=(lo, hi),
        omega_p_rad_per_s=(model.omega_p_min_rad_per_s, model.omega_p_max_rad_per_s),
        alpha_m=(model.eps_m, 1.0),
        omega_m_rad_per_s=(model.omega_m_min_rad_per_s, model.omega_m_max_rad_per_s),
        dp_pa=(0.0, model.dp_max_pa),
    )


def grid_points(box: tuple[tuple[float, float], ...], nodes: tuple[int, ...]) -> np.ndarray:
    """Every combination of evenly spaced nodes, (N, len(nodes)) in the order of ``box``.

    The endpoints are nodes, and so is 0 for α_P when inside its range: each SDC function
    of eq. (16), (37) is monotone in each variable (f in |α_P|), so its bounds are attained
    at nodes.
    """
    axes = []
    for (lo, hi), count in zip(box, nodes, strict=False):
        axis = np.linspace(lo, hi, count)
        axes.append(np.union1d(axis, [0.0]) if len(axes) == 0 and lo < 0.0 < hi else axis)
    return np.array(list(itertools.product(*axes)))


def random_points(
    box: tuple[tuple[float, float], ...], dims: int, count: int, seed: int
) -> np.ndarray:
    """``count`` operating points drawn uniformly from the first ``dims`` ranges of ``box``."""
    lo, hi = np.array(box[:dims]).T
    return lo + (hi - lo) * np.random.default_rng(seed).random((count, dims))


def closed_loop_matrices(
    points: np.ndarray, model: RigParams, weights: ControllerParams, t_s_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """A_c = A_wd - b_wd k_w' (eq. 21, 24-26) and θ = (f, f_c) (eq. 16) at each (α_P, ω_P,
    α_M); the gain is the SDRE gain of that operating point's own A_wd."""
    feedback = SdrePiFeedback(weights, t_s_s)
    a_c, theta = [], []
    for alpha_p, omega_p, alpha_m in points:
        m = design_model(alpha_p, alpha_m, omega_p, t_s_s, model)
        a_c.append(m.a_wd - np.outer(m.b_wd, feedback.gain(m)))
        theta.append((f_pump(alpha_p, omega_p, model), f_c(alpha_m, model)))
    return np.array(a_c), np.array(theta)


def observer_error_matrices(
    points: np.ndarray, model: RigParams, weights: ControllerParams, t_s_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """A_ed - H C_m (eq. 36-42) and θ = (f_1, f_2, f_3) (eq. 37) at each (α_P, ω_P, α_M, ω_M);
    Δp, q_U, τ_U enter neither."""
    observer = SdreObserver(model, weights, t_s_s, np.zeros(6))
    a_e, theta = [], []
    for alpha_p, omega_p, alpha_m, omega_m in points:
        x_e = np.array([alpha_p, alpha_m, 0.0, omega_m, 0.0, 0.0])
        a_ed, _ = observer_model(x_e, omega_p, t_s_s, model)
        a_e.append(a_ed - observer.gains(a_ed)[0] @ C_M)
        theta.append(
            (f_pump(alpha_p, omega_p, model), f_2(alpha_m, omega_m, model), f_3(alpha_m, model))
        )
    return np.array(a_e), np.array(theta)


def controller_vertices(points: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """The 2² operating points of eq. (26): min and max of f (over α_P, ω_P) with min and max
    of f_c (over α_M), all attained at grid nodes."""
    f_at = [points[np.argmin(theta[:, 0]), :2], points[np.argmax(theta[:, 0]), :2]]
    fc_at = [points[np.argmin(theta[:, 1]), 2], points[np.argmax(theta[:, 1]), 2]]
    return np.array([(*pump, alpha_m) for pump in f_at for alpha_m in fc_at])


def observer_vertices(points: np.ndarray, theta: np.ndarray, model: RigParams) -> np.ndarray:
    """Operating points at the 2³ corners of the box of (f_1, f_2, f_3), the paper's observer
    vertices. f_2 and f_3 share α_M, so a corner takes α_M from f_3's extreme and the ω_M
    that gives f_2's extreme there (f_2 is linear in ω_M); it may lie outside the envelope."""
    f1_at = [points[np.argmin(theta[:, 0]), :2], points[np.argmax(theta[:, 0]), :2]]
    f3_at = [points[np.argmin(theta[:, 2]), 2], points[np.argmax(theta[:, 2]), 2]]
    return np.array(
        [
            (*pump, alpha_m, f2 / f_2(alpha_m, 1.0, model))
            for pump in f1_at
            for f2 in (theta[:, 1].min(), theta[:, 1].max())
            for alpha_m in f3_at
        ]
    )


@dataclass(frozen=True, eq=False)
class LoopCertificate:
    """The certificate of one loop, the controller's or the observer's."""

    name: str
    states: tuple[str, ...]
    scheduling: tuple[str, ...]  # the SDC functions θ the matrices depend on
    theta_bounds: np.ndarray  # (q, 2): min and max of each over the operating range
    certified: bool
    method: str  # which Lyapunov function certifies, or "none"
    rate: float  # γ per step: the worse of the grid's and the random sample's
    grid_points: int  # distinct θ on the grid
    common: LmiResult  # eq. (26): one P_0 for every grid matrix
    parameter_dependent: LmiResult | None  # P(θ) affine in θ, tried if ``common`` fails
    paper_vertices: LmiResult  # eq. (26) at the 2^q corners of the θ box, as in the paper
    samples: int
    sample_rate: float  # γ of the certifying Lyapunov function at the random points
    eigenvalues_grid: np.ndarray  # Figs. 4-5
    eigenvalues_sample: np.ndarray

    @property
    def margin(self) -> float:
        return 1.0 - self.rate

    @property
    def max_spectral_radius_grid(self) -> float:
        return float(np.abs(self.eigenvalues_grid).max())

    @property
    def max_spectral_radius_sample(self) -> float:
        return float(np.abs(self.eigenvalues_sample).max())


@dataclass(frozen=True, eq=False)
class Certificate:
    """Whether a parameter and weight set is proven stable over its operating range."""

    certified: bool  # the full loop's map and both design-model LMIs
    controller: LoopCertificate
    observer: LoopCertificate
    full_loop: FullLoopMap | None  # None: not analysed, and then not certified
    t_s_s: float
    min_margin: float  # certified means γ <= 1 - min_margin in both LMI loops
    operating_range: OperatingRange
    runtime_s: float

    @property
    def design_model_certified(self) -> bool:
        return self.controller.certified and self.observer.certified


Matrices = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]


def _certify_loop(
    name: str,
    states: tuple[str, ...],
    scheduling: tuple[str, ...],
    matrices: Matrices,
    grid: np.ndarray,
    vertices: Callable[[np.ndarray, np.ndarray], np.ndarray],
    sample: np.ndarray,
    min_margin: float,
    gamma_tol: float,
) -> LoopCertificate:
    a_all, theta_all = matrices(grid)
    _, first = np.unique(theta_all, axis=0, return_index=True)  # equal θ, equal matrix
    a, theta = a_all[np.sort(first)], theta_all[np.sort(first)]
    bounds = np.column_stack((theta.min(axis=0), theta.max(axis=0)))
    mid, half = bounds.mean(axis=1), np.ptp(bounds, axis=1) / 2.0
    half = np.where(half > 0.0, half, 1.0)

    def normalised(th: np.ndarray) -> np.ndarray:
        return np.clip((th - mid) / half, -1.0, 1.0)  # bounds are attained: rounding only

    options = {"min_margin": min_margin, "gamma_tol": gamma_tol}
    common = lyapunov_lmi(a, **options)
    dependent = None if common.certified else lyapunov_lmi(a, normalised(theta), **options)
    paper = lyapunov_lmi(matrices(vertices(grid, theta_all))[0], **options)

    a_sample, theta_sample = matrices(sample)
    chosen = next((r for r in (common, dependent) if r is not None and r.certified), None)
    if chosen is None:
        method, sample_rate, certified = "none", math.inf, False
    else:
        method = "common P_0 (eq. 26)" if chosen is common else "parameter-dependent P(θ)"
        check = check_lyapunov(
            a_sample, chosen.p, None if chosen is common else normalised(theta_sample)
        )
        sample_rate = check.rate
        certified = check.proves(1.0 - min_margin)
    return LoopCertificate(
        name=name,
        states=states,
        scheduling=scheduling,
        theta_bounds=bounds,
        certified=certified,
        method=method,
        rate=max(chosen.rate, sample_rate) if chosen is not None else math.inf,
        grid_points=len(a),
        common=common,
        parameter_dependent=dependent,
        paper_vertices=paper,
        samples=len(sample),
        sample_rate=sample_rate,
        eigenvalues_grid=np.linalg.eigvals(a),
        eigenvalues_sample=np.linalg.eigvals(a_sample),
    )


def certify(
    model: RigParams,
    weights: ControllerParams,
    t_s_s: float,
    *,
    alpha_p_range: tuple[float, float] = (-1.0, 1.0),
    controller_nodes: tuple[int, int, int] = CONTROLLER_NODES,
    observer_nodes: tuple[int, int, int, int] = OBSERVER_NODES,
    samples: int = 1000,
    seed: int = 0,
    min_margin: float = 1e-3,
    gamma_tol: float = 2e-3,
    full_loop_nodes: tuple[int, int, int] | None = full_loop.NODES,
    mismatches: tuple[full_loop.Mismatch, ...] = full_loop.MISMATCHES,
    until_refuted: bool = False,
) -> Certificate:
    """Certify the complete loop, and the SDRE PI loop and the SDRE observer of the design
    model, of ``model`` with ``weights`` at the sampling time ``t_s_s`` (module docstring).

    Certified when the full loop's controlled modes have ρ <= RHO_MAX at every trim of the
    ``full_loop_nodes`` grid for every plant of ``mismatches`` (None skips it, and then
    nothing is certified), and when for both design-model loops a Lyapunov function found by
    the LMIs and checked with numpy proves the decay rate γ <= 1 - ``min_margin`` at every
    grid node and at every one of ``samples`` random operating points. Deterministic: the
    same arguments give the same certificate (but the runtimes).

    With ``until_refuted`` the full loop (the bulk of the time) is not analysed once a
    design-model LMI has failed: the verdict, not certified, is the same, reached sooner,
    and ``full_loop`` is None. For a gate that needs the verdict only (``rigctl run``).
    """
    start = time.perf_counter()
    if samples < 1:
        raise ConfigError(f"samples = {samples}: the off-grid check needs at least one point")
    envelope = operating_range(model, alpha_p_range)
    box = envelope.box()
    rng_seeds = np.random.SeedSequence(seed).generate_state(2)

    controller = _certify_loop(
        "controller",
        ("α_P", "Δp", "w"),
        ("f", "f_c"),
        lambda pts: closed_loop_matrices(pts, model, weights, t_s_s),
        grid_points(box, controller_nodes),
        controller_vertices,
        random_points(box, 3, samples, int(rng_seeds[0])),
        min_margin,
        gamma_tol,
    )
    observer = _certify_loop(
        "observer",
        ("α_P", "α_M", "Δp", "ω_M", "q_U", "τ_U"),
        ("f_1", "f_2", "f_3"),
        lambda pts: observer_error_matrices(pts, model, weights, t_s_s),
        grid_points(box, observer_nodes),
        lambda pts, theta: observer_vertices(pts, theta, model),
        random_points(box, 4, samples, int(rng_seeds[1])),
        min_margin,
        gamma_tol,
    )
    refuted = until_refuted and not (controller.certified and observer.certified)
    loop_map = (
        None
        if full_loop_nodes is None or refuted
        else full_loop_map(model, weights, t_s_s, nodes=full_loop_nodes, cases=mismatches)
    )
    return Certificate(
        certified=controller.certified
        and observer.certified
        and loop_map is not None
        and loop_map.certified,
        controller=controller,
        observer=observer,
        full_loop=loop_map,
        t_s_s=t_s_s,
        min_margin=min_margin,
        operating_range=envelope,
        runtime_s=time.perf_counter() - start,
    )


# --------------------------------------------------------------------------- report


def _number(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None  # JSON has no infinity


def _lmi_report(r: LmiResult | None) -> dict[str, Any] | None:
    if r is None:
        return None
    return {
        "certified": r.certified,
        "rate_per_step": _number(r.rate),
        "solver": r.solver,
        "status": r.status,
        "solves": r.solves,
        "matrices": r.matrices,
        "lmis": r.lmis,
        "max_spectral_radius": r.max_spectral_radius,
        "p_min_eig": None if r.check is None else r.check.p_min_eig,
        "decrease_max_eig": None if r.check is None else _number(r.check.decrease_max_eig),
        "p": None if r.p is None else r.p.tolist(),  # P_0[, P_1..P_q] in SI state units
    }


def _loop_report(c: LoopCertificate, t_s_s: float) -> dict[str, Any]:
    return {
        "certified": c.certified,
        "method": c.method,
        "rate_per_step": _number(c.rate),
        "margin": _number(1.0 - c.rate),
        "decay_rate_per_s": _number(-math.log(c.rate) / t_s_s) if 0 < c.rate < 1 else None,
        "states": list(c.states),
        "scheduling_bounds": dict(zip(c.scheduling, c.theta_bounds.tolist(), strict=True)),
        "grid_points": c.grid_points,
        "samples": c.samples,
        "sample_rate_per_step": _number(c.sample_rate),
        "max_spectral_radius_grid": c.max_spectral_radius_grid,
        "max_spectral_radius_sample": c.max_spectral_radius_sample,
        "common_p0": _lmi_report(c.common),
        "parameter_dependent": _lmi_report(c.parameter_dependent),
        "paper_vertices": _lmi_report(c.paper_vertices),
    }


def _mode_hz(z: complex, t_s_s: float) -> float:
    return abs(math.atan2(z.imag, z.real)) / (2.0 * math.pi * t_s_s)


def _point_report(c: CaseMap, i: int, t_s_s: float) -> dict[str, Any]:
    alpha_m_ref, omega_p, tau_ref = c.points[i]
    mode = complex(c.dominant[i])
    load = float(c.load_eigenvalue[i])
    return {
        "case": c.case.name,
        "alpha_m_ref": float(alpha_m_ref),
        "omega_p_rad_per_s": float(omega_p),
        "tau_ref_nm": float(tau_ref),
        "rho_controlled": float(c.rho_controlled[i]),
        "rho": float(c.rho[i]),
        "mode_modulus": abs(mode),
        "mode_hz": _mode_hz(mode, t_s_s),
        "load_eigenvalue": load if math.isfinite(load) else None,
    }


def worst_points(m: FullLoopMap, count: int = 10) -> list[tuple[CaseMap, int]]:
    """The ``count`` trims of largest controlled spectral radius over all plants."""
    ranked = sorted(
        ((c, i) for c in m.cases for i in range(len(c.points))),
        key=lambda ci: -ci[0].rho_controlled[ci[1]],
    )
    return ranked[:count]


def _load_max(c: CaseMap) -> float | None:
    found = c.load_eigenvalue[np.isfinite(c.load_eigenvalue)]
    return float(found.max()) if found.size else None


def _full_loop_report(m: FullLoopMap | None) -> dict[str, Any] | None:
    if m is None:
        return None
    return {
        "certified": m.certified,
        "scope": "the complete loop as it runs, linearised at the trim of each grid point",
        "rho_max": m.rho_max,
        "worst_rho_controlled": m.worst_rho_controlled,
        "max_trim_residual": m.max_residual,
        "load_modes_found": m.load_modes_found,
        "states": list(STATE_NAMES),
        "nodes": dict(
            zip(("alpha_m_ref", "omega_p_rad_per_s", "tau_ref_nm"), m.nodes, strict=True)
        ),
        "tau_ref_top": "the largest τ_d with α_P <= alpha_p_headroom (of the swashplate or "
        "of k_P u_P,max) and Δp <= dp_max, per plant",
        "alpha_p_headroom": full_loop.ALPHA_P_HEADROOM,
        "plants": len(m.cases),
        "trims": sum(len(c.points) for c in m.cases),
        "runtime_s": m.runtime_s,
        "worst_points": [_point_report(c, i, m.t_s_s) for c, i in worst_points(m)],
        "cases": [
            {
                "case": c.case.name,
                "plant_factors": dict(c.case.factors),
                "max_rho_controlled": float(c.rho_controlled.max()),
                "max_rho": float(c.rho.max()),
                "max_load_eigenvalue": _load_max(c),
                "worst": _point_report(c, c.worst, m.t_s_s),
                "points": c.points.tolist(),
                "rho_controlled": c.rho_controlled.tolist(),
                "rho": c.rho.tolist(),
            }
            for c in m.cases
        ],
        "covered": list(FULL_LOOP_COVERED),
        "not_covered": list(FULL_LOOP_NOT_COVERED),
    }


def report(cert: Certificate) -> dict[str, Any]:
    """The certificate as JSON-ready data."""
    env = cert.operating_range
    return {
        "certified": cert.certified,
        "design_model_certified": cert.design_model_certified,
        "t_s_s": cert.t_s_s,
        "min_margin": cert.min_margin,
        "runtime_s": cert.runtime_s,
        "operating_range": {
            "alpha_p": list(env.alpha_p),
            "omega_p_rad_per_s": list(env.omega_p_rad_per_s),
            "alpha_m": list(env.alpha_m),
            "omega_m_rad_per_s": list(env.omega_m_rad_per_s),
            "dp_pa": list(env.dp_pa),
        },
        "full_loop": _full_loop_report(cert.full_loop),
        "controller": _loop_report(cert.controller, cert.t_s_s),
        "observer": _loop_report(cert.observer, cert.t_s_s),
        "covered": list(COVERED),
        "not_covered": list(NOT_COVERED),
    }


def _point_text(c: CaseMap, i: int, t_s_s: float) -> str:
    alpha_m_ref, omega_p, tau_ref = c.points[i]
    mode = complex(c.dominant[i])
    return (
        f"ρ {c.rho_controlled[i]:.4f} ({_mode_hz(mode, t_s_s):.2f} Hz) at α_M,d {alpha_m_ref:.2f}, "
        f"ω_P {omega_p:.0f} rad/s, τ_d {tau_ref:.1f} N·m, plant {c.case.name}"
    )


def full_loop_summary(m: FullLoopMap) -> list[str]:
    n_am, n_wp, n_tau = m.nodes
    trims = len(m.cases[0].points)
    verdict = "certified" if m.certified else "NOT certified"
    lines = [
        f"full loop [{', '.join(STATE_NAMES)}] as it runs, linearised at {trims} trims x "
        f"{len(m.cases)} plants (α_M,d {n_am} x ω_P {n_wp} x τ_d {n_tau} nodes, τ_d from 0 to "
        f"the top torque): {verdict}, controlled modes ρ <= {m.worst_rho_controlled:.4f} "
        f"(bound {m.rho_max})",
        "  worst trims:",
        *(f"    {_point_text(c, i, m.t_s_s)}" for c, i in worst_points(m, 5)),
    ]
    per_plant = [f"{c.case.name} {c.rho_controlled.max():.4f}" for c in m.cases]
    lines.append("  worst per plant:")
    lines += ["    " + "; ".join(per_plant[i : i + 5]) for i in range(0, len(per_plant), 5)]
    loads = [(v, c.case.name) for c in m.cases if (v := _load_max(c)) is not None]
    if loads:
        value, name = max(loads)
        lines.append(
            f"  the load's own mode exp(-T_s (d_V + τ_f')/(1.1 J_V)), not the controller's: "
            f"up to {value:.4f} (plant {name})"
        )
    if not m.load_modes_found:
        lines.append(f"  a trim above {m.rho_max} where the load's mode was not identified")
    if m.max_residual > 1e-8:
        lines.append(f"  a trim not found: residual {m.max_residual:.1e}")
    lines.append(f"  ({m.runtime_s:.1f} s)")
    return lines


def summary(cert: Certificate) -> str:
    """A few lines for the terminal."""
    lines = (
        full_loop_summary(cert.full_loop)
        if cert.full_loop is not None
        else ["full loop: not analysed (nothing is certified without it)"]
    )
    lines.append("design model (eq. 21, 38), true states, each half alone: the LMIs of eq. (26)")
    for c in (cert.controller, cert.observer):
        vertices = f"paper's {c.paper_vertices.matrices} vertices"
        head = f"{c.name} [{', '.join(c.states)}], {c.grid_points} grid points:"
        if c.certified:
            verdict = (
                f"certified by {c.method}, γ = {c.rate:.4f}/step "
                f"(margin {1 - c.rate:.4f}, {-math.log(c.rate) / cert.t_s_s:.2f} 1/s)"
            )
        elif c.method != "none":
            verdict = (
                f"NOT certified: {c.method} holds on the grid, not at every random point "
                f"(γ there {c.sample_rate:.4f}): refine the grid"
            )
        else:
            verdict = "NOT certified: no Lyapunov function found"
        lines.append(f"{head} {verdict}")
        lines.append(
            f"  ρ_max {c.max_spectral_radius_grid:.4f} on the grid, "
            f"{c.max_spectral_radius_sample:.4f} at {c.samples} random points "
            f"(γ there {c.sample_rate:.4f})"
        )
        for label, r in (
            ("eq. (26) common P_0", c.common),
            ("parameter-dependent P(θ)", c.parameter_dependent),
            (f"eq. (26) at the {vertices}", c.paper_vertices),
        ):
            if r is not None:
                outcome = f"γ = {r.rate:.4f}" if r.certified else "not certified"
                lines.append(f"  {label}: {outcome} ({r.solver or '-'} {r.status})")
    full = "-" if cert.full_loop is None else ("yes" if cert.full_loop.certified else "NO")
    design = "yes" if cert.design_model_certified else "NO"
    verdict = "CERTIFIED" if cert.certified else "NOT CERTIFIED"
    lines.append(
        f"{verdict}: full loop at its trims {full}, design-model LMIs {design} "
        f"(T_s = {cert.t_s_s} s, {cert.runtime_s:.1f} s)"
    )
    return "\n".join(lines)


# --------------------------------------------------------------------------- figures


def write_eigenvalue_maps(cert: Certificate, out_dir: Path) -> list[Path]:
    """PNGs of the eigenvalues over the operating range in the unit circle, like Figs. 4-5:
    the grid's and the random sample's, with the certified decay rate γ as a circle."""
    import matplotlib

    matplotlib.use("Agg")  # files only: these machines have no screen
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    figures = (
        (cert.controller, "fig04_closed_loop_eigenvalues", "A_c = A_wd - b_wd k_w' (Fig. 4)"),
        (cert.observer, "fig05_observer_error_eigenvalues", "A_ed - H C_m (Fig. 5)"),
    )
    circle = np.exp(1j * np.linspace(0.0, 2.0 * np.pi, 721))
    written = []
    for c, stem, title in figures:
        fig, axes = plt.subplots(1, 2, figsize=(10, 5))
        grid, sample = c.eigenvalues_grid.ravel(), c.eigenvalues_sample.ravel()
        for ax in axes:
            ax.plot(circle.real, circle.imag, "k-", lw=0.8, label="unit circle")
            if c.certified:
                ax.plot(
                    c.rate * circle.real, c.rate * circle.imag, "g--", lw=0.8,
                    label=f"γ = {c.rate:.4f} ({c.method})",
                )  # fmt: skip
            ax.plot(sample.real, sample.imag, ".", ms=2, color="0.6",
                    label=f"{c.samples} random points")  # fmt: skip
            ax.plot(grid.real, grid.imag, "x", ms=4, color="C0",
                    label=f"{c.grid_points} grid points")  # fmt: skip
            ax.set_aspect("equal")
            ax.grid(True, alpha=0.3)
            ax.set_xlabel("Re z")
        # the zoom: a square on the eigenvalues within 0.25 of ρ_max, and the circle beside them
        everything = np.concatenate((grid, sample))
        rho = float(np.abs(everything).max())
        near = everything[np.abs(everything) >= rho - 0.25]
        side = 1.15 * max(1.0 - near.real.min(), 2.0 * np.abs(near.imag).max(), 0.05)
        right = 1.0 + 0.1 * side
        axes[0].set(xlim=(-1.1, 1.1), ylim=(-1.1, 1.1), ylabel="Im z", title="unit disc")
        axes[1].set(
            xlim=(right - side, right),
            ylim=(-side / 2.0, side / 2.0),
            title=f"zoom: ρ_max = {rho:.4f}",
        )
        handles, labels = axes[0].get_legend_handles_labels()
        fig.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize=8)
        verdict = "certified" if c.certified else "NOT certified"
        fig.suptitle(f"Eigenvalues of {title} over the operating range: {verdict}")
        fig.tight_layout(rect=(0.0, 0.06, 1.0, 0.96))
        path = out_dir / f"{stem}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    return written


def write_full_loop_figures(m: FullLoopMap, out_dir: Path) -> list[Path]:
    """PNGs of the full loop's map: the controlled modes' spectral radius over the grid (one
    panel per α_M,d node, the worst over all plants, the nominal value written beside), and
    every trim's eigenvalues in the unit disc with the worst radius per plant."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    n_am, n_wp, n_tau = m.nodes
    shape = (n_am, n_wp, n_tau)
    worst = np.max([c.rho_controlled.reshape(shape) for c in m.cases], axis=0)
    nominal = next((c for c in m.cases if not c.case.factors), m.cases[0])
    nom = nominal.rho_controlled.reshape(shape)
    grid = nominal.points.reshape((*shape, 3))
    share = np.linspace(0.0, 1.0, n_tau)
    lo, hi = min(float(worst.min()), m.rho_max - 0.1), max(float(worst.max()), 1.0)
    fig, axes = plt.subplots(1, n_am, figsize=(3.2 * n_am + 1.5, 3.8), squeeze=False, sharey=True)
    image = None
    for j, ax in enumerate(axes[0]):
        image = ax.imshow(
            worst[j].T, origin="lower", aspect="auto", cmap="RdYlGn_r", vmin=lo, vmax=hi,
            extent=(-0.5, n_wp - 0.5, -0.5, n_tau - 0.5),
        )  # fmt: skip
        for a in range(n_wp):
            for b in range(n_tau):
                ax.text(a, b, f"{worst[j, a, b]:.3f}\n({nom[j, a, b]:.3f})", ha="center",
                        va="center", fontsize=7)  # fmt: skip
        ax.set_xticks(range(n_wp), [f"{w:.0f}" for w in grid[j, :, 0, 1]])
        ax.set_yticks(range(n_tau), [f"{x:.0%}" for x in share])
        ax.set(xlabel="ω_P [rad/s]", title=f"α_M,d = {grid[j, 0, 0, 0]:.2f}")
    axes[0][0].set_ylabel("τ_d / top torque")
    fig.colorbar(image, ax=axes[0].tolist(), label="ρ of the controlled modes")
    verdict = "certified" if m.certified else "NOT certified"
    fig.suptitle(
        f"Full loop linearised at its trims: worst over {len(m.cases)} plants (nominal in "
        f"brackets), bound {m.rho_max}: {verdict}",
        fontsize=10,
    )
    path_map = out_dir / "fig_full_loop_spectral_radius.png"
    fig.savefig(path_map, dpi=110)
    plt.close(fig)

    fig, (ax_z, ax_b) = plt.subplots(1, 2, figsize=(12, 5.5))
    circle = np.exp(1j * np.linspace(0.0, 2.0 * np.pi, 721))
    ax_z.plot(circle.real, circle.imag, "k-", lw=0.8, label="unit circle")
    ax_z.plot(m.rho_max * circle.real, m.rho_max * circle.imag, "g--", lw=0.8,
              label=f"ρ = {m.rho_max}")  # fmt: skip
    for c in (*(c for c in m.cases if c is not nominal), nominal):  # the nominal on top
        e = c.eigenvalues.ravel()
        ax_z.plot(e.real, e.imag, ".", ms=2, color="C0" if c is nominal else "0.6")
    ax_z.plot([], [], ".", color="C0", label="nominal plant")
    ax_z.plot([], [], ".", color="0.6", label="mismatched plants")
    loads = np.concatenate([c.load_eigenvalue[np.isfinite(c.load_eigenvalue)] for c in m.cases])
    ax_z.plot(loads, np.zeros_like(loads), "x", ms=4, color="C3", label="the load's own mode")
    ax_z.set(xlim=(-1.05, 1.05), ylim=(-1.05, 1.05), xlabel="Re z", ylabel="Im z",
             title="eigenvalues of dF/dz at every trim")  # fmt: skip
    ax_z.set_aspect("equal")
    ax_z.grid(True, alpha=0.3)
    ax_z.legend(fontsize=7, loc="lower left")
    names = [c.case.name for c in m.cases]
    ax_b.barh(names, [c.rho_controlled.max() for c in m.cases], color="C0",
              label="controlled modes")  # fmt: skip
    load_max = [_load_max(c) for c in m.cases]
    ax_b.plot([np.nan if v is None else v for v in load_max], names, "x", color="C3",
              label="the load's own mode")  # fmt: skip
    ax_b.axvline(m.rho_max, color="g", ls="--", lw=0.8, label=f"bound {m.rho_max}")
    ax_b.axvline(1.0, color="k", lw=0.8)
    ax_b.set(xlim=(0.8, max(1.02, max(c.rho.max() for c in m.cases) + 0.01)),
             xlabel="largest spectral radius over the grid", title="per plant")  # fmt: skip
    ax_b.invert_yaxis()
    ax_b.tick_params(axis="y", labelsize=7)
    ax_b.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=3)
    fig.tight_layout()
    path_eig = out_dir / "fig_full_loop_eigenvalues.png"
    fig.savefig(path_eig, dpi=110)
    plt.close(fig)
    return [path_map, path_eig]


# --------------------------------------------------------------------------- command line


def _verify(args: argparse.Namespace) -> int:
    from rigctl.control.dare import DareError
    from rigctl.params import load_controller, load_rig, load_scenario

    if args.scenario is not None:
        if args.rig is not None or args.weights is not None:
            raise ConfigError("give either --scenario or --rig/--weights, not both")
        scenario = load_scenario(args.scenario)
        model, weights, t_s = scenario.model, scenario.controller, scenario.t_s_s
    else:
        model = load_rig(args.rig or CONFIG_DIR / "rig.toml")
        weights = load_controller(args.weights or CONFIG_DIR / "controller.toml")
        t_s = 0.05  # the paper's sampling time
    t_s = args.t_s_s if args.t_s_s is not None else t_s
    if not 0.0 < t_s <= 1.0:
        raise ConfigError(f"--t-s-s {t_s}: must be in (0, 1] s")
    if min(args.full_loop_nodes) < 2:
        raise ConfigError(f"--full-loop-nodes {args.full_loop_nodes}: at least 2 per axis")
    try:
        cert = certify(
            model,
            weights,
            t_s,
            alpha_p_range=tuple(args.alpha_p_range),
            controller_nodes=tuple(args.controller_nodes),
            observer_nodes=tuple(args.observer_nodes),
            samples=args.samples,
            full_loop_nodes=tuple(args.full_loop_nodes),
        )
    except DareError as exc:  # no stabilising gain somewhere: nothing to certify
        print(f"rigctl verify: NOT CERTIFIED, a Riccati equation has no solution: {exc}")
        return 1
    print(summary(cert))
    if args.report:
        with writing("--report", args.report):
            args.report.write_text(json.dumps(report(cert), indent=2, sort_keys=True) + "\n")
    if args.plot:
        with writing("--plot", args.plot):
            paths = write_eigenvalue_maps(cert, args.plot)
            if cert.full_loop is not None:
                paths += write_full_loop_figures(cert.full_loop, args.plot)
        for path in paths:
            print(f"wrote {path}")
    return 0 if cert.certified else 1


def register(subparsers: Any) -> None:
    """Add ``rigctl verify`` to the CLI's subcommands; its exit code is 0 when certified,
    1 when not, 2 on a configuration error."""
    p = subparsers.add_parser(
        "verify",
        help="stability certificates: the full loop's spectral radius map over the envelope and "
        "±25 %% plant mismatch, and the design-model LMIs (eq. 26, Figs. 4-5)",
    )
    p.add_argument("--scenario", type=Path, help="a scenario TOML: its model, weights and T_s")
    p.add_argument("--rig", type=Path, help="rig TOML (default configs/rig.toml)")
    p.add_argument("--weights", type=Path, metavar="TOML",
                   help="controller weights TOML (default configs/controller.toml)")  # fmt: skip
    p.add_argument("--t-s-s", type=float, help="sampling time [s] (default: scenario's, or 0.05)")
    p.add_argument(
        "--alpha-p-range", type=float, nargs=2, default=(-1.0, 1.0), metavar=("LO", "HI"),
        help="the swashplate range to grid, within [-1, 1] (default -1 1)",
    )  # fmt: skip
    p.add_argument(
        "--controller-nodes", type=int, nargs=3, default=CONTROLLER_NODES,
        metavar=("N_ALPHA_P", "N_OMEGA_P", "N_ALPHA_M"), help="grid nodes (default 9 5 9)",
    )  # fmt: skip
    p.add_argument(
        "--observer-nodes", type=int, nargs=4, default=OBSERVER_NODES,
        metavar=("N_ALPHA_P", "N_OMEGA_P", "N_ALPHA_M", "N_OMEGA_M"),
        help="grid nodes (default 7 3 7 5)",
    )  # fmt: skip
    p.add_argument(
        "--full-loop-nodes", type=int, nargs=3, default=full_loop.NODES,
        metavar=("N_ALPHA_M", "N_OMEGA_P", "N_TAU"),
        help="trims of the full loop per plant: α_M,d from ε_M to 1, ω_P over the envelope, "
        "τ_d from 0 to the top torque (default 4 4 4, for each of the 25 plants)",
    )  # fmt: skip
    p.add_argument("--samples", type=int, default=1000, help="random off-grid points per loop")
    p.add_argument("--report", type=Path, help="write the JSON report here")
    p.add_argument("--plot", type=Path, metavar="DIR", help="write PNGs like Figs. 4-5 here")
    p.set_defaults(func=_verify)
