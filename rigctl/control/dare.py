"""Discrete-time algebraic Riccati equation, eq. (23)-(24) and its dual eq. (41)-(42).

The paper's eq. (23) is garbled in print (ERRATA 3); solved here is the standard form

    P = A' P A - A' P B (R + B' P B)^-1 B' P A + Q,     K = (R + B' P B)^-1 B' P A,

for x(k+1) = A x(k) + B u(k) with cost sum x'Qx + u'Ru. The observer's filter Riccati
equation (ERRATA 4) is the same equation for (A', C'): its gain ``K`` is ``H'``.

SDRE control re-solves this every tick for matrices that change little from one tick to
the next, so the solve is warm-started: Newton's method (Hewer's iteration) from the
previous tick's solution, each step an exact Lyapunov solve. It converges quadratically,
which is why one or two steps reach machine precision. A cold start, or a warm start whose
gain no longer stabilises the new matrices, falls back to the structured doubling
algorithm (Chu, Fan & Lin 2005), which needs no stabilising initial gain. Both are plain
numpy on small dense matrices: no scipy import on the runtime's path.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rigctl.errors import RigctlError


class DareError(RigctlError, ArithmeticError):
    """The Riccati equation has no stabilising solution the solver could find."""


@dataclass(frozen=True)
class DareSolution:
    p: np.ndarray  # the stabilising solution P = P' > 0
    k: np.ndarray  # the gain (R + B'PB)^-1 B'PA
    iterations: int
    warm: bool  # True when Newton's method from the given start converged


def gain(a: np.ndarray, b: np.ndarray, r: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Eq. (24) with the missing A restored (ERRATA 3): K = (R + B'PB)^-1 B'PA."""
    bt_p = b.T @ p
    rhs = bt_p @ a
    if r.shape[0] == 1:  # scalar input: a division, not a LAPACK call
        return rhs / (r[0, 0] + bt_p @ b[:, 0])
    s = r + bt_p @ b
    if r.shape[0] == 2:  # two inputs (the observer's two outputs): Cramer's rule on SPD S
        det = s[0, 0] * s[1, 1] - s[0, 1] * s[1, 0]
        return np.array([[s[1, 1], -s[0, 1]], [-s[1, 0], s[0, 0]]]) @ rhs / det
    return np.linalg.solve(s, rhs)


def residual(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray, p: np.ndarray) -> float:
    """Relative residual ||A'PA - A'PB(R+B'PB)^-1 B'PA + Q - P||_F / ||P||_F."""
    at_p_b = a.T @ p @ b
    rhs = a.T @ p @ a - at_p_b @ np.linalg.solve(r + b.T @ p @ b, at_p_b.T) + q
    return float(np.linalg.norm(rhs - p) / np.linalg.norm(p))


def solve_dare(
    a: np.ndarray,
    b: np.ndarray,
    q: np.ndarray,
    r: np.ndarray,
    p0: np.ndarray | None = None,
    *,
    tol: float = 1e-12,
    max_iter: int = 60,
) -> DareSolution:
    """Stabilising solution of the DARE, warm-started from ``p0`` when given.

    Raises :class:`DareError` when neither method converges within ``max_iter`` steps
    (the pair is not stabilisable, or the data are not finite).
    """
    if p0 is not None:
        warm = _newton(a, b, q, r, p0, tol, max_iter)
        if warm is not None:
            return warm
    return _doubling(a, b, q, r, tol, max_iter)


def _newton(a, b, q, r, p, tol, max_iter) -> DareSolution | None:
    """Hewer's iteration: P_{j+1} solves P = A_c' P A_c + Q + K_j' R K_j, A_c = A - B K_j.

    The step is the error of the previous iterate, and the error after a step is of the
    order of the step squared, so a step below sqrt(tol) leaves an error near tol.
    Returns None when the start does not lead to the stabilising solution.
    """
    n = a.shape[0]
    diagonal = slice(None, None, n * n + 1)
    stop = np.sqrt(tol)
    for j in range(1, max_iter + 1):
        k = gain(a, b, r, p)
        a_c = a - b @ k
        q_k = q + k.T @ r @ k
        # Kronecker form of the Lyapunov equation: exact, and for n <= 6 cheaper in numpy
        # than Bartels-Stewart; a singular system means A_c has reciprocal eigenvalues.
        at = a_c.T
        lyap = (at[:, None, :, None] * -at[None, :, None, :]).reshape(n * n, n * n)
        lyap.flat[diagonal] += 1.0  # I - A_c' ⊗ A_c'
        try:
            p_new = np.linalg.solve(lyap, q_k.reshape(-1)).reshape(n, n)
        except np.linalg.LinAlgError:
            return None
        p_new = 0.5 * (p_new + p_new.T)
        step = np.abs(p_new - p).max()
        p = p_new
        if not np.isfinite(step):
            return None
        if step <= stop * np.abs(p).max():
            # a fixed point; it is the stabilising one only if P > 0 (Cholesky succeeds)
            try:
                np.linalg.cholesky(p)
            except np.linalg.LinAlgError:
                return None
            return DareSolution(p, gain(a, b, r, p), j, True)
    return None


def _doubling(a, b, q, r, tol, max_iter) -> DareSolution:
    """Structured doubling: H_j -> P quadratically, from A_0 = A, G_0 = B R^-1 B', H_0 = Q."""
    eye = np.eye(a.shape[0])
    a_j = a.copy()
    g = b @ np.linalg.solve(r, b.T)
    h = q.copy()
    with np.errstate(over="ignore", invalid="ignore"):  # divergence is caught by the step test
        for j in range(1, max_iter + 1):
            try:
                w_inv_ag = np.linalg.solve(eye + g @ h, np.hstack((a_j, g)))
            except np.linalg.LinAlgError as exc:
                raise DareError(f"doubling step {j}: singular I + G H") from exc
            w_inv_a, w_inv_g = np.hsplit(w_inv_ag, 2)
            h_new = h + a_j.T @ h @ w_inv_a
            g = g + a_j @ w_inv_g @ a_j.T
            a_j = a_j @ w_inv_a
            step = np.abs(h_new - h).max()
            scale = np.abs(h_new).max()
            h = 0.5 * (h_new + h_new.T)
            if not np.isfinite(step):
                break
            if step <= tol * scale:
                return DareSolution(h, gain(a, b, r, h), j, False)
    raise DareError(f"no stabilising solution after {max_iter} doubling steps")
