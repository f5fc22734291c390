"""Quadratic Lyapunov functions for a set of discrete-time matrices: the LMIs of eq. (26).

Eq. (26) asks for one P_0 > 0 with A_i' P_0 A_i - P_0 < 0 for all matrices A_1..A_N. Here the
decay rate is explicit, A_i' P A_i <= γ² P, so that ||x(k)||_P <= γ^k ||x(0)||_P for
x(k+1) = A_i(k) x(k) under any switching among the A_i or their convex combinations; γ is
minimised by bisection.

Where no common P exists, a parameter-dependent P(θ) = P_0 + Σ_j θ_j P_j, affine in the
scheduling parameters θ ∈ [-1, 1]^q of the matrices (A_i = A(θ_i)), can still prove
stability for an arbitrarily fast varying θ: V(x, θ) = x' P(θ) x decreases from any θ(k) = θ_i
to any θ(k+1) = θ⁺ in the box if A_i' P(θ⁺) A_i <= γ² P(θ_i). The left side is affine in θ⁺,
so the 2^q corners θ⁺ = c of the box suffice, and P(θ) > 0 on the box follows from the
corners too. With q = 0 this is eq. (26).

Each LMI is solved by cvxpy with an open conic solver (Clarabel, falling back to SCS) in
coordinates balanced by a diagonal similarity, and every answer is re-checked with numpy
(:func:`check_lyapunov`): only that check certifies.
"""

from __future__ import annotations

import itertools
import math
import warnings
from dataclasses import dataclass

import numpy as np

SOLVERS = ("CLARABEL", "SCS")
SOLVER_OPTIONS = {"SCS": {"max_iters": 10_000}}  # a fallback that returns rather than hangs


@dataclass(frozen=True, eq=False)
class LyapunovCheck:
    """The numpy check of a Lyapunov function for A_i = A(θ_i), in coordinates x = D x̃ with
    D = diag(P_0)^-1/2: a congruence, which keeps the signs of eigenvalues (Sylvester's law
    of inertia) and makes the check well conditioned whatever the units of x."""

    p_min_eig: float  # smallest eigenvalue of D P(c) D over the corners c: > 0 needed
    decrease_max_eig: float  # largest eigenvalue of D (A_i' P(c) A_i - P(θ_i)) D: < 0 needed
    rate: float  # γ = max over i, c of sqrt(λ_max(P(θ_i)^-1 A_i' P(c) A_i)), per step

    def proves(self, gamma_max: float) -> bool:
        """P > 0, a strict decrease, and the decay rate γ no larger than ``gamma_max``."""
        return self.p_min_eig > 0.0 and self.decrease_max_eig < 0.0 and self.rate <= gamma_max


@dataclass(frozen=True, eq=False)
class LmiResult:
    """The best Lyapunov function found for a set of matrices, and how it was found."""

    certified: bool  # the numpy check proves a decay rate γ <= 1 - min_margin
    rate: float  # γ of ``p`` per the numpy check (inf without a P)
    p: np.ndarray | None  # (q + 1, n, n): P_0, P_1..P_q in the matrices' own coordinates
    check: LyapunovCheck | None
    solver: str  # the solver that found ``p``, else the one that answered last
    status: str  # its cvxpy status, or why no solver was run
    solves: int  # LMI solves of the bisection
    matrices: int  # N
    lmis: int  # decrease conditions, N 2^q
    max_spectral_radius: float  # max_i ρ(A_i): a lower bound of any γ

    @property
    def margin(self) -> float:
        return 1.0 - self.rate


def box_corners(q: int) -> np.ndarray:
    """The 2^q corners of [-1, 1]^q, shape (2^q, q); one empty corner for q = 0."""
    return np.array(list(itertools.product((-1.0, 1.0), repeat=q))).reshape(2**q, q)


def _affine_weights(theta: np.ndarray | None, count: int) -> np.ndarray:
    """[1, θ] per row: P(θ) = Σ_j w_j P_j with w = [1, θ_1..θ_q]."""
    theta = np.zeros((count, 0)) if theta is None else np.asarray(theta, dtype=float)
    return np.hstack((np.ones((count, 1)), theta))


def check_lyapunov(
    matrices: np.ndarray, p: np.ndarray, theta: np.ndarray | None = None
) -> LyapunovCheck:
    """Check A_i' P(c) A_i <= γ² P(θ_i) with numpy, independently of any solver.

    ``matrices`` (N, n, n); ``p`` (q + 1, n, n) = P_0..P_q, or one (n, n) common P_0;
    ``theta`` (N, q) in [-1, 1]^q, None for a common P_0 (q = 0).
    """
    a = np.asarray(matrices, dtype=float)
    p = np.asarray(p, dtype=float)
    p = p[None] if p.ndim == 2 else p
    q = p.shape[0] - 1
    diag = np.diag(p[0])
    if not (diag > 0.0).all():  # a P_0 with a non-positive diagonal entry is not > 0
        return LyapunovCheck(float(diag.min()), math.inf, math.inf)
    d = 1.0 / np.sqrt(diag)
    p_s = p * d[None, :, None] * d[None, None, :]  # D P_j D
    a_s = a * d[None, None, :] / d[None, :, None]  # D^-1 A_i D
    p_corner = np.einsum("cj,jkl->ckl", _affine_weights(box_corners(q), 2**q), p_s)
    p_min = float(np.linalg.eigvalsh(p_corner).min())
    if p_min <= 0.0:
        return LyapunovCheck(p_min, math.inf, math.inf)
    p_node = np.einsum("ij,jkl->ikl", _affine_weights(theta, len(a)), p_s)
    apa = np.einsum("imk,cml,iln->ickn", a_s, p_corner, a_s)  # A_i' P(c) A_i, (N, 2^q, n, n)
    decrease = float(np.linalg.eigvalsh(apa - p_node[:, None]).max())
    # P(θ_i) > 0 on the box (its corners are): γ_ic² = λ_max(L^-1 A_i' P(c) A_i L^-T)
    chol = np.linalg.cholesky(p_node)[:, None]
    half = np.linalg.solve(chol, apa)
    scaled = np.linalg.solve(chol, np.swapaxes(half, -1, -2))
    gamma_sq = np.linalg.eigvalsh(0.5 * (scaled + np.swapaxes(scaled, -1, -2))).max()
    return LyapunovCheck(p_min, decrease, math.sqrt(max(float(gamma_sq), 0.0)))


class _Lmi:
    """The LMI of the module docstring at a decay rate γ, built once (γ² is a cvxpy
    parameter, so the bisection re-solves without re-compiling)."""

    def __init__(self, a: np.ndarray, theta: np.ndarray | None, solvers: tuple[str, ...]):
        import cvxpy as cp

        count, n, _ = a.shape
        q = 0 if theta is None else theta.shape[1]
        corners = _affine_weights(box_corners(q), 2**q)
        nodes = _affine_weights(theta, count)
        # P_j = Σ_k z_jk E_k over the symmetric basis E_k, so every LMI is affine in z
        rows, cols = np.triu_indices(n)
        basis = np.zeros((len(rows), n, n))
        basis[np.arange(len(rows)), rows, cols] = 1.0
        basis[np.arange(len(rows)), cols, rows] = 1.0
        vec_e = basis.reshape(len(rows), n * n).T  # (n², m)
        vec_aea = np.einsum("iba,kbc,icd->iadk", a, basis, a).reshape(count, n * n, -1)
        # row (i, c): vec P(θ_i) and vec A_i' P(c) A_i as linear maps of z = [z_0..z_q]
        p_node = np.einsum("ij,ak->iajk", nodes, vec_e).reshape(count, 1, n * n, -1)
        apa = np.einsum("cj,iak->icajk", corners, vec_aea).reshape(count, 2**q, n * n, -1)
        p_node = np.broadcast_to(p_node, apa.shape).reshape(-1, apa.shape[-1])
        p_corner = np.einsum("cj,ak->cajk", corners, vec_e).reshape(2**q * n * n, -1)

        self._z = cp.Variable(p_corner.shape[1])
        self._gamma_sq = cp.Parameter(nonneg=True)
        lmi_count = count * 2**q
        decrease = self._gamma_sq * (p_node @ self._z) - apa.reshape(-1, apa.shape[-1]) @ self._z
        p_c = cp.reshape(p_corner @ self._z, (2**q, n, n), order="C")
        eye = np.broadcast_to(np.eye(n), (2**q, n, n))
        constraints = [
            cp.reshape(decrease, (lmi_count, n, n), order="C") >> 0,  # one cone per (i, c)
            p_c - eye >> 0,  # P(c) >= I: the LMIs are homogeneous in P, so fix its scale
        ]
        # A feasibility problem: the interior-point solver stops at a centred point within
        # ~10 iterations; minimising P's condition number took 3x as many and ended
        # "inaccurate" on the observer's 6x6 LMIs.
        self._problem = cp.Problem(cp.Minimize(0), constraints)
        self._solvers = solvers
        self._shape = (q + 1, n, n)
        self._basis = basis

    def solve(self, gamma: float) -> tuple[str, str, np.ndarray | None]:
        """(solver, status, P_0..P_q or None if infeasible) at the decay rate γ."""
        import cvxpy as cp

        self._gamma_sq.value = gamma**2
        solver, status = "", "solver_error"
        for solver in self._solvers:
            try:
                with warnings.catch_warnings():  # "may be inaccurate": numpy checks every P
                    warnings.simplefilter("ignore", UserWarning)
                    self._problem.solve(
                        solver=solver, canon_backend="SCIPY", **SOLVER_OPTIONS.get(solver, {})
                    )
            except cp.error.SolverError:
                continue
            status = self._problem.status
            if status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
                z = self._z.value.reshape(self._shape[0], -1)
                return solver, status, np.einsum("jk,kab->jab", z, self._basis)
            if status in (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE):
                return solver, status, None
        return solver, status, None


def lyapunov_lmi(
    matrices: np.ndarray,
    theta: np.ndarray | None = None,
    *,
    min_margin: float = 1e-3,
    gamma_tol: float = 2e-3,
    solvers: tuple[str, ...] = SOLVERS,
) -> LmiResult:
    """The smallest decay rate γ (to ``gamma_tol``) of a Lyapunov function for ``matrices``.

    A common P_0 (eq. 26) when ``theta`` is None, else P(θ) affine in ``theta`` (N, q) in
    [-1, 1]^q, see the module docstring. Certified when the numpy check of the best P found
    proves γ <= 1 - ``min_margin``. Bisection runs between max_i ρ(A_i), below which no P
    exists, and 1 - ``min_margin``.
    """
    a = np.asarray(matrices, dtype=float)
    q = 0 if theta is None else theta.shape[1]
    rho = float(np.abs(np.linalg.eigvals(a)).max())
    gamma_max = 1.0 - min_margin
    counts = {"matrices": len(a), "lmis": len(a) * 2**q, "max_spectral_radius": rho}
    if rho >= gamma_max:
        status = f"not solved: a matrix has spectral radius {rho:.4f} >= 1 - margin"
        return LmiResult(False, math.inf, None, None, "", status, 0, **counts)

    # a diagonal similarity S^-1 A S that balances the rows and columns of Σ|A_i| (powers
    # of 2, so exact): the plant's units span 1e-12..1e10, which a conic solver cannot take
    from scipy.linalg import matrix_balance

    _, (scale, _) = matrix_balance(np.abs(a).sum(axis=0), permute=False, separate=True)
    lmi = _Lmi(a * scale[None, None, :] / scale[None, :, None], theta, solvers)
    best: tuple[LyapunovCheck, np.ndarray, str, str] | None = None
    last = ("", "")

    def feasible(gamma: float) -> bool:
        nonlocal best, last
        solver, status, p_balanced = lmi.solve(gamma)
        last = (solver, status)
        if p_balanced is None:
            return False
        p = p_balanced / (scale[:, None] * scale[None, :])  # back to x = S x_balanced
        check = check_lyapunov(a, p, theta)
        if best is None or check.rate < best[0].rate:
            best = (check, p, solver, status)
        return True

    solves, lo, hi = 1, rho, gamma_max
    if feasible(hi):
        while hi - lo > gamma_tol:
            mid = 0.5 * (lo + hi)
            hi, lo = (mid, lo) if feasible(mid) else (hi, mid)
            solves += 1
    if best is None:
        return LmiResult(False, math.inf, None, None, *last, solves, **counts)
    check, p, solver, status = best
    return LmiResult(
        check.proves(gamma_max), check.rate, p, check, solver, status, solves, **counts
    )
