"""Least-squares identification of the HST model's parameters from an experiment's data.

Output error: the model of eq. (9) with eq. (43) (virtual_rig.plant, integrated exactly as
the virtual rig does) is driven by the recorded commands and pump speed, and its Δp and
ω_M are fitted to the measured ones, each residual weighted by its noise (estimated from
the residuals: a first pass, then a second with the re-estimated weights). The initial
state is fitted too (a nuisance). The model is integrated for all finite-difference
perturbations at once (a batch: every parameter an array).

What the data can tell: the 95 % confidence interval of every parameter from the
Jacobian at the optimum (Gauss-Newton covariance, σ² from the residuals). The geometry
(V_P, V_M, α_Pmax, α_Mmax, ε_M), the friction's speed scale and the τ_U inertia ratio are
taken as known from the prior rig TOML (data sheets): with them fixed, the experiment of
configs/identify.toml makes the nine fitted ones identifiable; only J_V (1 + ratio) is seen.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from drivers.codec import DP_SIGNAL, OMEGA_M_SIGNAL, signal
from rigctl.identify.experiment import IdentData
from rigctl.params import RigParams
from virtual_rig.plant import PlantParams, integrate

# the fitted parameters, in the order of the fit's vector
FITTED = (
    "t_up_s",
    "k_p_per_v",
    "t_um_s",
    "k_m_per_v",
    "c_h_m3_per_pa",
    "leak_m3_per_s_pa",
    "j_v_kg_m2",
    "d_v_nm_s_per_rad",
    "coulomb_nm",
)
# The parameters eq. (9) + (43) sees only up to one common factor (docs/identification.md):
# scaled together they change Δp and ω_M only through the sin and tan curvature, and scale
# the torque; the motor's minimum stop in the experiment fixes the factor.
COMMON_SCALE = (
    "k_m_per_v",
    "k_p_per_v",
    "leak_m3_per_s_pa",
    "c_h_m3_per_pa",
    "d_v_nm_s_per_rad",
    "coulomb_nm",
    "j_v_kg_m2",
)
# the initial state's four entries, fitted beside them: Δp₀ [MPa], ω_M₀, α_P₀, α_M₀
NUISANCE = 4
# A parameter is "identified" when its 95 % interval is within ±2 %: then an estimate
# within the ±5 % a model-based controller needs is 5 standard deviations safe. Beyond
# ±50 % the data say nothing useful about it: the prior value is kept.
IDENTIFIED_REL = 0.02
UNIDENTIFIABLE_REL = 0.5
Z95 = 1.959964
FD_STEP = 1e-6  # relative, in the scaled parameters (each near 1)
# a pass converges in 10-20 evaluations when the data determine the parameters; one that
# has not by 60 is wandering along a direction the data do not see
MAX_EVALUATIONS = 60


@dataclass(frozen=True)
class Estimate:
    name: str
    prior: float
    value: float
    ci95_rel: float  # half-width of the 95 % interval over the value (inf: not seen at all)

    @property
    def verdict(self) -> str:
        if self.ci95_rel <= IDENTIFIED_REL:
            return "identified"
        return "uncertain" if self.ci95_rel <= UNIDENTIFIABLE_REL else "not identifiable"


@dataclass(frozen=True)
class FitResult:
    estimates: tuple[Estimate, ...]
    rig: RigParams  # the prior with the identified and uncertain values in
    dp_residual_rms_pa: float
    omega_m_residual_rms_rad_per_s: float
    dp_noise_pa: float  # the residuals' spread less the DBC's quantisation
    omega_m_noise_rad_per_s: float
    samples: int
    evaluations: int
    weakest: str  # the least identifiable combination of parameters, in words

    def estimate(self, name: str) -> Estimate:
        return next(e for e in self.estimates if e.name == name)


def _batch(prior: RigParams, theta: np.ndarray) -> RigParams:
    """The prior with the fitted fields replaced by arrays: theta (batch, len(FITTED))."""
    return dataclasses.replace(prior, **{n: theta[:, i] for i, n in enumerate(FITTED)})


def simulate(data: IdentData, p: RigParams, x0: tuple[np.ndarray, ...]) -> np.ndarray:
    """(batch, samples, 2): Δp and ω_M of the model at every tick, before its step."""
    x, plants = x0, PlantParams(p)
    out = np.empty((len(x0[0]), data.samples, 2))
    for k in range(data.samples):
        out[:, k, 0], out[:, k, 1] = x[2], x[3]
        x = integrate(x, data.u_p_v[k], data.u_m_v[k], data.omega_p_rad_per_s[k],
                      data.t_s_s, plants)  # fmt: skip
    return out


class _Problem:
    """The scaled fit: z = (θ / θ_prior, Δp₀ / 1 MPa, ω₀, α_P₀, α_M₀)."""

    def __init__(self, data: IdentData, prior: RigParams) -> None:
        self.data, self.prior = data, prior
        self.theta0 = np.array([getattr(prior, n) for n in FITTED])
        lo, hi = [], []
        for n, t0 in zip(FITTED, self.theta0, strict=True):
            meta = next(f for f in dataclasses.fields(RigParams) if f.name == n).metadata
            lo.append(meta["lo"] / t0)
            hi.append(meta["hi"] / t0)
        self.lower = np.array([*lo, -np.inf, -np.inf, -1.0, prior.eps_m])
        self.upper = np.array([*hi, np.inf, np.inf, 1.0, 1.0])
        self.y = np.column_stack((data.dp_pa, data.omega_m_rad_per_s))
        self.sigma = np.ones(2)
        self.evaluations = 0
        self._cache: tuple[bytes, np.ndarray, np.ndarray] | None = None

    def start(self) -> np.ndarray:
        d, p = self.data, self.prior
        ap0 = min(max(p.k_p_per_v * d.u_p_v[0], -1.0), 1.0)
        am0 = min(max(p.k_m_per_v * d.u_m_v[0], p.eps_m), 1.0)
        return np.array([*np.ones(len(FITTED)), d.dp_pa[0] / 1e6, d.omega_m_rad_per_s[0],
                         ap0, am0])  # fmt: skip

    def _steps(self, z: np.ndarray) -> np.ndarray:
        # forward differences, backward where a forward step would leave the bounds
        h = FD_STEP * np.maximum(np.abs(z), 1.0)
        return np.where(z + h > self.upper, -h, h)

    def _evaluate(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        key = z.tobytes()
        if self._cache is None or self._cache[0] != key:
            steps = self._steps(z)
            zs = np.vstack((z, z + np.diag(steps)))
            theta = zs[:, : len(FITTED)] * self.theta0
            x0 = (zs[:, -2], zs[:, -1], zs[:, -4] * 1e6, zs[:, -3])
            out = simulate(self.data, _batch(self.prior, theta), x0)
            r = ((out - self.y) / self.sigma).reshape(len(zs), -1)
            self.evaluations += 1
            jac = ((r[1:] - r[0]) / steps[:, None]).T
            self._cache = (key, r[0], jac)
        return self._cache[1], self._cache[2]

    def residual(self, z: np.ndarray) -> np.ndarray:
        return self._evaluate(z)[0]

    def jacobian(self, z: np.ndarray) -> np.ndarray:
        return self._evaluate(z)[1]

    def solve(self, z0: np.ndarray) -> np.ndarray:
        z0 = np.clip(z0, self.lower, self.upper)
        return least_squares(self.residual, z0, jac=self.jacobian, bounds=(self.lower,
                             self.upper), method="trf", x_scale="jac", xtol=1e-10,
                             ftol=1e-10, gtol=1e-10, max_nfev=MAX_EVALUATIONS).x  # fmt: skip

    def reweigh(self, z: np.ndarray) -> np.ndarray:
        """The residuals' rms per output at z (in the outputs' units); the new weights."""
        r = self.residual(z).reshape(-1, 2) * self.sigma
        self.sigma = np.sqrt(np.mean(r**2, axis=0))
        self._cache = None
        return self.sigma


def _quantisation_var(sig: tuple[str, str]) -> float:
    return float(signal(*sig).scale) ** 2 / 12.0


def fit(data: IdentData, prior: RigParams) -> FitResult:
    """Identify FITTED from the data, starting at (and scaled by) the prior."""
    prob = _Problem(data, prior)
    dp_scale = max(float(np.std(data.dp_pa)), 1.0)
    om_scale = max(float(np.std(data.omega_m_rad_per_s)), 1e-3)
    prob.sigma = np.array([dp_scale, om_scale])  # a first pass on the signals' own scales
    z = prob.solve(prob.start())
    prob.reweigh(z)
    z = prob.solve(z)
    rms = prob.reweigh(z)  # the weights of the last pass (σ ≈ 1 per residual)
    r, jac = prob.residual(z), prob.jacobian(z)
    dof = max(r.size - z.size, 1)
    s2 = float(r @ r) / dof
    _, sv, vt = np.linalg.svd(jac, full_matrices=False)
    tiny = sv <= sv[0] * 1e-12
    inv = np.where(tiny, 0.0, 1.0 / np.where(tiny, 1.0, sv) ** 2)
    cov = (vt.T * inv) @ vt * s2
    k = len(FITTED)
    theta = z[:k] * prob.theta0
    std = np.sqrt(np.maximum(np.diag(cov)[:k], 0.0))
    # a parameter the null space of the Jacobian moves is not seen by the data at all
    unseen = (np.abs(vt[tiny][:, :k]) > 0.1).any(axis=0)
    ci = np.where(unseen, math.inf, Z95 * std / np.maximum(np.abs(z[:k]), 1e-300))
    rows = zip(FITTED, prob.theta0, theta, ci, strict=True)
    estimates = tuple(Estimate(n, float(t0), float(t), float(c)) for n, t0, t, c in rows)
    kept = {e.name: e.value for e in estimates if e.verdict != "not identifiable"}
    noise = [math.sqrt(max(v**2 - _quantisation_var(s), 0.0))
             for v, s in zip(rms, (DP_SIGNAL, OMEGA_M_SIGNAL), strict=True)]  # fmt: skip
    rig = dataclasses.replace(prior, **kept, dp_noise_pa=noise[0],
                              omega_m_noise_rad_per_s=noise[1])  # fmt: skip
    return FitResult(estimates, rig, float(rms[0]), float(rms[1]), noise[0], noise[1],
                     data.samples, prob.evaluations, _weakest(vt[-1, :k]))  # fmt: skip


def _weakest(direction: np.ndarray) -> str:
    """The parameters the smallest singular direction moves, with their relative share."""
    share = np.abs(direction) / max(float(np.abs(direction).sum()), 1e-300)
    order = np.argsort(share)[::-1]
    return ", ".join(f"{FITTED[i]} {share[i]:.0%}" for i in order if share[i] >= 0.1)
