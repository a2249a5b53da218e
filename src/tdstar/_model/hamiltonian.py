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

from .._core.checks import check_float, check_int, check_x64
from .._core.custom_types import Args, Scalar, State
from .._core.tracing import traced_once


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
    - `ny`: the number of adapted velocities `y^A` (the rank of D); `0` for a
        kinematic problem, whose state is `(q, pq)` on T*Q (`y` and `py` empty).
    - `optimal_controls_fn`: optional, `optimal_controls_fn(q, y, pq, py, args) -> u`,
        the optimal controls recovered from state and costate (the maximum condition
        of Pontryagin's principle), for `Hamiltonian.optimal_controls`.
    - `switching_fn`: optional, `switching_fn(q, y, pq, py, args) -> sigma`, the
        switching function of a problem with bounded controls (the multiplier of the
        box: zero where no bound is active), for `Hamiltonian.switching`.

    **Raises:**

    - `ValueError` at construction if `nq` is not a positive integer, `ny` not a
        non-negative one, or `H` is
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
        check_int("nq", self.nq)
        # `ny = 0`: a kinematic problem, on T*Q (`tdstar.KinematicSystem`).
        check_int("ny", self.ny, minimum=0)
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
        # many times, under jvp and vmap (`tdstar._core.tracing.traced_once`).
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


def _field(hamiltonian: Hamiltonian, z: State, args: Args) -> State:
    # In the flat ordering z = (Q, P) with Q = (q, y), P = (pq, py):
    # zdot = Omega^{-1} dH = (dH/dP, -dH/dQ). The gradient is taken in the four parts,
    # split before differentiating: the gradient in the flat z transposes the split's
    # slices into four zero-padded cotangents that are then added and sliced again,
    # which XLA:CPU left as four kernels per evaluation next to the Hamiltonian's
    # own; the sum of the parts is the same.
    gq, gy, gpq, gpy = jax.grad(lambda parts: hamiltonian._value(*parts, args))(
        hamiltonian.split(z))
    return jnp.concatenate([gpq, gpy, -gq, -gy])


_jitted_field = traced_once(_field)


def _field_jacobian(hamiltonian: Hamiltonian, z: State, args: Args):
    # Forward over the gradient in the flat z, not over `_field`'s four parts: as the
    # stage Jacobians of Gauss-Legendre's implicit derivative it was faster
    # (`GaussLegendre.stage_jacobian`; the same numbers bit for bit), while the field
    # alone and its JVPs are faster split (`_field`).
    half = hamiltonian.nq + hamiltonian.ny

    def flat(z):
        grad = jax.grad(hamiltonian.__call__)(z, args)
        return jnp.concatenate([grad[half:], -grad[:half]])

    return jax.jacfwd(flat)(z)


_jitted_field_jacobian = traced_once(_field_jacobian)
