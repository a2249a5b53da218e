"""Second-order analysis of an extremal: the Jacobi fields along a `Solution` and its
conjugate points. It sits below shooting because `solve(..., check_second_order=True)`
runs the same analysis on the converged extremal.
"""
