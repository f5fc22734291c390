# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True
# cython: initializedcheck=False
"""The SDRE PI design's tick compiled (rigctl.control.sdre_pi, rigctl.control.disturbance):
the Euler design model of eq. (15), (19), (21) from its SDC coefficients, the gain k_w of
eq. (24) from the DARE (23) solved by the Riccati kernel's tracker (or a fixed gain), the
compensation coefficients (k_V1, k_V0) of eq. (30)-(31) and A_wd - b_wd k_w' for eq. (26),
for one controller or a batch whose members are each solved or fixed, compensated or not.

Why compiled: in numpy and plain floats the design model, the scaled solve and the
compensation were about 20 calls and 25 µs of the scalar tick's ~80 (paper scenario,
session 21, the machine's slow state), the 3-state solve itself a few of them. Why one
text for one and a batch: a batch member runs the C of its own controller, so it gets its
bits by construction. The SDC coefficients f (eq. 16) and f_c come in computed (by
rigctl.control.sdc, the one text of them).
"""

cimport numpy as cnp

from rigctl.control._arrays cimport coefficients, columns, data, matrix, new
from rigctl.control._riccati cimport DOUBLED, WARM, Iterate, Problem, Trackers

import numpy as np

from rigctl.control.dare import RESIDUAL_BOUND, doubling_failure
from rigctl.params import packed

cnp.import_array()

cdef double _COLD_BOUND = RESIDUAL_BOUND  # a cold solution's residual at most, as dare's

# The parameters the design model reads, in the order of their slots in a packed set.
FIELDS = ("t_up_s", "k_p_per_v", "c_h_m3_per_pa")

cdef enum:
    T_UP, K_P, C_H, N_FIELDS

cdef enum:
    NW = 3  # [α_P, Δp, w]


def pack(rig):
    """The fields of ``rig`` (floats or 1-D arrays of one length) as the kernel's
    parameter sets: float64 (sets, len(FIELDS))."""
    return packed(rig, FIELDS, "design")


cdef void _design(double f_1, double f_c, double t_s, const double* p, double* a_wd,
                  double* b_wd, double* e_d, double* c) noexcept nogil:
    """A_wd = I + T_s A_w (3×3, row-major) and b_wd = T_s b_w of eq. (19), (21), with
    e_d = T_s e and c = [0, f_c] of eq. (15); A_d and b_d are A_wd's and b_wd's first two
    rows and columns."""
    a_wd[0], a_wd[1], a_wd[2] = 1.0 - t_s / p[T_UP], 0.0, 0.0
    a_wd[3], a_wd[4], a_wd[5] = t_s * f_1, 1.0, 0.0
    a_wd[6], a_wd[7], a_wd[8] = 0.0, -t_s * f_c, 1.0  # -T_s c'
    b_wd[0], b_wd[1], b_wd[2] = t_s * p[K_P] / p[T_UP], 0.0, 0.0
    e_d[0], e_d[1] = 0.0, t_s / p[C_H]
    c[0], c[1] = 0.0, f_c


cdef void _compensation(double a00, double a01, double a10, double a11, double b0, double b1,
                        double e0, double e1, double c0, double c1, double k0, double k1,
                        double* kv) noexcept nogil:
    """(k_V1, k_V0) of eq. (30)-(31) for A_c = A_d - b_d k' of eq. (27), in the 2×2 algebra
    rigctl.control.disturbance derives: k_V1 = -c'e_d / n_b, k_V0 = -c'(A_c - tr(A_c) I) e_d
    / n_b, n_b = c'(A_c - tr(A_c) I) b_d."""
    cdef double ac00 = a00 - b0 * k0, ac01 = a01 - b0 * k1
    cdef double ac10 = a10 - b1 * k0, ac11 = a11 - b1 * k1
    cdef double trace = ac00 + ac11
    # c'(A_c - tr(A_c) I)
    cdef double s0 = c0 * ac00 + c1 * ac10 - trace * c0
    cdef double s1 = c0 * ac01 + c1 * ac11 - trace * c1
    cdef double n_b = s0 * b0 + s1 * b1
    kv[0] = -(c0 * e0 + c1 * e1) / n_b
    kv[1] = -(s0 * e0 + s1 * e1) / n_b


cdef inline cnp.ndarray _matrix(object x, tuple shape, str what):
    return matrix(x, shape, f"design kernel: {what}")


cdef cnp.ndarray _sets(object params):
    cdef cnp.ndarray p = np.ascontiguousarray(params, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != N_FIELDS or p.shape[0] < 1:
        raise ValueError(f"design kernel: params has shape {(<object>p).shape}, needs "
                         f"(sets, {N_FIELDS})")
    return p


def design(f_1, f_c, double t_s, params):
    """(A_wd, b_wd, e_d, c) of eq. (15)-(21) for the SDC coefficients f and f_c: (3, 3),
    (3,), (2,), (2,) for floats and one parameter set; with a leading B for 1-D arrays of B
    (broadcast against each other and the sets)."""
    cdef cnp.ndarray sets = _sets(params)
    scalar = np.ndim(f_1) == 0 and np.ndim(f_c) == 0 and len(sets) == 1
    c1, c2 = coefficients((f_1, f_c), len(sets), "design kernel")
    cdef Py_ssize_t n = len(c1), i, many = len(sets) > 1
    cdef cnp.ndarray a = new(3, n, NW, NW), b = new(2, n, NW, 0)
    cdef cnp.ndarray e = new(2, n, 2, 0), c = new(2, n, 2, 0)
    for i in range(n):
        _design(data(c1)[i], data(c2)[i], t_s, data(sets) + (i if many else 0) * N_FIELDS,
                data(a) + i * NW * NW, data(b) + i * NW, data(e) + i * 2, data(c) + i * 2)
    return (a[0], b[0], e[0], c[0]) if scalar else (a, b, e, c)


cdef class FeedbackKernel:
    """The design tick of B PI feedbacks of eq. (25): member i's gain solved by member
    ``solved[i]`` of ``trackers`` (a DareTracker's or BatchDareTracker's, cold at
    ``cold_tol``) in the Bryson-scaled coordinates (``similarity`` S^-1 A S element-wise,
    ``b_scale`` S^-1 dev_u, K = dev_u K_s S^-1), or, where ``solved[i]`` < 0, the fixed
    ``fixed[i]``."""

    cdef double t_s, cold_tol
    cdef double sim[NW * NW]
    cdef double b_scale[NW]
    cdef readonly object trackers  # Trackers, or None when no member is solved
    cdef Trackers _trackers
    cdef readonly Py_ssize_t batch
    cdef cnp.ndarray _solved, _fixed
    cdef object _scaling

    def __init__(self, double t_s, similarity, b_scale, trackers, double cold_tol, solved,
                 fixed):
        cdef Py_ssize_t i
        self.t_s, self.cold_tol = t_s, cold_tol
        self._solved = np.ascontiguousarray(solved, dtype=np.intp)
        self.batch = len(self._solved)
        if self._solved.ndim != 1 or self.batch < 1:
            raise ValueError("design kernel: solved must list one tracker index per member")
        self._fixed = _matrix(fixed, (self.batch, NW), "fixed")
        solved_members = int((self._solved >= 0).sum())
        if solved_members:
            if not isinstance(trackers, Trackers):
                raise ValueError("design kernel: solved members need their trackers")
            self._trackers = trackers
            if (self._trackers.pr.n != NW or self._trackers.pr.m != 1
                    or self._solved.max() >= self._trackers.batch):
                raise ValueError(f"design kernel: its trackers are not of the solved "
                                 f"members' 3-state, 1-input Riccati equations")
        self.trackers = trackers
        sim = _matrix(similarity, (NW, NW), "similarity")
        bs = _matrix(b_scale, (NW,), "b_scale")
        for i in range(NW * NW):
            self.sim[i] = data(sim)[i]
        for i in range(NW):
            self.b_scale[i] = data(bs)[i]
        self._scaling = (sim, bs)

    def __reduce__(self):
        """Pickled (a campaign's tasks, copy.deepcopy), the trackers shared as they are."""
        return (FeedbackKernel, (self.t_s, *self._scaling, self.trackers, self.cold_tol,
                                 self._solved, self._fixed))

    cdef void _scaled(self, const double* a_wd, const double* b_wd, Problem* pr) noexcept:
        """The DARE (23) of A_wd, b_wd in the scaled coordinates: S^-1 A_wd S, S^-1 b_wd dev_u."""
        cdef int r
        for r in range(NW * NW):
            pr.a[r] = a_wd[r] * self.sim[r]
        for r in range(NW):
            pr.b[r] = b_wd[r] * self.b_scale[r]

    cdef int _gain(self, Py_ssize_t j, const double* a_wd, const double* b_wd,
                   double* k_w) except -1:
        """k_w of eq. (24) by tracker member j for A_wd, b_wd (warm-started DARE (23))."""
        cdef Problem pr = self._trackers.pr
        cdef Iterate it
        cdef int r, steps = 0, status
        self._scaled(a_wd, b_wd, &pr)
        status = self._trackers._track(j, &pr, self.cold_tol, _COLD_BOUND, &it, &steps)
        if status != WARM and status != DOUBLED:
            raise doubling_failure(status, steps, it.rel)
        for r in range(NW):
            k_w[r] = it.k[r] * self.b_scale[r]
        return 0

    cdef int _tick(self, Py_ssize_t i, double f_1, double f_c, const double* p, bint compensated,
                   double* k_w, double* kv, double* a_cl) except -1:
        """Member i's gain, compensation coefficients (0 where not compensated) and
        A_wd - b_wd k_w'."""
        cdef double a_wd[NW * NW]
        cdef double b_wd[NW]
        cdef double e_d[2]
        cdef double c[2]
        cdef Py_ssize_t j = (<Py_ssize_t*>cnp.PyArray_DATA(self._solved))[i]
        cdef int r, col
        _design(f_1, f_c, self.t_s, p, a_wd, b_wd, e_d, c)
        if j >= 0:
            self._gain(j, a_wd, b_wd, k_w)
        else:
            for r in range(NW):
                k_w[r] = data(self._fixed)[i * NW + r]
        if compensated:
            _compensation(a_wd[0], a_wd[1], a_wd[3], a_wd[4], b_wd[0], b_wd[1], e_d[0], e_d[1],
                          c[0], c[1], k_w[0], k_w[1], kv)
        else:
            kv[0], kv[1] = 0.0, 0.0
        for r in range(NW):
            for col in range(NW):
                a_cl[r * NW + col] = a_wd[r * NW + col] - b_wd[r] * k_w[col]
        return 0

    cdef void _started(self) noexcept:
        if self._trackers is not None:
            self._trackers.started = True

    def tick_one(self, double f_1, double f_c, params, bint compensated):
        """The one member's (k_w (3,), k_V1, k_V0, A_wd - b_wd k_w' (3, 3)) for the SDC
        coefficients f, f_c on the design parameters ``params`` (one packed set)."""
        if self.batch != 1:
            raise ValueError(f"design kernel: tick_one on {self.batch} members")
        cdef double[:, ::1] p = params
        if p.shape[1] != N_FIELDS:
            raise ValueError(f"design kernel: params has {p.shape[1]} fields, needs {N_FIELDS}")
        cdef cnp.ndarray k_w = new(1, NW, 0, 0), a_cl = new(2, NW, NW, 0)
        cdef double kv[2]
        self._tick(0, f_1, f_c, &p[0, 0], compensated, data(k_w), kv, data(a_cl))
        self._started()
        return k_w, kv[0], kv[1], a_cl

    def tick(self, f_1, f_c, params, compensated):
        """Every member's (k_w (B, 3), k_V1 (B,), k_V0 (B,), A_wd - b_wd k_w' (B, 3, 3)) for
        their coefficients (floats or (B,) arrays), parameter sets (one, or B) and
        ``compensated`` (B,) flags."""
        cdef Py_ssize_t i, n = self.batch
        cdef cnp.ndarray sets = _sets(params)
        if len(sets) not in (1, n):
            raise ValueError(f"design kernel: {len(sets)} parameter sets for {n} members")
        cols = columns((f_1, f_c), n)
        flags = np.ascontiguousarray(np.broadcast_to(np.asarray(compensated, dtype=np.uint8),
                                                     (n,)))
        cdef double* c1 = data(cols[0])
        cdef double* c2 = data(cols[1])
        cdef unsigned char* comp = <unsigned char*>cnp.PyArray_DATA(flags)
        cdef Py_ssize_t many = len(sets) > 1
        cdef cnp.ndarray k_w = new(2, n, NW, 0), a_cl = new(3, n, NW, NW)
        cdef cnp.ndarray kv1 = new(1, n, 0, 0), kv0 = new(1, n, 0, 0)
        cdef double kv[2]
        for i in range(n):
            self._tick(i, c1[i], c2[i], data(sets) + (i if many else 0) * N_FIELDS, comp[i],
                       data(k_w) + i * NW, kv, data(a_cl) + i * NW * NW)
            data(kv1)[i], data(kv0)[i] = kv[0], kv[1]
        self._started()
        return k_w, kv1, kv0, a_cl

    def riccati_problem(self, double f_1, double f_c, params):
        """(A, B) of the scaled DARE (23) that ``tick_one`` with these arguments solves, for
        checks of its solution and the compute bench; changes nothing."""
        cdef double[:, ::1] p = params
        cdef Problem pr
        cdef double a_wd[NW * NW]
        cdef double b_wd[NW]
        cdef double e_d[2]
        cdef double c[2]
        cdef int i
        _design(f_1, f_c, self.t_s, &p[0, 0], a_wd, b_wd, e_d, c)
        self._scaled(a_wd, b_wd, &pr)
        a, b = new(2, NW, NW, 0), new(2, NW, 1, 0)
        for i in range(NW * NW):
            data(a)[i] = pr.a[i]
        for i in range(NW):
            data(b)[i] = pr.b[i]
        return a, b

    def gain(self, a_wd, b_wd):
        """k_w (3,) of eq. (24) for one member's A_wd (3, 3) and b_wd (3,): its tracker's
        warm-started solve (which moves on), or its fixed gain."""
        if self.batch != 1:
            raise ValueError(f"design kernel: gain on {self.batch} members")
        cdef cnp.ndarray a = _matrix(a_wd, (NW, NW), "A_wd"), b = _matrix(b_wd, (NW,), "b_wd")
        cdef cnp.ndarray k_w = new(1, NW, 0, 0)
        cdef Py_ssize_t j = (<Py_ssize_t*>cnp.PyArray_DATA(self._solved))[0]
        cdef int r
        if j >= 0:
            self._gain(j, data(a), data(b), data(k_w))
            self._started()
        else:
            for r in range(NW):
                data(k_w)[r] = data(self._fixed)[r]
        return k_w
