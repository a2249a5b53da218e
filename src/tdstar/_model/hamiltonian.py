"""Hamiltonians on T*D and the paper's worked examples.

The optimal control problem of a fully actuated nonholonomic system becomes, when it
is regular, Hamilton's equations on the cotangent bundle T*D of the constraint
distribution (paper, section 4.4). Coordinates on T*D are `(q, y, pq, py)`: the
configuration `q` (`nq` entries), the adapted velocities `y` on D in the basis
`e_A = rho_A^i d/dq^i` (`ny` entries), and their momenta. tdstar stores them as one
flat state `z = (q, y, pq, py)` of size `2 (nq + ny)`.

A user writes `H(q, y, pq, py, args)` in JAX; `Hamiltonian` gives the vector field by
automatic differentiation, the running cost along an extremal, and the splitting of the
flat state. The paper's three examples are at the bottom of this module.
"""

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from .._core.custom_types import Args, Scalar, State
from .._core.misc import check_float, check_int, check_x64, traced_once


class Hamiltonian(eqx.Module):
    """A Hamiltonian `H(q, y, pq, py, args)` on T*D, with its vector field by autodiff.

    **Arguments:**

    - `H`: the user's Hamiltonian, a JAX-traceable callable
        `H(q, y, pq, py, args) -> scalar`. `q` and `pq` have shape `(nq,)`, `y` and `py`
        shape `(ny,)`. It must return a real scalar. Anything that may change between
        calls (a parameter such as `kappa`) should come through `args`, so that a new
        value does not recompile. It may be an `equinox.Module` holding array
        parameters (the paper's examples below are), which are then traced too.
    - `nq`: the number of configuration coordinates `q^i` (the dimension of Q).
    - `ny`: the number of adapted velocities `y^A` (the rank of D).
    - `optimal_controls_fn`: optional, `optimal_controls_fn(q, y, pq, py, args) -> u`,
        the optimal controls recovered from state and costate (the maximum condition
        of Pontryagin's principle), for `Hamiltonian.optimal_controls`.
    - `switching_fn`: optional, `switching_fn(q, y, pq, py, args) -> sigma`, the
        switching function of a problem with bounded controls (the multiplier of the
        box: zero where no bound is active), for `Hamiltonian.switching`.

    **Raises:**

    - `ValueError` at construction if `nq` or `ny` is not a positive integer or `H` is
        not callable; at trace time, when called, if a state has the wrong size or a
        non-float dtype, or if `H` does not return a real scalar.
    """

    H: Callable[..., ArrayLike]
    nq: int = eqx.field(static=True)
    ny: int = eqx.field(static=True)
    optimal_controls_fn: Callable[..., ArrayLike] | None = None
    switching_fn: Callable[..., ArrayLike] | None = None

    def __check_init__(self):
        check_x64("tdstar.Hamiltonian")
        for name in ("nq", "ny"):
            check_int(name, getattr(self, name))
        if not callable(self.H):
            raise ValueError(f"`H` must be callable, got {type(self.H).__name__}.")

    @property
    def size(self) -> int:
        """The size `2 (nq + ny)` of the flat state `z = (q, y, pq, py)`."""
        return 2 * (self.nq + self.ny)

    def split(
        self, z: State
    ) -> tuple[Float[Array, " nq"], Float[Array, " ny"], Float[Array, " nq"], Float[
        Array, " ny"
    ]]:
        """Split a flat state `z` into `(q, y, pq, py)`.

        **Raises:** `ValueError` if `z` is not a float vector of size `2 (nq + ny)`.
        """
        z = check_float("z", z)
        if z.shape != (self.size,):
            raise ValueError(
                f"`z` must have shape ({self.size},) = 2 (nq + ny) with nq={self.nq}, "
                f"ny={self.ny}; got shape {z.shape}."
            )
        nq, ny = self.nq, self.ny
        return (
            z[:nq],
            z[nq : nq + ny],
            z[nq + ny : 2 * nq + ny],
            z[2 * nq + ny :],
        )

    def join(self, q, y, pq, py) -> State:
        """Join `(q, y, pq, py)` into the flat state `z`.

        **Raises:** `ValueError` if a part has the wrong shape or a non-float dtype.
        """
        parts = []
        for name, x, n in (("q", q, self.nq), ("y", y, self.ny), ("pq", pq, self.nq),
                           ("py", py, self.ny)):
            x = check_float(name, x)
            if x.shape != (n,):
                raise ValueError(
                    f"`{name}` must have shape ({n},) for nq={self.nq}, ny={self.ny}; "
                    f"got shape {x.shape}."
                )
            parts.append(x)
        return jnp.concatenate(parts)

    def __call__(self, z: State, args: Args = None) -> Scalar:
        """The value `H(z, args)` on the flat state.

        **Raises:** `ValueError` at trace time if `H` does not return a real scalar.
        """
        return self._value(*self.split(z), args)

    def _value(self, q, y, pq, py, args: Args) -> Scalar:
        # `H` on the parts, checked to be a real scalar.
        value = jnp.asarray(self.H(q, y, pq, py, args))
        if value.shape != ():
            raise ValueError(
                f"`H` must return a scalar; it returned shape {value.shape}. Sum or "
                "index the terms into one real number."
            )
        if not jnp.issubdtype(value.dtype, jnp.floating):
            raise ValueError(
                f"`H` must return a real floating scalar; it returned dtype "
                f"{value.dtype}."
            )
        return value

    def vector_field(self, t, z: State, args: Args = None) -> State:
        """Hamilton's equations on T*D (paper, section 4.4), by autodiff.

        `qdot = dH/dpq, ydot = dH/dpy, pqdot = -dH/dq, pydot = -dH/dy`, with the
        signature `(t, z, args) -> zdot` of a `diffrax.ODETerm`.
        """
        del t
        # Traced once per Hamiltonian and argument shapes: integrators call the field
        # many times, under jvp and vmap (`tdstar._misc.traced_once`).
        return _jitted_field(self, z, args)

    def field_jacobian(self, t, z: State, args: Args = None) -> Array:
        """The Jacobian of `vector_field` in `z`, `Omega^{-1} d^2H`, shape `(2n, 2n)`.

        The same numbers as `jax.jacfwd(self.vector_field, argnums=1)`, computed from
        the gradient in the flat state instead of the parts (Gauss-Legendre's
        implicit derivative calls it at every step).
        """
        del t
        return _jitted_field_jacobian(self, z, args)

    @property
    def term(self):
        """The vector field as a `diffrax.ODETerm`."""
        import diffrax as dfx

        return dfx.ODETerm(self.vector_field)

    def lagrangian(self, z: State, args: Args = None) -> Scalar:
        """The running cost along an extremal, `pq.dH/dpq + py.dH/dpy - H`.

        This is the inverse Legendre transform of section 4.4: with `pA = dL/dydot^A`
        and `H = pA ydot^A + pq_i rho^i_A y^A - L`, one has `dH/dpy = ydot` and
        `dH/dpq = rho y`, so `pq.dH/dpq + py.dH/dpy - H = L(q, y, ydot)`, the integrand
        of the cost functional (equation (lagrangiancontrol)). For the obstacle problem
        it is `(u1^2 + u2^2)/2 + kappa / (2 r^2)`; its integral over [0, T] is the
        paper's cost `J`.
        """
        q, y, pq, py = self.split(z)
        # Differentiated in the parts, as the vector field is (`_field`).
        value, (gpq, gpy) = jax.value_and_grad(
            lambda pq_, py_: self._value(q, y, pq_, py_, args), argnums=(0, 1)
        )(pq, py)
        return jnp.dot(pq, gpq) + jnp.dot(py, gpy) - value

    def optimal_controls(self, z: State, args: Args = None) -> Array:
        """The optimal controls `u` recovered from the state and costate.

        **Raises:** `ValueError` if this Hamiltonian was built without
        `optimal_controls_fn`.
        """
        if self.optimal_controls_fn is None:
            raise ValueError(
                "This Hamiltonian has no `optimal_controls_fn`: pass "
                "`optimal_controls_fn=lambda q, y, pq, py, args: u` when building it."
            )
        return jnp.asarray(self.optimal_controls_fn(*self.split(z), args))

    def switching(self, z: State, args: Args = None) -> Array:
        """The switching function `sigma` of bounded controls at `z` (see
        `OptimalControlProblem.switching_function`).

        **Raises:** `ValueError` if this Hamiltonian was built without
        `switching_fn` (a problem without `bounds`).
        """
        if self.switching_fn is None:
            raise ValueError(
                "This Hamiltonian has no `switching_fn`: it comes with the Hamiltonian "
                "of a `tdstar.OptimalControlProblem` built with `bounds=`."
            )
        return jnp.asarray(self.switching_fn(*self.split(z), args))


# ---------------------------------------------------------------------------------
# The paper's Hamiltonians.
#
# Each is an `equinox.Module` holding its physical parameters as arrays, so that they
# are traced (a new mass does not recompile); the obstacle strength `kappa` comes
# through `args` as `{"kappa": value}`, so that sweeps over it compile once.
# ---------------------------------------------------------------------------------


def _as_param(x) -> Array:
    return jnp.asarray(x, dtype=float)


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

    J1: Array = eqx.field(converter=_as_param)
    J2: Array = eqx.field(converter=_as_param)
    m: Array = eqx.field(converter=_as_param)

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

    m: Array = eqx.field(converter=_as_param)
    J: Array = eqx.field(converter=_as_param)
    b: Array = eqx.field(converter=_as_param)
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


def _field(hamiltonian: Hamiltonian, z: State, args: Args) -> State:
    # In the flat ordering z = (Q, P) with Q = (q, y), P = (pq, py):
    # zdot = Omega^{-1} dH = (dH/dP, -dH/dQ). The gradient is taken in the four parts,
    # split before differentiating: the gradient in the flat z transposes the split's
    # slices into four zero-padded cotangents that are then added and sliced again,
    # which XLA:CPU left as four kernels per evaluation next to the Hamiltonian's own
    # (the double integrator's field, stepped by DOP853: 53 kernels a step against
    # 14, BENCHMARKS.md, bench_bounds); the sum of the parts is the same.
    gq, gy, gpq, gpy = jax.grad(lambda parts: hamiltonian._value(*parts, args))(
        hamiltonian.split(z))
    return jnp.concatenate([gpq, gpy, -gq, -gy])


_jitted_field = traced_once(_field)


def _field_jacobian(hamiltonian: Hamiltonian, z: State, args: Args):
    # Forward over the gradient in the flat z, not over `_field`'s four parts: as the
    # stage Jacobians of Gauss-Legendre's implicit derivative it was faster (numbers
    # there; the same numbers bit for bit), while the field alone and its JVPs are
    # faster split (`_field`).
    half = hamiltonian.nq + hamiltonian.ny

    def flat(z):
        grad = jax.grad(hamiltonian.__call__)(z, args)
        return jnp.concatenate([grad[half:], -grad[:half]])

    return jax.jacfwd(flat)(z)


_jitted_field_jacobian = traced_once(_field_jacobian)
