"""Which entries of the construction vanish for every `q`: the structure of a problem.

`OptimalControlProblem.hamiltonian` writes its Hamiltonian over the entries of the
frame, the metric, the restricted metric, the spray and the cost's quadratic form
that are not identically zero (`tdstar._model.entries`); this module finds them.
"""

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.tree_util as jtu
import numpy as np
from jaxtyping import Array

from .._core.tracing import evaluate_now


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


# The partials of one entry of a user's function of `q`: `None` where they are not
# known, else `((k, partials of d_k entry), ...)` over the `k` for which `d_k entry`
# is not zero for every `q`.
_Partials = tuple | None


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
    rho_entry_partials: tuple[_Partials, ...] = ()
    metric_entry_partials: tuple[_Partials, ...] = ()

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
