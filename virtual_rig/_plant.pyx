# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True
# cython: initializedcheck=False
"""The virtual plant's equations compiled: eq. (9) with the disturbances of eq. (43) and
its RK4 step (virtual_rig.plant says why RK4 at 10 ms), for one plant or a batch.

Why compiled: in Python a 50 ms step was 21 evaluations of eq. (9) on tuples of floats,
32 µs of rigctl sim's 145 per tick (paper scenario, session 20). Why one text for floats
and arrays: a batch member (rigctl sim's batch, rigctl identify's fit) runs the C of a
single plant, so it gets that plant's bits by construction, with libm's sin, tan and tanh,
the functions Python's math module calls.

The state is x = [α_P, α_M, Δp, ω_M]. A function given floats and a plant of one
parameter set returns floats; given arrays (1-D, broadcast against each other and the
parameter sets) it returns float64 arrays of that length.
"""

cimport numpy as cnp
from libc.math cimport ceil, isfinite, sin, tan, tanh

import numpy as np

from rigctl.params import packed

cnp.import_array()

# The parameters the plant reads, in the order of their slots in a packed set.
FIELDS = (
    "k_p_per_v", "t_up_s", "k_m_per_v", "t_um_s", "v_p_m3_per_rad", "alpha_p_max_rad",
    "v_m_m3_per_rad", "alpha_m_max_rad", "c_h_m3_per_pa", "d_v_nm_s_per_rad", "j_v_kg_m2",
    "leak_m3_per_s_pa", "coulomb_nm", "coulomb_omega_rad_per_s", "tau_u_inertia_ratio",
    "eps_m",
)

cdef enum:
    K_P, T_UP, K_M, T_UM, V_P, A_PMAX, V_M, A_MMAX, C_H, D_V, J_V, LEAK, COULOMB, \
        COULOMB_OMEGA, TAU_RATIO, EPS_M, N_FIELDS


cdef inline double _clip(double v, double lo, double hi) noexcept nogil:
    # min(max(v, lo), hi) as Python evaluates it: a NaN stays NaN
    v = lo if lo > v else v
    return hi if hi < v else v


cdef void _field(const double* x, double u_p, double u_m, double omega_p, double q_u,
                 double tau_u, const double* p, double* d) noexcept nogil:
    """Eq. (9), with the lag gains as in eq. (7) (docs/paper.md, slip 1: the pump lag uses
    k_P/T_uP with u_P, the motor lag k_M/T_uM with u_M)."""
    cdef double sin_m = sin(p[A_MMAX] * x[1])
    d[0] = (p[K_P] * u_p - x[0]) / p[T_UP]
    d[1] = (p[K_M] * u_m - x[1]) / p[T_UM]
    d[2] = (2.0 * p[V_P] * tan(p[A_PMAX] * x[0]) * omega_p
            - 2.0 * p[V_M] * sin_m * x[3] - q_u) / p[C_H]
    d[3] = (p[V_M] * sin_m * x[2] - p[D_V] * x[3] - tau_u) / p[J_V]


cdef inline double _leakage(const double* x, const double* p) noexcept nogil:
    """q_U of eq. (43): 1e-12 Δp in the paper, the coefficient being leak_m3_per_s_pa."""
    return p[LEAK] * x[2]


cdef inline double _friction(const double* x, const double* p) noexcept nogil:
    """The non-inertial part of τ_U in eq. (43): 7 tanh(ω_M / 0.1) N·m in the paper."""
    return p[COULOMB] * tanh(x[3] / p[COULOMB_OMEGA])


cdef void _derivative(const double* x, double u_p, double u_m, double omega_p,
                      const double* p, double* d) noexcept nogil:
    """Eq. (9) closed with eq. (43). τ_U = 0.1 J_V dω_M/dt + τ_f contains the
    acceleration itself, so it is solved algebraically, not lagged: eq. (9)'s last row
    with τ_U = τ_f, divided by (1 + 0.1)."""
    _field(x, u_p, u_m, omega_p, _leakage(x, p), _friction(x, p), p, d)
    d[3] = d[3] / (1.0 + p[TAU_RATIO])


cdef void _integrate(double* x, double u_p, double u_m, double omega_p, double dt,
                     const double* p, double max_substep_s) noexcept nogil:
    """x after dt with the inputs held (zero-order hold), in place: RK4 at fixed substeps
    of at most max_substep_s, the displacement units held at their mechanical stops
    (below eq. 7)."""
    cdef int n = <int>ceil(dt / max_substep_s - 1e-9)
    cdef int s, i
    cdef double h, g, half
    cdef double k1[4]
    cdef double k2[4]
    cdef double k3[4]
    cdef double k4[4]
    cdef double xt[4]
    if n < 1:
        n = 1
    h = dt / n
    g = h / 6.0
    half = 0.5 * h
    for s in range(n):
        _derivative(x, u_p, u_m, omega_p, p, k1)
        for i in range(4):
            xt[i] = x[i] + half * k1[i]
        _derivative(xt, u_p, u_m, omega_p, p, k2)
        for i in range(4):
            xt[i] = x[i] + half * k2[i]
        _derivative(xt, u_p, u_m, omega_p, p, k3)
        for i in range(4):
            xt[i] = x[i] + h * k3[i]
        _derivative(xt, u_p, u_m, omega_p, p, k4)
        for i in range(4):
            x[i] = x[i] + g * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
        x[0] = _clip(x[0], -1.0, 1.0)
        x[1] = _clip(x[1], p[EPS_M], 1.0)


cdef inline double _torque(const double* x, const double* p) noexcept nogil:
    """The motor's hydraulic torque V_M sin(α_Mmax α_M) Δp in state x."""
    return p[V_M] * sin(p[A_MMAX] * x[1]) * x[2]


cdef void _disturbances(const double* x, double omega_p, const double* p,
                        double* out) noexcept nogil:
    """The true (q_U, τ_U) of eq. (43) in state x."""
    cdef double d[4]
    # dω_M/dt does not depend on the servo inputs, so any held input will do
    _derivative(x, 0.0, 0.0, omega_p, p, d)
    out[0] = _leakage(x, p)
    out[1] = p[TAU_RATIO] * p[J_V] * d[3] + _friction(x, p)


cdef class PlantParams:
    """A plant's parameters packed for the kernel: one set (``size`` 1) or a batch, from
    a RigParams whose fields are floats or 1-D arrays of one length."""

    cdef double[:, ::1] slots  # (sets, N_FIELDS)

    def __init__(self, rig):
        self.slots = packed(rig, FIELDS, "plant")

    @property
    def size(self):
        """The parameter sets: 1 for one plant."""
        return self.slots.shape[0]

    def __reduce__(self):
        return _rebuild, (np.asarray(self.slots).copy(),)


def _rebuild(slots):
    cdef PlantParams p = PlantParams.__new__(PlantParams)
    p.slots = np.ascontiguousarray(slots, dtype=np.float64)
    return p


cdef PlantParams _packed(p):
    return p if isinstance(p, PlantParams) else PlantParams(p)


cdef tuple _with(x, tuple inputs):
    if len(x) != 4:
        raise ValueError(f"a plant state has 4 components [α_P, α_M, Δp, ω_M], not {len(x)}")
    return (*x, *inputs)


cdef bint _floats(tuple values):
    for v in values:
        if not isinstance(v, (float, int)):
            return False
    return True


cdef double[:, ::1] _columns(tuple values, PlantParams p):
    """The inputs as columns of one (batch, len(values)) array, broadcast against each
    other and the parameter sets."""
    arrays = [np.asarray(v, dtype=np.float64) for v in values]
    cdef Py_ssize_t size = p.slots.shape[0]
    sets = (size,) if size != 1 else ()
    try:
        shape = np.broadcast_shapes(*(a.shape for a in arrays), sets)
    except ValueError as e:
        raise ValueError(f"plant inputs of shapes {[a.shape for a in arrays]} for {size} "
                         f"parameter sets") from e
    if len(shape) > 1:
        raise ValueError(f"plant inputs must be floats or 1-D arrays, not of shape {shape}")
    n = shape[0] if shape else 1
    return np.ascontiguousarray(np.stack([np.broadcast_to(a, (n,)) for a in arrays], axis=-1))


cdef enum:
    OP_FIELD, OP_DERIVATIVE, OP_INTEGRATE, OP_TORQUE, OP_DISTURBANCES


cdef void _run(int op, const double* v, const double* p, double dt, double max_substep_s,
               double* out) noexcept nogil:
    """One of the functions below on one row of inputs v = [x, inputs...]."""
    cdef int i
    if op == OP_FIELD:
        _field(v, v[4], v[5], v[6], v[7], v[8], p, out)
    elif op == OP_DERIVATIVE:
        _derivative(v, v[4], v[5], v[6], p, out)
    elif op == OP_INTEGRATE:
        for i in range(4):
            out[i] = v[i]
        _integrate(out, v[4], v[5], v[6], dt, p, max_substep_s)
    elif op == OP_TORQUE:
        out[0] = _torque(v, p)
    else:
        _disturbances(v, v[4], p, out)


cdef object _apply(int op, int n_out, tuple values, p, double dt=0.0,
                   double max_substep_s=1.0):
    """``op`` on floats (a tuple of n_out floats, or a float) or on broadcast arrays (a
    tuple of n_out arrays, or an array)."""
    cdef PlantParams pp = _packed(p)
    cdef double v[9]
    cdef double o[4]
    cdef double[:, ::1] c
    cdef double[:, ::1] out
    cdef Py_ssize_t i, sets = pp.slots.shape[0]
    if sets == 1 and _floats(values):
        for i in range(len(values)):
            v[i] = values[i]
        _run(op, v, &pp.slots[0, 0], dt, max_substep_s, o)
        if n_out == 4:
            return o[0], o[1], o[2], o[3]
        if n_out == 2:
            return o[0], o[1]
        return o[0]
    c = _columns(values, pp)
    out = np.empty((c.shape[0], n_out))
    for i in range(c.shape[0]):
        _run(op, &c[i, 0], &pp.slots[i if sets != 1 else 0, 0], dt, max_substep_s,
             &out[i, 0])
    result = np.asarray(out).T.copy()
    return tuple(result) if n_out > 1 else result[0]


def vector_field(x, u_p, u_m, omega_p, q_u, tau_u, p):
    """Eq. (9) with the disturbances q_U, τ_U given: dx/dt."""
    return _apply(OP_FIELD, 4, _with(x, (u_p, u_m, omega_p, q_u, tau_u)), p)


def derivative(x, u_p, u_m, omega_p, p):
    """Eq. (9) closed with eq. (43): dx/dt."""
    return _apply(OP_DERIVATIVE, 4, _with(x, (u_p, u_m, omega_p)), p)


def integrate(x, u_p, u_m, omega_p, double dt, p, double max_substep_s):
    """x after dt with the inputs held; ValueError for a step that is not a finite
    time >= 0 or a substep that is not a finite time > 0."""
    if not (isfinite(dt) and dt >= 0.0):
        raise ValueError(f"plant step dt = {dt} s: not a finite time >= 0")
    if not (isfinite(max_substep_s) and max_substep_s > 0.0):
        raise ValueError(f"plant substep = {max_substep_s} s: not a finite time > 0")
    if dt / max_substep_s > 1e6:
        raise ValueError(f"plant step dt = {dt} s is over 1e6 substeps of {max_substep_s} s")
    return _apply(OP_INTEGRATE, 4, _with(x, (u_p, u_m, omega_p)), p, dt, max_substep_s)


def torque_nm(x, p):
    """The motor's hydraulic torque V_M sin(α_Mmax α_M) Δp in state x."""
    return _apply(OP_TORQUE, 1, _with(x, ()), p)


def disturbances(x, omega_p, p):
    """The true (q_U, τ_U) of eq. (43) in state x."""
    return _apply(OP_DISTURBANCES, 2, _with(x, (omega_p,)), p)
