"""The direct transcription of a kinematic problem (`qdot = basis(q) u`, `ny = 0`).

Node unknowns `x_k = q_k`; each interval has its own unknowns `z_k = (K, U)`, the
stage slopes `K_i` of `q` and the stage controls `U_i` of s-stage Gauss collocation
(`s = 1`, the default, is the implicit midpoint rule: `Q_1 = (q_k + q_{k+1}) / 2`),
with stage values `Q_i = q_k + h sum_j a_ij K_j`. Its constraints are the
collocation conditions `h (K_i - basis(Q_i) U_i)` and the continuity
`q_{k+1} - q_k - h sum_i b_i K_i`, and `L_d = h sum_i b_i C(Q_i, U_i)`.

This is the mechanical transcription's Gauss collocation (`tdstar._direct.direct`,
"Higher order") with `y` taken out and the controls in place of the stage
accelerations `W_i`, so the whole solver (the KKT blocks, their condensation, the
projection, the free final time) runs on it unchanged. For `b_i > 0` the KKT
conditions are again `tdstar.GaussLegendre(s)` on Hamilton's equations of
`H(q, pq) = max_u (pq . basis(q) u - C(q, u))` (Hager 2000): the continuity
multipliers are the costates `pq` at the nodes, and the stage conditions
`b_i (dC/du - basis^T P_i) = 0` are the maximum condition at the stages.
"""

import jax
import jax.numpy as jnp
import numpy as np

from .._integrators.gauss_legendre import tableau
from .discrete import _Discrete, _traced_once


class KinematicDiscrete(_Discrete):
    """`_Discrete` for a kinematic problem (module docstring); `lagrangian` is the
    problem's cost `C(q, y, u, args)` with `y` empty."""

    @property
    def nu(self):
        return self.problem.nu

    @property
    def nz(self):
        return self.stages * (self.nq + self.nu)

    @property
    def nc(self):
        return (self.stages + 1) * self.nq

    def _stages(self, xa, z):
        s, nq, h = self.stages, self.nq, self.h
        A, _, _ = tableau(s)
        K, U = z[: s * nq].reshape(s, nq), z[s * nq :].reshape(s, self.nu)
        return K, U, xa[None, :] + h * (A @ K)

    def _cost(self, Q, U, args):
        return jax.vmap(lambda q, u: _traced_once(self.lagrangian, q, jnp.zeros(0), u,
                                                  args))(Q, U)

    def lagrangian_d(self, xa, z, xb, args):
        del xb
        _, b, _ = tableau(self.stages)
        _, U, Q = self._stages(xa, z)
        return self.h * (b @ self._cost(Q, U, args))

    def constraint(self, xa, z, xb, args):
        _, b, _ = tableau(self.stages)
        K, U, Q = self._stages(xa, z)
        system = self.problem.system
        R = jax.vmap(lambda q: _traced_once(system.rho, q, args))(Q)
        collocation = self.h * (K - jnp.einsum("sia,sa->si", R, U))
        continuity = xb - xa - self.h * (b @ K)
        return jnp.concatenate([collocation.reshape(-1), continuity])

    def condensed_plans(self):
        """As Gauss's (`_Discrete.condensed_plans`): each stage control alone (its
        diagonal `h b_i d^2C/du^2`), each collocation multiplier with its slope, and
        each continuity multiplier with its node component."""
        s, nq, nz = self.stages, self.nq, self.nz
        local = (tuple((s * nq + j,) for j in range(s * self.nu))
                 + tuple((nz + t, t) for t in range(s * nq)))
        reduced = tuple((j, nq + j) for j in range(nq))
        return nz + s * nq, local, reduced

    def initial(self, q, args):
        """The unknowns to start from, for node configurations `q` (the fixed end
        components set): each interval's slopes its chord, its controls the
        least-squares solution of `basis(qbar) U = chord` at the midpoint."""
        X = q.at[0].set(jnp.where(np.asarray(self.fixed0), self.values0, q[0]))
        X = X.at[-1].set(jnp.where(np.asarray(self.fixed1), self.values1, X[-1]))
        chord = (X[1:] - X[:-1]) / self.h
        R = jax.vmap(lambda q_: self.problem.system.rho(q_, args))((X[1:] + X[:-1]) / 2)
        rtr = jnp.einsum("kia,kib->kab", R, R)
        # (Regularised normal equations: a frame of lower rank at a point, as the
        # Heisenberg frame's third row at the origin, still gives a control.)
        eye = jnp.eye(self.nu)
        U = jnp.linalg.solve(rtr + 1e-12 * eye[None],
                             jnp.einsum("kia,ki->ka", R, chord)[..., None])[..., 0]
        s = self.stages
        K = jnp.tile(chord[:, None, :], (1, s, 1)).reshape(self.N, -1)
        U = jnp.tile(U[:, None, :], (1, s, 1)).reshape(self.N, -1)
        return X, jnp.concatenate([K, U], axis=1)

    def legendre(self, X, Z, args):
        """The cost's Hessian in `u` at the first interval's first stage (the
        regularity condition for a kinematic problem)."""
        _, U, Q = self._stages(X[0], Z[0])
        return jax.hessian(self.lagrangian, argnums=2)(Q[0], jnp.zeros(0), U[0], args)

    def rescaled(self, X, Z, r):
        """The same path in `r` times the time (`iteration._rescaled`): the slopes
        and the controls, both velocities, over `r`."""
        return X, Z / r
