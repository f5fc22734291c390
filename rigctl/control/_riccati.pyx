# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True
# cython: initializedcheck=False
"""The Riccati solves of rigctl.control.dare compiled: Hewer's iteration with its Stein
solves, the structured doubling, the gain, the relative residual, the test P > 0, and the
secant prediction of the start that :class:`Trackers` keeps per member, for the sizes the
laws have (n <= 6 states, m <= 2 inputs), on the stack, with no numpy call inside.

Why compiled: in numpy these were about 30 calls on 1×1 to 21×21 arrays per Newton step, and
the two warm solves of a tick took 100 and 135 µs of its ~370 (paper scenario, session
19), nearly all of it numpy's per-call overhead; the two cold ones (a tracker's first
solve, a refused warm start) 430 and 560 µs. Why written out here and not LAPACK through
scipy.linalg.cython_lapack: that import maps scipy's BLAS into the real-time process
(+26 MiB resident, measured) for LU solves of at most 21 unknowns and a 6×6 Cholesky, a
few lines each.

A batch's members and a single tracker run the same C per member, so a campaign's member
gets its own DareTracker's bits by construction. Arrays in are float64 of any strides;
arrays out are new and C-contiguous.
"""

cimport numpy as cnp
from libc.math cimport INFINITY, sqrt

import numpy as np

cnp.import_array()

# N_MAX, M_MAX, U_MAX, Problem, Iterate and the statuses: _riccati.pxd


cdef int _gauss(int size, double* lhs, double* rhs, int nrhs) noexcept:
    """LHS X = RHS for the size × size ``lhs`` and size × nrhs ``rhs`` (row-major, both
    overwritten; X in ``rhs``), by Gaussian elimination with partial pivoting (LAPACK's
    dgesv without blocking); 1 if a pivot is exactly zero (singular), else 0."""
    cdef int col, e, u, c, piv
    cdef double f, best, v
    for col in range(size):
        piv, best = col, abs(lhs[col * size + col])
        for e in range(col + 1, size):
            if abs(lhs[e * size + col]) > best:
                piv, best = e, abs(lhs[e * size + col])
        if best == 0.0:
            return 1
        if piv != col:
            for u in range(col, size):
                lhs[col * size + u], lhs[piv * size + u] = lhs[piv * size + u], lhs[col * size + u]
            for c in range(nrhs):
                rhs[col * nrhs + c], rhs[piv * nrhs + c] = rhs[piv * nrhs + c], rhs[col * nrhs + c]
        for e in range(col + 1, size):
            f = lhs[e * size + col] / lhs[col * size + col]
            if f != 0.0:
                for u in range(col + 1, size):
                    lhs[e * size + u] -= f * lhs[col * size + u]
                for c in range(nrhs):
                    rhs[e * nrhs + c] -= f * rhs[col * nrhs + c]
    for e in range(size - 1, -1, -1):
        for c in range(nrhs):
            v = rhs[e * nrhs + c]
            for u in range(e + 1, size):
                v -= lhs[e * size + u] * rhs[u * nrhs + c]
            rhs[e * nrhs + c] = v / lhs[e * size + e]
    return 0


cdef int _stein(int n, const double* a_c, const double* c, double* x) noexcept:
    """X = A_c' X A_c + C (C symmetric) in the n(n+1)/2 unknowns X_st, s <= t, by Gaussian
    elimination with partial pivoting; 1 if singular (A_c has a pair of reciprocal
    eigenvalues), else 0 with X in ``x`` (n × n).

    (A_c' X A_c)_ij = sum_st A_c[s,i] X_st A_c[t,j]: for s < t the unknown X_st = X_ts
    takes both products, for s = t one (the weight halves their sum there)."""
    cdef int rows[U_MAX]
    cdef int cols[U_MAX]
    cdef double lhs[U_MAX * U_MAX]
    cdef double rhs[U_MAX]
    cdef int size = 0, e, u, i, j, s, t
    cdef double v
    for i in range(n):
        for j in range(i, n):
            rows[size], cols[size] = i, j
            size += 1
    for e in range(size):
        i, j = rows[e], cols[e]
        rhs[e] = c[i * n + j]
        for u in range(size):
            s, t = rows[u], cols[u]
            v = a_c[s * n + i] * a_c[t * n + j] + a_c[t * n + i] * a_c[s * n + j]
            if s == t:
                v *= 0.5
            lhs[e * size + u] = (1.0 if e == u else 0.0) - v
    if _gauss(size, lhs, rhs, 1):
        return 1
    for u in range(size):
        s, t = rows[u], cols[u]
        x[s * n + t] = rhs[u]
        x[t * n + s] = rhs[u]
    return 0


cdef void _product(int rows, int cols, int inner, const double* x, int x_row, int x_inner,
                   const double* y, int y_inner, int y_col, const double* start, double sign,
                   double* out) noexcept:
    """out = start + sign X Y (rows × cols, row-major; ``start`` NULL: 0), each entry's sum
    in the order of l: X[i, l] is x[i x_row + l x_inner], Y[l, j] is y[l y_inner + j y_col],
    so a transpose is a choice of strides. ``out`` may not overlap x or y."""
    cdef int i, j, l
    cdef double v
    for i in range(rows):
        for j in range(cols):
            v = 0.0 if start == NULL else start[i * cols + j]
            for l in range(inner):
                v += sign * (x[i * x_row + l * x_inner] * y[l * y_inner + j * y_col])
            out[i * cols + j] = v


cdef void _iterate(const Problem* pr, Iterate* it) noexcept:
    """K, M and the relative residual of it.p, from the DARE in its filter form
    A'(P - PB S^-1 B'P)A + Q - P, S = R + B'PB (a division for one input, Cramer's rule
    for two)."""
    cdef int n = pr.n, m = pr.m, i, j
    cdef double bt_p[M_MAX * N_MAX]
    cdef double s[M_MAX * M_MAX]
    cdef double w[N_MAX * N_MAX]
    cdef double wa[N_MAX * N_MAX]
    cdef double res[N_MAX * N_MAX]
    cdef double v, det, res_sq = 0.0, p_sq = 0.0
    _product(m, n, n, pr.b, 1, m, it.p, n, 1, NULL, 1.0, bt_p)  # B'P
    _product(m, m, n, bt_p, n, 1, pr.b, m, 1, pr.r, 1.0, s)  # R + B'PB
    if m == 1:
        for j in range(n):
            it.g[j] = bt_p[j] / s[0]
    else:
        det = s[0] * s[3] - s[1] * s[2]
        for j in range(n):
            it.g[j] = (s[3] * bt_p[j] - s[1] * bt_p[n + j]) / det
            it.g[n + j] = (s[0] * bt_p[n + j] - s[2] * bt_p[j]) / det
    _product(n, n, m, bt_p, 1, n, it.g, n, 1, it.p, -1.0, w)  # P - PB S^-1 B'P
    _product(n, n, n, w, n, 1, pr.a, n, 1, NULL, 1.0, wa)
    _product(n, n, n, pr.a, 1, n, wa, n, 1, NULL, 1.0, res)  # A'(...)A
    for i in range(n * n):
        v = res[i] + (pr.q[i] - it.p[i])
        res_sq += v * v
        p_sq += it.p[i] * it.p[i]
    _product(m, n, n, it.g, n, 1, pr.a, n, 1, NULL, 1.0, it.k)  # K = M A
    it.rel = sqrt(res_sq / p_sq)


cdef bint _cholesky(int n, const double* p) noexcept:
    """P > 0 by a Cholesky factorisation of its lower triangle (as LAPACK's dpotrf: a
    pivot that is not positive, or not finite, fails)."""
    cdef double low[N_MAX * N_MAX]
    cdef int i, j, l
    cdef double d
    for j in range(n):
        d = p[j * n + j]
        for l in range(j):
            d -= low[j * n + l] * low[j * n + l]
        if not d > 0.0:
            return False
        low[j * n + j] = sqrt(d)
        for i in range(j + 1, n):
            d = p[i * n + j]
            for l in range(j):
                d -= low[i * n + l] * low[j * n + l]
            low[i * n + j] = d / low[j * n + j]
    return True


cdef bint _definite(int n, const double* p, const double* near_p, double near_rho) noexcept:
    """P > 0: within ρ of a definite P_ref (Weyl; ρ <= 0: none given), else Cholesky."""
    cdef int i
    cdef double d, dist_sq = 0.0
    if near_rho > 0.0:
        for i in range(n * n):
            d = p[i] - near_p[i]
            dist_sq += d * d
        if dist_sq < near_rho * near_rho:
            return True
    return _cholesky(n, p)


cdef int _newton(const Problem* pr, const double* k0, double tol, int max_iter,
                 double bound, const double* near_p, double near_rho, Iterate* it) noexcept:
    """Hewer's iteration from the gain K_0: P_{j+1} solves P = A_c' P A_c + Q + K_j' R K_j,
    A_c = A - B K_j, and K_{j+1} is its gain. Stops at a residual within ``tol``, or where
    it stops falling (the round-off floor, a start outside the quadratic convergence, or
    not finite). Returns the steps taken, 0 unless the last iterate is within ``bound``
    and P > 0."""
    cdef int n = pr.n, m = pr.m, i, steps = 0
    cdef double a_c[N_MAX * N_MAX]
    cdef double c[N_MAX * N_MAX]
    cdef double k[M_MAX * N_MAX]
    cdef double rk[M_MAX * N_MAX]
    cdef double best = INFINITY
    it.rel = INFINITY
    for i in range(m * n):
        k[i] = k0[i]
    while steps < max_iter:
        steps += 1
        _product(n, n, m, pr.b, m, 1, k, n, 1, pr.a, -1.0, a_c)  # A - B K
        _product(m, n, m, pr.r, m, 1, k, n, 1, NULL, 1.0, rk)
        _product(n, n, m, k, 1, n, rk, n, 1, pr.q, 1.0, c)  # Q + K'RK
        if _stein(n, a_c, c, it.p):
            return 0
        _iterate(pr, it)
        for i in range(m * n):
            k[i] = it.k[i]
        if it.rel <= tol or not it.rel < best:
            break
        best = it.rel
    if not it.rel <= bound or not _definite(n, it.p, near_p, near_rho):
        return 0
    return steps




cdef int _doubling(const Problem* pr, double tol, int max_iter, double bound, Iterate* it,
                   int* steps) noexcept:
    """Structured doubling (Chu, Fan & Lin 2005): H_j -> P quadratically, from A_0 = A,
    G_0 = B R^-1 B', H_0 = Q; stops where max|H_j+1 - H_j| <= tol max|H_j+1|. Needs no
    stabilising start. Returns one of DOUBLED ... DIVERGED, the steps in ``steps``."""
    cdef int n = pr.n, m = pr.m, i, j, step_j
    cdef double a_j[N_MAX * N_MAX]
    cdef double g[N_MAX * N_MAX]
    cdef double h[N_MAX * N_MAX]
    cdef double w[N_MAX * N_MAX]
    cdef double rhs[N_MAX * 2 * N_MAX]
    cdef double t[N_MAX * N_MAX]
    cdef double h_new[N_MAX * N_MAX]
    cdef double g_new[N_MAX * N_MAX]
    cdef double r_inv_bt[M_MAX * N_MAX]
    cdef double eye[N_MAX * N_MAX]
    cdef double det, change, scale
    for i in range(n * n):
        a_j[i], h[i] = pr.a[i], pr.q[i]
    if m == 1:
        for j in range(n):
            r_inv_bt[j] = pr.b[j] / pr.r[0]
    else:
        det = pr.r[0] * pr.r[3] - pr.r[1] * pr.r[2]
        for j in range(n):
            r_inv_bt[j] = (pr.r[3] * pr.b[j * 2] - pr.r[1] * pr.b[j * 2 + 1]) / det
            r_inv_bt[n + j] = (pr.r[0] * pr.b[j * 2 + 1] - pr.r[2] * pr.b[j * 2]) / det
    _product(n, n, m, pr.b, m, 1, r_inv_bt, n, 1, NULL, 1.0, g)  # B R^-1 B'
    for i in range(n * n):
        eye[i] = 1.0 if i % (n + 1) == 0 else 0.0
    for step_j in range(1, max_iter + 1):
        steps[0] = step_j
        _product(n, n, n, g, n, 1, h, n, 1, eye, 1.0, w)  # W = I + G H
        for i in range(n):  # [A_j, G] to solve W X = [A_j, G] for
            for j in range(n):
                rhs[i * 2 * n + j] = a_j[i * n + j]
                rhs[i * 2 * n + n + j] = g[i * n + j]
        if _gauss(n, w, rhs, 2 * n):
            return SINGULAR
        # H_j+1 = H + A_j' H (W^-1 A_j), G_j+1 = G + A_j (W^-1 G) A_j', A_j+1 = A_j (W^-1 A_j)
        _product(n, n, n, a_j, 1, n, h, n, 1, NULL, 1.0, t)
        _product(n, n, n, t, n, 1, rhs, 2 * n, 1, h, 1.0, h_new)
        _product(n, n, n, a_j, n, 1, rhs + n, 2 * n, 1, NULL, 1.0, t)
        _product(n, n, n, t, n, 1, a_j, 1, n, g, 1.0, g_new)
        _product(n, n, n, a_j, n, 1, rhs, 2 * n, 1, NULL, 1.0, t)
        change = scale = 0.0
        for i in range(n * n):
            a_j[i], g[i] = t[i], g_new[i]
            change = max(change, abs(h_new[i] - h[i]))
            scale = max(scale, abs(h_new[i]))
        for i in range(n):
            for j in range(n):
                h[i * n + j] = 0.5 * (h_new[i * n + j] + h_new[j * n + i])
        if not change < INFINITY:  # not finite: diverged
            return DIVERGED
        if change <= tol * scale:
            for i in range(n * n):
                it.p[i] = h[i]
            _iterate(pr, it)
            if not it.rel <= bound:
                return ABOVE_BOUND
            if not _cholesky(n, h):
                return INDEFINITE
            return DOUBLED
    return DIVERGED


cdef int _load(cnp.ndarray x, int nd, Py_ssize_t member, double* dst, int rows, int cols,
               str what) except -1:
    """Entry (member, i, j) of a (B, rows, cols) array, or (i, j) of a (rows, cols) one
    (nd 2), into the row-major ``dst``."""
    cdef cnp.npy_intp* shape
    cdef cnp.npy_intp* strides
    cdef char* base
    cdef int i, j
    if cnp.PyArray_TYPE(x) != cnp.NPY_DOUBLE or cnp.PyArray_NDIM(x) != nd:
        raise ValueError(f"Riccati kernel: {what} must be a {nd}-d float64 array, "
                         f"not {(<object>x).ndim}-d {(<object>x).dtype}")
    shape, strides = cnp.PyArray_DIMS(x), cnp.PyArray_STRIDES(x)
    if shape[nd - 2] != rows or shape[nd - 1] != cols or (nd == 3 and member >= shape[0]):
        raise ValueError(f"Riccati kernel: {what} has shape {(<object>x).shape}, needs "
                         f"{'(B, ' if nd == 3 else '('}{rows}, {cols})")
    base = <char*>cnp.PyArray_DATA(x) + (member * strides[0] if nd == 3 else 0)
    for i in range(rows):
        for j in range(cols):
            dst[i * cols + j] = (<double*>(base + i * strides[nd - 2] + j * strides[nd - 1]))[0]
    return 0


cdef cnp.ndarray _empty(int rows, int cols):
    """A new C-contiguous float64 array (rows, cols)."""
    cdef cnp.npy_intp dims[2]
    dims[0], dims[1] = rows, cols
    return cnp.PyArray_EMPTY(2, dims, cnp.NPY_DOUBLE, 0)


cdef inline double* _data(cnp.ndarray x):
    return <double*>cnp.PyArray_DATA(x)


cdef int _problem(Problem* pr, int n, int m, cnp.ndarray q, cnp.ndarray r) except -1:
    if not (0 < n <= N_MAX and 0 < m <= M_MAX):
        raise ValueError(f"Riccati kernel: n = {n}, m = {m}: needs n <= {N_MAX}, m <= {M_MAX}")
    pr.n, pr.m = n, m
    _load(q, 2, 0, pr.q, n, n, "Q")
    _load(r, 2, 0, pr.r, m, m, "R")
    return 0


cdef int _one_problem(Problem* pr, cnp.ndarray a, cnp.ndarray b, cnp.ndarray q,
                      cnp.ndarray r) except -1:
    """``pr`` for one (A, B, Q, R): the sizes from A and B, every matrix checked."""
    _problem(pr, a.shape[0], b.shape[1], q, r)
    _load(a, 2, 0, pr.a, pr.n, pr.n, "A")
    _load(b, 2, 0, pr.b, pr.n, pr.m, "B")
    return 0


cdef tuple _solution(Iterate* it, int n, int m):
    p, k, g = _empty(n, n), _empty(m, n), _empty(m, n)
    cdef int i
    for i in range(n * n):
        _data(p)[i] = it.p[i]
    for i in range(m * n):
        _data(k)[i] = it.k[i]
        _data(g)[i] = it.g[i]
    return p, k, g


def newton(cnp.ndarray a not None, cnp.ndarray b not None, cnp.ndarray q not None,
           cnp.ndarray r not None, cnp.ndarray k0 not None,
           double tol, int max_iter, double bound, object near_p, double near_rho):
    """Hewer's iteration for (A, B, Q, R) from K_0 (see ``_newton``): (P, K, M, steps,
    residual), or None if it did not converge to a definite P within ``bound``.
    ``near_p``/``near_rho``: a definite P_ref and the ρ within which P is definite
    (ρ <= 0 or P_ref None: none, Cholesky)."""
    cdef Problem pr
    cdef Iterate it
    cdef double k[M_MAX * N_MAX]
    cdef double near[N_MAX * N_MAX]
    cdef int steps
    _one_problem(&pr, a, b, q, r)
    _load(k0, 2, 0, k, pr.m, pr.n, "K_0")
    if near_p is None:
        near_rho = 0.0
    elif near_rho > 0.0:
        _load(near_p, 2, 0, near, pr.n, pr.n, "P_ref")
    steps = _newton(&pr, k, tol, max_iter, bound, near, near_rho, &it)
    if steps == 0:
        return None
    return (*_solution(&it, pr.n, pr.m), steps, it.rel)



def doubling(cnp.ndarray a not None, cnp.ndarray b not None, cnp.ndarray q not None,
             cnp.ndarray r not None, double tol, int max_iter, double bound):
    """The structured doubling for (A, B, Q, R) (see ``_doubling``): (status, steps, P, K,
    M, residual), status one of DOUBLED, SINGULAR, ABOVE_BOUND, INDEFINITE, DIVERGED (P,
    K, M and the residual meaningful for DOUBLED, ABOVE_BOUND and INDEFINITE)."""
    cdef Problem pr
    cdef Iterate it
    cdef int steps = 0, status
    _one_problem(&pr, a, b, q, r)
    it.rel = INFINITY
    status = _doubling(&pr, tol, max_iter, bound, &it, &steps)
    if status == SINGULAR or status == DIVERGED:
        return status, steps, None, None, None, it.rel
    return (status, steps, *_solution(&it, pr.n, pr.m), it.rel)


STATUS = {"doubled": DOUBLED, "singular": SINGULAR, "above_bound": ABOVE_BOUND,
          "indefinite": INDEFINITE, "diverged": DIVERGED, "warm": WARM}


def iterate(cnp.ndarray a not None, cnp.ndarray b not None, cnp.ndarray q not None,
            cnp.ndarray r not None, cnp.ndarray p not None):
    """(K, M, relative residual) of a given P (see ``_iterate``)."""
    cdef Problem pr
    cdef Iterate it
    _one_problem(&pr, a, b, q, r)
    _load(p, 2, 0, it.p, pr.n, pr.n, "P")
    _iterate(&pr, &it)
    _, k, g = _solution(&it, pr.n, pr.m)
    return k, g, it.rel


def stein(cnp.ndarray a_c not None, cnp.ndarray c not None):
    """The symmetric X of X = A_c' X A_c + C (C symmetric, n <= 6), or None if singular."""
    cdef int n = a_c.shape[0], i
    cdef double ac[N_MAX * N_MAX]
    cdef double cc[N_MAX * N_MAX]
    cdef double x[N_MAX * N_MAX]
    if not 0 < n <= N_MAX:
        raise ValueError(f"Stein kernel: A_c is {n}×{n}, needs n <= {N_MAX}")
    _load(a_c, 2, 0, ac, n, n, "A_c")
    _load(c, 2, 0, cc, n, n, "C")
    if _stein(n, ac, cc, x):
        return None
    out = _empty(n, n)
    for i in range(n * n):
        _data(out)[i] = x[i]
    return out


def definite(cnp.ndarray p not None):
    """P > 0 by Cholesky (n <= 6)."""
    cdef int n = p.shape[0]
    cdef double pp[N_MAX * N_MAX]
    if not 0 < n <= N_MAX:
        raise ValueError(f"Cholesky kernel: P is {n}×{n}, needs n <= {N_MAX}")
    _load(p, 2, 0, pp, n, n, "P")
    return _cholesky(n, pp)


cdef class Trackers:
    """The solves of B DareTrackers of one design (rigctl.control.dare): per member the
    last A and K, the secant dK/dvec(A) (Broyden), and the last P with the radius ρ within
    which it shows the next P definite. ``_track`` solves a member, warm or, refused, cold
    (for ``track_one`` and the kernels of the observer's and the design's ticks, which
    loop over their members); ``restart`` takes a cold solution found elsewhere."""

    # its attributes are declared in _riccati.pxd

    def __init__(self, cnp.ndarray q not None, cnp.ndarray r not None, Py_ssize_t batch,
                 double tol, int max_iter, double bound, double q_min):
        """``tol`` Newton's stop, ``bound`` the residual a warm solution may have at most,
        ``q_min`` λ_min(Q) (for ρ)."""
        n, m = q.shape[0], r.shape[0]
        _problem(&self.pr, n, m, q, r)
        self.q, self.r = q.copy(), r.copy()
        self.batch, self.started = batch, False
        self.tol, self.bound, self.q_min, self.max_iter = tol, bound, q_min, max_iter
        self.a_last, self.k_last = np.zeros((batch, n, n)), np.zeros((batch, m, n))
        self.jac = np.zeros((batch, m * n, n * n))
        self.near_p, self.near_rho = np.zeros((batch, n, n)), np.zeros(batch)
        self.cold_solves = np.zeros(batch, dtype=np.int64)

    def __reduce__(self):
        """Pickled (a campaign's tasks, copy.deepcopy) with its state."""
        return _rebuild, ((self.q, self.r, self.batch, self.tol, self.max_iter, self.bound,
                           self.q_min), self._state())

    def _state(self):
        return (self.started, self.a_last, self.k_last, self.jac, self.near_p, self.near_rho,
                self.cold_solves)

    def __setstate__(self, state):
        (self.started, a_last, k_last, jac, near_p, near_rho, cold) = state
        self.a_last, self.k_last, self.jac = a_last.copy(), k_last.copy(), jac.copy()
        self.near_p, self.near_rho, self.cold_solves = near_p.copy(), near_rho.copy(), cold.copy()

    cdef void _predict(self, Py_ssize_t i, const double* a, double* k0) noexcept:
        cdef int n = self.pr.n, mn = self.pr.m * self.pr.n, row, col
        cdef double* jac = _data(self.jac) + i * mn * n * n
        cdef double* a_last = _data(self.a_last) + i * n * n
        cdef double* k_last = _data(self.k_last) + i * mn
        cdef double v
        for row in range(mn):
            v = 0.0
            for col in range(n * n):
                v += jac[row * n * n + col] * (a[col] - a_last[col])
            k0[row] = k_last[row] + v

    def track_one(self, cnp.ndarray a not None, cnp.ndarray b not None, double cold_tol,
                  double cold_bound):
        """The whole solve of a tracker of one member (``_track``: warm from its predicted
        start, else cold at ``cold_tol`` within ``cold_bound``, restarting from the cold
        solution): (status,
        P, K, M, residual, steps), status WARM or the doubling's (P, K, M meaningful for
        WARM and DOUBLED)."""
        cdef Problem pr = self.pr
        cdef Iterate it
        cdef int n = self.pr.n, m = self.pr.m, steps = 0, status
        if self.batch != 1:
            raise ValueError(f"Riccati kernel: track_one on {self.batch} members")
        _load(a, 2, 0, pr.a, n, n, "A")
        _load(b, 2, 0, pr.b, n, m, "B")
        status = self._track(0, &pr, cold_tol, cold_bound, &it, &steps)
        self.started = True
        return (status, *_solution(&it, n, m), it.rel, steps)

    def predict_one(self, cnp.ndarray a not None):
        """``predict`` for a tracker of one member: K_0 (m, n) for ``a`` (n, n)."""
        cdef int n = self.pr.n, m = self.pr.m
        cdef double a_i[N_MAX * N_MAX]
        if self.batch != 1 or not self.started:
            raise ValueError("Riccati kernel: predict_one needs one member, solved before")
        _load(a, 2, 0, a_i, n, n, "A")
        out = _empty(m, n)
        self._predict(0, a_i, _data(out))
        return out

    cdef void _first(self, Py_ssize_t i, const double* a) noexcept:
        """Member i's first A, which has no start: solved cold by the caller."""
        cdef int col, nn = self.pr.n * self.pr.n
        for col in range(nn):
            _data(self.a_last)[i * nn + col] = a[col]

    cdef int _member(self, Py_ssize_t i, const Problem* pr, const double* start, double* p_out,
                     double* k_out, double* g_out, double* rel) noexcept:
        """Member i's warm solve of ``pr`` from ``start`` into the outputs (the refused
        iterate's where refused), its state moved on as ``solve`` says; returns Newton's
        steps, 0 if refused."""
        cdef int n = pr.n, mn = pr.m * pr.n, nn = pr.n * pr.n, row, col, steps
        cdef Iterate it
        cdef double step[N_MAX * N_MAX]
        cdef double size = 0.0
        cdef double* a_last = _data(self.a_last) + i * nn
        cdef double* jac = _data(self.jac) + i * mn * nn
        steps = _newton(pr, start, self.tol, self.max_iter, self.bound,
                        _data(self.near_p) + i * nn, _data(self.near_rho)[i], &it)
        for col in range(nn):
            step[col] = pr.a[col] - a_last[col]
            size += step[col] * step[col]
            a_last[col] = pr.a[col]
            p_out[col] = it.p[col]
        for col in range(mn):
            k_out[col], g_out[col] = it.k[col], it.g[col]
        rel[0] = it.rel
        if steps == 0:
            (<long long*>cnp.PyArray_DATA(self.cold_solves))[i] += 1
            for col in range(mn * nn):
                jac[col] = 0.0
            return 0
        if size > 0.0:
            for row in range(mn):
                for col in range(nn):
                    jac[row * nn + col] += (it.k[row] - start[row]) * (step[col] / size)
        self._accept(i, it.p, it.k, it.rel)
        return steps

    cdef void _accept(self, Py_ssize_t i, const double* p, const double* k, double rel) noexcept:
        """Member i's last solution: K, and P with ρ = λ_min(Q) - residual ||P||_F (P, the
        residual E and Weyl give λ_min(P) >= λ_min(Q) - ||E||_F; ρ <= 0: none)."""
        cdef int n = self.pr.n, mn = self.pr.m * self.pr.n, col
        cdef double p_sq = 0.0
        for col in range(n * n):
            _data(self.near_p)[i * n * n + col] = p[col]
            p_sq += p[col] * p[col]
        for col in range(mn):
            _data(self.k_last)[i * mn + col] = k[col]
        _data(self.near_rho)[i] = self.q_min - rel * sqrt(p_sq)

    cdef int _track(self, Py_ssize_t i, const Problem* pr, double cold_tol, double cold_bound,
                    Iterate* it, int* steps) noexcept:
        """Member i's solve of ``pr`` (this tracker's Q and R), for DareTracker.solve and
        for kernels that solve in their own loop: once started, the warm solve from the
        predicted start; else, or where refused, the doubling at ``cold_tol``, accepted
        within ``cold_bound``, from whose solution the member starts again. Returns WARM or
        the doubling's status, the solution in ``it``, the steps in ``steps``. ``started``
        is the caller's to set after the first solve of all members."""
        cdef double start[M_MAX * N_MAX]
        if self.started:
            self._predict(i, pr.a, start)
            steps[0] = self._member(i, pr, start, it.p, it.k, it.g, &it.rel)
            if steps[0] > 0:
                return WARM
        else:
            self._first(i, pr.a)
        steps[0] = 0
        it.rel = INFINITY
        status = _doubling(pr, cold_tol, self.max_iter, cold_bound, it, steps)
        if status == DOUBLED:
            self._accept(i, it.p, it.k, it.rel)
        return status

    def restart(self, Py_ssize_t i, cnp.ndarray p not None, cnp.ndarray k not None,
                double residual):
        """Member i's cold solution (P, K, its residual), from which it starts again."""
        cdef double pp[N_MAX * N_MAX]
        cdef double kk[M_MAX * N_MAX]
        if not 0 <= i < self.batch:
            raise IndexError(f"Riccati kernel: member {i} of {self.batch}")
        _load(p, 2, 0, pp, self.pr.n, self.pr.n, "P")
        _load(k, 2, 0, kk, self.pr.m, self.pr.n, "K")
        self._accept(i, pp, kk, residual)

    def definite_near(self, Py_ssize_t i):
        """(P, ρ) of member i's last solution, the radius within which it shows a P
        definite; None before the first solve or where ρ <= 0."""
        if not self.started or not 0 <= i < self.batch or not self.near_rho[i] > 0.0:
            return None
        return self.near_p[i].copy(), float(self.near_rho[i])

    def last(self, Py_ssize_t i):
        """(A, P, K) of member i: the A last solved for (refused or not) and the last
        accepted solution's P and K, copies; None before the first solve."""
        if not self.started or not 0 <= i < self.batch:
            return None
        return self.a_last[i].copy(), self.near_p[i].copy(), self.k_last[i].copy()

    def secant(self, Py_ssize_t i):
        """Member i's secant dK/dvec(A), (m·n, n²): a copy."""
        return self.jac[i].copy()


def _rebuild(args, state):
    trackers = Trackers(*args)
    trackers.__setstate__(state)
    return trackers
