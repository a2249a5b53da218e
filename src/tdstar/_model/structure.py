"""Which entries of the construction vanish for every `q`: the structure of a problem.

`OptimalControlProblem.hamiltonian` writes its Hamiltonian over the entries of the
frame, the metric, the restricted metric, the spray and the cost's quadratic form
that are not identically zero (`tdstar._model.entries`); this module finds them.
"""

from fractions import Fraction
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.tree_util as jtu
import numpy as np
from jaxtyping import Array

from .._core.dependence import dependence
from .._core.polynomial import Atoms, constants, NotPolynomial, Poly, polynomials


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
# the same: `_find_structure` reads off the program of the mechanics (its jaxpr, by
# the dependence analysis of `tdstar._core.dependence`) which entries of the frame,
# the metric, their derivatives, `G^D`, the spray, the potential's gradient and the
# cost's derivatives in `u` no input reaches, and records, as plain Python tuples,
# the others: those that may depend on `q`, `y`, `u`, `args` or the problem's own
# parameters (the array fields of its modules, which are inputs too, so that the
# structure holds for every value they may take, traced or differentiated). An entry
# that no input reaches is a constant, exact whatever the inputs are: a zero is
# dropped, a number (the cost's Hessian of |u|^2 / 2) is written in.
#
# `_hamiltonian_on_entries` then writes H as sums over those entries only (Python
# loops, unrolled at trace time, so that the result is scalar arithmetic that XLA
# fuses), with `None` standing for an entry that is zero for every input. Zeros
# thus never enter a product or a derivative, and JAX differentiates the lean
# program.
#
# What is read off is a proof, not an estimate: no sampled values enter it (before
# issue 33 they did, and a cost weight `1 + relu(q - 1)^2` was taken for the
# constant it is on the sample box). What it cannot see are identities between
# functions: the sleigh's `G^D_22 = m (cos^2 + sin^2) / m^2` counts as depending on
# theta, and the two terms of its spray that cancel are both computed, a few
# multiplications more than a hand derivation, which uses the identity.
# ---------------------------------------------------------------------------------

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


def _shape_key(tree, values: bool = False):
    """What the structure of `tree`'s program depends on: its tree structure, its
    non-array leaves and its arrays' shapes and dtypes, and with `values` the
    values of its concrete arrays."""
    leaves, treedef = jtu.tree_flatten(tree)

    def leaf(x):
        if not (eqx.is_array(x) or isinstance(x, float)):
            return x
        kept = _concrete_leaf(x) if values else None
        if kept is not None:
            kept = np.asarray(kept)
            return kept.shape, str(kept.dtype), kept.tobytes()
        return np.shape(x), jnp.result_type(x)

    return treedef, tuple(leaf(x) for x in leaves)


# The structures found so far, by `_shape_key` of the problem (with the values of
# its concrete parameters, which the algebra of `_by_algebra` takes as numbers) and
# of `args` (shapes only: `args` are always inputs).
_STRUCTURES: dict = {}
_STRUCTURES_MAX = 128


def structure_of(problem, args) -> "_Structure":
    """The structure of `problem` for `args` of this kind (`_find_structure`),
    computed once per kind of problem and of `args`."""
    key = (_shape_key(problem, values=True), _shape_key(args))
    try:
        hash(key)
    except TypeError:  # an unhashable static leaf
        return _find_structure(problem, args)
    if key not in _STRUCTURES:
        if len(_STRUCTURES) >= _STRUCTURES_MAX:
            _STRUCTURES.pop(next(iter(_STRUCTURES)))
        _STRUCTURES[key] = _find_structure(problem, args)
    return _STRUCTURES[key]


def value_key(tree):
    """A hashable key of a concrete `tree`: its structure, non-array leaves and the
    shapes, dtypes and bytes of its arrays; `None` where a leaf is traced or the key
    cannot be hashed."""
    if any(_concrete_leaf(x) is None for x in jtu.tree_leaves(tree)):
        return None
    key = _shape_key(tree, values=True)
    try:
        hash(key)
    except TypeError:
        return None
    return key


class _Parameters:
    """The problem as it was when its Hamiltonian was built, parameter values
    included: a static field of the built Hamiltonian. Its structure for each kind of
    `args` (a Hamiltonian is traced many times, by its value, its vector field and
    their derivatives in each integrator) comes from `structure_of`.

    Two of them are equal, and hash alike, where their problems have the same
    structure, non-array leaves and parameter values (`value_key`), which is what the
    structure and so the traced program depend on: the same problem built again, or
    `problem.hamiltonian()` called again (every `tdstar.BVP(problem, ...)` does),
    then reuses the compiled programs instead of compiling them again. A problem
    with a traced leaf (built inside a transformation) is compared by identity."""

    def __init__(self, problem):
        self.problem = problem
        self._key = value_key(problem)
        self._hash = hash(self._key) if self._key is not None else id(self)

    def structure(self, args) -> "_Structure":
        return structure_of(self.problem, args)

    def __eq__(self, other):
        if self is other:
            return True
        if not isinstance(other, _Parameters) or self._key is None:
            return False
        return self._hash == other._hash and self._key == other._key

    def __hash__(self):
        return self._hash

    def __fingerprint__(self):
        # What a program traced from it reads: the problem (its structure is a
        # function of it and of the call's `args`), for tdstar's call keys
        # (`_core/fingerprint.py`).
        return self.problem


def _mechanics(problem, q, y, u, args) -> dict[str, Array]:
    """The functions whose structure `_find_structure` reads: the frame, the metric,
    the potential, their first derivatives, `G^D`, the spray, and the cost's
    derivatives in `u` (its Hessian at `u`, its gradient at `u = 0`)."""
    system = problem.system
    values = dict(
        rho=system.rho(q, args),
        G=system.G(q, args),
        V=system.V(q, args),
        drho=jax.jacfwd(system.rho)(q, args),  # [i, A, k] = d_k rho^i_A
        dG=jax.jacfwd(system.G)(q, args),  # [i, j, k] = d_k G_ij
        GD=system.restricted_metric(q, args),
        spray=system.spray(q, y, args),
    )
    values["W"] = jax.hessian(problem.C, argnums=2)(q, y, u, args)
    values["g"] = jax.grad(problem.C, argnums=2)(q, y, jnp.zeros_like(u), args)
    return values


def _find_structure(problem: "OptimalControlProblem", args) -> _Structure:
    """The structure of `problem` (see the section comment), read off its program.

    Runs eagerly, also while a caller is being traced: it reads the shapes of
    `args` and of the problem's arrays, never traced values.
    """
    nq, ny = problem.nq, problem.ny
    rng = np.random.default_rng(0)
    # The values only matter where no input reaches (constants, exact whatever the
    # inputs): these are placeholders of the right shapes.
    q = rng.uniform(0.2, 0.8, nq)
    y = rng.uniform(0.5, 1.5, ny) * rng.choice([-1, 1], ny)
    u = rng.uniform(0.5, 1.5, ny)
    dynamic, static = eqx.partition(_stand_in(problem, rng, keep_concrete=True),
                                    eqx.is_array)
    stand_in_args = _stand_in(args, rng, keep_concrete=False)
    # Columns: q_k is k, y_A is nq + A, u_A is nq + ny + A, and every parameter
    # (the problem's arrays, args) is the last.
    other = nq + 2 * ny

    def fn(dynamic, q, y, u, args):
        return _mechanics(eqx.combine(dynamic, static), q, y, u, args)

    out_tree = jax.eval_shape(fn, dynamic, q, y, u, stand_in_args)
    values, masks = dependence(
        fn, (dynamic, q, y, u, stand_in_args),
        (other, np.arange(nq), nq + np.arange(ny), nq + ny + np.arange(ny), other),
        other + 1,
    )
    names = jtu.tree_structure(out_tree).unflatten(range(len(values)))
    value = {k: values[i] for k, i in names.items()}
    mask = {k: masks[i] for k, i in names.items()}

    def on_q(key):  # [..., k]: the entry depends on q_k
        return mask[key][..., :nq]

    def nonzero(key):  # the entry is not a constant zero
        return np.any(mask[key], axis=-1) | (value[key] != 0)

    def entries(key):
        return tuple(idx for idx in np.ndindex(*value[key].shape) if nonzero(key)[idx])

    rho = entries("rho")
    metric = entries("G")
    rho_dot = tuple(idx for idx in np.ndindex(nq, ny) if on_q("rho")[idx].any())
    metric_dot = tuple(idx for idx in np.ndindex(nq, nq) if on_q("G")[idx].any())
    metric_partials = tuple(
        (k, ij) for k in range(nq)
        if (ij := tuple(idx for idx in metric_dot if on_q("G")[idx][k]))
    )
    potential_grad = tuple(i for i in range(nq) if on_q("V")[i])

    def partials(key, idx):
        # The partials of entry `idx` that may be non-zero, each with the second
        # partials that may be non-zero (from the first derivative's own program);
        # beyond the second, unknown (None).
        return tuple(
            (k, tuple((j, None) for j in range(nq) if on_q("d" + key)[idx + (k,)][j]))
            for k in range(nq) if on_q(key)[idx][k]
        )

    lean = dict(rho_entry_partials=tuple(partials("rho", idx) for idx in rho),
                metric_entry_partials=tuple(partials("G", idx) for idx in metric))
    # The diagonal of G^D is always kept: it is the pivots of its factorisation.
    restricted = tuple((a, b) for a in range(ny) for b in range(a, ny)
                       if a == b or nonzero("GD")[a, b])
    spray = tuple(d for d in range(ny)
                  if (rho_dot or metric_dot) and nonzero("spray")[d])
    constant_GD = not on_q("GD").any()
    if not constant_GD or spray:
        # What data flow keeps, exact algebra may still prove constant or zero.
        try:
            constant_GD, zero_spray = _by_algebra(problem, stand_in_args, spray)
        except NotPolynomial:
            zero_spray = ()
        spray = tuple(d for d in spray if d not in zero_spray)
    restricted_at = (tuple(float(x) for x in q)
                     if constant_GD and np.all(np.isfinite(value["GD"])) else None)
    force = tuple(a for a in range(ny)
                  if any((i, a) in rho for i in potential_grad))
    W = tuple((a, b) for a, b in entries("W") if a <= b)
    g = tuple(a for (a,) in entries("g"))

    def number(key, idx):
        # Numbers where no input reaches them (as for |u|^2 / 2).
        if any(mask[key][i].any() for i in idx):
            return None
        return tuple(float(value[key][i]) for i in idx)

    cost = dict(cost_hessian=W, cost_hessian_value=number("W", W),
                cost_gradient=g, cost_gradient_value=number("g", g))
    return _Structure(rho, metric, restricted, restricted_at, spray, force,
                      rho_dot, metric_dot, metric_partials, potential_grad, **cost,
                      **lean)


def _by_algebra(problem, args, spray):
    """Whether `G^D` is free of `q`, and which of the `spray` components vanish, by
    exact algebra on the frame's and the metric's programs
    (`tdstar._core.polynomial`: polynomials in the inputs and their sines and
    cosines, reduced by `sin^2 + cos^2 = 1`). Raises `NotPolynomial` where a program
    leaves that algebra.

    The problem's concrete parameters enter as the numbers they are, as in a
    derivation by hand: the sleigh's G^D is free of theta because its metric has the
    same mass m in two places and its frame divides by it, which is true of these
    values and not of three independent symbols. (The structure is cached by those
    values; a traced parameter, and every leaf of `args`, is a symbol.)"""
    nq, ny = problem.nq, problem.ny
    atoms = Atoms()
    dynamic, static = eqx.partition(problem, eqx.is_array)
    leaves, treedef = jtu.tree_flatten((dynamic, args))
    concrete = [_concrete_leaf(x) for x in leaves]
    n_problem = len(jtu.tree_leaves(dynamic))
    # Only shapes are read off the leaves: a traced one (the problem passed whole
    # into a jit) has no value to convert, and is a symbol below.
    shapes = [np.shape(x if c is None else c) for x, c in zip(leaves, concrete)]

    def symbols(name, shape):
        out = np.empty(shape, object)
        for idx in np.ndindex(*shape):
            out[idx] = Poly.of_atom(atoms, atoms.atom("input", (name, idx)))
        return out

    q = symbols("q", (nq,))
    y = symbols("y", (ny,))
    q_atoms = {atoms.atom("input", ("q", (k,))) for k in range(nq)}
    parameters = [constants(atoms, c) if i < n_problem and c is not None
                  else symbols(f"p{i}", shape)
                  for i, (shape, c) in enumerate(zip(shapes, concrete))]

    def mechanics(q_, *xs):
        dynamic_, args_ = jtu.tree_unflatten(treedef, xs)
        system = eqx.combine(dynamic_, static).system
        return [system.rho(q_, args_), system.G(q_, args_)]

    R, G = polynomials(mechanics, [(nq,)] + shapes, atoms,
                       [q] + parameters)
    GD = np.einsum("ia,ij,jb->ab", R, G, R)
    constant = not any(p.reaches(q_atoms) for p in GD.flat)
    zero = ()
    if spray:
        qk = sorted(q_atoms)

        def d(x, k):
            out = np.empty(x.shape, object)
            for idx in np.ndindex(*x.shape):
                out[idx] = x[idx].derivative(qk[k])
            return out

        dR = [d(R, k) for k in range(nq)]
        dG = [d(G, k) for k in range(nq)]
        Y = np.einsum("ia,a->i", R, y)
        R_along = sum(dR[k] * Y[k] for k in range(nq))
        G_along = sum(dG[k] * Y[k] for k in range(nq))
        kinetic = np.array([np.einsum("j,jk,k->", Y, dG[i], Y) for i in range(nq)],
                           object)
        inner = (np.einsum("ij,ja,a->i", G, R_along, y)
                 + np.einsum("ij,j->i", G_along, Y) - kinetic * Fraction(1, 2))
        s_D = np.einsum("id,i->d", R, inner)
        zero = tuple(k for k in spray if not (s_D[k] + Poly(atoms, {})).terms)
    return constant, zero

