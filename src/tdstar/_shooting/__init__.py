"""The shooting layer: `solve` (the multiple-shooting residual of the segment flows and
an optimistix root finder), multi-arc shooting for bang and boundary arcs, the
continuation Newton, the solve of one point from given unknowns that sweeps repeat,
and what is read off a solution through the same shooting unknowns: its Jacobi
fields and conjugate points (which `solve(..., check_second_order=True)` runs) and
its implicit derivative with respect to `args`.
"""
