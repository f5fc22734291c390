"""Discrete-time algebraic Riccati equation, eq. (23)-(24) and its dual eq. (41)-(42).

The paper's eq. (23) is garbled in print (ERRATA 3); solved here is the standard form

    P = A' P A - A' P B (R + B' P B)^-1 B' P A + Q,     K = (R + B' P B)^-1 B' P A,

for x(k+1) = A x(k) + B u(k) with cost sum x'Qx + u'Ru. The observer's filter Riccati
equation (ERRATA 4) is the same equation for (A', C'): its gain ``K`` is ``H'``.

SDRE control re-solves this every tick for matrices that change little from one tick to
the next, so the solve is warm-started: Newton's method (Hewer's iteration) from a start
near the solution, each step an exact Stein (discrete Lyapunov) solve in the n(n+1)/2
unknowns of the symmetric P, one LU solve (6 unknowns for the PI design, 21 for the
observer, instead of the n²×n² Kronecker system). It converges quadratically: from
:class:`DareTracker`'s secant prediction of the gain one step reaches the tolerance on
almost every tick. Every iterate's relative residual is computed with its gain (they
share the products), so every warm solve is checked: it is accepted only with a residual
at most ``tol`` (and never above :data:`RESIDUAL_BOUND`) and P > 0, which for Q > 0 makes
it the stabilising solution. Otherwise, and on a cold start, the structured doubling algorithm
(Chu, Fan & Lin 2005) solves it, which needs no stabilising initial gain; its result is
checked against the same bound. Both are plain numpy on small dense matrices: no scipy
import on the runtime's path; products by ``ndarray.dot``, which costs about half of
``@``'s call at these sizes.
"""

from __future__ import annotations

import contextlib
import functools
import math
from typing import NamedTuple

import numpy as np

from rigctl.errors import RigctlError

RESIDUAL_BOUND = 1e-9  # the largest relative residual (see `residual`) a solve may return


class DareError(RigctlError, ArithmeticError):
    """The Riccati equation has no stabilising solution the solver could find."""


class DareSolution(NamedTuple):
    p: np.ndarray  # the stabilising solution P = P' > 0
    k: np.ndarray  # the gain (R + B'PB)^-1 B'PA
    m: np.ndarray  # (R + B'PB)^-1 B'P, so K = M A; for the dual (41) M' is the filter gain
    iterations: int
    warm: bool  # True when Newton's method from the given start converged
    residual: float  # its relative residual, as `residual` defines it


def gain(a: np.ndarray, b: np.ndarray, r: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Eq. (24) with the missing A restored (ERRATA 3): K = (R + B'PB)^-1 B'PA."""
    return _gain_m(b, r, p)[1] @ a


def _gain_m(b: np.ndarray, r: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """B'P and M = S^-1 B'P for the SPD S = R + B'PB: a division for one input, Cramer's
    rule for two (the observer's two outputs), not a LAPACK call."""
    bt_p = b.T.dot(p)
    s = r + bt_p.dot(b)
    if s.shape[0] == 1:
        return bt_p, bt_p / s[0, 0]
    if s.shape[0] == 2:
        (s00, s01), (s10, s11) = s.tolist()
        det = s00 * s11 - s01 * s10
        return bt_p, np.array(((s11 / det, -s01 / det), (-s10 / det, s00 / det))).dot(bt_p)
    return bt_p, np.linalg.solve(s, bt_p)


def _iterate(a, b, q, r, p) -> tuple[np.ndarray, np.ndarray, float]:
    """K and M of P, and its relative residual, from the DARE in its filter form
    A'(P - PB S^-1 B'P)A + Q - P (the same as `residual`'s, with the products shared)."""
    bt_p, m = _gain_m(b, r, p)
    res = a.T.dot(p - bt_p.T.dot(m)).dot(a)
    res += q
    res -= p
    return m.dot(a), m, math.sqrt(np.vdot(res, res) / np.vdot(p, p))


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
    pair is not stabilisable, or the data are not finite).
    """
    if k0 is None and p0 is not None:
        k0 = gain(a, b, r, p0)
    if k0 is not None:
        warm = _newton(a, b, q, r, k0, min(tol, RESIDUAL_BOUND), max_iter, definite_near)
        if warm is not None:
            return warm
    return _doubling(a, b, q, r, tol, max_iter)


def _newton(a, b, q, r, k, tol, max_iter, definite_near=None) -> DareSolution | None:
    """Hewer's iteration from the gain K_0: P_{j+1} solves P = A_c' P A_c + Q + K_j' R K_j,
    A_c = A - B K_j, and K_{j+1} is its gain.

    Stops at a residual within ``tol``, or where the residual stops falling (the round-off
    floor, or a start outside the quadratic convergence); returns None unless the last
    iterate is within RESIDUAL_BOUND and P > 0 (near ``definite_near``, or Cholesky).
    """
    rel = best = math.inf
    steps = 0
    while steps < max_iter:
        steps += 1
        p = _stein(a - b.dot(k), q + k.T.dot(r).dot(k))
        if p is None:
            return None
        k, m, rel = _iterate(a, b, q, r, p)
        if rel <= tol or not rel < best:  # converged, stalled, or not finite
            break
        best = rel
    if not rel <= RESIDUAL_BOUND or not _definite(p, definite_near):
        return None
    return DareSolution(p, k, m, steps, True, rel)


def _definite(p: np.ndarray, near: tuple[np.ndarray, float] | None = None) -> bool:
    """P > 0: within ρ of P_ref of ``near`` (see solve_dare), else by Cholesky."""
    if near is not None:
        d = p - near[0]
        if np.vdot(d, d) < near[1] * near[1]:
            return True
    try:
        np.linalg.cholesky(p)
    except np.linalg.LinAlgError:
        return False
    return True


class _SteinTables(NamedTuple):
    """Index tables of the Stein equation X - A_c' X A_c = C in the unknowns X_st, s <= t."""

    products: np.ndarray  # (2, N, N) flat indices in outer(A_c, A_c), row (i, j), column (s, t):
    # of A_c[s,i] A_c[t,j], then of A_c[t,i] A_c[s,j]
    factors: np.ndarray  # (2, 2, N, N) the same products' two factors, flat indices in A_c
    minus_weight: np.ndarray  # (N,) -1/2 on the diagonal unknowns (one product), else -1
    eye: np.ndarray  # (N, N)
    upper: np.ndarray  # (N,) flat index of C_ij, i <= j, in the n×n C
    full: np.ndarray  # (n, n) index of X_ij among the unknowns


@functools.cache
def _stein_tables(n: int) -> _SteinTables:
    rows, cols = np.triu_indices(n)
    i, j = rows[:, None], cols[:, None]  # the equation (i, j)
    s, t = rows[None, :], cols[None, :]  # the unknown X_st = X_ts
    nn = n * n
    full = np.empty((n, n), dtype=np.intp)
    full[rows, cols] = full[cols, rows] = np.arange(len(rows))
    products = np.stack(((s * n + i) * nn + t * n + j, (t * n + i) * nn + s * n + j))
    tables = _SteinTables(
        products=products,
        factors=np.stack(divmod(products, nn)),
        minus_weight=np.where(rows == cols, -0.5, -1.0),
        eye=np.eye(len(rows)),
        upper=rows * n + cols,
        full=full,
    )
    for table in tables:
        table.setflags(write=False)
    return tables


def _stein(a_c: np.ndarray, c: np.ndarray) -> np.ndarray | None:
    """The symmetric X of X = A_c' X A_c + C (C symmetric), or None if A_c has a pair of
    reciprocal eigenvalues (the equation is singular).

    (A_c' X A_c)_ij = sum_st A_c[s,i] X_st A_c[t,j]: for s < t the unknown X_st = X_ts
    takes both products, for s = t one (the weight halves their sum there).
    """
    t = _stein_tables(a_c.shape[0])
    flat = a_c.ravel()
    lhs = (flat[:, None] * flat).take(t.products).sum(axis=0)  # take() indexes it flat
    lhs *= t.minus_weight
    lhs += t.eye
    try:
        x = np.linalg.solve(lhs, c.take(t.upper))
    except np.linalg.LinAlgError:
        return None
    return x[t.full]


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
                k, m, rel = _iterate(a, b, q, r, h)
                if not rel <= RESIDUAL_BOUND:
                    raise DareError(
                        f"doubling converged to a relative residual {rel:.1e} > {RESIDUAL_BOUND:g}"
                    )
                if not _definite(h):
                    raise DareError("doubling converged to a P that is not positive definite")
                return DareSolution(h, k, m, j, False, rel)
    raise DareError(f"no stabilising solution after {max_iter} doubling steps")


class DareTracker:
    """The DARE of one SDRE design, re-solved every tick as its A moves with the estimate.

    Each tick's solve starts Hewer's iteration from a secant prediction of the gain: the
    last solution's K moved along a Jacobian dK/dvec(A) that Broyden's update learns
    from the solutions so far (J += (K - K_0) ΔA' / (ΔA'ΔA), K_0 the prediction made for
    ΔA). The operating point moves smoothly, and the noise of the estimate moves A only in
    the few entries the SDC factorisation lets vary, which the secant learns. On the paper
    scenario the predicted K_0 is off by 2e-8 to 3e-8 relative (median; at most 2e-5),
    the last solution's K by 1e-5 to 2e-5 (at most 3e-3), and one step from the
    prediction reaches the tolerance on 94 % (observer) and 98 % (PI) of the ticks, where
    the last solution needed two on most.

    The last solution P also shows the next one positive definite without a Cholesky
    factorisation, when it is near (solve_dare's ``definite_near``): P = Q + A_c'PA_c +
    K'RK - E with the residual E, and P > 0, give λ_min(P) >= λ_min(Q) - ||E||_F.

    B, Q and R are the design's and constant (the servo's b, the observer's C_m), so only
    A is followed. A warm start the solver refuses (its residual above the tolerance, or P
    not positive definite) is solved cold by the doubling and counted in ``cold_solves``;
    the secant then starts afresh. The first solve, which has no start, is cold and is not
    counted.
    """

    def __init__(self, q: np.ndarray, r: np.ndarray, *, tol: float, max_iter: int) -> None:
        self.q, self.r, self.tol, self.max_iter = q, r, tol, max_iter
        self.cold_solves = 0  # warm starts refused, solved cold instead
        self._q_min = float(np.linalg.eigvalsh(q)[0])
        self._a: np.ndarray | None = None  # A and K of the last solve
        self._k: np.ndarray | None = None
        self._near: tuple[np.ndarray, float] | None = None  # P and the ρ it shows definite
        # the secant dK/dvec(A), as a matrix: vec(K) = J vec(A) is one matrix-vector
        # product, which BatchDareTracker's stacked product repeats to the last bit
        self._jac = np.zeros((r.shape[0] * q.shape[0], q.size))

    @property
    def definite_near(self) -> tuple[np.ndarray, float] | None:
        """(P, ρ) of the last solution for solve_dare's ``definite_near`` (None if none)."""
        return self._near

    def predict(self, a: np.ndarray) -> np.ndarray | None:
        """The warm start K_0 for ``a`` (None before the first solve). Changes nothing."""
        return None if self._k is None else self._predict(a)[1]

    def _predict(self, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """ΔA as a vector, and K_0."""
        step = (a - self._a).ravel()
        return step, self._k + self._jac.dot(step).reshape(self._k.shape)

    def solve(self, a: np.ndarray, b: np.ndarray) -> DareSolution:
        """The stabilising solution for (a, b), from the predicted start; see the class."""
        if self._k is None:
            sol = solve_dare(a, b, self.q, self.r, tol=self.tol, max_iter=self.max_iter)
        else:
            step, k0 = self._predict(a)
            sol = solve_dare(a, b, self.q, self.r, k0=k0, definite_near=self._near,
                             tol=self.tol, max_iter=self.max_iter)  # fmt: skip
            size = step.dot(step)
            if not sol.warm:
                self.cold_solves += 1
                self._jac[:] = 0.0
            elif size > 0.0:
                self._jac += (sol.k - k0).reshape(-1, 1) * (step / size)
        radius = self._q_min - sol.residual * math.sqrt(np.vdot(sol.p, sol.p))
        self._near = (sol.p, radius) if radius > 0.0 else None
        self._a, self._k = a.copy(), sol.k
        return sol


# ---------------------------------------------------------------- a batch of trackers
#
# The same solves for B plants at once (a campaign's draws): every array gains a leading
# batch axis, and each member's numbers are its own DareTracker's to the last bit. That
# holds because every step is one of the operations numpy repeats per member unchanged:
# element-wise arithmetic, stacked matmul (one BLAS call per member, as ``dot`` makes for
# one), stacked LU solves, vecdot (ddot, as vdot). Newton's method runs each member until
# its own stop; a member whose warm start is refused is solved cold alone (_doubling).


class BatchSolution(NamedTuple):
    p: np.ndarray  # (B, n, n)
    k: np.ndarray  # (B, m, n)
    m: np.ndarray  # (B, m, n)
    warm: np.ndarray  # (B,) bool
    residual: np.ndarray  # (B,)


def _gain_m_batch(b: np.ndarray, r: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`_gain_m` for stacks: B'P and M = S^-1 B'P per member."""
    bt_p = b.mT @ p
    s = r + bt_p @ b
    if s.shape[-1] == 1:
        return bt_p, bt_p / s
    if s.shape[-1] == 2:
        s00, s01, s10, s11 = s[:, 0, 0], s[:, 0, 1], s[:, 1, 0], s[:, 1, 1]
        det = s00 * s11 - s01 * s10
        inv = np.stack((s11 / det, -s01 / det, -s10 / det, s00 / det), axis=-1)
        return bt_p, inv.reshape(-1, 2, 2) @ bt_p
    return bt_p, np.linalg.solve(s, bt_p)


def _frobenius_sq(x: np.ndarray) -> np.ndarray:
    flat = x.reshape(len(x), -1)
    return np.vecdot(flat, flat)


def _iterate_batch(a, b, q, r, p) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`_iterate` for stacks: K, M and the relative residual per member."""
    bt_p, m = _gain_m_batch(b, r, p)
    res = a.mT @ (p - bt_p.mT @ m) @ a
    res += q
    res -= p
    return m @ a, m, np.sqrt(_frobenius_sq(res) / _frobenius_sq(p))


def _stein_batch(a_c: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`_stein` for stacks: X per member, and which members' equations were singular
    (their X is NaN)."""
    batch, n = a_c.shape[0], a_c.shape[-1]
    t = _stein_tables(n)
    flat = a_c.reshape(batch, -1).T.copy()  # (n², B): each entry's B values in a row
    (left0, left1), (right0, right1) = t.factors
    # the two products of `_stein`'s outer product, multiplied and added as it does, laid
    # out (N, N, B): gathering rows of B is the fast way round
    lhs = flat[left0] * flat[right0]
    lhs += flat[left1] * flat[right1]
    lhs *= t.minus_weight[:, None]
    lhs += t.eye[:, :, None]
    lhs = lhs.transpose(2, 0, 1)
    rhs = c.reshape(batch, -1).take(t.upper, axis=1)
    try:
        x = np.linalg.solve(lhs, rhs[:, :, None])[:, :, 0]
        singular = np.zeros(batch, dtype=bool)
    except np.linalg.LinAlgError:  # one member singular: each alone
        x = np.full_like(rhs, np.nan)
        singular = np.ones(batch, dtype=bool)
        for i in range(batch):
            with contextlib.suppress(np.linalg.LinAlgError):
                x[i] = np.linalg.solve(lhs[i], rhs[i])
                singular[i] = False
    # contiguous: an index on the last axis lays x[:, t.full] out column-major, and BLAS
    # rounds products of strided operands otherwise than DareTracker's contiguous ones
    return np.ascontiguousarray(x[:, t.full]), singular


def _newton_batch(a, b, q, r, k, tol, max_iter, near_p, near_rho) -> BatchSolution:
    """`_newton` for stacks, each member stopping by its own test; ``warm`` False where
    `_newton` would return None. ``near_p``/``near_rho``: solve_dare's ``definite_near``
    per member (ρ <= 0: none). The first step takes the whole batch; the members that go on
    (a few: one step reaches the tolerance on most ticks) are taken out for the next."""
    p, singular = _stein_batch(a - b @ k, q + k.mT @ r @ k)
    k, m, rel = _iterate_batch(a, b, q, r, p)
    ok = ~singular
    active = np.flatnonzero(~((rel <= tol) | singular))  # rel < best = inf: unless NaN
    active = active[rel[active] < math.inf]
    steps = 1
    while active.size and steps < max_iter:
        steps += 1
        ka, aa, ba = k[active], a[active], b[active]
        p_a, singular = _stein_batch(aa - ba @ ka, q + ka.mT @ r @ ka)
        ok[active[singular]] = False
        k_a, m_a, rel_a = _iterate_batch(aa, ba, q, r, p_a)
        stop = (rel_a <= tol) | ~(rel_a < rel[active]) | singular
        p[active], k[active], m[active], rel[active] = p_a, k_a, m_a, rel_a
        active = active[~stop]
    ok &= rel <= RESIDUAL_BOUND
    # P > 0 as `_definite` shows it: near the last solution, else by Cholesky, alone
    close = (near_rho > 0.0) & (_frobenius_sq(p - near_p) < near_rho * near_rho)
    for i in np.flatnonzero(ok & ~close):
        ok[i] = _definite(p[i])
    return BatchSolution(p, k, m, ok, rel)


def _doubling_batch(a, b, q, r, tol, max_iter) -> BatchSolution:
    """`_doubling` for stacks, each member stopping at its own step; DareError if any
    member's would raise."""
    batch, n = a.shape[0], a.shape[-1]
    eye = np.eye(n)
    a_j = a.copy()
    g = b @ np.linalg.solve(r, b.mT)
    h = np.broadcast_to(q, a.shape).copy()
    p_out = np.empty_like(a)
    active = np.arange(batch)
    with np.errstate(over="ignore", invalid="ignore"):
        for j in range(1, max_iter + 1):
            try:
                w_inv_ag = np.linalg.solve(eye + g @ h, np.concatenate((a_j, g), axis=2))
            except np.linalg.LinAlgError as exc:
                raise DareError(f"doubling step {j}: singular I + G H") from exc
            w_inv_a, w_inv_g = w_inv_ag[:, :, :n], w_inv_ag[:, :, n:]
            h_new = h + a_j.mT @ h @ w_inv_a
            g = g + a_j @ w_inv_g @ a_j.mT
            a_j = a_j @ w_inv_a
            step = np.abs(h_new - h).max(axis=(1, 2))
            scale = np.abs(h_new).max(axis=(1, 2))
            h = 0.5 * (h_new + h_new.mT)
            if not np.isfinite(step).all():
                break
            done = step <= tol * scale
            p_out[active[done]] = h[done]
            active, a_j, g, h = active[~done], a_j[~done], g[~done], h[~done]
            if not active.size:
                k, m, rel = _iterate_batch(a, b, q, r, p_out)
                if not (rel <= RESIDUAL_BOUND).all():
                    raise DareError(f"doubling converged to a relative residual "
                                    f"{rel.max():.1e} > {RESIDUAL_BOUND:g}")  # fmt: skip
                for i in range(batch):
                    if not _definite(p_out[i]):
                        raise DareError("doubling converged to a P that is not positive "
                                        "definite")  # fmt: skip
                return BatchSolution(p_out, k, m, np.zeros(batch, dtype=bool), rel)
    raise DareError(f"no stabilising solution after {max_iter} doubling steps")


class BatchDareTracker:
    """B DareTrackers of one design (the same Q, R, tol, max_iter) stepped together:
    ``solve`` takes the B members' A (B, n, n) and B (B, n, m) and gives each member the
    solution its own DareTracker would, to the last bit; ``cold_solves`` per member."""

    def __init__(
        self, q: np.ndarray, r: np.ndarray, batch: int, *, tol: float, max_iter: int
    ) -> None:
        self.q, self.r, self.tol, self.max_iter = q, r, tol, max_iter
        n, m = q.shape[0], r.shape[0]
        self.cold_solves = np.zeros(batch, dtype=int)
        self._q_min = float(np.linalg.eigvalsh(q)[0])
        self._a: np.ndarray | None = None
        self._k = np.zeros((batch, m, n))
        self._near_p = np.zeros((batch, n, n))
        self._near_rho = np.zeros(batch)  # <= 0: no definite_near for that member
        self._jac = np.zeros((batch, m * n, n * n))

    def solve(self, a: np.ndarray, b: np.ndarray) -> BatchSolution:
        batch = len(a)
        if self._a is None:  # the first solve, cold, as solve_dare without a start
            out = _doubling_batch(a, b, self.q, self.r, self.tol, self.max_iter)
        else:
            step = (a - self._a).reshape(batch, -1)
            k0 = self._k + (self._jac @ step[:, :, None]).reshape(self._k.shape)
            out = _newton_batch(a, b, self.q, self.r, k0, min(self.tol, RESIDUAL_BOUND),
                                self.max_iter, self._near_p, self._near_rho)  # fmt: skip
            for i in np.flatnonzero(~out.warm):
                sol = _doubling(a[i], b[i], self.q, self.r, self.tol, self.max_iter)
                out.p[i], out.k[i], out.m[i], out.residual[i] = sol.p, sol.k, sol.m, sol.residual
            self.cold_solves += ~out.warm
            self._jac[~out.warm] = 0.0
            size = np.vecdot(step, step)
            learn = out.warm & (size > 0.0)
            with np.errstate(invalid="ignore", divide="ignore"):  # ΔA = 0: not learned
                update = (out.k - k0).reshape(batch, -1, 1) * (step / size[:, None])[:, None, :]
            if learn.all():
                self._jac += update
            else:
                self._jac[learn] += update[learn]
        self._near_rho = self._q_min - out.residual * np.sqrt(_frobenius_sq(out.p))
        self._near_p = out.p
        self._a, self._k = a.copy(), out.k
        return out
