# cython: language_level=3, boundscheck=False, wraparound=False
"""numpy arrays from the nested tuples of plain floats the scalar laws write their matrices
as (rigctl.control.sdc: FLOATS.array, for observer_model and design_model).

Why compiled: numpy's ``np.array`` on a tuple of tuples inspects every entry's type and
nesting first; the six matrices and vectors of a tick (6×6 and 6×2 of eq. 38, 3×3 and
three vectors of eq. 15 and 22) took 10.4 µs of the tick so, 0.7-4.0 µs each (session 20).
Here each entry is read once as a double (ints and numpy floats too).
"""

cimport numpy as cnp

cnp.import_array()


def array(entries, lead=()):
    """The vector (a tuple of numbers) or matrix (a tuple of equal tuples of numbers)
    ``entries`` as a new float64 array; ``lead`` is the batch form's and is unused here.
    ValueError for rows of unequal length, TypeError for an entry that is no number."""
    cdef Py_ssize_t rows = len(entries), cols, i, j
    cdef cnp.npy_intp dims[2]
    cdef cnp.ndarray out
    cdef double* d
    if rows and isinstance(entries[0], tuple):
        cols = len(entries[0])
        dims[0], dims[1] = rows, cols
        out = cnp.PyArray_EMPTY(2, dims, cnp.NPY_FLOAT64, 0)
        d = <double*>cnp.PyArray_DATA(out)
        for i in range(rows):
            row = entries[i]
            if len(row) != cols:
                raise ValueError(f"matrix row {i} has {len(row)} entries, row 0 {cols}")
            for j in range(cols):
                d[i * cols + j] = row[j]
        return out
    dims[0] = rows
    out = cnp.PyArray_EMPTY(1, dims, cnp.NPY_FLOAT64, 0)
    d = <double*>cnp.PyArray_DATA(out)
    for i in range(rows):
        d[i] = entries[i]
    return out
