"""The paper's three systems as problems (sections 3.1 to 3.3), built from mechanics.

Their Hamiltonians are those written out by hand in `tdstar._model.hamiltonian`
(`tdstar.cvt`, `tdstar.chaplygin_sleigh`, `tdstar.chaplygin_obstacle`), which the
tests compare them with.
"""

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array

from .nonholonomic import NonholonomicSystem
from .problem import OptimalControlProblem


# ---------------------------------------------------------------------------------
# The paper's three systems as problems (sections 3.1 to 3.3). Parameters are array
# fields of the modules, so that they are traced and a new value does not recompile.
# ---------------------------------------------------------------------------------


def _param(x) -> Array:
    return jnp.asarray(x, dtype=float)


class _DiagonalMetric(eqx.Module):
    """A constant diagonal metric `diag(entries)`."""

    entries: Array = eqx.field(converter=_param)

    def __call__(self, q, args):
        return jnp.diag(self.entries)


class _CVTFrame(eqx.Module):
    """Section 3.1: `X1 = (1/m) d/dx`, `X2 = (1 - x) d/dtheta1 + x d/dtheta2`."""

    m: Array = eqx.field(converter=_param)

    def __call__(self, q, args):
        x = q[2]
        zero = jnp.zeros_like(x)
        X1 = jnp.stack([zero, zero, 1 / self.m + zero])
        X2 = jnp.stack([1 - x, x, zero])
        return jnp.stack([X1, X2], axis=1)


class _SleighFrame(eqx.Module):
    """Section 3.2: `X1 = (1/J) d/dtheta`, `X2 = (cos/m) d/dx + (sin/m) d/dy`."""

    m: Array = eqx.field(converter=_param)
    J: Array = eqx.field(converter=_param)

    def __call__(self, q, args):
        th = q[2]
        zero = jnp.zeros_like(th)
        X1 = jnp.stack([zero, zero, 1 / self.J + zero])
        X2 = jnp.stack([jnp.cos(th) / self.m, jnp.sin(th) / self.m, zero])
        return jnp.stack([X1, X2], axis=1)


def _effort(q, y, u, args):
    """The paper's cost `(u1^2 + u2^2) / 2`."""
    return 0.5 * jnp.sum(u**2)


class _ObstacleCost(eqx.Module):
    """Section 3.3: `(u1^2 + u2^2) / 2` plus the navigation function `kappa / (2 r^2)`,
    `r^2 = (x - x_C)^2 + (y - y_C)^2`, with `kappa` from `args={"kappa": value}`."""

    centre: Array = eqx.field(converter=_param)

    def __call__(self, q, y, u, args):
        if not isinstance(args, dict) or "kappa" not in args:
            raise ValueError(
                "The obstacle problem takes its strength through `args`: pass "
                f"`args={{'kappa': value}}`; got {args!r}."
            )
        r2 = (q[0] - self.centre[0]) ** 2 + (q[1] - self.centre[1]) ** 2
        return 0.5 * jnp.sum(u**2) + args["kappa"] / (2 * r2)


def _sleigh_system(m, J, b) -> NonholonomicSystem:
    # The reading of section 3.2's print that tdstar implements (module docstring):
    # the metric diag(m, m, b J), the printed diag(m, m, J) at b = 1.
    m, J, b = _param(m), _param(J), _param(b)
    return NonholonomicSystem(
        _DiagonalMetric(jnp.stack([m, m, b * J])), _SleighFrame(m, J), nq=3, ny=2
    )


def cvt_problem(
    J1: float = 1.0, J2: float = 1.0, m: float = 1.0
) -> OptimalControlProblem:
    """The continuously variable transmission (paper, sections 3.1 and 4.5), built from
    its mechanics: `q = (theta1, theta2, x)`, the metric `diag(J1, J2, m)`, the frame
    `X1 = (1/m) d/dx`, `X2 = (1 - x) d/dtheta1 + x d/dtheta2`, force controls and the
    cost `(u1^2 + u2^2) / 2`. Its `.hamiltonian()` is `tdstar.cvt(J1, J2, m)`; the
    model needs `0 < x < 1`.

    **Returns:** a `tdstar.OptimalControlProblem` (`nq = 3`, `ny = 2`).
    """
    J1, J2, m = _param(J1), _param(J2), _param(m)
    system = NonholonomicSystem(
        _DiagonalMetric(jnp.stack([J1, J2, m])), _CVTFrame(m), nq=3, ny=2
    )
    return OptimalControlProblem(system, _effort, quadratic=True)


def chaplygin_sleigh_problem(
    m: float = 1.0, J: float = 1.0, b: float = 0.1
) -> OptimalControlProblem:
    """The Chaplygin sleigh (paper, sections 3.2 and 4.6), built from its mechanics:
    `q = (x, y, theta)`, the metric `diag(m, m, b J)` (the reading of the print that
    gives its restricted Lagrangian; see the module docstring), the frame
    `X1 = (1/J) d/dtheta`, `X2 = (cos/m) d/dx + (sin/m) d/dy`, force controls and
    the cost `(u1^2 + u2^2) / 2`. Its `.hamiltonian()` is
    `tdstar.chaplygin_sleigh(m, J, b)`.

    **Returns:** a `tdstar.OptimalControlProblem` (`nq = 3`, `ny = 2`).
    """
    return OptimalControlProblem(_sleigh_system(m, J, b), _effort, quadratic=True)


def chaplygin_obstacle_problem(
    m: float = 1.0,
    J: float = 1.0,
    b: float = 0.1,
    x_C: float = 0.5,
    y_C: float = 0.5,
) -> OptimalControlProblem:
    """The Chaplygin sleigh avoiding a circular obstacle centred at `(x_C, y_C)`
    (paper, section 3.3 and the end of section 4.6): the sleigh of
    `chaplygin_sleigh_problem` with the cost `(u1^2 + u2^2) / 2 + kappa / (2 r^2)`,
    `r^2 = (x - x_C)^2 + (y - y_C)^2`, the strength through `args={"kappa": value}`.
    Its `.hamiltonian()` is `tdstar.chaplygin_obstacle(m, J, b, x_C, y_C)`.

    **Returns:** a `tdstar.OptimalControlProblem` (`nq = 3`, `ny = 2`).
    """
    cost = _ObstacleCost(jnp.stack([_param(x_C), _param(y_C)]))
    return OptimalControlProblem(_sleigh_system(m, J, b), cost, quadratic=True)
