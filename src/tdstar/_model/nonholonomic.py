"""From mechanics to the Hamiltonian on T*D: the paper's construction, by autodiff.

The paper (sections 2 to 4) starts from a nonholonomic mechanical system, a metric
`G` (the kinetic energy), a potential `V` and a constraint distribution `D` spanned by
vector fields `e_A = rho_A^i d/dq^i`, and a cost `C(q, y, u)`. From these it derives

1. the restricted metric `G^D_AB = G(e_A, e_B)`, the `G`-orthogonal projectors `P`
   onto `D` and `Q` onto its complement, and the nonholonomic bracket
   `[[X, Y]] = P [X, Y]` (section 2);
2. the nonholonomic Levi-Civita connection, with Christoffel symbols
   `nabla_{e_A} e_B = Gamma^C_AB e_C` fixed by symmetry with respect to `[[., .]]` and
   metricity (section 2);
3. the nonholonomic and the fully actuated controlled equations
   `qdot = rho y`, `ydot^C = -Gamma^C_AB y^A y^B - (G^D)^CB rho_B^i dV/dq^i + u^C`
   (sections 2 and 3);
4. the Lagrangian `L(q, y, ydot)` on `D^(2)` of equation (lagrangiancontrol), its
   regularity condition and the Legendre transform `pA = dL/dydot^A` (sections 3, 4.3);
5. the Hamiltonian `H = pA ydot^A + pq_i rho^i_A y^A - L` on T*D (section 4.4).

`NonholonomicSystem` does 1 to 3, `OptimalControlProblem` does 4 and 5 and returns a
`tdstar.Hamiltonian` that `tdstar.flow` and the shooting solver take unchanged. Every
derivative is taken by JAX: nothing is derived by hand, and nothing is baked into a
trace that `args` could carry.

**Two conventions for the controls.** Section 3 defines the controls as accelerations,
`nabla_gamma gamma + grad V = u^A e_A`, that is

    u^C = ydot^C + Gamma^C_AB y^A y^B + (G^D)^CB rho_B^i dV/dq^i   ("acceleration").

The paper's worked examples (sections 3.1, 3.2, 3.3) use instead the forces and torques
of the Lagrange-d'Alembert principle, the covariant acceleration lowered by the metric,

    u_A = G^D_AB (ydot^B + Gamma^B_CD y^C y^D) + rho_A^i dV/dq^i            ("force"),

and they number the controls in the opposite order to the basis: for the CVT the
paper's `u1 = ydot2 B - y1 y2 A / m` is tdstar's `u_2` and its `u2 = ydot1 / m` is
tdstar's `u_1`; for the Chaplygin sleigh the paper's `u1 = ydot2 / m` is `u_2` and its
`u2 = b ydot1 / J` is `u_1`. The costs `(u1^2 + u2^2) / 2` are symmetric, so the
Lagrangians and Hamiltonians do not depend on the labels. tdstar always numbers `u`
like the basis, `u_A` or `u^A` paired with `e_A`.

**The paper's misprints.** The sleigh's metric as printed in section 3.2 is not
consistent with the rest of that section; tdstar implements the reading
`diag(m, m, b J)`, which reproduces every printed formula (it is the printed metric at
`b = 1`), and two equations of the sleigh's Lagrangian submanifold (remark of section
4.2) are misprinted. The derivations are in `docs/errata.md`, with the tests that pin
them.

**What the built Hamiltonian computes.** The construction multiplies small matrices
full of entries that are zero for every `q`, which XLA cannot remove from
floating-point code. The Hamiltonian that `OptimalControlProblem.hamiltonian` returns
is therefore written over the entries that are not: those of the frame, the metric
and their derivatives, of the restricted metric (and whether it depends on `q`), of
the spray and of the cost's quadratic form, found by evaluating the mechanics at a
few random points (see `_find_structure`). Zeros never enter a product or a
derivative, and the sleigh's vanishing connection (`cos^2 + sin^2 = 1`) is dropped as
a hand derivation drops it. The matrix form, `OptimalControlProblem.hamiltonian_value`,
is the same function.

The paper's three systems are `cvt_problem`, `chaplygin_sleigh_problem` and
`chaplygin_obstacle_problem`, whose Hamiltonians are the hand-written `tdstar.cvt`,
`tdstar.chaplygin_sleigh` and `tdstar.chaplygin_obstacle`.
"""

import functools
from collections.abc import Callable
from typing import Literal, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import jax.tree_util as jtu
import numpy as np
from jax.custom_derivatives import SymbolicZero
from jaxtyping import Array, ArrayLike, Float

from .._core.custom_types import Args, Scalar
from .._core.implicit import implicit_solve
from .._core.misc import (
    check_float,
    check_int,
    evaluate_now,
    is_traced,
    jvp_where_nonzero,
    traced_once,
)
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
from .hamiltonian import Hamiltonian


_CONVENTIONS = ("force", "acceleration")


# ---------------------------------------------------------------------------------
# Small linear algebra that compiles away.
#
# The matrices here are k x k with k the rank of D (2 for every example in the
# paper). On CPU, `jnp.linalg.solve` is a LAPACK custom call that XLA cannot fuse
# with the few arithmetic operations around it, and that call alone costs more than a
# hand-written Hamiltonian's whole vector field. An unrolled square-root-free
# Cholesky factorisation `A = L D L^T` is a handful of scalar operations instead, and
# for a diagonal `A` (a frame orthogonal for the metric, as in all of the paper's
# examples) it reduces to one division per entry when written over the non-zero
# entries (`_spd_solve_entries` below). Both matrices solved with, the restricted metric
# and the cost's Hessian in u, are symmetric, and positive definite where the
# construction is valid (`NonholonomicSystem.check`,
# `OptimalControlProblem.check_regularity`).
# ---------------------------------------------------------------------------------

_UNROLL_MAX = 4


def _spd_solve(A: Float[Array, "k k"], b: Float[Array, "k *m"]) -> Array:
    """Solve `A x = b` for symmetric positive definite `A` (`L D L^T`, unrolled)."""
    k = A.shape[0]
    if k > _UNROLL_MAX:
        return jsl.cho_solve(jsl.cho_factor(A, lower=True), b)
    L = [[None] * k for _ in range(k)]
    d = [None] * k
    for j in range(k):
        s = A[j, j]
        for p in range(j):
            s = s - L[j][p] ** 2 * d[p]
        d[j] = s
        for i in range(j + 1, k):
            s = A[i, j]
            for p in range(j):
                s = s - L[i][p] * L[j][p] * d[p]
            L[i][j] = s / d[j]
    # L z = b (unit lower triangular), then D L^T x = z.
    z = [None] * k
    for i in range(k):
        s = b[i]
        for p in range(i):
            s = s - L[i][p] * z[p]
        z[i] = s
    x = [None] * k
    for i in reversed(range(k)):
        s = z[i] / d[i]
        for p in range(i + 1, k):
            s = s - L[p][i] * x[p]
        x[i] = s
    return jnp.stack(x)


def _mm(A: Array, B: Array) -> Array:
    """The matrix product `A @ B` for small operands, as a fusable multiply-and-sum.

    XLA lowers `@` to a `dot`, which on CPU is a separate library call per product;
    the frames and metrics here are a few entries each, and as elementwise arithmetic
    XLA fuses them with everything around them.
    """
    if A.ndim == 1:
        return _mm(A[None, :], B)[0]
    if B.ndim == 1:
        return _mm(A, B[:, None])[:, 0]
    return jnp.sum(A[:, :, None] * B[None, :, :], axis=1)


def _vdot(a: Array, b: Array) -> Array:
    return jnp.sum(a * b)


def _spd_inverse(A: Float[Array, "k k"]) -> Float[Array, "k k"]:
    return _spd_solve(A, jnp.eye(A.shape[0], dtype=A.dtype))


# ---------------------------------------------------------------------------------
# Checks.
# ---------------------------------------------------------------------------------


def _fmt(x) -> str:
    return np.array2string(np.asarray(x), precision=6, separator=", ")


def _concrete(name: str, x) -> np.ndarray:
    """The value of a check's input, which must be concrete (not traced)."""
    try:
        return np.asarray(x, dtype=float)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        raise ValueError(
            f"`{name}` must be a concrete array to check it; this check inspects "
            "values and cannot run under `jax.jit` or `jax.vmap`. Call it outside of "
            "transformations, at a sample point."
        ) from None


def _shaped(name: str, value, shape: tuple[int, ...], what: str) -> Array:
    """Trace-time check of the shape and dtype of a user callable's output."""
    value = jnp.asarray(value)
    if value.shape != shape:
        raise ValueError(
            f"`{name}` must return {what} of shape {shape}; it returned shape "
            f"{value.shape}."
        )
    if not jnp.issubdtype(value.dtype, jnp.floating):
        raise ValueError(
            f"`{name}` must return a real floating array; it returned dtype "
            f"{value.dtype}."
        )
    return value


def _check_vector(name: str, x, n: int) -> Array:
    x = check_float(name, x)
    if x.shape != (n,):
        raise ValueError(f"`{name}` must have shape ({n},); got shape {x.shape}.")
    return x


def _check_convention(controls: str) -> str:
    if controls not in _CONVENTIONS:
        raise ValueError(
            f"`controls` must be 'force' or 'acceleration'; got {controls!r}."
        )
    return controls


# ---------------------------------------------------------------------------------
# The mechanical system.
# ---------------------------------------------------------------------------------


class NonholonomicSystem(eqx.Module):
    """A nonholonomic mechanical system `(G, V, D)` (paper, Definition 2.1), in a frame.

    `D` is spanned by the columns `e_A = rho_A^i d/dq^i` of `basis(q)`; the adapted
    velocities `y^A` are the components of `qdot = rho(q) y` in that frame. Every
    quantity below is a jittable function of `q` (and `args`), derived by automatic
    differentiation from the three callables.

    **Arguments:**

    - `metric`: `metric(q, args) -> (nq, nq)`, the kinetic energy metric `G_ij(q)`,
        symmetric positive definite.
    - `basis`: `basis(q, args) -> (nq, ny)`, whose columns are the vector fields
        `e_A` spanning `D`, linearly independent (rank `ny`).
    - `potential`: `potential(q, args) -> scalar`, the potential energy `V(q)`, or
        `None` for `V = 0`.
    - `nq`: the dimension of the configuration space Q.
    - `ny`: the rank of D, the number of adapted velocities.

    Parameters that may change between calls (masses, inertias) should come through
    `args`, or be array fields of an `equinox.Module` passed as a callable, so that
    they are traced and a new value does not recompile.

    **Raises:**

    - `ValueError` at construction if a callable is not callable or `nq`, `ny` are
        not positive ints with `ny <= nq`; at trace time if a callable returns the
        wrong shape or dtype. Values (symmetry, definiteness, rank) are checked at a
        point by `check`.
    """

    metric: Callable[..., ArrayLike]
    basis: Callable[..., ArrayLike]
    potential: Callable[..., ArrayLike] | None = None
    nq: int = eqx.field(static=True, kw_only=True)
    ny: int = eqx.field(static=True, kw_only=True)

    def __check_init__(self):
        for name in ("nq", "ny"):
            check_int(name, getattr(self, name))
        if self.ny > self.nq:
            raise ValueError(
                f"`ny` (the rank of D) cannot exceed `nq` (the dimension of Q); got "
                f"ny={self.ny}, nq={self.nq}."
            )
        for name in ("metric", "basis"):
            if not callable(getattr(self, name)):
                raise ValueError(f"`{name}` must be callable.")
        if self.potential is not None and not callable(self.potential):
            raise ValueError("`potential` must be callable or None.")

    # -- the user's callables, with their shapes checked at trace time ------------

    def _q(self, q) -> Array:
        return _check_vector("q", q, self.nq)

    def _y(self, y) -> Array:
        return _check_vector("y", y, self.ny)

    def G(self, q, args: Args = None) -> Float[Array, "nq nq"]:
        """The metric `G_ij(q)`."""
        return _shaped(
            "metric", self.metric(q, args), (self.nq, self.nq), "the metric matrix"
        )

    def rho(self, q, args: Args = None) -> Float[Array, "nq ny"]:
        """The frame `rho^i_A(q)`, column `A` the vector field `e_A`."""
        return _shaped(
            "basis", self.basis(q, args), (self.nq, self.ny), "the frame rho^i_A"
        )

    def V(self, q, args: Args = None) -> Scalar:
        """The potential energy `V(q)` (zero if none was given)."""
        if self.potential is None:
            return jnp.zeros((), dtype=jnp.result_type(q))
        return _shaped("potential", self.potential(q, args), (), "a scalar")

    # -- section 2: metric, projectors, brackets, connection ------------------------

    def restricted_metric(self, q, args: Args = None) -> Float[Array, "ny ny"]:
        """The restricted metric `G^D_AB = G(e_A, e_B) = rho^T G rho` (section 2)."""
        q = self._q(q)
        rho = self.rho(q, args)
        return _mm(_mm(rho.T, self.G(q, args)), rho)

    def restricted_metric_inverse(self, q, args: Args = None) -> Float[Array, "ny ny"]:
        """The inverse `(G^D)^AB` of the restricted metric."""
        return _spd_inverse(self.restricted_metric(q, args))

    def projector(self, q, args: Args = None) -> Float[Array, "nq nq"]:
        """The `G`-orthogonal projector `P: TQ -> D` (section 2), as a matrix `P^i_j`.

        `P = rho (G^D)^{-1} rho^T G`: it fixes `D` (`P rho = rho`) and kills the
        `G`-orthogonal complement, since `rho^T G v = 0` for `v` in `D^perp`. In the
        paper's tensor notation `P = P^i_j dq^j (x) d/dq^i`.
        """
        q = self._q(q)
        rho, G = self.rho(q, args), self.G(q, args)
        GD = rho.T @ G @ rho
        return rho @ _spd_solve(GD, rho.T @ G)

    def complement_projector(self, q, args: Args = None) -> Float[Array, "nq nq"]:
        """The `G`-orthogonal projector `Q = I - P: TQ -> D^perp` (section 2)."""
        return jnp.eye(self.nq) - self.projector(q, args)

    def lie_bracket(self, q, args: Args = None) -> Float[Array, "nq ny ny"]:
        """The Lie brackets `[e_A, e_B]^i` of the frame, indexed `[i, A, B]`.

        `[X, Y]^i = X^j d_j Y^i - Y^j d_j X^i`, from the Jacobian of `basis`.
        """
        q = self._q(q)
        rho = self.rho(q, args)
        drho = jax.jacfwd(self.rho)(q, args)  # [i, A, j] = d_j rho^i_A
        return jnp.einsum("ibj,ja->iab", drho, rho) - jnp.einsum(
            "iaj,jb->iab", drho, rho
        )

    def structure_functions(self, q, args: Args = None) -> Float[Array, "ny ny ny"]:
        """The structure functions of the nonholonomic bracket, indexed `[C, A, B]`.

        `[[e_A, e_B]] = P [e_A, e_B] = C^C_AB e_C` (section 2). The components of
        `P v` in the frame are `(G^D)^{-1} rho^T G v`.
        """
        q = self._q(q)
        rho, G = self.rho(q, args), self.G(q, args)
        GD = rho.T @ G @ rho
        lowered = jnp.einsum("jd,jk,kab->dab", rho, G, self.lie_bracket(q, args))
        k = self.ny
        return _spd_solve(GD, lowered.reshape(k, k * k)).reshape(k, k, k)

    def nonholonomic_bracket(self, q, args: Args = None) -> Float[Array, "nq ny ny"]:
        """The nonholonomic brackets `[[e_A, e_B]]^i = (P [e_A, e_B])^i`, `[i,A,B]`."""
        q = self._q(q)
        return jnp.einsum(
            "ic,cab->iab", self.rho(q, args), self.structure_functions(q, args)
        )

    def christoffel(self, q, args: Args = None) -> Float[Array, "ny ny ny"]:
        """The Christoffel symbols of the nonholonomic Levi-Civita connection.

        Indexed `[C, A, B]`: `nabla_{e_A} e_B = Gamma^C_AB e_C` (section 2). The
        connection is the one with the two defining properties of section 2,
        symmetry `nabla_X Y - nabla_Y X = [[X, Y]]` and metricity with respect to
        `G^D`. Exactly as for the Levi-Civita connection, those two properties give
        the Koszul formula, here written in the frame `e_A` with the nonholonomic
        bracket in place of the Lie bracket:

            2 Gamma_ABD = e_A(g_BD) + e_B(g_DA) - e_D(g_AB)
                          + C_ABD - C_BDA + C_DAB,

        where `g = G^D`, `Gamma_ABD = g(nabla_{e_A} e_B, e_D)`,
        `C_ABD = g([[e_A, e_B]], e_D) = G([e_A, e_B], e_D)` (the projection drops out
        against `e_D` in D, as `P` is `G`-orthogonal), and `e_A(f) = rho^i_A d_i f`.
        Then `Gamma^C_AB = g^CD Gamma_ABD`.
        """
        q = self._q(q)
        rho, G = self.rho(q, args), self.G(q, args)
        GD = rho.T @ G @ rho
        dGD = jax.jacfwd(self.restricted_metric)(q, args)  # [A, B, i] = d_i g_AB
        e_g = jnp.einsum("abi,ic->abc", dGD, rho)  # [A, B, C] = e_C(g_AB)
        C = jnp.einsum("iab,ij,jd->abd", self.lie_bracket(q, args), G, rho)
        lowered = 0.5 * (
            jnp.einsum("bda->abd", e_g)
            + jnp.einsum("dab->abd", e_g)
            - e_g
            + C
            - jnp.einsum("bda->abd", C)
            + jnp.einsum("dab->abd", C)
        )
        k = self.ny
        # Gamma^C_AB = g^CD Gamma_ABD: move D to the front and solve with g.
        front = jnp.einsum("abd->dab", lowered).reshape(k, k * k)
        return _spd_solve(GD, front).reshape(k, k, k)

    def spray(self, q, y, args: Args = None) -> Float[Array, " ny"]:
        """The lowered geodesic spray `s_D = G^D_DC Gamma^C_AB y^A y^B`.

        Computed without the Christoffel symbols, from the Lagrange-d'Alembert
        principle (section 2): along an admissible curve, `qdot = rho y = Y` and
        `qddot = (D_Y rho) y + rho ydot`, and the metric's Euler-Lagrange expression
        projected on the frame is

            rho^T (G qddot + (D_Y G) Y - (1/2) grad_q <Y, G(q) Y>)
                = G^D ydot + rho^T (G (D_Y rho) y + (D_Y G) Y - (1/2) grad <Y, G Y>),

        where `D_Y` is the derivative along `Y` and the gradient is taken at fixed
        `Y`. The nonholonomic equations say that it equals `G^D (ydot + Gamma y y)`,
        so `s = rho^T (G (D_Y rho) y + (D_Y G) Y - (1/2) grad <Y, G Y>)`. This costs
        one forward and one reverse pass, instead of the Jacobians of `G^D` and of
        the frame that `christoffel` needs; the tests check the two against each
        other to round-off. Only the symmetric part of `Gamma` enters.
        """
        q, y = self._q(q), self._y(y)
        rho = self.rho(q, args)
        Y = _mm(rho, y)
        _, rho_dot = jax.jvp(lambda q_: self.rho(q_, args), (q,), (Y,))
        G, G_dot = jax.jvp(lambda q_: self.G(q_, args), (q,), (Y,))
        grad_kinetic = jax.grad(lambda q_: _vdot(Y, _mm(self.G(q_, args), Y)))(q)
        return _mm(
            rho.T, _mm(G, _mm(rho_dot, y)) + _mm(G_dot, Y) - 0.5 * grad_kinetic
        )

    def restricted_lagrangian(self, q, y, args: Args = None) -> Scalar:
        """The restricted Lagrangian `l = G^D(y, y) / 2 - V` on D (section 2)."""
        q, y = self._q(q), self._y(y)
        return 0.5 * y @ self.restricted_metric(q, args) @ y - self.V(q, args)

    def potential_force(self, q, args: Args = None) -> Float[Array, " ny"]:
        """The frame components `rho_A^i dV/dq^i = e_A(V)` of `dV`."""
        q = self._q(q)
        return _mm(self.rho(q, args).T, jax.grad(self.V)(q, args))

    # -- sections 2 and 3: the equations of motion ---------------------------------

    def _drift(self, q, y, args):
        """`(qdot, G^D, b)` with `G^D ydot = u_force - b` on admissible curves."""
        rho = self.rho(q, args)
        GD = _mm(_mm(rho.T, self.G(q, args)), rho)
        b = self.spray(q, y, args) + self.potential_force(q, args)
        return _mm(rho, y), GD, b

    def nonholonomic_equations(
        self, q, y, args: Args = None
    ) -> tuple[Float[Array, " nq"], Float[Array, " ny"]]:
        """The unforced nonholonomic equations (section 2): `(qdot, ydot)` with

        `qdot = rho y`, `ydot = -Gamma y y - (G^D)^{-1} rho^T dV`.
        """
        q, y = self._q(q), self._y(y)
        qdot, GD, b = self._drift(q, y, args)
        return qdot, -_spd_solve(GD, b)

    def controlled_equations(
        self, q, y, u, args: Args = None, *, controls: str = "force"
    ) -> tuple[Float[Array, " nq"], Float[Array, " ny"]]:
        """The fully actuated controlled equations (section 3): `(qdot, ydot)`.

        - `controls="force"`: `G^D (ydot + Gamma y y) + rho^T dV = u` (the forces and
            torques of the paper's examples);
        - `controls="acceleration"`: `ydot + Gamma y y + (G^D)^{-1} rho^T dV = u`
            (section 3's definition).

        `u` is numbered like the basis (see the module docstring for the paper's
        permuted labels).
        """
        _check_convention(controls)
        q, y, u = self._q(q), self._y(y), _check_vector("u", u, self.ny)
        qdot, GD, b = self._drift(q, y, args)
        if controls == "force":
            return qdot, _spd_solve(GD, u - b)
        return qdot, u - _spd_solve(GD, b)

    def controls_from_motion(
        self, q, y, ydot, args: Args = None, *, controls: str = "force"
    ) -> Float[Array, " ny"]:
        """The controls `u` that produce the acceleration `ydot` at `(q, y)`.

        The inverse of `controlled_equations`: `u_A = G^D_AB (ydot^B + Gamma y y) +
        e_A(V)` for `"force"`, `u^C = ydot^C + Gamma^C y y + (G^D)^CB e_B(V)` for
        `"acceleration"`.
        """
        _check_convention(controls)
        q, y = self._q(q), self._y(y)
        ydot = _check_vector("ydot", ydot, self.ny)
        _, GD, b = self._drift(q, y, args)
        if controls == "force":
            return _mm(GD, ydot) + b
        return ydot + _spd_solve(GD, b)

    # -- checks at a point ----------------------------------------------------------

    def check(self, q, args: Args = None) -> None:
        """Check the system at the point `q`: metric and frame are valid there.

        Runs on concrete values (not under `jit`). Three checks, each named in the
        error: the metric is symmetric, the metric is positive definite, the frame
        has full rank `ny`.

        **Raises:** `ValueError` naming the failed check and the point.
        """
        q_np = _concrete("q", q)
        q = self._q(jnp.asarray(q_np))
        G = _concrete("metric(q, args)", self.G(q, args))
        rho = _concrete("basis(q, args)", self.rho(q, args))
        where = f"at q = {_fmt(q_np)}"
        if not (np.all(np.isfinite(G)) and np.all(np.isfinite(rho))):
            raise ValueError(
                f"finiteness check failed {where}: the metric or the basis is not "
                f"finite there.\nmetric =\n{_fmt(G)}\nbasis =\n{_fmt(rho)}"
            )
        scale = np.max(np.abs(G))
        asym = np.max(np.abs(G - G.T))
        if asym > 1e3 * np.finfo(float).eps * scale:
            raise ValueError(
                f"metric symmetry check failed {where}: max |G - G^T| = {asym:.3e} "
                f"(relative to max |G| = {scale:.3e}). A kinetic energy metric is "
                f"symmetric.\nmetric =\n{_fmt(G)}"
            )
        eig = np.linalg.eigvalsh(0.5 * (G + G.T))
        if not eig[0] > 1e3 * np.finfo(float).eps * max(scale, eig[-1]):
            raise ValueError(
                f"metric positive-definiteness check failed {where}: the smallest "
                f"eigenvalue of the metric is {eig[0]:.3e} (largest {eig[-1]:.3e}). A "
                f"kinetic energy metric is positive definite.\nmetric =\n{_fmt(G)}"
            )
        sv = np.linalg.svd(rho, compute_uv=False)
        tol = max(rho.shape) * np.finfo(float).eps * sv[0] * 1e3
        rank = int(np.sum(sv > tol))
        if rank < self.ny:
            raise ValueError(
                f"basis rank check failed {where}: the {self.ny} columns e_A of "
                f"`basis` span a space of rank {rank} (singular values "
                f"{_fmt(sv)}). They must be linearly independent to be a frame of D."
                f"\nbasis =\n{_fmt(rho)}"
            )


# ---------------------------------------------------------------------------------
# The Hamiltonian written over the non-zero entries.
#
# The construction multiplies small matrices full of zeros that are there for every
# `q`: a frame `rho` with constant zero entries, a diagonal metric, their
# derivatives. XLA cannot remove `x * 0` from floating-point code (it would change
# `inf * 0 = nan`), so a matrix-form Hamiltonian carries every one of those products
# and every one of their derivatives. A person deriving H by hand first notes which
# entries vanish, which quantities do not depend on `q`, and that the sleigh's
# connection is zero, and then writes only what remains. The built Hamiltonian does
# the same: `_find_structure` evaluates the mechanics at a few random points and
# records, as plain Python tuples,
#
# - the non-zero entries of the frame, of the metric and of their derivatives
#   (exact zeros: a structurally zero entry evaluates to 0.0 at every point);
# - the entries of `G^D` that vanish identically and whether `G^D` depends on `q`
#   (to round-off, since these can vanish by identities such as
#   `cos^2 + sin^2 = 1`, as for the sleigh);
# - the components of the lowered spray `s_D = G^D_DC Gamma^C_AB y^A y^B` and of
#   the potential force `e_A(V)` that vanish identically (to round-off: the sleigh's
#   connection is zero, by the same identity).
#
# `_hamiltonian_on_entries` then writes H as sums over those entries only (Python
# loops, unrolled at trace time, so that the result is scalar arithmetic that XLA
# fuses), with `None` standing for an entry that is zero for every `q`. Zeros thus
# never enter a product or a derivative, and JAX differentiates the lean program.
#
# The points are random, and so are the values given to `args` there (uniform in
# (0.5, 1.5)), so that the structure does not depend on values that change between
# calls. The problem's own parameters (the array fields of its modules) keep the
# values they have when `hamiltonian()` is called, because the identities that make
# entries vanish relate them (the sleigh's metric has m twice): an entry that
# vanishes only for those particular values (a parameter set to zero) would be
# dropped for other values too, so such a parameter belongs in `args`. The cost's
# quadratic form becomes numbers only where it is also the same for random
# parameter values. An entry that is non-finite at a sample point counts as non-zero
# and as depending on `q`, so that a domain error can only keep work in.
# ---------------------------------------------------------------------------------

_SAMPLES = 3
# An entry counts as vanishing identically where it is below this fraction of the
# scale of the terms that make it up at every sample point: round-off of O(1)
# random data is ~1e-16, a non-zero function of O(1) random data is far above.
_NEGLIGIBLE = 1e-10


class _Structure(NamedTuple):
    """The entries of the construction that are not zero for every `q` (static)."""

    rho: tuple[tuple[int, int], ...]  # (i, A): rho^i_A
    metric: tuple[tuple[int, int], ...]  # (i, j): G_ij
    restricted: tuple[tuple[int, int], ...]  # (A, B), A <= B: G^D_AB
    # Where G^D does not depend on q: a point at which to evaluate it (a sample
    # point, where the mechanics are finite), else None.
    restricted_at: tuple[float, ...] | None
    spray: tuple[int, ...]  # D: s_D(q, y) not identically zero
    force: tuple[int, ...]  # A: e_A(V) not identically zero
    rho_dot: tuple[tuple[int, int], ...]  # (i, A): d_j rho^i_A != 0 for some j
    metric_dot: tuple[tuple[int, int], ...]  # (i, j): d_k G_ij != 0 for some k
    metric_partials: tuple[tuple[int, tuple[tuple[int, int], ...]], ...]
    potential_grad: tuple[int, ...]  # i: d_i V != 0
    # A quadratic cost C = C(q, y, 0) + g.u + u.W u / 2: the non-zero entries of
    # W (A <= B) and g, and their values where they are numbers (the same at every
    # sample point for all parameter values, as for |u|^2 / 2), else None.
    cost_hessian: tuple[tuple[int, int], ...] = ()
    cost_hessian_value: tuple[float, ...] | None = None
    cost_gradient: tuple[int, ...] = ()
    cost_gradient_value: tuple[float, ...] | None = None
    # For each entry of `rho` and `metric`, its partials (`_Partials`).
    rho_entry_partials: tuple["_Partials", ...] = ()
    metric_entry_partials: tuple["_Partials", ...] = ()

    def folds(self, nq: int, ny: int) -> bool:
        """Whether anything vanishes: for a dense frame and metric, a restricted
        metric that depends on `q` and a full spray, the entry-wise program is only
        longer to trace and compile than the matrix form."""
        return (len(self.rho) < nq * ny or len(self.metric) < nq * nq
                or self.restricted_at is not None or len(self.spray) < ny)


def _concrete_leaf(x):
    """A leaf's concrete value, or None for a traced array."""
    if not eqx.is_array(x):
        return x
    try:
        return np.asarray(x)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return None


def _stand_in(tree, rng, *, keep_concrete: bool):
    """`tree` with its floating leaves replaced by random values in (0.5, 1.5); with
    `keep_concrete`, only its traced ones."""

    # numpy arrays: concrete also while a caller is being traced (`jnp.asarray` would
    # be staged into that trace, and inside a custom derivative rule being linearised
    # it is, even under `jax.ensure_compile_time_eval`).
    def leaf(x):
        kept = _concrete_leaf(x)
        if keep_concrete and kept is not None and eqx.is_array(x):
            return kept
        if isinstance(x, float) or (
            eqx.is_array(x) and jnp.issubdtype(x.dtype, jnp.floating)
        ):
            return np.asarray(rng.uniform(0.5, 1.5, np.shape(x)), jnp.result_type(x))
        if eqx.is_array(x):
            return np.ones(x.shape, x.dtype) if kept is None else kept
        return x

    return jtu.tree_map(leaf, tree)


class _Parameters:
    """The problem as it was when its Hamiltonian was built, parameter values
    included, and its structure for each kind of `args` met so far (a Hamiltonian
    is traced many times, by its value, its vector field and their derivatives in
    each integrator): a static field, compared by identity."""

    def __init__(self, problem):
        self.problem = problem
        self._structures = {}

    def structure(self, args) -> "_Structure":
        leaves, treedef = jtu.tree_flatten(args)
        key = (treedef, tuple((np.shape(x), jnp.result_type(x)) if eqx.is_array(x)
                              or isinstance(x, float) else x for x in leaves))
        try:
            hash(key)
        except TypeError:  # an unhashable static leaf in args
            return _find_structure(self.problem, args)
        if key not in self._structures:
            self._structures[key] = _find_structure(self.problem, args)
        return self._structures[key]


@eqx.filter_jit
def _derivatives(problem, args, q, y) -> dict[str, Array]:
    """The frame, metric, potential and cost and their derivatives at one point."""
    system = problem.system
    values = dict(
        rho=system.rho(q, args),
        G=system.G(q, args),
        drho=jax.jacfwd(system.rho)(q, args),  # [i, A, k] = d_k rho^i_A
        dG=jax.jacfwd(system.G)(q, args),  # [i, j, k] = d_k G_ij
        ddrho=jax.jacfwd(jax.jacfwd(system.rho))(q, args),  # [i, A, k, l]
        ddG=jax.jacfwd(jax.jacfwd(system.G))(q, args),  # [i, j, k, l]
        dV=jax.grad(system.V)(q, args),
    )
    if problem.quadratic:
        u0 = jnp.zeros(system.ny, q.dtype)
        values["W"] = jax.hessian(problem.C, argnums=2)(q, y, u0, args)
        values["g"] = jax.grad(problem.C, argnums=2)(q, y, u0, args)
    return values


def _sample(problem, args, q, y) -> dict[str, np.ndarray]:
    """The mechanics at one point, as numpy arrays: `_derivatives`, and from them
    `G^D`, its derivatives and the spray (`NonholonomicSystem.spray`)."""
    values = evaluate_now(_derivatives, problem, args, np.asarray(q), np.asarray(y))
    s = {k: np.asarray(v) for k, v in values.items()}
    rho, G, drho, dG = s["rho"], s["G"], s["drho"], s["dG"]
    s["GD"] = rho.T @ G @ rho
    s["dGD"] = (np.einsum("iak,ij,jb->abk", drho, G, rho)
                + np.einsum("ia,ijk,jb->abk", rho, dG, rho)
                + np.einsum("ia,ij,jbk->abk", rho, G, drho))
    Y = rho @ y
    kinetic_grad = np.einsum("i,ijk,j->k", Y, dG, Y)
    s["spray"] = rho.T @ (G @ (drho @ Y) @ y + (dG @ Y) @ Y - 0.5 * kinetic_grad)
    s["q"], s["y"] = q, y
    return s


def _nonzero(x) -> bool:
    return not np.all(x == 0)  # NaN counts as non-zero


def _negligible(x, scale) -> bool:
    return bool(np.all(np.abs(x) <= _NEGLIGIBLE * scale))  # NaN is not negligible


def _find_structure(problem: "OptimalControlProblem", args) -> _Structure:
    """The structure of `problem` (see the section comment), from random points.

    Runs eagerly, also while a caller is being traced: it reads the shapes of
    `args` and the concrete parameter values of `problem`, never traced values.
    """
    nq, ny = problem.nq, problem.ny
    rng = np.random.default_rng(0)
    samples = []
    for _ in range(_SAMPLES):
        q = rng.uniform(0.2, 0.8, nq)
        y = rng.uniform(0.5, 1.5, ny) * rng.choice([-1, 1], ny)
        samples.append(_sample(_stand_in(problem, rng, keep_concrete=True),
                               _stand_in(args, rng, keep_concrete=False), q, y))

    def entries(key, shape):
        # For a derivative, `s[key][idx]` is the vector of its partials.
        return tuple(idx for idx in np.ndindex(*shape)
                     if any(_nonzero(s[key][idx]) for s in samples))

    rho = entries("rho", (nq, ny))
    metric = entries("G", (nq, nq))
    rho_dot = entries("drho", (nq, ny))
    metric_dot = entries("dG", (nq, nq))
    metric_partials = tuple(
        (k, ij) for k in range(nq)
        if (ij := tuple(idx for idx in metric_dot
                        if any(_nonzero(s["dG"][idx + (k,)]) for s in samples)))
    )
    potential_grad = tuple(i for i in range(nq)
                           if any(_nonzero(s["dV"][i]) for s in samples))

    def partials(key, idx):
        # The first and second partials of entry `idx` that are non-zero at some
        # sample point; beyond the second, unknown (None).
        d, dd = "d" + key, "dd" + key
        return tuple(
            (k, tuple((j, None) for j in range(nq)
                      if any(_nonzero(s[dd][idx + (k, j)]) for s in samples)))
            for k in range(nq) if any(_nonzero(s[d][idx + (k,)]) for s in samples)
        )

    lean = dict(rho_entry_partials=tuple(partials("rho", idx) for idx in rho),
                metric_entry_partials=tuple(partials("G", idx) for idx in metric))

    def scale(s, *keys):
        return np.prod([1 + np.max(np.abs(s[k]), initial=0) for k in keys])

    # G^D_AB is a sum over rho^i_A G_ij rho^j_B: zero if no term is, or if the
    # terms cancel at every point.
    restricted = tuple(
        (a, b) for a in range(ny) for b in range(a, ny)
        if any((i, a) in rho and (j, b) in rho for i, j in metric)
        and (a == b or not all(_negligible(s["GD"][a, b], scale(s, "rho", "rho", "G"))
                               for s in samples))
    )
    restricted_at = tuple(float(x) for x in samples[0]["q"]) if all(
        _negligible(s["dGD"], scale(s, "rho", "rho", "G", "drho", "dG"))
        for s in samples
    ) else None
    spray = tuple(
        d for d in range(ny)
        if (rho_dot or metric_dot)
        and not all(_negligible(s["spray"][d],
                                scale(s, "rho", "rho", "rho", "G", "drho", "dG", "y",
                                      "y"))
                    for s in samples)
    )
    force = tuple(a for a in range(ny)
                  if any((i, a) in rho for i in potential_grad))
    cost = {}
    if problem.quadratic:
        W = tuple((a, b) for a, b in entries("W", (ny, ny)) if a <= b)
        g = tuple(a for (a,) in entries("g", (ny,)))

        def number(key, idx):
            values = [s[key] for s in samples]
            same = all(np.array_equal(v, values[0]) for v in values)
            return tuple(float(values[0][i]) for i in idx) if same else None

        # The numbers must not depend on the parameters either: one more sample
        # with random values for them.
        samples.append(_sample(_stand_in(problem, rng, keep_concrete=False),
                               _stand_in(args, rng, keep_concrete=False), q, y))
        cost = dict(cost_hessian=W, cost_hessian_value=number("W", W),
                    cost_gradient=g, cost_gradient_value=number("g", g))
    return _Structure(rho, metric, restricted, restricted_at, spray, force,
                      rho_dot, metric_dot, metric_partials, potential_grad, **cost,
                      **lean)


# Arithmetic on entries, `None` being an entry that is zero for every `q`.


def _sum(terms):
    total = None
    for t in terms:
        if t is not None:
            total = t if total is None else total + t
    return total


def _is_one(x) -> bool:
    return isinstance(x, float) and x == 1.0


def _prod(*factors):
    if any(f is None for f in factors):
        return None
    factors = [f for f in factors if not _is_one(f)] or [1.0]
    out = factors[0]
    for f in factors[1:]:
        out = out * f
    return out


def _div(a, b):
    if a is None:
        return None
    return a if _is_one(b) else a / b


def _sub(a, b):
    if b is None:
        return a
    return -b if a is None else a - b


def _dot(a, b):
    return _sum(_prod(x, y) for x, y in zip(a, b))


def _spd_solve_entries(A, b):
    """`A x = b` for symmetric positive definite `A` given as entries (lists, with
    `None` for zero), by the unrolled `L D L^T` factorisation of `_spd_solve`; the
    zeros of a diagonal `A` leave one reciprocal per entry.

    The pivots are inverted once and multiplied by: where `A` is known while
    tracing (a restricted metric that does not depend on `q`), the reciprocals are
    numbers to XLA, and what remains in the value and in its derivatives is
    multiplications, as in a hand-derived Hamiltonian with `1 / m` written out."""
    k = len(b)
    L = [[None] * k for _ in range(k)]
    d = [None] * k
    inv = [None] * k
    for j in range(k):
        d[j] = _sub(A[j][j], _sum(_prod(L[j][p], L[j][p], d[p]) for p in range(j)))
        inv[j] = _div(1.0, d[j])
        for i in range(j + 1, k):
            s = _sub(A[i][j], _sum(_prod(L[i][p], L[j][p], d[p]) for p in range(j)))
            L[i][j] = _prod(s, inv[j])
    z = [None] * k
    for i in range(k):
        z[i] = _sub(b[i], _sum(_prod(L[i][p], z[p]) for p in range(i)))
    x = [None] * k
    for i in reversed(range(k)):
        s = _prod(z[i], inv[i])
        x[i] = _sub(s, _sum(_prod(L[p][i], x[p]) for p in range(i + 1, k)))
    return x


def _entries(fn, pattern, shape) -> dict:
    """The entries `fn()[idx]` for `idx` in `pattern`, of an array of `shape`.

    Where the pattern has zeros, each entry comes from its own call of `fn`: the
    calls compute the same values and XLA merges them, and what one call per entry
    buys is the reverse-mode derivative: each entry's cotangent then flows back
    through the user's code on its own, instead of being scattered into a dense
    matrix of zeros that XLA cannot fold away. A full pattern has no zeros to
    scatter, and one call traces and compiles faster.
    """
    if len(pattern) == np.prod(shape):
        value = fn()
        return {idx: value[idx] for idx in pattern}
    return {idx: fn()[idx] for idx in pattern}


# The partials of one entry of a user's function of `q`: `None` where they are not
# known, else `((k, partials of d_k entry), ...)` over the `k` for which `d_k entry`
# is not zero for every `q`.
_Partials = tuple | None


def _lean(values, q, entries: tuple[tuple[tuple, _Partials], ...]) -> tuple:
    """`values(q)`, a tuple of entries of a user's function of `q`, ordered like
    `entries` (pairs `(index, partials)`), with derivatives that go by the entries.

    Differentiated as it is, taking entry `(i, j)` of the user's matrix transposes,
    in reverse mode, into scattering its cotangent into a matrix of zeros, whose
    zeros then multiply through the user's construction of every other entry
    (`0 * cos theta`), which XLA cannot fold. Here the derivative of the entries is
    instead the linear map `dq -> sum_k d_k entry * dq_k` over the partials known to
    be non-zero, with each column `d_k entry` computed in forward mode along a
    constant unit vector (where the other entries' tangents are dead code that XLA
    removes), as a function of `q` of the same kind, so that second derivatives go
    by the entries too. Reverse mode
    transposes only the multiplications by the columns. Where the partials are not
    known, the user's code is differentiated as it is.
    """
    if any(partials is None for _, partials in entries):
        return values(q)
    converted, consts = jax.closure_convert(values, q)
    return _lean_call(converted, entries, q, *consts)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1))
def _lean_call(values, entries, q, *consts):
    return values(q, *consts)


@functools.partial(_lean_call.defjvp, symbolic_zeros=True)
def _lean_call_jvp(values, entries, primals, tangents):
    q, *consts = primals
    dq, *dconsts = tangents
    out = _lean_call(values, entries, q, *consts)
    tangent = [None] * len(out)
    if not isinstance(dq, SymbolicZero):
        for k in sorted({k for _, partials in entries for k, _ in partials}):
            at = [n for n, (_, partials) in enumerate(entries) if k in dict(partials)]
            sub = tuple((entries[n][0], dict(entries[n][1])[k]) for n in at)
            unit = jnp.zeros_like(q).at[k].set(1)

            def column(q_, at=at, unit=unit):
                d = jax.jvp(lambda x: values(x, *consts), (q_,), (unit,))[1]
                return tuple(d[n] for n in at)

            for n, c in zip(at, _lean(column, q, sub)):
                tangent[n] = _sum([tangent[n], c * dq[k]])
    if not all(isinstance(d, SymbolicZero) for d in dconsts):
        # Derivatives in parameters of the user's function (closed-over traced
        # values, such as `args` when differentiating in them): as it is.
        dconsts = [jnp.zeros_like(c) if isinstance(d, SymbolicZero) else d
                   for c, d in zip(consts, dconsts)]
        _, t = jax.jvp(lambda *c: values(q, *c), tuple(consts), tuple(dconsts))
        tangent = [_sum([a, b]) for a, b in zip(tangent, t)]
    return out, tuple(jnp.zeros_like(o) if t is None else t
                      for o, t in zip(out, tangent))


def _lean_entries(fn, q, pattern, partials) -> dict:
    """The entries `fn(q)[idx]` for `idx` in `pattern`, by `_lean` with the
    `partials` of each entry."""
    pattern = tuple(pattern)
    first = _outer_axis(fn, q)

    def values(q_):
        v = fn(q_)
        return tuple(_take(v, idx, first) for idx in pattern)

    if len(partials) != len(pattern):
        partials = (None,) * len(pattern)
    return dict(zip(pattern, _lean(values, q, tuple(zip(pattern, partials)))))


def _outer_axis(fn, q) -> int | None:
    """The axis along which `fn(q)` is assembled last, where it is a stack or a
    concatenation (`jnp.stack` of the frame's columns: axis 1), else None.

    XLA folds taking an element of a concatenation into the operand that holds it,
    through the reshapes that `jnp.stack` inserts, only when the element is taken
    along the concatenated axis first: `v[:, j][i]` of a stack of columns becomes
    that column's own expression, whereas `v[i, j]` leaves the column assembled as
    an array of its own, a separate kernel in a compiled loop.
    """
    closed = jax.make_jaxpr(fn)(q)
    out = closed.jaxpr.outvars[0]
    for eqn in reversed(closed.jaxpr.eqns):
        if out in eqn.outvars:
            if eqn.primitive.name == "stack":
                return eqn.params["axis"]
            if eqn.primitive.name == "concatenate":
                return eqn.params["dimension"]
            return None
    return None


def _take(v, idx, first):
    """`v[idx]`, taken along axis `first` (if not None) before the others."""
    if first is None or len(idx) < 2:
        return v[idx]
    along = v[(slice(None),) * first + (idx[first],)]
    return along[idx[:first] + idx[first + 1:]]


def _dense(entries, like) -> Array:
    return jnp.stack([jnp.zeros_like(like) if e is None else e for e in entries])


def _hamiltonian_on_entries(problem, S: _Structure, q, y, pq, py, args) -> Scalar:
    """`OptimalControlProblem.hamiltonian_value`, written over the entries in `S`."""
    system = problem.system
    nq, ny = system.nq, system.ny
    q, y = system._q(q), system._y(y)
    pq, py = _check_vector("pq", pq, nq), _check_vector("py", py, ny)
    ys, pys, pqs = list(y), list(py), list(pq)

    qdot, GD, b = _drift_on_entries(system, S, q, ys, args)

    pq_qdot = _dot(pqs, qdot)
    if problem.controls == "force":
        # ydot = (G^D)^{-1} (u - b): py.ydot = w.(u - b), w = (G^D)^{-1} py, and
        # the maximum condition is grad_u C = w.
        w = _spd_solve_entries(GD, pys)
        w_b = _dot(w, b)
    else:
        # ydot = u - (G^D)^{-1} b, w = py.
        w = pys
        w_b = _dot(_spd_solve_entries(GD, pys), b) if any(
            x is not None for x in b) else None
    if problem.quadratic and problem.bounds is None:
        max_term = _quadratic_maximum(problem, S, q, y, w, args)
    else:
        if problem._saturation == "clip" and any(a != b for a, b in S.cost_hessian):
            raise ValueError(
                "`saturation='clip'` is exact only for a cost whose Hessian in u is "
                "diagonal (a separable cost); this cost couples controls "
                f"{[(a, b) for a, b in S.cost_hessian if a != b]}. Use "
                "`saturation='barrier'`."
            )
        # max_u (w.u - C(q, y, u)) at the maximiser u (Newton, or clipped).
        max_term = _maximum(problem, q, y, _dense(w, py[0]), args)
    return _sum([max_term, _sub(pq_qdot, w_b)])


def _maximand(problem, q, y, w, u, args) -> Scalar:
    return jnp.dot(w, u) - problem._maximised_cost()(q, y, u, args)


@eqx.filter_custom_jvp
def _maximum(problem, q, y, w, args) -> Scalar:
    """`max_u (w.u - C(q, y, u))` over the box (with the barrier for
    `saturation="barrier"`), at the maximiser of `_controls_from_w`.

    Its derivative is that of `w.u - C(q, y, u)` with `u` held at the maximiser: the
    envelope theorem (the derivative in `u` vanishes there, or `u` sits on a bound
    that does not move), so that the Hamiltonian's gradient, the vector field, does
    not differentiate the maximiser: neither the Newton solve and its implicit
    derivative nor a closed form through the barrier's logarithms. (Differentiated
    through the closed form of the minimum-time barrier, the double integrator's
    field stepped by DOP853 was 183 kernels a step against 53; BENCHMARKS.md,
    bench_bounds.) The second derivatives still see the maximiser move: the
    derivative of this rule differentiates `u = u(q, y, w)` inside it."""
    return _maximand(problem, q, y, w, problem._controls_from_w(q, y, w, args), args)


@_maximum.def_jvp
def _maximum_jvp(primals, tangents):
    problem, q, y, w, args = primals
    u = problem._controls_from_w(q, y, w, args)
    return jvp_where_nonzero(lambda p: _maximand(*p[:4], u, p[4]), primals, tangents)


def _drift_on_entries(system, S: _Structure, q, ys, args):
    """`NonholonomicSystem._drift` over the entries in `S`: `qdot = rho y`, `G^D` and
    `b = s + e(V)` (`G^D ydot = u - b` for force controls), as lists with `None`
    for the entries that vanish identically."""
    nq, ny = system.nq, system.ny
    r = _lean_entries(lambda q_: system.rho(q_, args), q, S.rho, S.rho_entry_partials)
    qdot = [_sum(_prod(r.get((i, a)), ys[a]) for a in range(ny)) for i in range(nq)]
    GD = _restricted_on_entries(system, S, q, r, args)
    spray = [None] * ny
    if S.spray:
        spray = _spray_on_entries(system, S, q, ys, qdot, r, args)
    force = [None] * ny
    if S.force:
        dV = _entries(lambda: jax.grad(system.V)(q, args),
                      [(i,) for i in S.potential_grad], (nq,))
        for a in S.force:
            force[a] = _sum(_prod(r.get((i, a)), dV[i,]) for i in S.potential_grad)
    return qdot, GD, [_sum([s, f]) for s, f in zip(spray, force)]


def _lagrangian_on_entries(problem, S: _Structure, q, y, ydot, args) -> Scalar:
    """`OptimalControlProblem.lagrangian`, `C(q, y, u)` with the controls of the
    motion (`NonholonomicSystem.controls_from_motion`), written over the entries in
    `S`: what `tdstar.direct` differentiates twice in every interval, at about the
    cost of a hand-written Lagrangian (the matrix form's forces, built by autodiff of
    the metric and frame, make its Hessian ~20 times dearer)."""
    system = problem.system
    q, y = system._q(q), system._y(y)
    ydot = _check_vector("ydot", ydot, system.ny)
    _, GD, b = _drift_on_entries(system, S, q, list(y), args)
    ydots = list(ydot)
    if problem.controls == "force":  # u = G^D ydot + b
        u = [_sum([_dot(row, ydots), ba]) for row, ba in zip(GD, b)]
    else:  # u = ydot + (G^D)^{-1} b
        extra = (_spd_solve_entries(GD, b) if any(x is not None for x in b)
                 else [None] * system.ny)
        u = [_sum([a, e]) for a, e in zip(ydots, extra)]
    return problem.C(q, y, _dense(u, ydot[0]), args)


def _restricted_on_entries(system, S, q, r, args):
    """`G^D_AB = rho^i_A G_ij rho^j_B` over the entries in `S`, as a nested list."""
    nq, ny = system.nq, system.ny
    if S.restricted_at is None:
        G = _lean_entries(lambda q_: system.G(q_, args), q, S.metric,
                          S.metric_entry_partials)
        return _restricted_from(S, r, G, ny)
    # Where G^D does not depend on q, it is computed at a fixed point: no derivative
    # of it is formed, and where the problem's parameters are concrete it is
    # computed now, so that XLA sees numbers and folds them into the products and
    # reciprocals that use them, as in a hand-derived Hamiltonian.
    with jax.ensure_compile_time_eval():
        q_GD = jnp.asarray(S.restricted_at, q.dtype)
        r_GD = _entries(lambda: system.rho(q_GD, args), S.rho, (nq, ny))
        G_GD = _entries(lambda: system.G(q_GD, args), S.metric, (nq, nq))
        return _restricted_from(S, r_GD, G_GD, ny)


def _restricted_from(S, r, G, ny):
    GD = [[None] * ny for _ in range(ny)]
    for a, b in S.restricted:
        GD[a][b] = GD[b][a] = _sum(
            _prod(r.get((i, a)), G[i, j], r.get((j, b))) for i, j in S.metric
        )
    return GD


def _quadratic_maximum(problem, S, q, y, w, args):
    """`max_u (w.u - C(q, y, u))` for `C = C0 + g.u + u.W u / 2`:
    `v.W^{-1} v / 2 - C0` with `v = w - g`, at the maximiser `u = W^{-1} v`."""
    ny = problem.ny
    u0 = jnp.zeros(ny, q.dtype)
    if S.cost_hessian_value is not None:
        W_entries = dict(zip(S.cost_hessian, S.cost_hessian_value))
    else:
        W_dense = jax.hessian(problem.C, argnums=2)(q, y, u0, args)
        W_entries = {(a, b): W_dense[a, b] for a, b in S.cost_hessian}
    W = [[W_entries.get((min(a, b), max(a, b))) for b in range(ny)]
         for a in range(ny)]
    g = [None] * ny
    if S.cost_gradient_value is not None:
        for a, value in zip(S.cost_gradient, S.cost_gradient_value):
            g[a] = value
    elif S.cost_gradient:
        g_dense = jax.grad(problem.C, argnums=2)(q, y, u0, args)
        for a in S.cost_gradient:
            g[a] = g_dense[a]
    v = [_sub(wa, ga) for wa, ga in zip(w, g)]
    return _sub(0.5 * _dot(v, _spd_solve_entries(W, v)), problem.C(q, y, u0, args))


def _spray_on_entries(system, S, q, ys, qdot, r, args):
    """`NonholonomicSystem.spray` over the entries in `S`:
    `s_D = rho^i_D (G_ij (D_Y rho)^j_A y^A + (D_Y G)_ij Y^j - (1/2) Y^j d_i G_jk Y^k)`
    for the components `D` that do not vanish identically."""
    nq = system.nq
    Y = _dense(qdot, q[0])
    G = _lean_entries(lambda q_: system.G(q_, args), q, S.metric,
                      S.metric_entry_partials)

    def along(fn, v):
        return lambda: jax.jvp(lambda q_: fn(q_, args), (q,), (v,))[1]

    rho_dot = _entries(along(system.rho, Y), S.rho_dot, (nq, system.ny))
    v = [_sum(rho_dot[i, a] * ys[a] for i_, a in S.rho_dot if i_ == i)
         for i in range(nq)]
    Gv = [_sum(_prod(G[i, j], v[j]) for i_, j in S.metric if i_ == i)
          for i in range(nq)]
    GdotY = [None] * nq
    kinetic_grad = [None] * nq
    if S.metric_dot:
        G_dot = _entries(along(system.G, Y), S.metric_dot, (nq, nq))
        GdotY = [_sum(_prod(G_dot[i, j], qdot[j]) for i_, j in S.metric_dot if i_ == i)
                 for i in range(nq)]
        for k, pattern in S.metric_partials:
            unit = jnp.zeros(nq, q.dtype).at[k].set(1)
            dG = _entries(along(system.G, unit), pattern, (nq, nq))
            kinetic_grad[k] = _sum(_prod(qdot[i], dG[i, j], qdot[j])
                                   for i, j in pattern)
    spray = [None] * system.ny
    for d in S.spray:
        spray[d] = _sum(
            _prod(r.get((i, d)),
                  _sub(_sum([Gv[i], GdotY[i]]),
                       None if kinetic_grad[i] is None else 0.5 * kinetic_grad[i]))
            for i in range(nq)
        )
    return spray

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

    **Raises:** `ValueError` for an unknown `controls` or `saturation`, a
        non-callable `cost`, a `system` that is not a `tdstar.NonholonomicSystem`,
        `bounds` of the wrong shape or with `u_min > u_max` (`>=` for the barrier), or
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

    def __check_init__(self):
        if not isinstance(self.system, NonholonomicSystem):
            raise ValueError(
                "`system` must be a `tdstar.NonholonomicSystem`; got "
                f"{type(self.system).__name__}."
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
            check_bounds(*self.bounds, self.ny, self._saturation)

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
            inf = jnp.full((self.ny,), jnp.inf)
            return -inf, inf
        bounds = self.bounds(args) if callable(self.bounds) else self.bounds
        if not isinstance(bounds, tuple | list) or len(bounds) != 2:
            raise ValueError(
                "`bounds(args)` must return a pair `(u_min, u_max)`; got "
                f"{type(bounds).__name__}."
            )
        u_min, u_max = (jnp.asarray(b, dtype=float) for b in bounds)
        return check_bounds(u_min, u_max, self.ny, self._saturation)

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

    def C(self, q, y, u, args: Args = None) -> Scalar:
        """The running cost `C(q, y, u)`, its output checked to be a real scalar."""
        return _shaped("cost", self.cost(q, y, u, args), (), "a scalar")

    # -- section 3: the Lagrangian on D^(2) -----------------------------------------

    def lagrangian(self, q, y, ydot, args: Args = None) -> Scalar:
        """`L(q, y, ydot) = C(q, y, u(q, y, ydot))` on `D^(2)` (lagrangiancontrol)."""
        # Traced once per problem and argument shapes: the direct method differentiates
        # it in every block of its KKT system (`tdstar._misc.traced_once`).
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
    minimum time's `C = 1`): its Hessian in `u` is exactly zero at random points
    (the test of `_find_structure`), decided at trace time."""
    rng = np.random.default_rng(0)
    p = _stand_in(problem, rng, keep_concrete=True)
    a = _stand_in(args, rng, keep_concrete=False)
    for _ in range(2):
        q, y, u = (rng.uniform(0.5, 1.5, n)
                   for n in (problem.nq, problem.ny, problem.ny))
        if np.any(np.asarray(evaluate_now(_cost_hessian, p, q, y, u, a)) != 0):
            return False
    return True


@eqx.filter_jit
def _cost_hessian(problem, q, y, u, args):
    return jax.hessian(problem.C, argnums=2)(q, y, u, args)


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
# every time (as it did, 4 s per call, for the free final time's seed).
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


def _lagrangian(problem: OptimalControlProblem, q, y, ydot, args) -> Scalar:
    u = problem.system.controls_from_motion(q, y, ydot, args,
                                            controls=problem.controls)
    return problem.C(q, y, u, args)


_traced_lagrangian = traced_once(_lagrangian)
