"""Which entries of a program's outputs depend on which of its inputs, read off the
program itself (its jaxpr), never from values it takes at sample points.

`dependence(fn, inputs, columns)` interprets the jaxpr of `fn(*inputs)` once, carrying
beside every intermediate array a mask: for each of its elements and each *column*
(a group of input elements that the caller names), whether a path of data flow
leads from that column to the element. An output element that no column reaches is
a constant of the program; its value is exact whatever the inputs are, and is
returned with the masks.

The rules are exact for data movement (reshapes, slices, stacks, gathers and
scatters with constant indices, contractions) and for products with a constant
zero; every other primitive is handled conservatively (each output element depends
on everything any input depends on), so that the analysis can keep work in but
never drop it: a mask says "may depend", and `False` is a proof of "does not".

Two identities are assumed, as a person deriving by hand assumes them: `x * 0 = 0`
and `0 / x = 0` for a constant zero, whatever `x` is (floating point makes them
`nan` for an infinite `x`, or for `x = 0` in the quotient). Identities between
functions (`cos^2 + sin^2 = 1`) are not seen: an entry that vanishes by one counts
as depending on its inputs.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.tree_util as jtu
import numpy as np

from .tracing import evaluate_now


# Primitives computed element by element from operands of one shape (lax broadcasts
# nothing itself: `jnp` inserts `broadcast_in_dim` first), whose output element
# depends on the same element of each operand.
_ELEMENTWISE = frozenset("""
    abs acos acosh add and asin asinh atan atan2 atanh cbrt ceil clamp conj
    convert_element_type copy copy_p cos cosh digamma eq erf erf_inv erfc exp exp2
    expm1 floor igamma igammac imag integer_pow is_finite le lgamma log log1p logistic
    lt max min mul div ne neg nextafter not or pow real reduce_precision rem round
    rsqrt ge gt
    select_n shift_left shift_right_arithmetic shift_right_logical sign sin sinh
    sqrt square stop_gradient sub tan tanh xor
""".split())

# Data movement: the primitive itself, applied to a mask (as 0/1 floats), moves the
# mask as it moves the data. The value gives, for each operand, whether it is data
# (moved) or an index (read): an index that depends on an input makes every output
# element depend on it.
_MOVES = {
    "broadcast_in_dim": "d", "reshape": "d", "transpose": "d", "squeeze": "d",
    "expand_dims": "d", "rev": "d", "slice": "d", "concatenate": "*",
    "stack": "*", "pad": "dd", "dynamic_slice": "d*i", "dynamic_update_slice": "dd*i",
    "gather": "di", "scatter": "did", "scatter-add": "did",
    "reduce_sum": "d", "reduce_max": "d", "reduce_min": "d", "reduce_prod": "d",
    "reduce_or": "d", "reduce_and": "d", "argmax": "d", "argmin": "d",
    "cumsum": "d", "cummax": "d", "cummin": "d", "cumprod": "d", "cumlogsumexp": "d",
    "split": "d",
}
# Where applying the primitive to a mask would not move it but combine it: the
# mask's own counterpart (an element depends on an input if any element it is
# made from does).
_MOVED_AS = {
    "reduce_prod": jax.lax.reduce_max_p, "reduce_min": jax.lax.reduce_max_p,
    "reduce_and": jax.lax.reduce_max_p, "reduce_or": jax.lax.reduce_max_p,
    "reduce_sum": jax.lax.reduce_max_p, "cumprod": jax.lax.cummax_p,
    "cumsum": jax.lax.cummax_p, "cummin": jax.lax.cummax_p,
    "cumlogsumexp": jax.lax.cummax_p,
}
# Call primitives whose inner program is interpreted in place, by the name of the
# parameter that holds it.
_CALLS = {"jit": "jaxpr", "pjit": "jaxpr", "closed_call": "call_jaxpr",
          "core_call": "call_jaxpr", "remat": "jaxpr", "checkpoint": "jaxpr",
          "custom_jvp_call": "call_jaxpr", "custom_vjp_call": "call_jaxpr",
          "custom_vjp_call_jaxpr": "fun_jaxpr"}


def _read(env, v):
    if hasattr(v, "val"):  # a literal: a constant
        value = jnp.asarray(v.val, v.aval.dtype)
        return value, None
    return env[v]


def _masks(mask, shape, columns):
    """A mask as an array (`None` is a constant: no column reaches it)."""
    if mask is None:
        return jnp.zeros(tuple(shape) + (columns,), bool)
    return mask


def _zero(value, mask):
    """The elements that are a constant zero."""
    if mask is None:
        return value == 0
    return ~jnp.any(mask, axis=-1) & (value == 0)


def _everything(in_masks, shapes, columns):
    """The conservative rule: every output element depends on every column that
    reaches any element of any operand."""
    reached = jnp.zeros((columns,), bool)
    for m in in_masks:
        if m is not None:
            reached = reached | jnp.any(m.reshape(-1, columns), axis=0)
    return [jnp.broadcast_to(reached, tuple(s) + (columns,)) for s in shapes]


def _bind(eqn, values):
    params = eqn.primitive.get_bind_params(eqn.params)
    out = eqn.primitive.bind(*values, **params)
    return list(out) if eqn.primitive.multiple_results else [out]


def _move(eqn, kinds, values, masks, columns):
    """`_MOVES`: the primitive applied to the data operands' masks, mapped over the
    columns, with the index operands' values."""
    n = len(values)
    if kinds == "*":
        kinds = "d" * n
    elif "*" in kinds:
        head, tail = kinds.split("*")
        # "d*i": data first, then indices to the end; "dd*i" likewise.
        kinds = head + tail[0] * (n - len(head))
    index_masks = [m for k, m in zip(kinds, masks) if k == "i" and m is not None]
    data = [_masks(m, np.shape(v), columns).astype(jnp.float64)
            if k == "d" else v for k, v, m in zip(kinds, values, masks)]
    primitive = _MOVED_AS.get(eqn.primitive.name, eqn.primitive)
    params = dict(eqn.params)
    if primitive is not eqn.primitive:
        params = {"axes": params["axes"]} if "axes" in params else {
            "axis": params["axis"], "reverse": params["reverse"]}
    elif eqn.primitive.name in ("argmax", "argmin"):
        primitive, params = jax.lax.reduce_max_p, {"axes": params["axes"]}
        data = data[:1]
        kinds = kinds[:1]

    def one(*column):
        it = iter(column)
        operands = [next(it) if k == "d" else v for k, v in zip(kinds, data)]
        out = primitive.bind(*operands, **primitive.get_bind_params(params))
        return tuple(out) if primitive.multiple_results else (out,)

    columns_in = [d for k, d in zip(kinds, data) if k == "d"]
    outs = jax.vmap(one, in_axes=-1, out_axes=-1)(*columns_in)
    outs = [o > 0 for o in outs]
    if index_masks:
        shapes = [o.shape[:-1] for o in outs]
        extra = _everything(index_masks, shapes, columns)
        outs = [o | e for o, e in zip(outs, extra)]
    return outs


def _elementwise(eqn, values, masks, out_value, columns):
    shape = np.shape(out_value)
    full = [None if m is None else jnp.broadcast_to(m, shape + (columns,))
            for m in masks]
    name = eqn.primitive.name
    if name == "select_n":
        pred, cases = values[0], values[1:]
        pred_mask, case_masks = full[0], [_masks(m, shape, columns) for m in full[1:]]
        chosen = jax.vmap(lambda *c: jax.lax.select_n(
            jnp.broadcast_to(pred, shape), *c), in_axes=-1, out_axes=-1)(*case_masks)
        if pred_mask is None:
            return [chosen]
        any_case = case_masks[0]
        for m in case_masks[1:]:
            any_case = any_case | m
        constant = ~jnp.any(any_case, axis=-1)
        equal = jnp.all(jnp.stack([jnp.broadcast_to(c, shape) == cases[0]
                                   for c in cases]), axis=0)
        depends_on_pred = pred_mask & ~(constant & equal)[..., None]
        return [jnp.where(jnp.any(pred_mask, axis=-1)[..., None],
                          any_case | depends_on_pred, chosen)]
    out = jnp.zeros(shape + (columns,), bool)
    for m in full:
        if m is not None:
            out = out | m
    if name == "mul":
        zero = jnp.zeros(shape, bool)
        for v, m in zip(values, masks):
            zero = zero | jnp.broadcast_to(_zero(v, m), shape)
        out = out & ~zero[..., None]
    elif name == "div":
        out = out & ~jnp.broadcast_to(_zero(values[0], masks[0]), shape)[..., None]
    return [out]


def _dot_general(eqn, values, masks, columns):
    """`a . b` depends on a column where some term `a_k b_k` does: `a_k` depends on it
    and `b_k` is not a constant zero, or the other way round."""
    a, b = values
    ma, mb = masks
    dims = eqn.params["dimension_numbers"]

    def dot(x, y):
        return jax.lax.dot_general(x.astype(jnp.float64), y.astype(jnp.float64), dims)

    total = None
    for m, other, other_mask, first in ((ma, b, mb, True), (mb, a, ma, False)):
        if m is None:
            continue
        nonzero = ~_zero(other, other_mask)
        if first:
            t = jax.vmap(lambda x: dot(x, nonzero), in_axes=-1, out_axes=-1)(m)
        else:
            t = jax.vmap(lambda x: dot(nonzero, x), in_axes=-1, out_axes=-1)(m)
        total = t if total is None else total + t
    return [total > 0]


def _interpret(jaxpr, consts, values, masks, columns):
    """Values and masks of the outputs of `jaxpr` for those of its inputs."""
    env = {}
    for v, c in zip(jaxpr.constvars, consts):
        env[v] = (jnp.asarray(c), None)
    for v, x, m in zip(jaxpr.invars, values, masks):
        env[v] = (x, m)
    for eqn in jaxpr.eqns:
        read = [_read(env, v) for v in eqn.invars]
        in_values = [r[0] for r in read]
        in_masks = [r[1] for r in read]
        name = eqn.primitive.name
        inner = eqn.params.get(_CALLS.get(name, ""), None)
        if inner is not None and hasattr(inner, "consts") and (
            len(inner.jaxpr.invars) == len(in_values)
        ):
            out_values, out_masks = _interpret(inner.jaxpr, inner.consts, in_values,
                                               in_masks, columns)
        else:
            out_values = _bind(eqn, in_values)
            if all(m is None for m in in_masks):
                out_masks = [None] * len(out_values)
            elif name in _ELEMENTWISE and len(out_values) == 1:
                out_masks = _elementwise(eqn, in_values, in_masks, out_values[0],
                                         columns)
            elif name == "dot_general":
                out_masks = _dot_general(eqn, in_values, in_masks, columns)
            elif name in _MOVES:
                out_masks = _move(eqn, _MOVES[name], in_values, in_masks, columns)
            else:
                out_masks = _everything(in_masks, [np.shape(v) for v in out_values],
                                        columns)
        for v, x, m in zip(eqn.outvars, out_values, out_masks):
            env[v] = (x, m)
    outs = [_read(env, v) for v in jaxpr.outvars]
    return [o[0] for o in outs], [o[1] for o in outs]


# The analysis runs once per problem: XLA's optimisations would take longer than
# they save (0.5 s against 0.25 s to compile the sleigh's, which runs in 1 ms).
_RUN_ONCE = {"xla_backend_optimization_level": 0,
             "xla_llvm_disable_expensive_passes": True}


@eqx.filter_jit
def _analysis(closed, count, leaves, masks):
    values, out_masks = _interpret(closed.jaxpr, closed.consts, list(leaves),
                                   list(masks), count)
    return values, [_masks(m, np.shape(v), count) for v, m in zip(values, out_masks)]


def dependence(fn, inputs: tuple, columns: tuple, count: int):
    """The dependence of `fn(*inputs)`'s outputs on groups of its inputs' elements.

    **Arguments:**

    - `fn`: a function of the pytrees `inputs`, returning a pytree of arrays.
    - `inputs`: the inputs, a tuple of pytrees, at concrete values (used for the
      program's values only: the masks do not depend on them). Their array leaves
      are the program's inputs; other leaves are closed over, as constants.
    - `columns`: one entry per input: `None` (the input is a constant of the
      program), an integer (the column of every element of every array leaf of
      that input), or an integer array of the shape of that input, itself an array
      (the column of each of its elements). Columns are in `[0, count)`.
    - `count`: the number of columns.

    **Returns:** `(values, masks)`, lists over the leaves of `fn`'s output:
    `values[k]` the output at `inputs` (exact where no column reaches), `masks[k]` a
    boolean numpy array of shape `values[k].shape + (count,)`, `True` where a path
    of data flow may lead from the column to the element (`False`: it does not).

    Computed as one compiled program, also while a caller is being traced.
    """
    dynamic, static = eqx.partition(tuple(inputs), eqx.is_array)
    leaves, treedef = jtu.tree_flatten(dynamic)
    leaves = [np.asarray(x) for x in leaves]
    column_leaves = []
    for x, col in zip(dynamic, columns):
        for leaf in jtu.tree_leaves(x):
            column_leaves.append(col)

    def flat(*xs):
        return jtu.tree_leaves(fn(*eqx.combine(jtu.tree_unflatten(treedef, xs),
                                               static)))

    closed = jax.make_jaxpr(flat)(*leaves)
    masks = [None if col is None else
             np.arange(count) == np.broadcast_to(np.asarray(col), x.shape)[..., None]
             for x, col in zip(leaves, column_leaves)]
    values, out_masks = evaluate_now(_analysis, closed, count, leaves, masks,
                                     compiler_options=_RUN_ONCE)
    return [np.asarray(v) for v in values], [np.asarray(m) for m in out_masks]
