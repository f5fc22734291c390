"""The complete discrete loop of Fig. 6 around the nonlinear plant, linearised at its trim
points over the operating envelope.

What one tick does, exactly as the runtime does it (sensor noise and quantisation off, the
references held): ``HstController.step`` — the feedforward (13), the SDRE PI law (25) with
its integrator (17), the compensation (31) with its memory v(k-1), the SDRE observer (39) —
and ``HstPlant.step`` — eq. (9) + (43) over one T_s by RK4 substeps, with the servo lags of
eq. (7) and the end stops. Its state is

    z = [α_P, α_M, Δp, ω_M | α̂_P, α̂_M, Δp̂, ω̂_M, q̂_U, τ̂_U | w | v(k-1) | α_M,d(k-1)],

plant, observer, integrator, compensator and feedforward, and z(k+1) = F(z(k)) is the
one-tick map. Its trim z* = F(z*) at an operating point (α_M,d, ω_P, τ_d) is found by
Newton's method from the steady state of eq. (9) + (43), and its Jacobian dF/dz at z* by
central differences of F, both through the controller's own ``step``: whatever the laws
become, this analyses the loop they form. The spectral radius of dF/dz decides the local
exponential stability of that trim, with the plant's parameters set apart from the
controller's model (``MISMATCHES``).

One eigenvalue is no gain's to move: the load's. With the torque held, (1 + 0.1) J_V dω_M/dt
= τ - d_V ω_M - τ_f(ω_M) of eq. (9) + (43) leaves the speed to the load machine: a zero of
the path from u_P to the torque, at exp(-T_s (d_V + τ_f'(ω_M)) / ((1 + 0.1) J_V)), 0.988 at
speed on the substitute rig. A torque controller moves it only by giving up the torque. It
is identified by that value and reported apart; ``rho_controlled`` is the spectral radius
of the other modes, which the controller does set.

At α_M,d = 1 (or ε_M) the bent axis rests on its stop and moves one way only, so its
column of dF/dz is a mean of the two sides. Its row is fed by the feedforward alone, which
no other state reaches: the pair is upstream of the loop and the other eigenvalues do not
depend on it. Controller memory not in z (a reference prefilter, say) is held where the
trim's first tick left it; it is upstream too, with the references held.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from rigctl.control.controller import HstController, initial_estimate
from rigctl.control.disturbance import lumped_disturbance
from rigctl.control.observer import observer_model
from rigctl.names import ALPHA_P, DP, OMEGA_M, Q_U, TAU_U
from virtual_rig.plant import HstPlant

if TYPE_CHECKING:
    from rigctl.params import ControllerParams, RigParams

STATE_NAMES = (
    "α_P", "α_M", "Δp", "ω_M",
    "α̂_P", "α̂_M", "Δp̂", "ω̂_M", "q̂_U", "τ̂_U",
    "w", "v(k-1)", "α_M,d(k-1)",
)  # fmt: skip

RHO_MAX = 0.97  # the certified bound on the controlled modes' spectral radius
ALPHA_P_HEADROOM = 0.95  # the top torque leaves the loop 5 % of the swashplate (or of u_P)
MISMATCH = 0.25  # ±25 % on each parameter of PARAMETER_GROUPS
# Default grid: α_M,d from ε_M to 1, ω_P over [envelope], τ_d from 0 to the top torque
# at each (α_M,d, ω_P); endpoints included. 4 x 4 x 4 = 64 trims per plant, 23 plants.
NODES = (4, 4, 4)
# The plant parameters that the ±25 % mismatch moves, in groups moved together.
PARAMETER_GROUPS: dict[str, tuple[str, ...]] = {
    "C_H": ("c_h_m3_per_pa",),
    "J_V": ("j_v_kg_m2",),
    "leakage": ("leak_m3_per_s_pa",),
    "friction": ("coulomb_nm",),
    "d_V": ("d_v_nm_s_per_rad",),
    "T_uP": ("t_up_s",),
    "T_uM": ("t_um_s",),
    "k_P": ("k_p_per_v",),
    "k_M": ("k_m_per_v",),
}
ISSUE_GROUPS = ("C_H", "J_V", "leakage", "friction")  # the combination found worst in issue 11

_NEWTON_TOL = 1e-11  # |F(z) - z| per state scale at the trim
_NEWTON_MAX = 12
_STEP = 1e-6  # central-difference step per state scale
_DARE_TOL = 1e-14  # Riccati solves to round-off, so that differences see only the law
_LOAD_MATCH = 0.02  # |λ - λ_load| within which an eigenvalue is the load's mode


@dataclass(frozen=True)
class Mismatch:
    """A plant that differs from the controller's model: each named parameter times its factor."""

    name: str
    factors: tuple[tuple[str, float], ...]

    def apply(self, model: RigParams) -> RigParams:
        return dataclasses.replace(model, **{k: getattr(model, k) * f for k, f in self.factors})


def _case(name: str, groups: tuple[str, ...], sign: float) -> Mismatch:
    factors = tuple((p, 1.0 + sign * MISMATCH) for g in groups for p in PARAMETER_GROUPS[g])
    return Mismatch(name, factors)


def _cases() -> tuple[Mismatch, ...]:
    """Nominal; each group at -25 % and +25 %; the issue's four together; all together."""
    cases = [Mismatch("nominal", ())]
    for groups, label in (
        *(((g,), g) for g in PARAMETER_GROUPS),
        (ISSUE_GROUPS, ", ".join(ISSUE_GROUPS)),
        (tuple(PARAMETER_GROUPS), "all"),
    ):
        cases += [_case(f"{label} {sign * MISMATCH:+.0%}", groups, sign) for sign in (-1.0, 1.0)]
    return tuple(cases)


MISMATCHES = _cases()


# --------------------------------------------------------------------------- steady state


@dataclass(frozen=True)
class PlantTrim:
    """The plant's steady state of eq. (9) + (43) under the loop at references held, arrays
    over the operating points: the controller drives its torque estimate f_c(α̂_M) Δp̂ to
    τ_d, and its feedforward (13) holds u_M = α_M,d / k_M of the model."""

    alpha_p: np.ndarray
    alpha_m: np.ndarray
    dp_pa: np.ndarray
    omega_m_rad_per_s: np.ndarray
    u_p_v: np.ndarray
    u_m_v: np.ndarray


def _speed(torque_nm: np.ndarray, plant: RigParams) -> np.ndarray:
    """ω_M >= 0 with d_V ω_M + τ_f(ω_M) = τ, τ_f of eq. (43): monotone, so by bisection."""
    lo, hi = np.zeros_like(torque_nm), np.maximum(torque_nm, 0.0) / plant.d_v_nm_s_per_rad
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        load = plant.d_v_nm_s_per_rad * mid + plant.coulomb_nm * np.tanh(
            mid / plant.coulomb_omega_rad_per_s
        )
        above = load > torque_nm
        hi, lo = np.where(above, mid, hi), np.where(above, lo, mid)
    return 0.5 * (lo + hi)


def plant_trim(
    plant: RigParams,
    model: RigParams,
    alpha_m_ref: np.ndarray,
    omega_p: np.ndarray,
    tau_ref: np.ndarray,
) -> PlantTrim:
    if plant.d_v_nm_s_per_rad <= 0.0:
        raise ValueError("d_v_nm_s_per_rad = 0: a torque-held motor has no steady speed")
    u_m = alpha_m_ref / model.k_m_per_v
    alpha_m = np.clip(plant.k_m_per_v * u_m, plant.eps_m, 1.0)
    dp = tau_ref / (model.v_m_m3_per_rad * np.sin(model.alpha_m_max_rad * alpha_m_ref))
    torque_per_pa = plant.v_m_m3_per_rad * np.sin(plant.alpha_m_max_rad * alpha_m)
    omega_m = _speed(torque_per_pa * dp, plant)
    flow = 2.0 * torque_per_pa * omega_m + plant.leak_m3_per_s_pa * dp
    alpha_p = np.arctan(flow / (2.0 * plant.v_p_m3_per_rad * omega_p)) / plant.alpha_p_max_rad
    return PlantTrim(alpha_p, alpha_m, dp, omega_m, alpha_p / plant.k_p_per_v, u_m)


def top_torque(
    plant: RigParams, model: RigParams, alpha_m_ref: np.ndarray, omega_p: np.ndarray
) -> np.ndarray:
    """The largest τ_d whose trim needs no more than ALPHA_P_HEADROOM of the swashplate's
    range (or of the servo's u_P range, if its gain reaches less) and Δp <= dp_max."""
    alpha_cap = ALPHA_P_HEADROOM * min(1.0, plant.k_p_per_v * plant.u_p_limit_v)
    f_c_model = model.v_m_m3_per_rad * np.sin(model.alpha_m_max_rad * alpha_m_ref)
    lo, hi = np.zeros_like(alpha_m_ref), f_c_model * plant.dp_max_pa
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        over = plant_trim(plant, model, alpha_m_ref, omega_p, mid).alpha_p > alpha_cap
        hi, lo = np.where(over, mid, hi), np.where(over, lo, mid)
    return lo


def envelope_points(
    plant: RigParams, model: RigParams, nodes: tuple[int, int, int] = NODES
) -> np.ndarray:
    """(N, 3) operating points (α_M,d, ω_P, τ_d): α_M,d from ε_M to 1 and ω_P over the
    model's [envelope], evenly; τ_d evenly from 0 to ``top_torque`` of ``plant`` there."""
    if min(nodes) < 2:
        raise ValueError(f"grid nodes {nodes}: at least 2 per axis (the endpoints)")
    am = np.linspace(model.eps_m, 1.0, nodes[0])
    wp = np.linspace(model.omega_p_min_rad_per_s, model.omega_p_max_rad_per_s, nodes[1])
    am_g, wp_g = (g.ravel() for g in np.meshgrid(am, wp, indexing="ij"))
    tau_top = top_torque(plant, model, am_g, wp_g)
    share = np.linspace(0.0, 1.0, nodes[2])
    return np.column_stack(
        (
            np.repeat(am_g, nodes[2]),
            np.repeat(wp_g, nodes[2]),
            (tau_top[:, None] * share[None, :]).ravel(),
        )
    )


def load_eigenvalue(plant: RigParams, omega_m: float, t_s_s: float) -> float:
    """The load's own mode with the torque held (module docstring), exactly sampled."""
    sech = 1.0 / math.cosh(min(abs(omega_m) / plant.coulomb_omega_rad_per_s, 350.0))
    friction_slope = plant.coulomb_nm / plant.coulomb_omega_rad_per_s * sech**2
    rate = (plant.d_v_nm_s_per_rad + friction_slope) / (
        (1.0 + plant.tau_u_inertia_ratio) * plant.j_v_kg_m2
    )
    return math.exp(-rate * t_s_s)


# --------------------------------------------------------------------------- the map


def controller_state(ctrl: HstController) -> np.ndarray:
    """[x̂ (6), w, v(k-1), α_M,d(k-1)]: the memory HstController.step carries over a tick."""
    return np.array(
        [
            *ctrl.observer.x_hat,
            ctrl.feedback.w_nm_s,
            ctrl.compensator.v_prev,
            ctrl.feedforward._alpha_ref_prev,  # its one state
        ]
    )


def set_controller_state(ctrl: HstController, c: np.ndarray) -> None:
    ctrl.observer.x_hat = np.array(c[:6])
    ctrl.feedback.w_nm_s = float(c[6])
    ctrl.compensator.v_prev = float(c[7])
    ctrl.feedforward._alpha_ref_prev = float(c[8])


class LoopMap:
    """z(k+1) = F(z(k)) of the module docstring at one operating point (α_M,d, ω_P, τ_d)."""

    def __init__(
        self,
        plant: RigParams,
        model: RigParams,
        weights: ControllerParams,
        t_s_s: float,
        point: tuple[float, float, float],
        x_hat: np.ndarray,
    ) -> None:
        self.point = point
        self._t_s = t_s_s
        self._model = model
        self._weights = dataclasses.replace(weights, dare_tol=_DARE_TOL)
        self._plant = HstPlant(plant, (0.0, point[0], 0.0, 0.0), seed=0)
        self._base = HstController(model, self._weights, t_s_s, point[0], x_hat)
        # the parameter sets are frozen: the copies of the controller share them
        self._shared = {id(model): model, id(self._weights): self._weights}
        # one tick warms the Riccati solvers' start near the trim; the state is set anew
        self._base.step(x_hat[DP], x_hat[OMEGA_M], point[1], point[2], point[0])

    def step(self, z: np.ndarray) -> tuple[np.ndarray, float]:
        """F(z), and u_FB + u_DC of that tick: the u_P of eq. (32) before its clip."""
        alpha_m_ref, omega_p, tau_ref = self.point
        ctrl = copy.deepcopy(self._base, dict(self._shared))
        set_controller_state(ctrl, z[4:])
        out = ctrl.step(float(z[2]), float(z[3]), omega_p, tau_ref, alpha_m_ref)
        self._plant.x = (float(z[0]), float(z[1]), float(z[2]), float(z[3]))
        self._plant.step(out.u_p_v, out.u_m_v, omega_p, self._t_s)
        return np.concatenate((self._plant.x, controller_state(ctrl))), out.u_fb_v + out.u_dc_v

    def __call__(self, z: np.ndarray) -> np.ndarray:
        return self.step(z)[0]

    def jacobian(self, z: np.ndarray, scale: np.ndarray) -> np.ndarray:
        """dF/dz by central differences, each state stepped by _STEP times its scale."""
        n = len(z)
        jac = np.empty((n, n))
        for i in range(n):
            dz = np.zeros(n)
            dz[i] = _STEP * scale[i]
            jac[:, i] = (self(z + dz) - self(z - dz)) / (2.0 * dz[i])
        return jac


def state_scale(model: RigParams) -> np.ndarray:
    """A typical size of each state of z, for the differences and the Newton test."""
    dp, om = model.dp_max_pa, model.omega_m_max_rad_per_s
    flow = 2.0 * model.v_m_m3_per_rad * om
    q_u = max(model.leak_m3_per_s_pa * dp, 1e-3 * flow)
    return np.array([1.0, 1.0, dp, om, 1.0, 1.0, dp, om, q_u, 10.0, 1.0, flow, 1.0])


# --------------------------------------------------------------------------- linearisation


@dataclass(frozen=True, eq=False)
class Linearisation:
    """The loop at one trim: dF/dz, its eigenvalues, which of them is the load's mode."""

    point: tuple[float, float, float]  # (α_M,d, ω_P, τ_d)
    z: np.ndarray  # the trim z*
    jacobian: np.ndarray
    eigenvalues: np.ndarray
    residual: float  # max |F(z*) - z*| per state scale
    load_eigenvalue: float  # predicted by load_eigenvalue()
    load_index: int  # the eigenvalue matched to it, -1 if none within _LOAD_MATCH

    @property
    def rho(self) -> float:
        return float(np.abs(self.eigenvalues).max())

    @property
    def rho_controlled(self) -> float:
        """The spectral radius without the load's mode (if it was found)."""
        keep = np.ones(len(self.eigenvalues), bool)
        if self.load_index >= 0:
            keep[self.load_index] = False
        return float(np.abs(self.eigenvalues[keep]).max())

    @property
    def dominant(self) -> complex:
        """The controlled mode of largest modulus."""
        e = self.eigenvalues.copy()
        if self.load_index >= 0:
            e[self.load_index] = 0.0
        return complex(e[np.argmax(np.abs(e))])


def linearise(
    plant: RigParams,
    model: RigParams,
    weights: ControllerParams,
    t_s_s: float,
    point: tuple[float, float, float],
) -> Linearisation:
    """Trim and linearise the complete loop at one operating point (module docstring)."""
    alpha_m_ref, omega_p, _ = point
    pt = plant_trim(plant, model, *(np.array([v]) for v in point))
    if not (abs(pt.alpha_p[0]) < 1.0 and abs(pt.u_p_v[0]) < plant.u_p_limit_v):
        raise ValueError(
            f"τ_d = {point[2]} N·m at α_M,d = {alpha_m_ref}, ω_P = {omega_p} rad/s needs more "
            f"flow than the pump has (α_P = {pt.alpha_p[0]:.3f}): no trim inside the stops"
        )
    x = np.array([pt.alpha_p[0], pt.alpha_m[0], pt.dp_pa[0], pt.omega_m_rad_per_s[0]])
    u = np.array([pt.u_p_v[0], pt.u_m_v[0]])
    # the observer's own steady state with zero innovation: its model's rates give q̂_U, τ̂_U
    x_hat = initial_estimate(alpha_m_ref)
    x_hat[ALPHA_P], x_hat[DP], x_hat[OMEGA_M] = model.k_p_per_v * u[0], x[DP], x[OMEGA_M]
    a_ed, b_ed = observer_model(x_hat, omega_p, t_s_s, model)
    rate = a_ed @ x_hat + b_ed @ u - x_hat
    x_hat[Q_U] = rate[DP] / -a_ed[DP, Q_U]
    x_hat[TAU_U] = rate[OMEGA_M] / -a_ed[OMEGA_M, TAU_U]
    v = lumped_disturbance(alpha_m_ref, x[OMEGA_M], x_hat[Q_U], model)
    loop = LoopMap(plant, model, weights, t_s_s, point, x_hat)
    scale = state_scale(model)

    z = np.concatenate((x, x_hat, [0.0, v, alpha_m_ref]))
    # the integral state that commands the trim's u_P (a secant: u_P is affine in w in (25))
    u_0 = loop.step(z)[1]
    z[10] = 1.0
    u_1 = loop.step(z)[1]
    z[10] = (u[0] - u_0) / (u_1 - u_0) if u_1 != u_0 else 0.0

    jac = loop.jacobian(z, scale)
    moved = np.zeros_like(z)
    residual = math.inf
    for _ in range(_NEWTON_MAX):
        r = loop(z) - z
        residual = float(np.abs(r / scale).max())
        if residual <= _NEWTON_TOL:
            break
        # lstsq: a loop with a mode at exactly 1 (an integrator cut off) has no unique trim
        dz = np.linalg.lstsq(jac - np.eye(len(z)), -r, rcond=None)[0]
        z, moved = z + dz, moved + dz
        if np.abs(moved / scale).max() > 1e-5:  # the chord has gone far: a new Jacobian
            jac, moved = loop.jacobian(z, scale), np.zeros_like(z)
    if np.abs(moved / scale).max() > 1e-8:
        jac = loop.jacobian(z, scale)

    eig = np.linalg.eigvals(jac)
    lam_load = load_eigenvalue(plant, float(z[3]), t_s_s)
    distance = np.abs(eig - lam_load)
    index = int(np.argmin(distance)) if distance.min() <= _LOAD_MATCH else -1
    return Linearisation(point, z, jac, eig, residual, lam_load, index)


# --------------------------------------------------------------------------- the map


@dataclass(frozen=True, eq=False)
class CaseMap:
    """The spectral radius over the grid for one plant (nominal or mismatched)."""

    case: Mismatch
    points: np.ndarray  # (N, 3)
    rho: np.ndarray  # (N,)
    rho_controlled: np.ndarray  # (N,)
    dominant: np.ndarray  # (N,) complex: the controlled mode of largest modulus
    load_eigenvalue: np.ndarray  # (N,) predicted; NaN where not matched
    residual: np.ndarray  # (N,)
    eigenvalues: np.ndarray  # (N, 13)

    @property
    def worst(self) -> int:
        return int(np.argmax(self.rho_controlled))


@dataclass(frozen=True, eq=False)
class FullLoopMap:
    """The spectral radius map of the complete loop over the envelope and the mismatches."""

    cases: tuple[CaseMap, ...]
    nodes: tuple[int, int, int]
    rho_max: float
    t_s_s: float
    runtime_s: float

    @property
    def worst_rho_controlled(self) -> float:
        return max(float(c.rho_controlled.max()) for c in self.cases)

    @property
    def max_residual(self) -> float:
        return max(float(c.residual.max()) for c in self.cases)

    @property
    def load_modes_found(self) -> bool:
        """Every point's modes above rho_max other than one are the controller's: the load
        mode was matched wherever the full spectral radius exceeds the bound."""
        return all(
            bool(np.all((c.rho <= self.rho_max) | np.isfinite(c.load_eigenvalue)))
            for c in self.cases
        )

    @property
    def certified(self) -> bool:
        return (
            self.worst_rho_controlled <= self.rho_max
            and self.load_modes_found
            and self.max_residual <= 1e-8
        )


def case_map(
    case: Mismatch,
    model: RigParams,
    weights: ControllerParams,
    t_s_s: float,
    nodes: tuple[int, int, int] = NODES,
) -> CaseMap:
    plant = case.apply(model)
    points = envelope_points(plant, model, nodes)
    lins = [linearise(plant, model, weights, t_s_s, tuple(p)) for p in points]
    return CaseMap(
        case=case,
        points=points,
        rho=np.array([lin.rho for lin in lins]),
        rho_controlled=np.array([lin.rho_controlled for lin in lins]),
        dominant=np.array([lin.dominant for lin in lins]),
        load_eigenvalue=np.array(
            [lin.load_eigenvalue if lin.load_index >= 0 else np.nan for lin in lins]
        ),
        residual=np.array([lin.residual for lin in lins]),
        eigenvalues=np.array([lin.eigenvalues for lin in lins]),
    )


def full_loop_map(
    model: RigParams,
    weights: ControllerParams,
    t_s_s: float,
    *,
    nodes: tuple[int, int, int] = NODES,
    cases: tuple[Mismatch, ...] = MISMATCHES,
) -> FullLoopMap:
    start = time.perf_counter()
    maps = tuple(case_map(c, model, weights, t_s_s, nodes) for c in cases)
    return FullLoopMap(maps, nodes, RHO_MAX, t_s_s, time.perf_counter() - start)
