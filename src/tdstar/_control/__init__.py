"""The control layer: a converged extremal turned into a controller (the
neighbouring-extremal feedback along it) and the closed-loop simulation of a
problem's controlled system under any controller.
"""
