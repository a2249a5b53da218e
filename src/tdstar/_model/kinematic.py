"""Kinematic systems: the controls are the velocities, `qdot = basis(q) u`.

A kinematic (driftless, first-order) control system on Q, such as the unicycle, the
Heisenberg (Brockett) integrator or a car, has no adapted velocities `y` to carry:
the controls `u` (`nu` of them) are the components of `qdot` in the frame
`basis(q)`. Its optimal control problem, minimise `int C(q, u) dt`, becomes by
Pontryagin's maximum principle Hamilton's equations on T*Q of

    H(q, pq) = max_u (pq . basis(q) u - C(q, u)),

the same construction as for a mechanical problem (maximise over `u`) with
`w = basis(q)^T pq` in place of section 4.4's `w = B^T py`. tdstar holds it as a
`tdstar.Hamiltonian` with `ny = 0`: the flat state is `z = (q, pq)`, of size `2 nq`,
and every entry point (`tdstar.BVP`, `tdstar.solve`, `tdstar.direct`, `tdstar.sweep`,
`tdstar.conjugate_points`) takes it as it takes a mechanical one.

`tdstar.OptimalControlProblem(system, cost)` with a `KinematicSystem` builds a
`KinematicProblem` (a subclass), whose cost is `cost(q, u, args)`. The maximiser is
the mechanical problem's own (`OptimalControlProblem._controls_from_w`: closed form
for a quadratic cost, damped Newton otherwise, clipping or the barrier for bounds),
called with an empty `y`.
"""

from collections.abc import Callable
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .._core.checks import check_int, check_x64
from .._core.custom_types import Args, Scalar
from .._core.dependence import dependence
from .entries import _maximum
from .hamiltonian import Hamiltonian
from .linalg import _vdot
from .nonholonomic import _check_vector, _shaped
from .problem import OptimalControlProblem
from .structure import _shape_key, _stand_in


class KinematicSystem(eqx.Module):
    """A kinematic control system `qdot = basis(q, args) @ u` on Q.

    **Arguments:**

    - `basis`: `basis(q, args) -> (nq, nu)`, whose columns are the vector fields
        driven by the controls `u` (the unicycle's `(cos th, sin th, 0)` and
        `(0, 0, 1)`; the Heisenberg group's `X1 = (1, 0, -y/2)`, `X2 = (0, 1, x/2)`).
    - `nq`: the dimension of the configuration space Q.
    - `nu`: the number of controls.

    Parameters that may change between calls should come through `args`, or be array
    fields of an `equinox.Module` passed as `basis`, so that a new value does not
    recompile.

    **Raises:** `ValueError` at construction if `basis` is not callable or `nq`, `nu`
    are not positive ints; at trace time, naming `basis`, if it returns an array
    that is not a real `(nq, nu)` matrix.
    """

    basis: Callable[..., ArrayLike]
    nq: int = eqx.field(static=True, kw_only=True)
    nu: int = eqx.field(static=True, kw_only=True)

    def __check_init__(self):
        check_x64("tdstar.KinematicSystem")
        for name in ("nq", "nu"):
            check_int(name, getattr(self, name))
        if not callable(self.basis):
            raise ValueError(
                f"`basis` must be callable, `basis(q, args) -> (nq, nu)`; got "
                f"{type(self.basis).__name__}."
            )

    @property
    def ny(self) -> int:
        """No adapted velocities: `0` (the state on T*Q is `(q, pq)`)."""
        return 0

    @property
    def _problem_class(self):
        # What `tdstar.OptimalControlProblem(system, cost)` builds.
        return KinematicProblem

    def rho(self, q, args: Args = None) -> Float[Array, "nq nu"]:
        """The frame `basis(q, args)`, its shape `(nq, nu)` checked at trace time."""
        q = _check_vector("q", q, self.nq)
        return _shaped("basis", self.basis(q, args), (self.nq, self.nu),
                       f"the kinematic frame (nq, nu) = ({self.nq}, {self.nu})")

    def velocity(self, q, u, args: Args = None) -> Float[Array, " nq"]:
        """`qdot = basis(q) u`."""
        return self.rho(q, args) @ _check_vector("u", u, self.nu)


# A NumPy constant, not a JAX array: a JAX array made at import would start XLA's
# backend then, before the user's own XLA_FLAGS or JAX settings (tests/test_import.py).
_NO_Y = np.zeros((0,))


class KinematicProblem(OptimalControlProblem):
    """Minimise `int C(q, u) dt` subject to `qdot = basis(q) u` (module docstring).

    Built by `tdstar.OptimalControlProblem(system, cost, ...)` when `system` is a
    `tdstar.KinematicSystem`; the keyword arguments are the mechanical problem's
    (`quadratic`, `max_newton`, `bounds` of shape `(nu,)`, `saturation`), and
    `controls` has no meaning here.

    **Arguments:**

    - `system`: a `tdstar.KinematicSystem`.
    - `cost`: `cost(q, u, args) -> scalar`, the running cost `C`, strictly convex in
        `u` (or affine, with finite bounds: minimum time).

    **Raises:** the `ValueError`s of `tdstar.OptimalControlProblem`, and at trace
    time, naming `cost`, a cost that does not return a real scalar.
    """

    _system_type: ClassVar[type] = KinematicSystem

    @property
    def nu(self) -> int:
        """The number of controls."""
        return self.system.nu

    def C(self, q, y, u, args: Args = None) -> Scalar:
        """`cost(q, u, args)` in the mechanical problem's signature (`y` empty), so
        that its maximisers (`_controls_from_w`) serve here unchanged."""
        del y
        return _shaped("cost", self.cost(q, u, args), (), "a scalar")

    def w(self, q, pq, args: Args = None) -> Float[Array, " nu"]:
        """`w = basis(q)^T pq`, what the maximum condition pairs with `u`."""
        pq = _check_vector("pq", pq, self.nq)
        return self.system.rho(q, args).T @ pq

    def controls_at(self, q, pq, args: Args = None) -> Float[Array, " nu"]:
        """The optimal controls `u*(q, pq) = argmax_u (pq . basis(q) u - C(q, u))`."""
        q = _check_vector("q", q, self.nq)
        return self._controls_from_w(q, _NO_Y, self.w(q, pq, args), args)

    def optimal_controls(self, q, y, py, args: Args = None):
        raise ValueError(
            "A kinematic problem's controls depend on `pq`: use "
            "`problem.controls_at(q, pq, args)` or `problem.hamiltonian()."
            "optimal_controls(z, args)`."
        )

    def switching(self, q, pq, args: Args = None) -> Float[Array, " nu"]:
        """`sigma = w - dC/du (q, u*)`, the multiplier of the box (see
        `OptimalControlProblem.switching_function`)."""
        u = self.controls_at(q, pq, args)
        return self.w(q, pq, args) - jax.grad(self.C, argnums=2)(q, _NO_Y, u, args)

    def pre_hamiltonian(self, q, y, pq, py, u, args: Args = None) -> Scalar:
        """`pq . basis(q) u - C(q, u)` at given controls (`y`, `py` empty)."""
        del y, py
        return _vdot(pq, self.system.velocity(q, u, args)) - self.C(q, _NO_Y, u, args)

    def hamiltonian_value(self, q, y, pq, py, args: Args = None) -> Scalar:
        """`H(q, pq) = max_u (pq . basis(q) u - C(q, u))` (`y`, `py` empty)."""
        q = _check_vector("q", q, self.nq)
        for name, x in (("y", y), ("py", py)):
            _check_vector(name, x, 0)
        if self._saturation == "clip":
            off = [(a, b) for a, b in _cost_hessian_entries(self, args) if a != b]
            if off:
                raise ValueError(
                    "`saturation='clip'` is exact only for a cost whose Hessian in u "
                    f"is diagonal (a separable cost); this cost couples controls "
                    f"{off}. Use `saturation='barrier'`."
                )
        # The envelope theorem's derivative (`entries._maximum`): the vector field
        # does not differentiate the maximiser.
        return _maximum(self, q, _NO_Y, self.w(q, pq, args), args)

    def hamiltonian(self) -> Hamiltonian:
        """The Hamiltonian on T*Q as a `tdstar.Hamiltonian` with `ny = 0`; its
        `optimal_controls(z)` gives `u*(q, pq)`, its `switching(z)` (with bounds) the
        multiplier of the box."""
        return Hamiltonian(
            _KinematicH(self), nq=self.nq, ny=0,
            optimal_controls_fn=_KinematicControls(self),
            switching_fn=None if self.bounds is None else _KinematicSwitching(self),
        )

    def check_regularity(self, q, u, args: Args = None) -> Array:
        """Check at `(q, u)` (concrete) that the cost's Hessian in `u` is positive
        definite, the strong Legendre condition that the maximum condition needs.

        **Returns:** its determinant.

        **Raises:** `ValueError` naming the point where it is not.
        """
        q, u = np.asarray(q, float), np.asarray(u, float)
        hess = np.asarray(jax.hessian(self.C, argnums=2)(
            jnp.asarray(q), _NO_Y, jnp.asarray(u), args))
        eig = np.linalg.eigvalsh(0.5 * (hess + hess.T))
        if not (np.all(np.isfinite(eig)) and eig[0] > 0):
            raise ValueError(
                f"regularity check failed at q = {q}, u = {u}: the cost's Hessian in "
                f"u has eigenvalues {eig}; the maximum condition needs it positive "
                "definite (or a cost affine in u with finite bounds)."
            )
        return jnp.asarray(np.linalg.det(hess))

    def _second_order_only(self, *args, **kwargs):
        raise ValueError(
            "A kinematic problem has no adapted velocities: the Lagrangian on D^(2) "
            "and its Legendre transform are those of a mechanical problem. Its "
            "controls are `controls_at(q, pq, args)`, its switching function "
            "`switching(q, pq, args)`."
        )

    lagrangian = regularity_matrix = legendre = inverse_legendre = _second_order_only
    switching_function = switching_at = _second_order_only

    def _cost_is_affine(self, args) -> bool:
        # (`problem.cost_is_affine`: the mechanical structure reads the metric.)
        return not _cost_hessian_entries(self, args)


class _KinematicH(eqx.Module):
    problem: KinematicProblem

    def __call__(self, q, y, pq, py, args):
        return self.problem.hamiltonian_value(q, y, pq, py, args)


class _KinematicControls(eqx.Module):
    problem: KinematicProblem

    def __call__(self, q, y, pq, py, args):
        return self.problem.controls_at(q, pq, args)


class _KinematicSwitching(eqx.Module):
    problem: KinematicProblem

    def __call__(self, q, y, pq, py, args):
        return self.problem.switching(q, pq, args)


_HESSIANS: dict = {}


def _cost_hessian_entries(problem: KinematicProblem, args) -> tuple:
    """The entries `(a, b)`, `a <= b`, of the cost's Hessian in `u` that are not a
    constant zero of its program (`tdstar._core.dependence`, as the mechanical
    structure's `cost_hessian`), once per kind of problem and `args`."""
    key = (_shape_key(problem, values=True), _shape_key(args))
    try:
        hash(key)
    except TypeError:
        key = None
    if key is not None and key in _HESSIANS:
        return _HESSIANS[key]
    nq, nu = problem.nq, problem.nu
    rng = np.random.default_rng(0)
    dynamic, static = eqx.partition(_stand_in(problem, rng, keep_concrete=True),
                                    eqx.is_array)
    stand_in_args = _stand_in(args, rng, keep_concrete=False)

    def fn(dynamic, q, u, args):
        p = eqx.combine(dynamic, static)
        return jax.hessian(p.C, argnums=2)(q, _NO_Y, u, args)

    q, u = rng.uniform(0.2, 0.8, nq), rng.uniform(0.5, 1.5, nu)
    (value,), (mask,) = dependence(fn, (dynamic, q, u, stand_in_args),
                                   (0, 0, 0, 0), 1)
    entries = tuple((a, b) for a in range(nu) for b in range(a, nu)
                    if mask[a, b].any() or value[a, b] != 0)
    if key is not None:
        if len(_HESSIANS) >= 64:
            _HESSIANS.pop(next(iter(_HESSIANS)))
        _HESSIANS[key] = entries
    return entries
