"""The shooting layer: `solve` (the multiple-shooting residual of the segment flows and
an optimistix root finder), multi-arc shooting for bang and boundary arcs, the
continuation Newton, the solve of one point from given unknowns that sweeps repeat,
and the implicit derivative of a solution with respect to its `args`.
"""
