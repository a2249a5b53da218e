"""`OptimalControlProblem`: a `NonholonomicSystem` and a cost, to H on T*D.

The Lagrangian on D^(2) of equation (lagrangiancontrol), its regularity and
Legendre transform (paper, sections 3 and 4.3), the maximum condition over the
controls (a damped Newton solve differentiated implicitly, a closed form for a
quadratic cost, or clipping and the barrier for bounds), and the Hamiltonian
`H = pA ydot^A + pq_i rho^i_A y^A - L` of section 4.4 that `hamiltonian()` builds.
"""

from collections.abc import Callable
from typing import ClassVar, Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.tree_util as jtu
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .._core.checks import check_int, is_traced
from .._core.custom_types import Args, Scalar
from .._core.implicit import implicit_solve
from .._core.tracing import traced_once
from .bounds import (
    affine_barrier_maximiser,
    bang,
    BarrierCost,
    check_bounds,
    convert_bounds,
    epsilon_from,
    interior_point,
    SATURATIONS,
)
from .constraints import check_constraints
from .entries import _hamiltonian_on_entries, _lagrangian_on_entries, _maximum
from .hamiltonian import Hamiltonian
from .linalg import _spd_solve, _vdot
from .nonholonomic import (
    _check_convention,
    _check_vector,
    _concrete,
    _fmt,
    _shaped,
    NonholonomicSystem,
)
from .structure import _Parameters, structure_of


# ---------------------------------------------------------------------------------
# The optimal control problem.
# ---------------------------------------------------------------------------------


def _legendre_residual(u, params, *, cost_static):
    # The optimal control maximises py.ydot - L over ydot, i.e. w.u - C(q, y, u) over
    # u (see `OptimalControlProblem.optimal_controls`): grad_u C(q, y, u) = w.
    q, y, w, args, cost_dynamic = params
    cost = eqx.combine(cost_dynamic, cost_static)
    return jax.grad(cost, argnums=2)(q, y, u, args) - w


def _legendre_hessian(u, params, *, cost_static):
    q, y, _, args, cost_dynamic = params
    cost = eqx.combine(cost_dynamic, cost_static)
    return jax.hessian(cost, argnums=2)(q, y, u, args)


def _legendre_damped_newton(params, *, cost_static, max_steps):
    """Solve `grad_u C(q, y, u) = w` by damped Newton; returns `(u, converged)`.

    This minimises `phi(u) = C(q, y, u) - w.u`, strictly convex, with Newton steps and
    a backtracking (Armijo) line search on `phi`, so that it converges from `u = 0`
    for any strictly convex cost (a bare Newton iteration on `sinh(u) = w` overshoots
    to `u = w` and then to `cosh(w)` territory). Failure gives `u = NaN`, which the
    flow reports as a non-finite state instead of continuing with a wrong control.
    """
    q, y, w, args, cost_dynamic = params
    cost = eqx.combine(cost_dynamic, cost_static)
    phi = lambda u: cost(q, y, u, args) - _vdot(w, u)  # noqa: E731
    eps = jnp.finfo(w.dtype).eps

    def body(carry):
        u, k, _, _ = carry
        g = _legendre_residual(u, params, cost_static=cost_static)
        d = -_spd_solve(_legendre_hessian(u, params, cost_static=cost_static), g)
        slope = _vdot(g, d)  # = -(Newton decrement)^2 < 0 when the Hessian is SPD
        phi0 = phi(u)
        # Close to the solution the decrease in phi is below round-off of phi, and
        # the Armijo test would reject good steps: take full steps there.
        resolvable = -slope > 1e3 * eps * (1 + jnp.abs(phi0))

        def halve(c):
            # Backtrack until the Armijo condition holds (NaN/inf trials fail it).
            t, it = c
            armijo = phi(u + t * d) <= phi0 + 1e-4 * t * slope
            return resolvable & (it < 60) & ~armijo

        t, _ = jax.lax.while_loop(
            halve, lambda c: (0.5 * c[0], c[1] + 1), (jnp.ones((), w.dtype), 0)
        )
        u_new = u + t * d
        norm = jnp.max(jnp.abs(t * d))
        # After a full Newton step of size |d|, the error is O(|d|^2): a full step
        # below 1e-10 leaves an error far below round-off.
        converged = (t == 1) & (norm <= 1e-10 * jnp.maximum(1, jnp.max(jnp.abs(u))))
        finite = jnp.all(jnp.isfinite(u_new))
        return u_new, k + 1, converged | ~finite, converged & finite

    # The barrier's cost is finite only inside the box: start there.
    u_init = (interior_point(*cost.bounds(args)) if isinstance(cost, BarrierCost)
              else jnp.zeros_like(w))
    init = (jnp.broadcast_to(u_init, w.shape).astype(w.dtype), 0, False, False)
    u, _, _, ok = jax.lax.while_loop(
        lambda c: (~c[2]) & (c[1] < max_steps), body, init
    )
    return jnp.where(ok, u, jnp.nan), ok


def _legendre_newton(params, *, cost_static, max_steps):
    """The damped Newton solve, differentiated implicitly (`tdstar._implicit`):
    `du = -(d^2 C / du^2)^{-1} dF/dp dp` at the solution, independent of the
    iterations the primal solve took; jacfwd-of-jacfwd (the Hessian of H) works."""
    residual = lambda u, p: _legendre_residual(u, p, cost_static=cost_static)  # noqa: E731
    hessian = lambda u, p: _legendre_hessian(u, p, cost_static=cost_static)  # noqa: E731
    return implicit_solve(
        params,
        None,
        solve=lambda p, _: _legendre_damped_newton(
            p, cost_static=cost_static, max_steps=max_steps
        ),
        residual=residual,
        linear_solve=lambda u, p, b: _spd_solve(hessian(u, p), b),
    )


class OptimalControlProblem(eqx.Module):
    """The optimal control problem of a fully actuated nonholonomic system (section 3).

    Minimise `int C(q, y, u) dt` over admissible curves of `system` driven by the
    controls `u`, between boundary conditions on D. The problem is the Lagrangian
    `L(q, y, ydot) = C(q, y, u(q, y, ydot))` on `D^(2)` (equation
    (lagrangiancontrol)), and when it is regular, Hamilton's equations of
    `H = pA ydot^A + pq_i rho^i_A y^A - L` on T*D (section 4.4).

    **Arguments:**

    - `system`: a `tdstar.NonholonomicSystem`.
    - `cost`: `cost(q, y, u, args) -> scalar`, the running cost `C`, with `u`
        numbered like the basis. Terms appended to the cost that do not depend on
        `u` (the obstacle's navigation function) go here too.
    - `controls`: `"force"` (default), controls as the forces and torques
        `u_A = G^D_AB (ydot^B + Gamma^B y y) + e_A(V)` of the paper's worked examples;
        or `"acceleration"`, `u^C = ydot^C + Gamma^C y y + (G^D)^CB e_B(V)`, section
        3's definition.
    - `quadratic`: `True` if the cost is quadratic in `u` (at fixed `q, y`); the
        Legendre transform is then inverted in closed form, one exact Newton step
        from `u = 0`, which compiles to a few arithmetic operations. Otherwise
        (default) it is inverted by damped Newton iterations, for strictly convex
        costs, with implicit derivatives. Declaring a non-quadratic cost quadratic
        gives a wrong Hamiltonian; `check_regularity` detects it at a point.
    - `max_newton`: the most Newton iterations for a non-quadratic cost.
    - `bounds`: `None` (default, unconstrained controls), or the box
        `(u_min, u_max)` of the controls, arrays of shape `(ny,)` (or scalars) with
        `-inf`/`inf` allowed, numbered like `u`; or a function
        `bounds(args) -> (u_min, u_max)` for bounds that a sweep varies through
        `args`. The maximum condition is then solved on the box (module
        `tdstar._bounds`), as `saturation` says.
    - `saturation`: how a bounded maximum condition is solved. `"clip"` (the
        default for `quadratic=True`): exact saturation, the unconstrained maximiser
        clipped to the box, exact for a cost whose Hessian in `u` is diagonal (checked
        when the Hamiltonian is traced). `"barrier"` (the default otherwise): the
        smoothing homotopy, the cost plus `epsilon` times the box's logarithmic
        barrier with `epsilon = args["epsilon"]`, maximised by damped Newton inside
        the box; for any convex cost, including one without `u` (minimum time, whose
        limit `epsilon -> 0` is bang-bang). Follow it to small `epsilon` with
        `tdstar.sweep` over `args["epsilon"]`. The reported cost then includes the
        barrier term.
    - `constraints`: `None` (default), or state constraints `g(q, y, args)`, an
        array of shape `(m,)` (or a scalar) whose components must stay `>= 0`
        along the path; solved by `tdstar.solve_constrained` (module
        `tdstar._model.constraints`). The Hamiltonian of `hamiltonian()` is the
        unconstrained one.

    **Raises:** `ValueError` for an unknown `controls` or `saturation`, a
        non-callable `cost`, a `system` that is not a `tdstar.NonholonomicSystem`,
        `bounds` of the wrong shape or with `u_min >= u_max` (both saturations: an
        empty box has no maximiser, equal bounds fix the control; bounds given as
        `bounds(args)` are checked by `tdstar.solve` at concrete `args`, and give the
        result `infeasible_bounds` where they are traced), or
        `saturation="clip"` with a cost not declared quadratic.
    """

    system: NonholonomicSystem
    cost: Callable[..., ArrayLike]
    controls: Literal["force", "acceleration"] = eqx.field(
        static=True, default="force", kw_only=True
    )
    quadratic: bool = eqx.field(static=True, default=False, kw_only=True)
    max_newton: int = eqx.field(static=True, default=100, kw_only=True)
    bounds: tuple[Array, Array] | Callable | None = eqx.field(
        default=None, kw_only=True, converter=convert_bounds
    )
    saturation: Literal["clip", "barrier"] | None = eqx.field(
        static=True, default=None, kw_only=True
    )
    # State constraints `g(q, y, args) >= 0` (`tdstar._model.constraints`; solved by
    # `tdstar.solve_constrained`).
    constraints: Callable | None = eqx.field(default=None, kw_only=True)

    # The kind of system a problem class takes (`KinematicProblem`: a kinematic one).
    _system_type: ClassVar[type] = NonholonomicSystem

    def __new__(cls, system=None, *args, **kwargs):
        # A system may name its own problem class, a subclass: a kinematic one
        # (`qdot = basis(q) u`, no adapted velocities) `tdstar._model.kinematic.
        # KinematicProblem`.
        own = getattr(system, "_problem_class", None)
        if cls is OptimalControlProblem and own is not None:
            cls = own
        return super().__new__(cls)

    def __check_init__(self):
        check_constraints(self.constraints)
        if not isinstance(self.system, self._system_type):
            raise ValueError(
                "`system` must be a `tdstar.NonholonomicSystem` (or a "
                f"`tdstar.KinematicSystem`); got {type(self.system).__name__}."
            )
        if not callable(self.cost):
            raise ValueError("`cost` must be callable: `cost(q, y, u, args)`.")
        _check_convention(self.controls)
        if not isinstance(self.quadratic, bool):
            raise ValueError(f"`quadratic` must be a bool, got {self.quadratic!r}.")
        check_int("max_newton", self.max_newton)
        if self.saturation is not None and self.saturation not in SATURATIONS:
            raise ValueError(
                f"`saturation` must be 'clip' or 'barrier'; got {self.saturation!r}."
            )
        if self.bounds is None and self.saturation is not None:
            raise ValueError("`saturation` was given without `bounds`.")
        if self._saturation == "clip" and not self.quadratic:
            raise ValueError(
                "`saturation='clip'` (exact saturation) needs a cost quadratic in u, "
                "declared with `quadratic=True`; for other costs use "
                "`saturation='barrier'`."
            )
        if self.bounds is not None and not callable(self.bounds):
            check_bounds(*self.bounds, self.nu, self._saturation)

    @property
    def _saturation(self) -> str | None:
        if self.bounds is None:
            return None
        if self.saturation is not None:
            return self.saturation
        return "clip" if self.quadratic else "barrier"

    def control_bounds(self, args: Args = None):
        """The box `(u_min, u_max)`, each of shape `(ny,)`, at these `args`
        (`(-inf, inf)` for an unbounded problem).

        **Raises:** `ValueError` for bounds of the wrong shape or order.
        """
        if self.bounds is None:
            inf = jnp.full((self.nu,), jnp.inf)
            return -inf, inf
        bounds = self.bounds(args) if callable(self.bounds) else self.bounds
        if not isinstance(bounds, tuple | list) or len(bounds) != 2:
            raise ValueError(
                "`bounds(args)` must return a pair `(u_min, u_max)`; got "
                f"{type(bounds).__name__}."
            )
        u_min, u_max = (jnp.asarray(b, dtype=float) for b in bounds)
        return check_bounds(u_min, u_max, self.nu, self._saturation)

    def _maximised_cost(self) -> Callable:
        """The cost the maximum condition maximises `w.u - C` against: `C`, or `C`
        plus the barrier for `saturation="barrier"`."""
        if self._saturation == "barrier":
            return BarrierCost(self.C, self.control_bounds)
        return self.C

    def pre_hamiltonian(self, q, y, pq, py, u, args: Args = None) -> Scalar:
        """`py.ydot(u) + pq.qdot - C(q, y, u)` at given controls `u` (the function the
        maximum condition maximises; `hamiltonian_value` is its maximum)."""
        q, y = self.system._q(q), self.system._y(y)
        qdot, GD, b = self.system._drift(q, y, args)
        return (_vdot(py, self._ydot(GD, b, u)) + _vdot(pq, qdot)
                - self.C(q, y, u, args))

    def switching_at(self, q, y, py, u, args: Args = None) -> Float[Array, " ny"]:
        """`w - dC/du (q, y, u)` at given controls (`switching_function` at the
        optimal ones)."""
        _, GD, _ = self.system._drift(q, y, args)
        return self._w(GD, py) - jax.grad(self.C, argnums=2)(q, y, u, args)

    def switching_function(self, q, y, py, args: Args = None) -> Float[Array, " ny"]:
        """`sigma = w - dC/du (q, y, u*)`, the multiplier of the box at the optimal
        control `u*` (`tdstar._bounds`): zero where no bound is active, `> 0` where
        `u_max` is, `< 0` where `u_min` is; for a cost without `u`, `sigma = w`, the
        classical switching function of bang-bang control. With the barrier it is
        `epsilon db/du`, which tends to the bounded problem's multiplier."""
        q, y = self.system._q(q), self.system._y(y)
        py = _check_vector("py", py, self.ny)
        _, GD, _ = self.system._drift(q, y, args)
        u = self._controls_from_w(q, y, self._w(GD, py), args)
        return self.switching_at(q, y, py, u, args)

    @property
    def nq(self) -> int:
        return self.system.nq

    @property
    def ny(self) -> int:
        return self.system.ny

    @property
    def nu(self) -> int:
        """The number of controls (`ny` here; a kinematic problem's own)."""
        return self.ny

    def C(self, q, y, u, args: Args = None) -> Scalar:
        """The running cost `C(q, y, u)`, its output checked to be a real scalar."""
        return _shaped("cost", self.cost(q, y, u, args), (), "a scalar")

    # -- section 3: the Lagrangian on D^(2) -----------------------------------------

    def lagrangian(self, q, y, ydot, args: Args = None) -> Scalar:
        """`L(q, y, ydot) = C(q, y, u(q, y, ydot))` on `D^(2)` (lagrangiancontrol)."""
        # Traced once per problem and argument shapes: the direct method differentiates
        # it in every block of its KKT system (`tdstar._core.tracing.traced_once`).
        return _traced_lagrangian(self, q, y, ydot, args)

    def regularity_matrix(self, q, y, ydot, args: Args = None) -> Float[Array, "k k"]:
        """The Hessian `d^2 L / dydot^A dydot^B` of section 4.3."""
        return jax.hessian(self.lagrangian, argnums=2)(q, y, ydot, args)

    def legendre(self, q, y, ydot, args: Args = None) -> Float[Array, " ny"]:
        """The Legendre transform `pA = dL/dydot^A` (section 4.3)."""
        return jax.grad(self.lagrangian, argnums=2)(q, y, ydot, args)

    def check_regularity(self, q, y, ydot, args: Args = None) -> Array:
        """Check at the point `(q, y, ydot)` that the problem is regular (section 4.3).

        Checks the system at `q` (`NonholonomicSystem.check`), then that the Hessian
        of `L` in `ydot` is non-singular (the paper's regularity condition,
        equivalently the cost's Hessian in `u` is), then, for a cost inverted by
        Newton's method, that the cost is strictly convex in `u` there, and, for a
        cost declared `quadratic`, that its Hessian in `u` is the same at `u` and at
        `u = 0`. Runs on concrete values (not under `jit`).

        **Returns:** the determinant of the Hessian of `L` in `ydot`.

        **Raises:** `ValueError` naming the failed check and the point.
        """
        q_np, y_np = _concrete("q", q), _concrete("y", y)
        ydot_np = _concrete("ydot", ydot)
        self.system.check(q_np, args)
        q, y, ydot = jnp.asarray(q_np), jnp.asarray(y_np), jnp.asarray(ydot_np)
        where = f"at q = {_fmt(q_np)}, y = {_fmt(y_np)}, ydot = {_fmt(ydot_np)}"
        hess_L, hess_C, hess_C0 = (
            np.asarray(x) for x in _regularity_data(self, q, y, ydot, args)
        )
        if not (np.all(np.isfinite(hess_L)) and np.all(np.isfinite(hess_C))):
            raise ValueError(
                f"regularity check failed {where}: the Hessian of L in ydot is not "
                f"finite.\nd^2L/dydot^2 =\n{_fmt(hess_L)}"
            )
        sv = np.linalg.svd(hess_L, compute_uv=False)
        if not sv[-1] > 1e3 * self.ny * np.finfo(float).eps * sv[0]:
            raise ValueError(
                f"regularity check failed {where}: the Hessian d^2L/dydot^A dydot^B "
                f"is singular (singular values {_fmt(sv)}), so the Legendre "
                "transform pA = dL/dydot^A cannot be inverted and there is no "
                "Hamiltonian on T*D (paper, section 4.3). Equivalently the cost's "
                f"Hessian in u is singular:\nd^2C/du^2 =\n{_fmt(hess_C)}"
            )
        if not self.quadratic:
            eig = np.linalg.eigvalsh(0.5 * (hess_C + hess_C.T))
            if not eig[0] > 0:
                raise ValueError(
                    f"convexity check failed {where}: the cost's Hessian in u has "
                    f"eigenvalues {_fmt(eig)}; inverting the Legendre transform by "
                    "Newton's method needs a strictly convex cost in u."
                )
        else:
            gap = np.max(np.abs(hess_C - hess_C0))
            if gap > 1e-10 * max(1.0, np.max(np.abs(hess_C0))):
                raise ValueError(
                    f"quadratic-cost check failed {where}: the cost was declared "
                    "`quadratic=True` but its Hessian in u differs between u and "
                    f"u = 0 by {gap:.3e}. Use `quadratic=False` (Newton's method)."
                )
        return jnp.asarray(np.linalg.det(hess_L))

    def _regularity_data(self, q, y, ydot, args):
        u = self.system.controls_from_motion(q, y, ydot, args, controls=self.controls)
        hess_C = jax.hessian(self.C, argnums=2)
        return (self.regularity_matrix(q, y, ydot, args), hess_C(q, y, u, args),
                hess_C(q, y, jnp.zeros_like(u), args))

    # -- section 4: the inverse Legendre transform and the Hamiltonian --------------

    def optimal_controls(self, q, y, py, args: Args = None) -> Float[Array, " ny"]:
        """The controls `u(q, y, py)` of the inverse Legendre transform (section 4.4).

        With `ydot = f(q, y) + B(q) u` (`B = (G^D)^{-1}` for forces, `I` for
        accelerations), `L(q, y, ydot) = C(q, y, u)` and `pA = dL/dydot^A =
        (B^{-T} dC/du)_A`, so the inverse Legendre transform is the solution `u` of
        `dC/du (q, y, u) = B^T py =: w`, the maximiser of `w.u - C(q, y, u)`
        (Pontryagin's maximum condition). Closed form for a quadratic cost; damped
        Newton with implicit derivatives otherwise.
        """
        q, y = self.system._q(q), self.system._y(y)
        py = _check_vector("py", py, self.ny)
        _, GD, _ = self.system._drift(q, y, args)
        return self._controls_from_w(q, y, self._w(GD, py), args)

    def _w(self, GD, py):
        return _spd_solve(GD, py) if self.controls == "force" else py

    def _controls_from_w(self, q, y, w, args):
        if self.bounds is not None:
            return self._bounded_controls(q, y, w, args)
        if self.quadratic:
            return self._quadratic_controls(q, y, w, args)
        return self._newton_controls(q, y, w, args)

    def _quadratic_controls(self, q, y, w, args):
        # Exact for a quadratic cost: one Newton step from u = 0,
        # u = W^{-1} (w - dC/du(0)), W = d^2 C / du^2.
        u0 = jnp.zeros_like(w)
        g0 = jax.grad(self.C, argnums=2)(q, y, u0, args)
        W = jax.hessian(self.C, argnums=2)(q, y, u0, args)
        return _spd_solve(W, w - g0)

    def _newton_controls(self, q, y, w, args):
        cost_dynamic, cost_static = eqx.partition(self._maximised_cost(), eqx.is_array)
        u, _ = _legendre_newton(
            (q, y, w, args, cost_dynamic),
            cost_static=cost_static,
            max_steps=self.max_newton,
        )
        return u

    def _bounded_controls(self, q, y, w, args):
        """The maximiser of `w.u - C(q, y, u)` (plus the barrier) on the box."""
        u_min, u_max = self.control_bounds(args)
        if not self.quadratic:  # the barrier (clipping needs a quadratic cost)
            return self._newton_controls(q, y, w, args)
        if cost_is_affine(self, args):
            if not is_traced((u_min, u_max)) and not (
                np.all(np.isfinite(u_min)) and np.all(np.isfinite(u_max))
            ):
                raise ValueError(
                    "A cost without a quadratic part in u (minimum time, C = 1) "
                    "needs finite `bounds` for every control: the maximum of a "
                    "linear function on an unbounded box is infinite."
                )
            # C = C0 + g.u (minimum time: C = 1): the maximiser of v.u, v = w - g,
            # on the box is bang-bang, and with the barrier it has a closed form
            # (`_bounds`).
            v = w - jax.grad(self.C, argnums=2)(q, y, jnp.zeros_like(w), args)
            if self._saturation == "clip":
                return bang(v, u_min, u_max)
            return affine_barrier_maximiser(v, u_min, u_max, epsilon_from(args))
        if self._saturation == "clip":
            # Exact for a diagonal W (checked where the Hamiltonian is traced): a
            # separable concave quadratic is maximised on a box one component at a
            # time, by its unconstrained maximiser clipped.
            return jnp.clip(self._quadratic_controls(q, y, w, args), u_min, u_max)
        return self._newton_controls(q, y, w, args)

    def inverse_legendre(self, q, y, py, args: Args = None) -> Float[Array, " ny"]:
        """`ydot(q, y, py)`, the inverse of `pA = dL/dydot^A` (section 4.4)."""
        q, y = self.system._q(q), self.system._y(y)
        py = _check_vector("py", py, self.ny)
        _, GD, b = self.system._drift(q, y, args)
        u = self._controls_from_w(q, y, self._w(GD, py), args)
        return self._ydot(GD, b, u)

    def _ydot(self, GD, b, u):
        if self.controls == "force":
            return _spd_solve(GD, u - b)
        return u - _spd_solve(GD, b)

    def hamiltonian_value(self, q, y, pq, py, args: Args = None) -> Scalar:
        """`H(q, y, pq, py) = pA ydot^A + pq_i rho^i_A y^A - L` (section 4.4).

        `ydot = ydot(q, y, py)` is the inverse Legendre transform, and
        `L(q, y, ydot) = C(q, y, u)` at the control `u` that produces it (by the
        definition of `L`, equation (lagrangiancontrol)), so `L` is evaluated at `u`
        directly rather than recovering `u` from `ydot` again.
        """
        q, y = self.system._q(q), self.system._y(y)
        pq = _check_vector("pq", pq, self.nq)
        py = _check_vector("py", py, self.ny)
        qdot, GD, b = self.system._drift(q, y, args)
        if self.controls == "force":
            # ydot = (G^D)^{-1} (u - b), so py.ydot = w.(u - b) with the same
            # w = (G^D)^{-1} py that the maximum condition needs (G^D symmetric):
            # one solve instead of two.
            w = _spd_solve(GD, py)
            w_b = _vdot(w, b)
        else:
            # ydot = u - (G^D)^{-1} b, w = py.
            w = py
            w_b = _vdot(_spd_solve(GD, py), b)
        return _maximum(self, q, y, w, args) - w_b + _vdot(pq, qdot)

    def hamiltonian(self) -> Hamiltonian:
        """The Hamiltonian on T*D as a `tdstar.Hamiltonian` (section 4.4).

        Usable directly by `tdstar.flow`, `tdstar.BVP`, `tdstar.solve` and
        `tdstar.sweep`; its `controls` gives the optimal controls `u(q, y, py)`,
        numbered like the basis. Parameters come through `args` at call time.

        It is `hamiltonian_value` written over the entries of the construction that
        are not zero for every `q` (found at random points when it is traced; see
        the comment above `_find_structure`), so that it compiles to about the
        arithmetic of a hand-derived Hamiltonian.
        """
        return Hamiltonian(
            _BuiltHamiltonian(self, _Parameters(self)),
            nq=self.nq,
            ny=self.ny,
            optimal_controls_fn=_BuiltControls(self),
            switching_fn=None if self.bounds is None else _BuiltSwitching(self),
        )


def cost_is_affine(problem, args) -> bool:
    """Whether a cost declared quadratic has no quadratic part (`C = C0 + g.u`, as
    minimum time's `C = 1`): every entry of its Hessian in `u` is a constant zero of
    the program (`tdstar._core.dependence`), decided at trace time."""
    own = getattr(problem, "_cost_is_affine", None)  # a kinematic problem's
    if own is not None:
        return own(args)
    return not structure_of(problem, args).cost_hessian


@eqx.filter_jit
def _regularity_data(problem, q, y, ydot, args):
    # One compiled evaluation of the Hessians that `check_regularity` inspects.
    return problem._regularity_data(q, y, ydot, args)


class _BuiltHamiltonian(eqx.Module):
    problem: OptimalControlProblem
    parameters: _Parameters = eqx.field(static=True)

    def __call__(self, q, y, pq, py, args):
        problem = self.problem
        structure = self.parameters.structure(args)
        if not structure.folds(problem.nq, problem.ny):
            return problem.hamiltonian_value(q, y, pq, py, args)
        return _hamiltonian_on_entries(problem, structure, q, y, pq, py, args)


class _BuiltLagrangian(eqx.Module):
    """`OptimalControlProblem.lagrangian` over the entries of the construction that
    are not zero (`_lagrangian_on_entries`), sharing the Hamiltonian's structure."""

    problem: OptimalControlProblem
    parameters: _Parameters = eqx.field(static=True)

    def __call__(self, q, y, ydot, args):
        problem = self.problem
        structure = self.parameters.structure(args)
        if not structure.folds(problem.nq, problem.ny):
            return problem.lagrangian(q, y, ydot, args)
        return _lagrangian_on_entries(problem, structure, q, y, ydot, args)


def built_lagrangian(problem: OptimalControlProblem, hamiltonian):
    """The entry-wise Lagrangian of `problem`, with the structure cache of its built
    `hamiltonian` (a BVP's, so that repeated solves of one BVP share one compiled
    program; a fresh cache for any other Hamiltonian); a subclass's own `lagrangian`
    where it overrides it."""
    if type(problem).lagrangian is not OptimalControlProblem.lagrangian:
        # A subclass that writes its Lagrangian out: that one, as written.
        return problem.lagrangian
    H = getattr(hamiltonian, "H", None)
    if isinstance(H, _BuiltHamiltonian) and _same_problem(H.problem, problem):
        return _BuiltLagrangian(problem, H.parameters)
    return _BuiltLagrangian(problem, _parameters_of(problem))


def _problem_key(problem):
    """A hashable key of a concrete problem (its structure and parameter values);
    `None` where a leaf is traced or the structure cannot be hashed."""
    leaves, treedef = jtu.tree_flatten(problem)
    if is_traced(leaves):
        return None

    def leaf_key(x):
        if not eqx.is_array(x):
            return x
        x = np.asarray(x)
        return x.shape, str(x.dtype), x.tobytes()

    key = (treedef, tuple(leaf_key(x) for x in leaves))
    try:
        hash(key)
    except TypeError:
        return None
    return key


def _same_problem(a, b) -> bool:
    """`a is b`, or the same concrete problem rebuilt (`eqx.tree_at` on a BVP
    rebuilds its nodes: the free final time's fixed-horizon seed did, and a user's
    or a sweep's may)."""
    if a is b:
        return True
    key = _problem_key(a)
    return key is not None and key == _problem_key(b)


# Structure caches of the problems given to `built_lagrangian` without their own
# Hamiltonian (the unbounded seed of a bounded problem, rebuilt per call): without
# it each call would bring a new static field, and `direct` would compile again
# every time (as it did for the free final time's seed).
_PARAMETERS: dict = {}
_PARAMETERS_MAX = 64


def _parameters_of(problem) -> _Parameters:
    key = _problem_key(problem)
    if key is None:
        return _Parameters(problem)
    if key not in _PARAMETERS:
        if len(_PARAMETERS) >= _PARAMETERS_MAX:
            _PARAMETERS.pop(next(iter(_PARAMETERS)))
        _PARAMETERS[key] = _Parameters(problem)
    return _PARAMETERS[key]


class _BuiltControls(eqx.Module):
    problem: OptimalControlProblem

    def __call__(self, q, y, pq, py, args):
        del pq
        return self.problem.optimal_controls(q, y, py, args)


class _BuiltSwitching(eqx.Module):
    problem: OptimalControlProblem

    def __call__(self, q, y, pq, py, args):
        del pq
        return self.problem.switching_function(q, y, py, args)




def _lagrangian(problem: OptimalControlProblem, q, y, ydot, args) -> Scalar:
    u = problem.system.controls_from_motion(q, y, ydot, args,
                                            controls=problem.controls)
    return problem.C(q, y, u, args)


_traced_lagrangian = traced_once(_lagrangian)
