"""tdstar's integrators, one file each over a shared base (as diffrax's `_solver/`).

`base.py` holds the interface every caller uses (`AbstractIntegrator.segment` and
`.states`) and its fixed-step implementation; `implicit.py` the one implicit stage
solver that the symplectic methods share; then one small file per method.
"""
