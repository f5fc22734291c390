"""Offline analysis of a parameter and weight set: the complete loop linearised over the
envelope and plant mismatch (full_loop.py), and stability certificates (eq. 26, Figs. 4-5).

Nothing here runs on the control path; it may use scipy, cvxpy and matplotlib (the
``verify`` extra), imported inside the functions that need them.
"""
