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
few random points (`tdstar._model.structure`). Zeros never enter a product or a
derivative, and the sleigh's vanishing connection (`cos^2 + sin^2 = 1`) is dropped as
a hand derivation drops it. The matrix form, `OptimalControlProblem.hamiltonian_value`,
is the same function.

The paper's three systems are `cvt_problem`, `chaplygin_sleigh_problem` and
`chaplygin_obstacle_problem`, whose Hamiltonians are the hand-written `tdstar.cvt`,
`tdstar.chaplygin_sleigh` and `tdstar.chaplygin_obstacle`.
"""

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .._core.checks import check_float, check_int
from .._core.custom_types import Args, Scalar
from .linalg import _mm, _spd_inverse, _spd_solve, _vdot


_CONVENTIONS = ("force", "acceleration")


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
        check_values(G, rho, self.ny, f"at q = {_fmt(q_np)}")


def check_values(G, rho, ny: int, where: str) -> None:
    """The checks of `NonholonomicSystem.check` on the values `G` (the metric) and
    `rho` (the frame) at one point, described by `where` in the errors.

    **Raises:** `ValueError` naming the failed check (finiteness, symmetry and
    positive definiteness of the metric, rank `ny` of the frame) and the point.
    """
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
    if rank < ny:
        raise ValueError(
            f"basis rank check failed {where}: the {ny} columns e_A of "
            f"`basis` span a space of rank {rank} (singular values "
            f"{_fmt(sv)}). They must be linearly independent to be a frame of D."
            f"\nbasis =\n{_fmt(rho)}"
        )
