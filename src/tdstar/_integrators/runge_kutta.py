"""Explicit Runge-Kutta methods with fixed steps, from diffrax's Butcher tableaux."""

import functools as ft
from typing import ClassVar

import diffrax as dfx
import equinox as eqx
import jax.numpy as jnp

from .._core.checks import check_int
from .._core.results import RESULTS
from .base import AbstractFixedStep


@ft.cache
def _stages(solver_type: type):
    """`(c, a, b)` of a diffrax solver class's tableau, as Python floats, for the
    stages that matter (cached per class: the tableau is a class attribute).

    diffrax stores `c` without the leading 0 and the strictly lower triangle of `A`
    row by row. Stages that neither enter `b` nor any stage that does (the extra
    stages of an FSAL method or of its dense output) are dropped: they cost vector
    field evaluations and contribute nothing to a fixed step.
    """
    tableau = solver_type.tableau
    s = len(tableau.b_sol)
    c = [0.0] + [float(x) for x in tableau.c]
    a = [[]] + [[float(x) for x in row] for row in tableau.a_lower]
    b = [float(x) for x in tableau.b_sol]
    needed = [bi != 0.0 for bi in b]
    for i in reversed(range(s)):
        if needed[i]:
            for j, aij in enumerate(a[i]):
                if aij != 0.0:
                    needed[j] = True
    keep = [i for i in range(s) if needed[i]]
    index = {old: new for new, old in enumerate(keep)}
    return (
        tuple(c[i] for i in keep),
        tuple(
            tuple((index[j], aij) for j, aij in enumerate(a[i]) if aij != 0.0)
            for i in keep
        ),
        tuple((index[i], b[i]) for i in keep if b[i] != 0.0),
    )


class RungeKutta(AbstractFixedStep):
    """An explicit Runge-Kutta method with uniform steps, in a plain `lax.scan`.

    Its derivative is ordinary forward-mode autodiff through the steps: no linear
    solves (unlike the implicit Gauss-Legendre methods, whose exact derivative needs a
    dense solve per step), which makes a flow with its Jacobian several times cheaper
    at the same accuracy on short horizons. Not symplectic: over long horizons its
    energy error drifts (`examples/long_time_energy.py`); use `GaussLegendre` there.

    **Arguments:**

    - `solver`: a diffrax explicit Runge-Kutta solver whose tableau is used, e.g.
        `diffrax.Dopri8()` (DOP853, order 8, the default), `diffrax.Tsit5()` (order
        5), `diffrax.Dopri5()`, `diffrax.Bosh3()`, `diffrax.Heun()`; its step-size
        control and interpolation are not used.

    Stage combinations are written as sums of scaled vectors with the tableau's
    non-zero coefficients only, which XLA fuses into a few kernels per step.

    **Raises:** `ValueError` if `solver` is not an explicit diffrax Runge-Kutta solver.
    """

    solver: dfx.AbstractERK = eqx.field(static=True, default_factory=dfx.Dopri8)
    # Explicit with fixed steps: the same work in every lane (`AbstractIntegrator`).
    lockstep: ClassVar[bool] = True

    def __check_init__(self):
        if not isinstance(self.solver, dfx.AbstractERK) or not isinstance(
            getattr(self.solver, "tableau", None), dfx.ButcherTableau
        ):
            raise ValueError(
                "`solver` must be an explicit diffrax Runge-Kutta solver with one "
                "Butcher tableau, such as `diffrax.Dopri8()` or `diffrax.Tsit5()`; got "
                f"{type(self.solver).__name__}."
            )

    @property
    def order(self) -> int:  # pyright: ignore[reportIncompatibleVariableOverride]
        return check_int("order", self.solver.order(None))

    def step(self, hamiltonian, t, z, h, args, state, integrand=None):
        c, a, b = _stages(type(self.solver))
        ks, zs = [], []
        for ci, row in zip(c, a):
            zs.append(z if not row else z + h * _combination(row, ks))
            ks.append(hamiltonian.vector_field(t + ci * h, zs[-1], args))
        z_next = z + h * _combination(b, ks)
        if integrand is None:
            quad = jnp.zeros((), z.dtype)
        else:
            # The method applied to the augmented component c' = integrand(t, z): the
            # same weights on the stage states (same order).
            quad = h * _combination(
                b, {i: integrand(t + c[i] * h, zs[i]) for i, _ in b})
        return z_next, RESULTS.successful, quad, state


def _combination(coefficients, values):
    """`sum_j a_j values[j]` over the `(j, a_j)` in `coefficients`, the numbers `a_j`
    constants of the tableau.

    The step `h` multiplies the sum, not each coefficient: with `(h a_j) k_j` the
    products `h a_j`, the same in every step, were hoisted out of the loop by XLA as
    one small kernel each (68 for DOP853, per flow call, as many as a step's own), and
    with the coefficients constant the sum is one fused expression.
    """
    total = None
    for j, aj in coefficients:
        term = aj * values[j]
        total = term if total is None else total + term
    return total
