# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True
# cython: initializedcheck=False
"""The SDRE observer's tick compiled (rigctl.control.observer): the system matrices of eq.
(36)-(38) from their SDC coefficients, the dual Riccati equation (41) solved by the Riccati
kernel's tracker, the gains of eq. (42), the correction x̂(k|k) and the prediction (39) with
the leakage's known input, for one observer or a batch.

Why compiled: in numpy the observer was about 20 calls on 2- to 6-vectors and 6×6
matrices around its compiled Riccati solve, 34 of the scalar tick's 70 µs (paper scenario,
session 21), the solve itself about a third of that. Why one text for one and a batch: a batch member (a
campaign's draw) runs the C of a single observer, so it gets that observer's bits by
construction. The SDC coefficients f_1, f_2, f_3 of eq. (37) come in computed (by
rigctl.control.sdc, the one text of them, for the design model too).

The layout of x̂ is rigctl.names's: [α_P, α_M, Δp, ω_M, q_U, τ_U]; y_m = [Δp, ω_M] (34).
"""

cimport numpy as cnp
from libc.math cimport expm1

from rigctl.control._arrays cimport coefficients, columns, data, matrix, new
from rigctl.control._riccati cimport DOUBLED, WARM, Iterate, Problem, Trackers

import numpy as np

from rigctl.control.dare import RESIDUAL_BOUND, doubling_failure
from rigctl.params import packed

cnp.import_array()

cdef double _COLD_BOUND = RESIDUAL_BOUND  # a cold solution's residual at most, as dare's

# The parameters the observer's matrices read, in the order of their slots in a packed set.
FIELDS = ("t_up_s", "t_um_s", "k_p_per_v", "k_m_per_v", "c_h_m3_per_pa", "j_v_kg_m2",
          "d_v_nm_s_per_rad", "leak_m3_per_s_pa")

cdef enum:
    T_UP, T_UM, K_P, K_M, C_H, J_V, D_V, LEAK, N_FIELDS

cdef enum:
    NX = 6  # x̂
    NY = 2  # y_m, and u
    DP = 2  # x̂'s entries measured (rigctl.names)
    OMEGA_M = 3
    Q_U = 4


def pack(rig):
    """The fields of ``rig`` (a RigParams, its fields floats or 1-D arrays of one length)
    as the kernel's parameter sets: float64 (sets, len(FIELDS))."""
    return packed(rig, FIELDS, "observer")


cdef void _model(double f_1, double f_2, double f_3, double t_s, const double* p, double* a,
                 double* b) noexcept nogil:
    """A_ed (6×6) and B_ed (6×2) of eq. (36)-(38), row-major (rigctl.control.observer's
    observer_model says why the lags' rows are exact and the rest Euler)."""
    cdef int i
    # the lags of eq. (7) over the step: 1 - e^(-T_s/T_u) (expm1: exact for small T_s too),
    # and ∫ e^(-t/T_u) dt, which weighs the pump and motor flows' SDC into Δp
    cdef double gain_p = -expm1(-t_s / p[T_UP])
    cdef double gain_m = -expm1(-t_s / p[T_UM])
    cdef double mean_p = p[T_UP] * gain_p
    cdef double mean_m = p[T_UM] * gain_m
    for i in range(NX * NX):
        a[i] = 0.0
    for i in range(NX * NY):
        b[i] = 0.0
    a[0] = 1.0 - gain_p
    a[7] = 1.0 - gain_m
    a[12], a[13], a[14], a[16] = f_1 * mean_p, f_2 * mean_m, 1.0, -t_s / p[C_H]
    a[20], a[21], a[23] = t_s * f_3, 1.0 - t_s * p[D_V] / p[J_V], -t_s / p[J_V]
    a[28], a[35] = 1.0, 1.0
    b[0], b[3] = p[K_P] * gain_p, p[K_M] * gain_m
    # the angles' travel to k u within the step, into Δp
    b[4], b[5] = f_1 * p[K_P] * (t_s - mean_p), f_2 * p[K_M] * (t_s - mean_m)


cdef inline cnp.ndarray _matrix(object x, tuple shape, str what):
    return matrix(x, shape, f"observer kernel: {what}")


def model(f_1, f_2, f_3, double t_s, cnp.ndarray params not None):
    """A_ed and B_ed of eq. (36)-(38) for the SDC coefficients f_1, f_2, f_3 of eq. (37):
    (6, 6) and (6, 2) for floats and one parameter set; (B, 6, 6) and (B, 6, 2) for 1-D
    arrays of B (broadcast against each other and the sets)."""
    cdef cnp.ndarray sets = _matrix(params, (params.shape[0], N_FIELDS), "params")
    scalar = np.ndim(f_1) == 0 and np.ndim(f_2) == 0 and np.ndim(f_3) == 0 and len(sets) == 1
    c1, c2, c3 = coefficients((f_1, f_2, f_3), len(sets), "observer kernel")
    cdef Py_ssize_t n = len(c1), i, many = len(sets) > 1
    cdef cnp.ndarray a = new(3, n, NX, NX), b = new(3, n, NX, NY)
    for i in range(n):
        _model(data(c1)[i], data(c2)[i], data(c3)[i], t_s,
               data(sets) + (i if many else 0) * N_FIELDS, data(a) + i * NX * NX,
               data(b) + i * NX * NY)
    return (a[0], b[0]) if scalar else (a, b)


cdef class ObserverKernel:
    """B observers' memory and tick: x̂(k) (B, 6) and, between ``correct`` and ``predict``,
    the step's A_ed, B_ed, H and innovation. The dual Riccati equation is solved in the
    coordinates rigctl.control.observer.SdreObserver scales it to (``similarity`` S^-1 A S
    element-wise, ``c_scaled`` (T^-1 C_m S)', ``h_scale`` back to H and M) by the
    ``trackers`` of its DareTracker (or BatchDareTracker), cold at ``cold_tol``."""

    cdef double[:, ::1] params
    cdef double t_s, cold_tol
    cdef double sim[NX * NX]
    cdef double c_s[NX * NY]
    cdef double h_scale[NX * NY]
    cdef readonly Trackers trackers
    cdef readonly Py_ssize_t batch
    cdef cnp.ndarray _x_hat, _a_ed, _b_ed, _h, _innovation
    cdef bint _corrected  # a correction's step is kept for the prediction that ends the tick
    cdef object _scaling  # the constructor's arrays, for pickling

    def __init__(self, cnp.ndarray params not None, double t_s, similarity, c_scaled,
                 h_scale, Trackers trackers not None, double cold_tol, x_hat0):
        cdef Py_ssize_t i
        x0 = np.array(x_hat0, dtype=np.float64)
        if x0.ndim != 2 or x0.shape[1] != NX:
            raise ValueError(f"observer kernel: x̂0 has shape {x0.shape}, needs (B, {NX})")
        self.batch = x0.shape[0]
        sets = _matrix(params, (params.shape[0], N_FIELDS), "params")
        if len(sets) not in (1, self.batch):
            raise ValueError(f"observer kernel: {len(sets)} parameter sets for "
                             f"{self.batch} observers")
        if trackers.batch != self.batch or trackers.pr.n != NX or trackers.pr.m != NY:
            raise ValueError("observer kernel: its trackers are not of B 6-state, "
                             "2-output Riccati equations")
        self.params, self.t_s, self.cold_tol, self.trackers = sets, t_s, cold_tol, trackers
        sim = _matrix(similarity, (NX, NX), "similarity")
        c = _matrix(c_scaled, (NX, NY), "c_scaled")
        hs = _matrix(h_scale, (NX, NY), "h_scale")
        for i in range(NX * NX):
            self.sim[i] = data(sim)[i]
        for i in range(NX * NY):
            self.c_s[i], self.h_scale[i] = data(c)[i], data(hs)[i]
        self._scaling = (sim, c, hs)
        self._x_hat = x0
        self._a_ed, self._b_ed = new(3, self.batch, NX, NX), new(3, self.batch, NX, NY)
        self._h, self._innovation = new(3, self.batch, NX, NY), new(2, self.batch, NY, 0)

    def __reduce__(self):
        """Pickled (a campaign's tasks, copy.deepcopy) with its memory."""
        return (_rebuild, ((np.asarray(self.params), self.t_s, *self._scaling, self.trackers,
                            self.cold_tol, self._x_hat),
                           (self._a_ed, self._b_ed, self._h, self._innovation, self._corrected)))

    def __setstate__(self, state):
        *step, self._corrected = state
        self._a_ed, self._b_ed, self._h, self._innovation = (x.copy() for x in step)

    cdef int _in_order(self, bint correcting) except -1:
        """The tick's order: ``correct``, then ``predict`` with its step, then again (a
        failed correction leaves it to be made again)."""
        if correcting and self._corrected:
            raise RuntimeError("observer kernel: correct twice in a tick")
        if not correcting and not self._corrected:
            raise RuntimeError("observer kernel: predict without this tick's correct")
        return 0

    @property
    def x_hat(self):
        """x̂(k) (B, 6), the prediction: a new array every ``predict``, so a reference
        kept from a tick stays that tick's."""
        return self._x_hat

    @x_hat.setter
    def x_hat(self, value):
        self._x_hat = _matrix(np.array(value, dtype=np.float64), (self.batch, NX), "x̂").copy()

    cdef const double* _set(self, Py_ssize_t i) noexcept:
        return &self.params[0 if self.params.shape[0] == 1 else i, 0]

    cdef void _scaled(self, const double* a_ed, Problem* pr) noexcept:
        """The dual DARE (41) of A_ed in the scaled coordinates: A = (S^-1 A_ed S)', B = C_s."""
        cdef int r, c
        for r in range(NX):
            for c in range(NX):
                pr.a[r * NX + c] = a_ed[c * NX + r] * self.sim[c * NX + r]
        for r in range(NX * NY):
            pr.b[r] = self.c_s[r]

    cdef int _gains(self, Py_ssize_t i, const double* a_ed, double* h, double* m) except -1:
        """H and M (6×2) of member i for its A_ed, from its warm-started dual DARE (41)."""
        cdef Problem pr = self.trackers.pr
        cdef Iterate it
        cdef int r, c, steps = 0, status
        self._scaled(a_ed, &pr)
        status = self.trackers._track(i, &pr, self.cold_tol, _COLD_BOUND, &it, &steps)
        if status != WARM and status != DOUBLED:
            raise doubling_failure(status, steps, it.rel)
        for r in range(NX):
            for c in range(NY):  # H = S H_s T^-1: the dual's K' scaled back, M likewise
                h[r * NY + c] = it.k[c * NX + r] * self.h_scale[r * NY + c]
                m[r * NY + c] = it.g[c * NX + r] * self.h_scale[r * NY + c]
        return 0

    cdef int _correct(self, Py_ssize_t i, double dp, double omega_m, double f_1, double f_2,
                      double f_3, double* x_out) except -1:
        """Member i's x̂(k|k) = x̂(k) + M (y_m(k) - C_m x̂(k)) into ``x_out``, keeping the
        step's A_ed, B_ed, H and innovation for ``predict``."""
        cdef const double* x = data(self._x_hat) + i * NX
        cdef double* a = data(self._a_ed) + i * NX * NX
        cdef double* e = data(self._innovation) + i * NY
        cdef double m[NX * NY]
        cdef int r
        _model(f_1, f_2, f_3, self.t_s, self._set(i), a, data(self._b_ed) + i * NX * NY)
        self._gains(i, a, data(self._h) + i * NX * NY, m)
        e[0], e[1] = dp - x[DP], omega_m - x[OMEGA_M]
        for r in range(NX):
            x_out[r] = x[r] + (m[r * NY] * e[0] + m[r * NY + 1] * e[1])
        return 0

    cdef void _predict(self, Py_ssize_t i, double u_p, double u_m, double* x_next,
                       double* a_err) noexcept:
        """Member i's x̂(k+1) = A_ed x̂(k) + B_ed u(k) + H (y_m(k) - C_m x̂(k)) by eq. (39),
        with the leakage's known change λ (Δp̂(k+1) - Δp̂(k)) added to q̂_U (the module
        docstring of rigctl.control.observer), and A_ed - H C_m of the step."""
        cdef const double* x = data(self._x_hat) + i * NX
        cdef const double* a = data(self._a_ed) + i * NX * NX
        cdef const double* b = data(self._b_ed) + i * NX * NY
        cdef const double* h = data(self._h) + i * NX * NY
        cdef const double* e = data(self._innovation) + i * NY
        cdef int r, c
        cdef double v
        for r in range(NX):
            v = a[r * NX] * x[0]
            for c in range(1, NX):
                v += a[r * NX + c] * x[c]
            x_next[r] = (v + (b[r * NY] * u_p + b[r * NY + 1] * u_m)
                         + (h[r * NY] * e[0] + h[r * NY + 1] * e[1]))
        x_next[Q_U] += self._set(i)[LEAK] * (x_next[DP] - x[DP])
        for r in range(NX):
            for c in range(NX):  # C_m's rows pick Δp and ω_M (34)
                a_err[r * NX + c] = a[r * NX + c] - (h[r * NY] * (1.0 if c == DP else 0.0)
                                                     + h[r * NY + 1] * (1.0 if c == OMEGA_M else 0.0))

    def correct(self, dp, omega_m, f_1, f_2, f_3):
        """x̂(k|k) (B, 6) of every member from the measurements Δp, ω_M and the SDC
        coefficients of their predictions (floats or (B,) arrays each)."""
        cdef Py_ssize_t i, n = self.batch
        cols = columns((dp, omega_m, f_1, f_2, f_3), n)
        cdef double* y0 = data(cols[0])
        cdef double* y1 = data(cols[1])
        cdef double* c1 = data(cols[2])
        cdef double* c2 = data(cols[3])
        cdef double* c3 = data(cols[4])
        cdef cnp.ndarray out = new(2, n, NX, 0)
        self._in_order(True)
        for i in range(n):
            self._correct(i, y0[i], y1[i], c1[i], c2[i], c3[i], data(out) + i * NX)
        self.trackers.started = self._corrected = True
        return out

    def correct_one(self, double dp, double omega_m, double f_1, double f_2, double f_3):
        """``correct`` for one observer: (x̂(k|k) (6,), H (6, 2))."""
        if self.batch != 1:
            raise ValueError(f"observer kernel: correct_one on {self.batch} observers")
        cdef cnp.ndarray out = new(1, NX, 0, 0)
        self._in_order(True)
        self._correct(0, dp, omega_m, f_1, f_2, f_3, data(out))
        self.trackers.started = self._corrected = True
        return out, self._h[0].copy()

    def predict(self, u_p, u_m):
        """Every member's x̂(k+1) from its command u_P, u_M (floats or (B,) arrays), after
        ``correct``; returns A_ed - H C_m (B, 6, 6)."""
        cdef Py_ssize_t i, n = self.batch
        cu = columns((u_p, u_m), n)
        cdef double* up = data(cu[0])
        cdef double* um = data(cu[1])
        cdef cnp.ndarray x_next = new(2, n, NX, 0), a_err = new(3, n, NX, NX)
        self._in_order(False)
        for i in range(n):
            self._predict(i, up[i], um[i], data(x_next) + i * NX, data(a_err) + i * NX * NX)
        self._x_hat, self._corrected = x_next, False
        return a_err

    def predict_one(self, double u_p, double u_m):
        """``predict`` for one observer: A_ed - H C_m (6, 6)."""
        if self.batch != 1:
            raise ValueError(f"observer kernel: predict_one on {self.batch} observers")
        cdef cnp.ndarray x_next = new(2, 1, NX, 0), a_err = new(2, NX, NX, 0)
        self._in_order(False)
        self._predict(0, u_p, u_m, data(x_next), data(a_err))
        self._x_hat, self._corrected = x_next, False
        return a_err

    def riccati_problem(self, double f_1, double f_2, double f_3):
        """(A, B) of the dual DARE (41), scaled, that the one observer's ``correct`` with
        these SDC coefficients solves: for checks of its solution and the compute bench."""
        cdef Problem pr
        cdef double a_ed[NX * NX]
        cdef double b_ed[NX * NY]
        cdef int i
        _model(f_1, f_2, f_3, self.t_s, self._set(0), a_ed, b_ed)
        self._scaled(a_ed, &pr)
        a, b = new(2, NX, NX, 0), new(2, NX, NY, 0)
        for i in range(NX * NX):
            data(a)[i] = pr.a[i]
        for i in range(NX * NY):
            data(b)[i] = pr.b[i]
        return a, b

    def gains(self, a_ed):
        """H of eq. (42) and the filter gain M (6, 2) for ``a_ed`` (6, 6), from the
        warm-started dual DARE (41) of the one observer (its tracker moves on)."""
        if self.batch != 1:
            raise ValueError(f"observer kernel: gains on {self.batch} observers")
        cdef cnp.ndarray a = _matrix(a_ed, (NX, NX), "A_ed")
        cdef cnp.ndarray h = new(2, NX, NY, 0), m = new(2, NX, NY, 0)
        self._gains(0, data(a), data(h), data(m))
        self.trackers.started = True
        return h, m


def _rebuild(args, state):
    kernel = ObserverKernel(*args)
    kernel.__setstate__(state)
    return kernel
