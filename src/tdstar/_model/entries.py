"""The construction written over the non-zero entries of a `_Structure`.

Arithmetic on entries (`None` for an entry zero for every `q`), the lean calls of
a user's frame and metric whose derivatives go by their non-zero partials, and the
Hamiltonian, Lagrangian, drift and spray of `OptimalControlProblem` over them.
"""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_derivatives import SymbolicZero
from jaxtyping import Array

from .._core.checks import is_traced
from .._core.custom_types import Scalar
from .._core.tracing import evaluate_now, jvp_where_nonzero
from .nonholonomic import _check_vector
from .structure import _Partials, _Structure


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
        if d[j] is None:
            # A pivot that is zero for every input: G^D(e_j, e_j) = 0, a metric
            # that is zero (or singular) on D.
            raise ValueError(
                f"The restricted metric G^D = rho^T G rho has a pivot that is zero for "
                f"every q (entry {j}): the metric is singular on D, G(e_A, e_A) = 0 "
                "for a vector field of the frame. A kinetic energy metric is positive "
                "definite (`NonholonomicSystem.check(q, args)` tests a point)."
            )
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
    through the closed form of the minimum-time barrier, a step compiles to several
    times as many kernels.) The second derivatives still see the maximiser move: the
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
    the metric and frame, make its Hessian many times dearer)."""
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
    # of it is formed, and where the problem's parameters (and `args`) are concrete
    # it is computed now, so that XLA sees numbers and folds them into the products
    # and reciprocals that use them, as in a hand-derived Hamiltonian. Now means one
    # compiled evaluation (`evaluate_now`), not JAX's op-by-op evaluation, which
    # compiled each of the ~24 operations of the sleigh's frame and metric on its
    # own in a fresh process (0.3-0.5 s of its first answer).
    q_GD = np.asarray(S.restricted_at, q.dtype)
    if not is_traced((system, args)):
        values = evaluate_now(_restricted_at, system, S, q_GD, args)
        return [[None if v is None else v for v in row] for row in values]
    r_GD = _entries(lambda: system.rho(q_GD, args), S.rho, (nq, ny))
    G_GD = _entries(lambda: system.G(q_GD, args), S.metric, (nq, nq))
    return _restricted_from(S, r_GD, G_GD, ny)


@eqx.filter_jit
def _restricted_at(system, S, q, args):
    nq, ny = system.nq, system.ny
    r = _entries(lambda: system.rho(q, args), S.rho, (nq, ny))
    G = _entries(lambda: system.G(q, args), S.metric, (nq, nq))
    return _restricted_from(S, r, G, ny)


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
