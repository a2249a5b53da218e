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

**The Chaplygin sleigh's metric.** The paper's print is not consistent with itself
(section 3.2): it prints the metric `diag(m, m, J)`, says the kinetic energy is that
of the centre of mass at distance `a` from the knife edge plus the rotation, and
prints the restricted Lagrangian `l = y2^2 / (2 m) + b y1^2 / (2 J)` with
`b = a^2 m / J`, for the basis `X1 = (1/J) d/dtheta`,
`X2 = (cos/m) d/dx + (sin/m) d/dy`. With these `X1, X2`:

- `diag(m, m, J)` gives `l = y2^2 / (2 m) + y1^2 / (2 J)`, i.e. `b = 1`;
- the kinetic energy `m |v_C|^2 / 2 + J thetadot^2 / 2` with `x_C = x + a cos`,
  `y_C = y + a sin` gives `b = 1 + a^2 m / J`, and its metric has off-diagonal
  entries `-m a sin`, `m a cos` that make its projector `P` differ from the printed
  one in the `theta` row;
- `diag(m, m, b J)` (i.e. `diag(m, m, m a^2)`) gives the printed `l`, the printed
  projector `P` (any `diag(m, m, c)` does), the printed bracket `[[X1, X2]] = 0`, the
  printed controlled equations and the printed Hamiltonian.

tdstar's tests implement the last reading, which reduces to the printed metric at
`b = 1`. (The printed regularity determinant `a^4 / J^4` is consistent: it equals
`b^2 / (J^2 m^2)` for `b = a^2 m / J`.) The sleigh's Lagrangian submanifold in the
remark of section 4.2 is misprinted in two of its equations: from (eqlagsub),
`mu_1 = -gamma_theta / J` (printed with a spurious `b^2`) and
`mu_2 = -(gamma_x cos + gamma_y sin) / m` (printed `-m (gamma_x cos + gamma_y cos)`).

**Compiling the construction away.** The construction multiplies small matrices full
of structural zeros, which XLA cannot remove from floating-point code; the
Hamiltonian that `OptimalControlProblem.hamiltonian` returns is therefore written out
element by element at trace time, its zeros folded, before JAX differentiates it (see
`_scalarize`). What remains is the arithmetic that a hand derivation removes only with
identities such as `cos^2 + sin^2 = 1`.
"""

from collections.abc import Callable
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import jax.tree_util as jtu
import numpy as np
from jax import lax
from jax.extend import core as jcore
from jaxtyping import Array, ArrayLike, Float

from ._custom_types import Args, Scalar
from ._hamiltonian import Hamiltonian
from ._implicit import implicit_solve
from ._misc import check_float, check_int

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
# examples) it reduces to one division per entry once the structural zeros are
# folded (see `_scalarize` below). Both matrices solved with, the restricted metric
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

    def controls(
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
# Compiling the construction away.
#
# The construction multiplies small matrices full of structural zeros: a frame
# `rho` with constant zero entries, a diagonal metric, their Jacobians. XLA cannot
# remove `x * 0` for floats (it would change `inf * 0 = nan`), so the compiled
# Hamiltonian would carry every one of those products, and every one of their
# derivatives: 10 to 70 times the arithmetic of a hand-derived Hamiltonian. The
# remedy is what a person does by hand: write every small array out element by
# element, fold the constants (`0 * x = 0`, `1 * x = x`, `0 + x = x`, operations on
# known values), and keep only the arithmetic that remains. `_scalarize` does this to
# the traced program (the jaxpr) of a function, at trace time, and re-emits it as
# scalar JAX operations; JAX then differentiates that lean program, and XLA
# compiles it, exactly as it would a hand-written one. Primitives without a rule here
# (loops, custom derivatives, gathers) are emitted unchanged on their whole arrays,
# so the result is always the same function; only the zeros' IEEE special cases
# (`inf * 0`) differ. Programs with an array larger than `_SCALARIZE_MAX_SIZE`
# elements are left as they are: element-wise code is only a gain for small arrays.
# ---------------------------------------------------------------------------------

_SCALARIZE_MAX_SIZE = 256
_CALLS = ("jit", "pjit", "closed_call", "core_call")


def _is_known(e) -> bool:
    """Whether an element is a known constant (a Python scalar) or a traced value."""
    return not isinstance(e, jax.Array)


def _traced(e, dtype):
    return jnp.asarray(e, dtype=dtype) if _is_known(e) else e


class _Elements:
    """An array written out element by element: an object array of known Python
    scalars and 0-d traced arrays, with the array's dtype."""

    __slots__ = ("el", "dtype")

    def __init__(self, el: np.ndarray, dtype):
        self.el = el
        self.dtype = np.dtype(dtype)

    @classmethod
    def known(cls, value, dtype) -> "_Elements":
        value = np.asarray(value)
        el = np.empty(value.shape, dtype=object)
        for idx in np.ndindex(value.shape):
            el[idx] = value[idx].item()
        return cls(el, dtype)

    @classmethod
    def traced(cls, x) -> "_Elements":
        el = np.empty(x.shape, dtype=object)
        if x.ndim == 0:
            el[()] = x
        else:
            flat = x.reshape(-1)
            for i, idx in enumerate(np.ndindex(x.shape)):
                el[idx] = flat[i]
        return cls(el, x.dtype)

    def array(self) -> Array:
        """Reassemble the elements into one array."""
        flat = list(self.el.flat)
        if all(_is_known(e) for e in flat):
            values = np.asarray(flat, dtype=self.dtype).reshape(self.el.shape)
            return jnp.asarray(values)
        flat = [_traced(e, self.dtype) for e in flat]
        if self.el.ndim == 0:
            return flat[0]
        return jnp.stack(flat).reshape(self.el.shape)


def _zero(e) -> bool:
    return _is_known(e) and not isinstance(e, bool) and e == 0


def _one(e) -> bool:
    return _is_known(e) and not isinstance(e, bool) and e == 1


def _fold_add(a, b):
    if _zero(a):
        return b
    if _zero(b):
        return a
    return None


def _fold_sub(a, b):
    if _zero(b):
        return a
    if _zero(a) and not _is_known(b):
        return _arith(lax.neg, False, b, dtype=b.dtype)
    return None


def _fold_mul(a, b):
    if _zero(a) or _zero(b):
        return 0.0
    if _one(a):
        return b
    if _one(b):
        return a
    return None


def _fold_div(a, b):
    if _zero(a):
        return 0.0
    if _one(b):
        return a
    return None


def _fold_integer_pow(a, *, y):
    if y == 0:
        return 1.0
    if y == 1:
        return a
    if y > 0 and _zero(a):
        return 0.0
    return None


def _fold_select_n(pred, *cases):
    return cases[int(pred)] if _is_known(pred) else None


_FOLDS = {
    "add": _fold_add,
    "add_any": _fold_add,
    "sub": _fold_sub,
    "mul": _fold_mul,
    "div": _fold_div,
    "select_n": _fold_select_n,
}

_ELEMENTWISE = frozenset(
    """add add_any sub mul div neg sin cos tan exp exp2 log log1p expm1 sqrt rsqrt
    cbrt integer_pow pow tanh abs max min sign eq ne lt le gt ge and or not xor
    select_n is_finite atan2 asin acos atan sinh cosh asinh acosh atanh logistic
    erf erfc erf_inv lgamma digamma square rem floor ceil round clamp
    convert_element_type""".split()
)


# Common subexpressions, while one program is written out: the matrix form computes
# the same scalar many times (cos(theta) in every entry of the frame and of its
# derivatives), and JAX would differentiate every copy. Keys are the operation and
# its operands' identities; the operands are kept alive in the value so that their
# ids cannot be reused.
_MEMO: dict | None = None
_COMMUTATIVE = frozenset({"add", "add_any", "mul", "max", "min"})


def _operand_key(e):
    return ("known", type(e), e) if _is_known(e) else ("traced", id(e))


def _bind(prim, params, ins, dtypes):
    """Emit `prim` on traced scalars, reusing an identical operation already emitted."""
    return _memoised(
        (prim, tuple(sorted(params.items()))),
        prim.name in _COMMUTATIVE,
        lambda *xs: prim.bind(*xs, **params),
        ins,
        dtypes,
    )


def _arith(fn, commutative, *ins, dtype):
    """Emit the folded arithmetic of sums and products with `lax` (not a bare
    primitive, whose parameters vary between JAX versions)."""
    return _memoised((fn,), commutative, fn, ins, [dtype] * len(ins))


def _memoised(op_key, commutative, emit, ins, dtypes):
    def run():
        return emit(*[_traced(e, d) for e, d in zip(ins, dtypes)])

    if _MEMO is None:
        return run()
    operands = tuple(_operand_key(e) for e in ins)
    if commutative:
        operands = tuple(sorted(operands, key=repr))
    try:
        key = (op_key, operands, tuple(dtypes))
        hit = _MEMO.get(key)
    except TypeError:  # unhashable parameters
        return run()
    if hit is None:
        hit = _MEMO[key] = (run(), ins)
    return hit[0]


def _elementwise(eqn, invals):
    prim, params, name = eqn.primitive, eqn.params, eqn.primitive.name
    out = eqn.outvars[0].aval
    els = [np.broadcast_to(a.el, out.shape) for a in invals]
    dtypes = [a.dtype for a in invals]
    result = np.empty(out.shape, dtype=object)
    for idx in np.ndindex(out.shape):
        ins = [e[idx] for e in els]
        r = None
        if name in _FOLDS:
            r = _FOLDS[name](*ins)
        elif name == "integer_pow":
            r = _fold_integer_pow(ins[0], y=params["y"])
        elif name == "convert_element_type" and not _is_known(ins[0]):
            if ins[0].dtype == out.dtype:
                r = ins[0]
        if r is None:
            if all(_is_known(e) for e in ins):
                # Constant folding: evaluate now, not in the traced program.
                with jax.ensure_compile_time_eval():
                    r = np.asarray(_bind(prim, params, ins, dtypes)).item()
            else:
                r = _bind(prim, params, ins, dtypes)
        result[idx] = r
    return [_Elements(result, out.dtype)]


def _sum(terms, dtype):
    total = 0.0
    for t in terms:
        r = _fold_add(total, t)
        if r is None:
            if _is_known(total) and _is_known(t):
                r = total + t
            else:
                r = _arith(lax.add, True, total, t, dtype=dtype)
        total = r
    return total


def _product(a, b, dtype):
    r = _fold_mul(a, b)
    if r is None:
        r = a * b if _is_known(a) and _is_known(b) else _arith(
            lax.mul, True, a, b, dtype=dtype
        )
    return r


def _reduce_sum(eqn, invals):
    (a,) = invals
    axes = tuple(eqn.params["axes"])
    shape = eqn.outvars[0].aval.shape
    keep = [d for d in range(a.el.ndim) if d not in axes]
    moved = np.transpose(a.el, keep + list(axes)).reshape(shape + (-1,))
    result = np.empty(shape, dtype=object)
    for idx in np.ndindex(shape):
        result[idx] = _sum(list(moved[idx]), a.dtype)
    return [_Elements(result, a.dtype)]


def _dot_general(eqn, invals):
    lhs, rhs = invals
    (lc, rc), (lb, rb) = eqn.params["dimension_numbers"]
    dtype = eqn.outvars[0].aval.dtype
    lf = [d for d in range(lhs.el.ndim) if d not in lc and d not in lb]
    rf = [d for d in range(rhs.el.ndim) if d not in rc and d not in rb]
    L = np.transpose(lhs.el, list(lb) + lf + list(lc))
    R = np.transpose(rhs.el, list(rb) + rf + list(rc))
    nb = len(lb)
    batch, lfree = L.shape[:nb], L.shape[nb : nb + len(lf)]
    rfree = R.shape[nb : nb + len(rf)]
    L = L.reshape(batch + lfree + (-1,))
    R = R.reshape(batch + rfree + (-1,))
    result = np.empty(batch + lfree + rfree, dtype=object)
    for b in np.ndindex(batch):
        for i in np.ndindex(lfree):
            for j in np.ndindex(rfree):
                terms = [_product(x, y, dtype) for x, y in zip(L[b + i], R[b + j])]
                result[b + i + j] = _sum(terms, dtype)
    return [_Elements(result, dtype)]


def _broadcast_in_dim(eqn, x):
    shape, dims = eqn.params["shape"], eqn.params["broadcast_dimensions"]
    expanded = [1] * len(shape)
    for i, d in enumerate(dims):
        expanded[d] = x.shape[i]
    return np.broadcast_to(x.reshape(expanded), shape)


def _slice(eqn, x):
    p = eqn.params
    strides = p["strides"] or (1,) * x.ndim
    return x[
        tuple(
            slice(a, b, s)
            for a, b, s in zip(p["start_indices"], p["limit_indices"], strides)
        )
    ]


def _pad(eqn, x, value):
    value = value[()]
    for axis, (lo, hi, interior) in enumerate(eqn.params["padding_config"]):
        n = x.shape[axis]
        if interior > 0 and n > 0:
            shape = list(x.shape)
            shape[axis] = n + (n - 1) * interior
            y = np.full(shape, value, dtype=object)
            index = [slice(None)] * x.ndim
            index[axis] = slice(None, None, interior + 1)
            y[tuple(index)] = x
            x = y
        index = [slice(None)] * x.ndim
        index[axis] = slice(max(-lo, 0), x.shape[axis] - max(-hi, 0))
        x = x[tuple(index)]
        before, after = list(x.shape), list(x.shape)
        before[axis], after[axis] = max(lo, 0), max(hi, 0)
        x = np.concatenate(
            [
                np.full(before, value, dtype=object),
                x,
                np.full(after, value, dtype=object),
            ],
            axis=axis,
        )
    return x


def _structural(fn):
    def rule(eqn, invals):
        return [_Elements(fn(eqn, *[a.el for a in invals]), eqn.outvars[0].aval.dtype)]

    return rule


def _split(eqn, invals):
    (a,) = invals
    cuts = np.cumsum(eqn.params["sizes"])[:-1]
    parts = np.split(a.el, cuts, axis=eqn.params["axis"])
    return [_Elements(p, a.dtype) for p in parts]


def _iota(eqn, invals):
    del invals
    p = eqn.params
    shape, dim = p["shape"], p["dimension"]
    expanded = [1] * len(shape)
    expanded[dim] = shape[dim]
    values = np.arange(shape[dim], dtype=p["dtype"]).reshape(expanded)
    return [_Elements.known(np.broadcast_to(values, shape), p["dtype"])]


_reshape = _structural(lambda e, x: x.reshape(e.outvars[0].aval.shape))
_RULES = {
    "slice": _structural(_slice),
    "squeeze": _reshape,
    "reshape": _reshape,
    "broadcast_in_dim": _structural(_broadcast_in_dim),
    "transpose": _structural(lambda e, x: np.transpose(x, e.params["permutation"])),
    "concatenate": _structural(
        lambda e, *xs: np.concatenate(xs, axis=e.params["dimension"])
    ),
    "stack": _structural(lambda e, *xs: np.stack(xs, axis=e.params["axis"])),
    "pad": _structural(_pad),
    "rev": _structural(lambda e, x: np.flip(x, axis=tuple(e.params["dimensions"]))),
    "reduce_sum": _reduce_sum,
    "dot_general": _dot_general,
    "split": _split,
    "iota": _iota,
}


def _opaque(eqn, invals):
    # Emit the primitive unchanged, on whole arrays (as `jax.core.eval_jaxpr` does).
    params = eqn.primitive.get_bind_params(eqn.params)
    outs = eqn.primitive.bind(*[a.array() for a in invals], **params)
    if not eqn.primitive.multiple_results:
        outs = [outs]
    return [_Elements.traced(o) for o in outs]


def _inner_jaxpr(eqn):
    closed = eqn.params.get("jaxpr", eqn.params.get("call_jaxpr"))
    if isinstance(closed, jcore.ClosedJaxpr):
        return closed.jaxpr, closed.consts
    return closed, []


def _eval_elements(jaxpr, consts, args):
    env = {}

    def read(v):
        if isinstance(v, jcore.Literal):
            return _Elements.known(v.val, v.aval.dtype)
        return env[v]

    env.update(zip(jaxpr.constvars, consts))
    env.update(zip(jaxpr.invars, args))
    for eqn in jaxpr.eqns:
        invals = [read(v) for v in eqn.invars]
        name = eqn.primitive.name
        if name in _CALLS:
            inner, inner_consts = _inner_jaxpr(eqn)
            outs = _eval_elements(inner, [_constant(c) for c in inner_consts], invals)
        elif name in _RULES:
            outs = _RULES[name](eqn, invals)
        elif name in _ELEMENTWISE:
            outs = _elementwise(eqn, invals)
        else:
            outs = _opaque(eqn, invals)
        for v, o in zip(eqn.outvars, outs):
            env[v] = o
    return [read(v) for v in jaxpr.outvars]


def _constant(c) -> _Elements:
    if isinstance(c, jax.core.Tracer):
        return _Elements.traced(c)
    c = np.asarray(c)
    return _Elements.known(c, c.dtype)


def _largest_array(jaxpr) -> int:
    size = 0
    for v in [*jaxpr.invars, *jaxpr.constvars]:
        size = max(size, int(np.prod(getattr(v.aval, "shape", ()))))
    for eqn in jaxpr.eqns:
        for v in eqn.outvars:
            size = max(size, int(np.prod(getattr(v.aval, "shape", ()))))
        if eqn.primitive.name in _CALLS:
            size = max(size, _largest_array(_inner_jaxpr(eqn)[0]))
    return size


def _is_dynamic(x) -> bool:
    return eqx.is_array(x) or isinstance(x, float)


def _live_count(jaxpr) -> int:
    """The number of operations whose results are used (inner calls counted in)."""
    live = {v for v in jaxpr.outvars if isinstance(v, jcore.Var)}
    count = 0
    for eqn in reversed(jaxpr.eqns):
        if eqn.effects or any(v in live for v in eqn.outvars):
            if eqn.primitive.name in _CALLS:
                count += _live_count(_inner_jaxpr(eqn)[0])
            else:
                count += 1
            live.update(v for v in eqn.invars if isinstance(v, jcore.Var))
    return count


def _aval_key(x):
    aval = jax.typeof(x)
    return aval.shape, aval.dtype, getattr(aval, "weak_type", False)


# Traced programs by structure: a Hamiltonian is traced many times (its value, its
# vector field, the vector field's Jacobian, inside each integrator), always with the
# same structure, and writing a program out element by element costs Python time.
_SCALARIZE_CACHE: dict = {}
_SCALARIZE_CACHE_SIZE = 64


def _scalarize(fn):
    """`fn` with its small arrays written out and its structural zeros folded.

    The same function (see the section comment above); its inputs may be any pytree,
    of which the arrays and Python floats are traced and the rest is static. The
    element-wise program is used only where it has fewer live operations than the
    original (a dense metric in a generic frame has few zeros to fold, and writing
    it out would only lengthen compilation); otherwise the original program is.
    """

    def scalarized(*args):
        dynamic, static = eqx.partition(args, _is_dynamic)
        leaves, treedef = jtu.tree_flatten(dynamic)
        leaves = [jnp.asarray(x) for x in leaves]
        static_leaves, static_def = jtu.tree_flatten(static)
        key = (fn, treedef, static_def, tuple(static_leaves),
               tuple(_aval_key(x) for x in leaves))
        try:
            entry = _SCALARIZE_CACHE.get(key)
        except TypeError:  # an unhashable static leaf: no caching
            key, entry = None, None
        if entry is None:
            entry = _trace_scalarized(fn, static, treedef, leaves)
            if key is not None:
                if len(_SCALARIZE_CACHE) >= _SCALARIZE_CACHE_SIZE:
                    _SCALARIZE_CACHE.pop(next(iter(_SCALARIZE_CACHE)))
                _SCALARIZE_CACHE[key] = entry
        program, out_tree = entry
        return jtu.tree_unflatten(out_tree, jcore.jaxpr_as_fun(program)(*leaves))

    return scalarized


def _trace_scalarized(fn, static, treedef, leaves):
    def flat_fn(*xs):
        out = fn(*eqx.combine(jtu.tree_unflatten(treedef, xs), static))
        return jtu.tree_leaves(out)

    closed = jax.make_jaxpr(flat_fn)(*leaves)
    out_tree = jtu.tree_structure(
        jax.eval_shape(lambda *xs: fn(*eqx.combine(jtu.tree_unflatten(treedef, xs),
                                                   static)), *leaves)
    )
    if _largest_array(closed.jaxpr) > _SCALARIZE_MAX_SIZE:
        return closed, out_tree
    scalar = _elementwise_program(closed, leaves)
    if _live_count(scalar.jaxpr) < _live_count(closed.jaxpr):
        return scalar, out_tree
    return closed, out_tree


def _elementwise_program(closed, leaves):
    """The program `closed` written out element by element, folded, as a jaxpr."""

    def emit(*xs):
        global _MEMO
        _MEMO = {}
        try:
            outs = _eval_elements(
                closed.jaxpr,
                [_constant(c) for c in closed.consts],
                [_Elements.traced(x) for x in xs],
            )
            return [
                o.array().astype(v.aval.dtype)
                for o, v in zip(outs, closed.jaxpr.outvars)
            ]
        finally:
            _MEMO = None

    return jax.make_jaxpr(emit)(*leaves)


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

    init = (jnp.zeros_like(w), 0, False, False)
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

    **Raises:** `ValueError` for an unknown `controls`, a non-callable `cost`, or a
        `system` that is not a `tdstar.NonholonomicSystem`.
    """

    system: NonholonomicSystem
    cost: Callable[..., ArrayLike]
    controls: Literal["force", "acceleration"] = eqx.field(
        static=True, default="force", kw_only=True
    )
    quadratic: bool = eqx.field(static=True, default=False, kw_only=True)
    max_newton: int = eqx.field(static=True, default=100, kw_only=True)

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
        u = self.system.controls(q, y, ydot, args, controls=self.controls)
        return self.C(q, y, u, args)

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
        u = self.system.controls(q, y, ydot, args, controls=self.controls)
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
        if self.quadratic:
            # Exact for a quadratic cost: one Newton step from u = 0,
            # u = W^{-1} (w - dC/du(0)), W = d^2 C / du^2.
            u0 = jnp.zeros_like(w)
            g0 = jax.grad(self.C, argnums=2)(q, y, u0, args)
            W = jax.hessian(self.C, argnums=2)(q, y, u0, args)
            return _spd_solve(W, w - g0)
        cost_dynamic, cost_static = eqx.partition(self.C, eqx.is_array)
        u, _ = _legendre_newton(
            (q, y, w, args, cost_dynamic),
            cost_static=cost_static,
            max_steps=self.max_newton,
        )
        return u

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
            u = self._controls_from_w(q, y, w, args)
            py_ydot = _vdot(w, u - b)
        else:
            # ydot = u - (G^D)^{-1} b, w = py.
            u = self._controls_from_w(q, y, py, args)
            py_ydot = _vdot(py, u) - _vdot(_spd_solve(GD, py), b)
        return py_ydot + _vdot(pq, qdot) - self.C(q, y, u, args)

    def hamiltonian(self, *, scalarize: bool = True) -> Hamiltonian:
        """The Hamiltonian on T*D as a `tdstar.Hamiltonian` (section 4.4).

        Usable directly by `tdstar.flow`, `tdstar.BVP`, `tdstar.solve` and
        `tdstar.sweep`; its `controls` gives the optimal controls `u(q, y, py)`,
        numbered like the basis. Parameters come through `args` at call time.

        **Arguments:**

        - `scalarize`: if `True` (default), the traced construction is written out
            element by element with its structural zeros folded, at trace time, so
            that it compiles to about the arithmetic of a hand-derived Hamiltonian
            (see the comment above `_scalarize`). `False` keeps the matrix form, the
            same function to round-off.
        """
        return Hamiltonian(
            _BuiltHamiltonian(self, scalarize),
            nq=self.nq,
            ny=self.ny,
            controls_fn=_BuiltControls(self),
        )


@eqx.filter_jit
def _regularity_data(problem, q, y, ydot, args):
    # One compiled evaluation of the Hessians that `check_regularity` inspects.
    return problem._regularity_data(q, y, ydot, args)


class _BuiltHamiltonian(eqx.Module):
    problem: OptimalControlProblem
    scalarize: bool = eqx.field(static=True)

    def __call__(self, q, y, pq, py, args):
        if not self.scalarize:
            return self.problem.hamiltonian_value(q, y, pq, py, args)
        # The problem's arrays (masses held by the user's modules) are passed in, not
        # closed over, so that they stay traced inputs of the scalarised program.
        return _scalarize(_hamiltonian_value)(self.problem, q, y, pq, py, args)


def _hamiltonian_value(problem, q, y, pq, py, args):
    return problem.hamiltonian_value(q, y, pq, py, args)


class _BuiltControls(eqx.Module):
    problem: OptimalControlProblem

    def __call__(self, q, y, pq, py, args):
        del pq
        return self.problem.optimal_controls(q, y, py, args)

