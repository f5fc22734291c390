# The Riccati kernel's C interface (rigctl/control/_riccati.pyx), for the kernels that
# run its solves per member in their own loops (rigctl/control/_observer.pyx).

cimport numpy as cnp

cdef enum:
    N_MAX = 6  # states
    M_MAX = 2  # inputs (the observer's dual: outputs)
    U_MAX = 21  # the unknowns of a symmetric N_MAX × N_MAX X

cdef enum:
    DOUBLED = 0  # converged to a definite P within the bound
    SINGULAR = 1  # I + G H singular at the step
    ABOVE_BOUND = 2  # converged, its residual above the bound
    INDEFINITE = 3  # converged, P not positive definite
    DIVERGED = 4  # not finite, or no convergence within max_iter steps
    WARM = 5  # (Trackers._track) the warm start converged


cdef struct Problem:
    int n
    int m
    double a[N_MAX * N_MAX]  # row-major, n × n
    double b[N_MAX * M_MAX]  # n × m
    double q[N_MAX * N_MAX]
    double r[M_MAX * M_MAX]


cdef struct Iterate:
    double p[N_MAX * N_MAX]
    double k[M_MAX * N_MAX]  # (R + B'PB)^-1 B'PA, m × n
    double g[M_MAX * N_MAX]  # M = (R + B'PB)^-1 B'P, so K = M A
    double rel  # the relative residual of P


cdef class Trackers:
    cdef Problem pr
    cdef readonly Py_ssize_t batch
    cdef readonly bint started  # False until the first solve: no start to predict from
    cdef double tol, bound, q_min
    cdef int max_iter
    cdef cnp.ndarray q, r, a_last, k_last, jac, near_p, near_rho
    cdef readonly cnp.ndarray cold_solves  # (B,) int64: warm starts refused

    cdef void _predict(self, Py_ssize_t i, const double* a, double* k0) noexcept
    cdef void _first(self, Py_ssize_t i, const double* a) noexcept
    cdef int _member(self, Py_ssize_t i, const Problem* pr, const double* start, double* p_out,
                     double* k_out, double* g_out, double* rel) noexcept
    cdef void _accept(self, Py_ssize_t i, const double* p, const double* k, double rel) noexcept
    cdef int _track(self, Py_ssize_t i, const Problem* pr, double cold_tol, double cold_bound,
                    Iterate* it, int* steps) noexcept
