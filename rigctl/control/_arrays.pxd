# The array handling the compiled ticks share (rigctl/control/_observer.pyx, _feedback.pyx),
# inlined into each: float64 arrays in and out, checked with the kernel's name for errors.

cimport numpy as cnp


cdef inline double* data(cnp.ndarray x) noexcept:
    return <double*>cnp.PyArray_DATA(x)


cdef inline cnp.ndarray new(int nd, Py_ssize_t d0, Py_ssize_t d1, Py_ssize_t d2):
    """A new C-contiguous float64 array of ``nd`` dimensions, the first of (d0, d1, d2)."""
    cdef cnp.npy_intp dims[3]
    dims[0], dims[1], dims[2] = d0, d1, d2
    return cnp.PyArray_EMPTY(nd, dims, cnp.NPY_DOUBLE, 0)


cdef inline cnp.ndarray matrix(object x, tuple shape, str what):
    """``x`` as a C-contiguous float64 array of ``shape``, or ValueError naming ``what``."""
    import numpy
    cdef cnp.ndarray out = numpy.ascontiguousarray(x, dtype=numpy.float64)
    if (<object>out).shape != shape:
        raise ValueError(f"{what} has shape {(<object>out).shape}, needs {shape}")
    return out


cdef inline list columns(tuple values, Py_ssize_t n):
    """Each of ``values`` (a float, or an array of n) as a C-contiguous float64 array (n,)."""
    import numpy
    return [numpy.ascontiguousarray(numpy.broadcast_to(numpy.asarray(v, dtype=numpy.float64),
                                                       (n,))) for v in values]


cdef inline list coefficients(tuple values, Py_ssize_t sets, str kernel):
    """The SDC coefficients ``values`` (floats or 1-D arrays) broadcast against each other
    and ``sets`` parameter sets, as C-contiguous float64 arrays of one length; ValueError
    naming the ``kernel`` where they cannot be."""
    import numpy
    arrays = [numpy.atleast_1d(numpy.asarray(v, dtype=numpy.float64)) for v in values]
    try:
        cols = numpy.broadcast_arrays(*arrays, numpy.zeros(sets))
    except ValueError as err:
        raise ValueError(f"{kernel}: coefficients and parameter sets of different "
                         f"lengths") from err
    if cols[0].ndim != 1:
        raise ValueError(f"{kernel}: the coefficients must be floats or 1-D arrays")
    return [numpy.ascontiguousarray(c) for c in cols[:-1]]
