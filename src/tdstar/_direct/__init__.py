"""The direct method: the paper's discrete problem on D_d^(2) (section 6), solved by
an SQP iteration over a block-tridiagonal KKT system, whose factorisation is a module
of its own. `solve` calls it for a seed when it is given no guess.
"""
