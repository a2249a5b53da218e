"""The model layer: the `Hamiltonian` on T*D (a user's `H`, or one built by
`OptimalControlProblem` from a `NonholonomicSystem` and a cost), bounds on the
controls, and the paper's systems.
"""
