"""Discrete-time algebraic Riccati equation, eq. (23)-(24) and its dual eq. (41)-(42).

The paper's eq. (23) is garbled in print (ERRATA 3); solved here is the standard form

    P = A' P A - A' P B (R + B' P B)^-1 B' P A + Q,     K = (R + B' P B)^-1 B' P A,

for x(k+1) = A x(k) + B u(k) with cost sum x'Qx + u'Ru. The observer's filter Riccati
equation (ERRATA 4) is the same equation for (A', C'): its gain ``K`` is ``H'``.

SDRE control re-solves this every tick for matrices that change little from one tick to
the next, so the solve is warm-started: Newton's method (Hewer's iteration) from a start
near the solution, each step an exact Stein (discrete Lyapunov) solve in the n(n+1)/2
unknowns of the symmetric P (6 for the PI design, 21 for the observer, instead of the
n²×n² Kronecker system). It converges quadratically: from :class:`DareTracker`'s secant
prediction of the gain one step reaches the tolerance on almost every tick. Every
iterate's relative residual is computed with its gain (they share the products), so every
warm solve is checked: it is accepted only with a residual at most ``tol`` (and never
above :data:`RESIDUAL_BOUND`) and P > 0, which for Q > 0 makes it the stabilising solution.
Otherwise, and on a cold start, the structured doubling algorithm (Chu, Fan & Lin 2005)
solves it, which needs no stabilising initial gain; its result is checked against the
same bound.

Both, with the trackers' secant, are compiled (rigctl/control/_riccati.pyx: why, there),
so a refused warm start costs ~20 µs, not the ~1 ms the doubling took in numpy. No scipy
import on the runtime's path.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from rigctl.control import _riccati
from rigctl.errors import RigctlError

RESIDUAL_BOUND = 1e-9  # the largest relative residual (see `residual`) a solve may return
_WARM, _DOUBLED = _riccati.STATUS["warm"], _riccati.STATUS["doubled"]


class DareError(RigctlError, ArithmeticError):
    """The Riccati equation has no stabilising solution the solver could find."""


class DareSolution(NamedTuple):
    p: np.ndarray  # the stabilising solution P = P' > 0
    k: np.ndarray  # the gain (R + B'PB)^-1 B'PA
    m: np.ndarray  # (R + B'PB)^-1 B'P, so K = M A; for the dual (41) M' is the filter gain
    iterations: int
    warm: bool  # True when Newton's method from the given start converged
    residual: float  # its relative residual, as `residual` defines it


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
    k0: np.ndarray | None = None,
    definite_near: tuple[np.ndarray, float] | None = None,
    tol: float = 1e-12,
    max_iter: int = 60,
) -> DareSolution:
    """Stabilising solution of the DARE, warm-started from the gain ``k0`` or, without it,
    from the gain of ``p0``, when given.

    ``tol`` is the relative residual at which Newton's method has converged (at most
    :data:`RESIDUAL_BOUND`), and the doubling's relative step. ``definite_near`` is
    (P_ref, ρ) with P_ref positive definite and λ_min(P_ref) >= ρ > 0: a warm solution
    within ρ of P_ref (Frobenius norm) is positive definite by Weyl's inequality, and is
    not factorised to show it. Raises :class:`DareError` when neither method converges
    within ``max_iter`` steps to a residual within :data:`RESIDUAL_BOUND` and P > 0 (the
    pair is not stabilisable, or the data are not finite), and ValueError for more than 6
    states or 2 inputs (the compiled kernel's sizes: the laws have 3 and 1, 6 and 2).
    """
    if k0 is None and p0 is not None:
        k0 = _riccati.iterate(a, b, q, r, p0)[0]
    if k0 is not None:
        near_p, near_rho = (None, 0.0) if definite_near is None else definite_near
        warm = _riccati.newton(a, b, q, r, k0, min(tol, RESIDUAL_BOUND), max_iter,
                               RESIDUAL_BOUND, near_p, near_rho)  # fmt: skip
        if warm is not None:
            return DareSolution(*warm[:3], warm[3], True, warm[4])
    return _doubling(a, b, q, r, tol, max_iter)


def _doubling(a, b, q, r, tol, max_iter) -> DareSolution:
    """Structured doubling (compiled: rigctl/control/_riccati.pyx), checked against the
    bound and P > 0; DareError naming what failed."""
    status, steps, p, k, m, rel = _riccati.doubling(a, b, q, r, tol, max_iter, RESIDUAL_BOUND)
    if status == _riccati.STATUS["doubled"]:
        return DareSolution(p, k, m, steps, False, rel)
    raise doubling_failure(status, steps, rel)


def doubling_failure(status: int, steps: int, rel: float) -> DareError:
    """The DareError of a doubling that ended in ``status`` (the kernel's STATUS) after
    ``steps`` steps, at relative residual ``rel``."""
    code = _riccati.STATUS
    if status == code["singular"]:
        return DareError(f"doubling step {steps}: singular I + G H")
    if status == code["above_bound"]:
        return DareError(
            f"doubling converged to a relative residual {rel:.1e} > {RESIDUAL_BOUND:g}"
        )
    if status == code["indefinite"]:
        return DareError("doubling converged to a P that is not positive definite")
    return DareError(f"no stabilising solution after {steps} doubling steps")


def _warm_trackers(
    q: np.ndarray, r: np.ndarray, batch: int, tol: float, max_iter: int
) -> _riccati.Trackers:
    """The kernel's warm solves for ``batch`` members: Newton stops at ``tol`` (at most
    RESIDUAL_BOUND), accepts within RESIDUAL_BOUND, and ρ starts from λ_min(Q)."""
    return _riccati.Trackers(q, r, batch, min(tol, RESIDUAL_BOUND), max_iter, RESIDUAL_BOUND,
                             float(np.linalg.eigvalsh(q)[0]))  # fmt: skip


class BatchDareTracker:
    """The DARE of one SDRE design for B plants (a campaign's draws; one controller's is
    :class:`DareTracker`), re-solved every tick as their A move with the estimates.

    Each member's solve starts Hewer's iteration from a secant prediction of its gain: the
    last solution's K moved along a Jacobian dK/dvec(A) that Broyden's update learns from
    the solutions so far (J += (K - K_0) ΔA' / (ΔA'ΔA), K_0 the prediction made for ΔA).
    The operating point moves smoothly, and the noise of the estimate moves A only in the
    few entries the SDC factorisation lets vary, which the secant learns. On the paper
    scenario the predicted K_0 is off by 2e-8 to 3e-8 relative (median; at most 2e-5), the
    last solution's K by 1e-5 to 2e-5 (at most 3e-3), and one step from the prediction
    reaches the tolerance on 94 % (observer) and 98 % (PI) of the ticks, where the last
    solution needed two on most.

    The last solution P also shows the next one positive definite without a Cholesky
    factorisation, when it is near (solve_dare's ``definite_near``): P = Q + A_c'PA_c +
    K'RK - E with the residual E, and P > 0, give λ_min(P) >= λ_min(Q) - ||E||_F.

    B, Q and R are the design's and constant (the servo's b, the observer's C_m), so only
    A is followed. A warm start the solver refuses (its residual above the tolerance, or P
    not positive definite) is solved cold by the doubling and counted in ``cold_solves``
    (per member); the member's secant then starts afresh. The first solve, which has no
    start, is cold and is not counted. The solves and the secant run compiled
    (rigctl/control/_riccati.pyx), called per member by the observer's and the design's
    compiled ticks (``trackers``), the same C as :class:`DareTracker`'s ``solve``, so a
    member of a batch has the bits of its own tracker.
    """

    def __init__(
        self, q: np.ndarray, r: np.ndarray, batch: int, *, tol: float, max_iter: int
    ) -> None:
        self.q, self.r, self.tol, self.max_iter = q, r, tol, max_iter
        self._warm = _warm_trackers(q, r, batch, tol, max_iter)

    @property
    def cold_solves(self) -> np.ndarray:
        """(B,) the warm starts refused and solved cold instead, so far."""
        return self._warm.cold_solves

    @property
    def trackers(self) -> _riccati.Trackers:
        """The compiled solves, for the kernels that solve their members in their own loop
        (rigctl/control/_observer.pyx, _feedback.pyx), cold at ``tol``."""
        return self._warm


class DareTracker:
    """The tracker of :class:`BatchDareTracker` for one controller's design, on its (n, n)
    and (n, m) matrices, with its :class:`DareSolution`: the kernel's one-member calls, the
    same C without the batch axis's arrays."""

    def __init__(self, q: np.ndarray, r: np.ndarray, *, tol: float, max_iter: int) -> None:
        self.q, self.r, self.tol, self.max_iter = q, r, tol, max_iter
        self._warm = _warm_trackers(q, r, 1, tol, max_iter)

    @property
    def cold_solves(self) -> int:
        """The warm starts refused and solved cold instead, so far."""
        return int(self._warm.cold_solves[0])

    @property
    def trackers(self) -> _riccati.Trackers:
        """The compiled solve, for the kernels that solve in their own loop
        (rigctl/control/_observer.pyx, _feedback.pyx), cold at ``tol`` as ``solve`` does."""
        return self._warm

    @property
    def definite_near(self) -> tuple[np.ndarray, float] | None:
        """(P, ρ) of the last solution for solve_dare's ``definite_near`` (None if none)."""
        return self._warm.definite_near(0)

    @property
    def last(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """(A, P, K): the A last solved for, and the last accepted solution's P and K
        (None before the first solve)."""
        return self._warm.last(0)

    def predict(self, a: np.ndarray) -> np.ndarray | None:
        """The warm start K_0 for ``a`` (None before the first solve). Changes nothing."""
        return self._warm.predict_one(a) if self._warm.started else None

    def solve(self, a: np.ndarray, b: np.ndarray) -> DareSolution:
        """The stabilising solution for (a, b), from the predicted start; see the class.
        One kernel call (the observer's compiled tick makes the same, per member)."""
        status, p, k, m, rel, steps = self._warm.track_one(a, b, self.tol, RESIDUAL_BOUND)
        if status in (_WARM, _DOUBLED):
            return DareSolution(p, k, m, steps, status == _WARM, rel)
        raise doubling_failure(status, steps, rel)
