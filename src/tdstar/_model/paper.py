"""The paper's three systems: their Hamiltonians written out by hand, and the same
systems as problems built from their mechanics (sections 3.1 to 3.3 and 4.5).

The tests compare each built Hamiltonian with its hand-written twin
(`tdstar.cvt` with `tdstar.cvt_problem`, and so on).
"""

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from .._core.checks import as_array, is_traced
from .hamiltonian import Hamiltonian
from .nonholonomic import NonholonomicSystem
from .problem import OptimalControlProblem


# ---------------------------------------------------------------------------------
# The paper's three systems as problems (sections 3.1 to 3.3). Parameters are array
# fields of the modules, so that they are traced and a new value does not recompile.
# ---------------------------------------------------------------------------------


def _param(x) -> Array:
    return jnp.asarray(x, dtype=float) if is_traced(x) else \
        as_array(np.asarray(x, dtype=float))


def _stacked(*xs) -> Array:
    """`jnp.stack(xs)`, concrete parameters in NumPy: each eager JAX operation of
    a first call compiles a small program (40-120 ms on two cores)."""
    if is_traced(xs):
        return jnp.stack(xs)
    return as_array(np.stack([np.asarray(x, dtype=float) for x in xs]))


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
    bJ = b * J if is_traced((b, J)) else np.asarray(b) * np.asarray(J)
    return NonholonomicSystem(
        _DiagonalMetric(_stacked(m, m, bJ)), _SleighFrame(m, J), nq=3, ny=2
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
        _DiagonalMetric(_stacked(J1, J2, m)), _CVTFrame(m), nq=3, ny=2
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
    cost = _ObstacleCost(_stacked(x_C, y_C))
    return OptimalControlProblem(_sleigh_system(m, J, b), cost, quadratic=True)


# ---------------------------------------------------------------------------------
# The paper's Hamiltonians.
#
# Each is an `equinox.Module` holding its physical parameters as arrays, so that they
# are traced (a new mass does not recompile); the obstacle strength `kappa` comes
# through `args` as `{"kappa": value}`, so that sweeps over it compile once.
# ---------------------------------------------------------------------------------


class _CVT(eqx.Module):
    r"""The continuously variable transmission, paper sections 3.1 and 4.5.

    q = (theta1, theta2, x), D spanned by X1 = (1/m) d/dx and
    X2 = (1 - x) d/dtheta1 + x d/dtheta2, with A(x) = J1 (1 - x) - J2 x and
    B(x) = J1 (1 - x)^2 + J2 x^2. From the paper's Lagrangian on D^(2),
    L = (ydot2 B - y1 y2 A / m)^2 / 2 + ydot1^2 / (2 m^2), the Legendre transform gives
    p1 = ydot1 / m^2 and p2 = B (ydot2 B - y1 y2 A / m), and

        H = m^2 p1^2 / 2 + p2^2 / (2 B^2) + p2 A y1 y2 / (m B)
            + p_theta1 (1 - x) y2 + p_theta2 x y2 + p_x y1 / m,

    as printed in section 4.5.
    """

    J1: Array = eqx.field(converter=_param)
    J2: Array = eqx.field(converter=_param)
    m: Array = eqx.field(converter=_param)

    def AB(self, x):
        A = self.J1 * (1 - x) - self.J2 * x
        B = self.J1 * (1 - x) ** 2 + self.J2 * x**2
        return A, B

    def __call__(self, q, y, pq, py, args):
        del args
        x = q[2]
        y1, y2 = y
        p1, p2 = py
        A, B = self.AB(x)
        m = self.m
        return (
            m**2 * p1**2 / 2
            + p2**2 / (2 * B**2)
            + p2 * A * y1 * y2 / (m * B)
            + pq[0] * (1 - x) * y2
            + pq[1] * x * y2
            + pq[2] * y1 / m
        )

    def optimal_controls(self, q, y, pq, py, args):
        # The paper's controlled equations (section 3.1) are
        #   u1 = ydot2 B - y1 y2 A / m,   u2 = ydot1 / m.
        # With ydot1 = dH/dp1 = m^2 p1 and ydot2 = dH/dp2 = p2 / B^2 + A y1 y2 / (m B):
        #   u1 = p2 / B,   u2 = m p1,
        # and indeed (u1^2 + u2^2) / 2 = p2^2 / (2 B^2) + m^2 p1^2 / 2 = L.
        del pq, args
        _, B = self.AB(q[2])
        return jnp.stack([py[1] / B, self.m * py[0]])


class _Sleigh(eqx.Module):
    r"""The Chaplygin sleigh, paper sections 3.2 and 4.6, optionally with the obstacle.

    q = (x, y, theta), D spanned by X1 = (1/J) d/dtheta and
    X2 = (cos theta / m) d/dx + (sin theta / m) d/dy. The Lagrangian on D^(2) is
    L = b^2 ydot1^2 / (2 J^2) + ydot2^2 / (2 m^2) + kappa / (2 r^2), with
    r^2 = (x - x_C)^2 + (y - y_C)^2 (section 3.3). Then p1 = b^2 ydot1 / J^2,
    p2 = ydot2 / m^2 and

        H = J^2 p1^2 / (2 b^2) + m^2 p2^2 / 2 + p_x cos(theta) y2 / m
            + p_y sin(theta) y2 / m + p_theta y1 / J - kappa / (2 r^2),

    as printed at the end of section 4.6 (the last term written there as
    kappa / (2 (x - x_C)^2 + 2 (y - y_C)^2)).
    """

    m: Array = eqx.field(converter=_param)
    J: Array = eqx.field(converter=_param)
    b: Array = eqx.field(converter=_param)
    centre: Array | None = None
    obstacle: bool = eqx.field(static=True, default=False)

    def kappa(self, args):
        if not self.obstacle:
            return None
        if not isinstance(args, dict) or "kappa" not in args:
            raise ValueError(
                "The Chaplygin sleigh with obstacle takes its strength through `args`: "
                "pass `args={'kappa': value}`; got "
                f"{args!r}."
            )
        return jnp.asarray(args["kappa"])

    def __call__(self, q, y, pq, py, args):
        m, J, b = self.m, self.J, self.b
        theta = q[2]
        y1, y2 = y
        p1, p2 = py
        H = (
            J**2 * p1**2 / (2 * b**2)
            + m**2 * p2**2 / 2
            + pq[0] * jnp.cos(theta) * y2 / m
            + pq[1] * jnp.sin(theta) * y2 / m
            + pq[2] * y1 / J
        )
        if self.obstacle:
            r2 = (q[0] - self.centre[0]) ** 2 + (q[1] - self.centre[1]) ** 2
            H = H - self.kappa(args) / (2 * r2)
        return H

    def optimal_controls(self, q, y, pq, py, args):
        # The controlled equations of section 3.2 are b ydot1 / J = u2 and
        # ydot2 / m = u1 (note the paper's permuted labels: u1 drives y2). With
        # ydot1 = J^2 p1 / b^2 and ydot2 = m^2 p2: u1 = m p2, u2 = J p1 / b.
        del q, y, pq, args
        return jnp.stack([self.m * py[1], self.J * py[0] / self.b])


def cvt(J1: float = 1.0, J2: float = 1.0, m: float = 1.0) -> Hamiltonian:
    """The continuously variable transmission (paper, sections 3.1 and 4.5).

    State `z = (theta1, theta2, x, y1, y2, p_theta1, p_theta2, p_x, p1, p2)`; the cost
    is `(u1^2 + u2^2) / 2` with controls `u1 = p2 / B(x)` (the torque, in the `y2`
    equation) and `u2 = m p1` (the slider force, in the `y1` equation),
    `B(x) = J1 (1 - x)^2 + J2 x^2`. The model needs
    `0 < x < 1` (finite gear ratio). `args` is unused.

    **Arguments:** `J1`, `J2`: the pulleys' inertias; `m`: the belt slider's mass.

    **Returns:** a `tdstar.Hamiltonian` with `nq = 3`, `ny = 2`.
    """
    H = _CVT(J1, J2, m)
    return Hamiltonian(H, nq=3, ny=2, optimal_controls_fn=H.optimal_controls)


def chaplygin_sleigh(m: float = 1.0, J: float = 1.0, b: float = 0.1) -> Hamiltonian:
    """The Chaplygin sleigh (paper, sections 3.2 and 4.6).

    State `z = (x, y, theta, y1, y2, p_x, p_y, p_theta, p1, p2)`; cost
    `(u1^2 + u2^2) / 2` with `u1 = m p2`, `u2 = J p1 / b`. `args` is unused.

    **Arguments:** `m`: the mass; `J`: the inertia parameter; `b = a^2 m / J` as in the
    paper's restricted Lagrangian (section 3.2).

    **Returns:** a `tdstar.Hamiltonian` with `nq = 3`, `ny = 2`.
    """
    H = _Sleigh(m, J, b)
    return Hamiltonian(H, nq=3, ny=2, optimal_controls_fn=H.optimal_controls)


def chaplygin_obstacle(
    m: float = 1.0,
    J: float = 1.0,
    b: float = 0.1,
    x_C: float = 0.5,
    y_C: float = 0.5,
) -> Hamiltonian:
    """The Chaplygin sleigh avoiding a circular obstacle (paper, end of section 4.6).

    The navigation function `V = kappa / r^2`, `r^2 = (x - x_C)^2 + (y - y_C)^2`, is
    appended to the cost, whose running part is `(u1^2 + u2^2 + V) / 2`. The strength
    comes through `args={"kappa": value}` (traced: a sweep over it compiles once).

    **Arguments:** `m`, `J`, `b` as for `chaplygin_sleigh`; `x_C`, `y_C`: the obstacle
    centre (the paper's experiment uses (0.5, 0.5)).

    **Returns:** a `tdstar.Hamiltonian` with `nq = 3`, `ny = 2`.
    """
    H = _Sleigh(m, J, b, centre=jnp.asarray([x_C, y_C], dtype=float), obstacle=True)
    return Hamiltonian(H, nq=3, ny=2, optimal_controls_fn=H.optimal_controls)


