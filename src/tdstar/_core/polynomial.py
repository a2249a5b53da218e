"""Exact algebra on a program: its outputs as polynomials in its inputs and in the
sines and cosines of them, read off its jaxpr.

`dependence` proves that an entry no input reaches is a constant. Some entries
are constant, or zero, by identities that data flow does not show: the terms
`cos(th) sin(th) - sin(th) cos(th)` of the sleigh's spray cancel, and its restricted
metric `m (cos^2 th + sin^2 th) / m^2` does not depend on `th`. `polynomials`
interprets a jaxpr over polynomials with exact rational coefficients (`Fraction`)
in *atoms*: the inputs' elements, `sin p`, `cos p` and `1 / p` of polynomials `p`.
Products of a sine and a cosine of the same argument are reduced by
`sin^2 p = 1 - cos^2 p`, which makes the form canonical: a polynomial is zero,
or free of an atom, as a function exactly when its reduced form is. Every other
primitive raises `NotPolynomial`, and the caller keeps what `dependence` found:
the algebra can prove more constants and zeros, never fewer.
"""

import math
from fractions import Fraction

import jax
import numpy as np


class NotPolynomial(Exception):
    """The program leaves the algebra (an operation it does not model)."""


class Atoms:
    """The atoms met in one interpretation: `kind` is `"input"` (an input element,
    named by the caller), `"sin"`, `"cos"` or `"inv"` of a polynomial."""

    def __init__(self):
        self.info = []  # (kind, argument polynomial or input name)
        self.index = {}

    def atom(self, kind, arg) -> int:
        key = (kind, arg.key() if isinstance(arg, Poly) else arg)
        if key not in self.index:
            self.index[key] = len(self.info)
            self.info.append((kind, arg))
        return self.index[key]


class Poly:
    """A polynomial: `{monomial: Fraction}`, a monomial a sorted tuple of
    `(atom, power)`, reduced by `sin^2 = 1 - cos^2`."""

    __slots__ = ("atoms", "terms")

    def __init__(self, atoms: Atoms, terms: dict):
        self.atoms = atoms
        self.terms = {m: c for m, c in terms.items() if c != 0}

    @classmethod
    def constant(cls, atoms, value):
        value = float(value)
        if not math.isfinite(value):
            raise NotPolynomial("a non-finite constant")
        return cls(atoms, {(): Fraction(value)})

    @classmethod
    def of_atom(cls, atoms, a):
        return cls(atoms, {((a, 1),): Fraction(1)})

    def key(self):
        return tuple(sorted(self.terms.items()))

    def number(self):
        """The value, where the polynomial is a constant; else None."""
        if not self.terms:
            return Fraction(0)
        if list(self.terms) == [()]:
            return self.terms[()]
        return None

    def _lift(self, other):
        return other if isinstance(other, Poly) else Poly.constant(self.atoms, other)

    def __add__(self, other):
        other = self._lift(other)
        terms = dict(self.terms)
        for m, c in other.terms.items():
            terms[m] = terms.get(m, 0) + c
        return Poly(self.atoms, terms)

    __radd__ = __add__

    def __neg__(self):
        return Poly(self.atoms, {m: -c for m, c in self.terms.items()})

    def __sub__(self, other):
        return self + (-self._lift(other))

    def __rsub__(self, other):
        return self._lift(other) - self

    def __mul__(self, other):
        # The products' terms are collected in one dict: adding each to a new Poly
        # copied and filtered the whole sum so far every time (quadratic in the
        # terms: 33 s of a generic 3-dof system's 16-20 s structure analyses, under
        # cProfile, went to that copy).
        other = self._lift(other)
        terms = {}
        for m1, c1 in self.terms.items():
            for m2, c2 in other.terms.items():
                _add_reduced(self.atoms, terms, _merge(m1, m2), c1 * c2)
        return Poly(self.atoms, terms)

    __rmul__ = __mul__

    def derivative(self, wrt: int) -> "Poly":
        """The partial derivative in the input atom `wrt`."""
        terms, derivatives = {}, {}  # (as in `__mul__`); each atom's derivative once
        for m, c in self.terms.items():
            for i, (a, e) in enumerate(m):
                if a not in derivatives:
                    derivatives[a] = _atom_derivative(self.atoms, a, wrt)
                d = derivatives[a]
                if d.terms:
                    rest = m[:i] + (((a, e - 1),) if e > 1 else ()) + m[i + 1:]
                    for m2, c2 in d.terms.items():
                        _add_reduced(self.atoms, terms, _merge(rest, m2), c * e * c2)
        return Poly(self.atoms, terms)

    def reaches(self, inputs) -> bool:
        """Whether an atom of the polynomial depends on one of the input atoms."""
        return any(_atom_reaches(self.atoms, a, inputs)
                   for m in self.terms for a, _ in m)


def _merge(m1, m2):
    powers = dict(m1)
    for a, e in m2:
        powers[a] = powers.get(a, 0) + e
    return tuple(sorted(powers.items()))


def _add_reduced(atoms, terms: dict, monomial, coefficient) -> None:
    """Add `coefficient * monomial` to `terms` (in place), with every `sin^2 p`
    replaced by `1 - cos^2 p` (inverses are atoms of their own). Terms whose
    coefficients cancel are left at 0, which `Poly` drops."""
    for a, e in monomial:
        kind, arg = atoms.info[a]
        if kind == "sin" and e >= 2:
            c = atoms.atom("cos", arg)
            rest = dict(monomial)
            rest[a] = e - 2
            rest = tuple(sorted((b, f) for b, f in rest.items() if f))
            # rest (1 - cos^2 p); rest may hold another sine squared.
            _add_reduced(atoms, terms, rest, coefficient)
            _add_reduced(atoms, terms, _merge(rest, ((c, 2),)), -coefficient)
            return
    terms[monomial] = terms.get(monomial, 0) + coefficient


def _atom_derivative(atoms, a, wrt) -> Poly:
    kind, arg = atoms.info[a]
    if kind == "input":
        return Poly(atoms, {(): Fraction(1)} if a == wrt else {})
    d = arg.derivative(wrt)
    if not d.terms:
        return d
    if kind == "sin":
        return Poly.of_atom(atoms, atoms.atom("cos", arg)) * d
    if kind == "cos":
        return -(Poly.of_atom(atoms, atoms.atom("sin", arg)) * d)
    # d (1 / p) = -(1 / p)^2 dp
    inv = Poly.of_atom(atoms, a)
    return -(inv * inv * d)


def _atom_reaches(atoms, a, inputs) -> bool:
    kind, arg = atoms.info[a]
    if kind == "input":
        return a in inputs
    return arg.reaches(inputs)


# ---------------------------------------------------------------------------------
# The interpreter.
# ---------------------------------------------------------------------------------


def constants(atoms, x):
    """A constant array as an object array of polynomials."""
    x = np.asarray(x)
    out = np.empty(x.shape, object)
    for idx in np.ndindex(*x.shape):
        out[idx] = Poly.constant(atoms, x[idx])
    return out


def _map(fn, *xs):
    shape = np.broadcast_shapes(*(np.shape(x) for x in xs))
    xs = [np.broadcast_to(x, shape) for x in xs]
    out = np.empty(shape, object)
    for idx in np.ndindex(*shape):
        out[idx] = fn(*(x[idx] for x in xs))
    return out


def _inverse(atoms, p: Poly) -> Poly:
    n = p.number()
    if n is not None:
        if n == 0:
            raise NotPolynomial("a division by zero")
        return Poly(atoms, {(): 1 / n})
    return Poly.of_atom(atoms, atoms.atom("inv", p))


def _trig(atoms, kind, p: Poly) -> Poly:
    n = p.number()
    if n is not None:
        return Poly.constant(atoms, (math.sin if kind == "sin" else math.cos)(n))
    return Poly.of_atom(atoms, atoms.atom(kind, p))


def _power(p: Poly, n: int):
    if n < 0:
        return _inverse(p.atoms, _power(p, -n))
    out = Poly(p.atoms, {(): Fraction(1)})
    for _ in range(n):
        out = out * p
    return out


_COMPARE = {"eq": lambda a, b: a == b, "ne": lambda a, b: a != b,
            "lt": lambda a, b: a < b, "le": lambda a, b: a <= b,
            "gt": lambda a, b: a > b, "ge": lambda a, b: a >= b}
_CALLS = {"jit": "jaxpr", "pjit": "jaxpr", "closed_call": "call_jaxpr",
          "custom_jvp_call": "call_jaxpr", "custom_vjp_call": "call_jaxpr"}


def _equation(atoms, eqn, xs):
    name, params = eqn.primitive.name, eqn.params
    if name in _CALLS:
        inner = params[_CALLS[name]]
        return _interpret(atoms, inner.jaxpr, inner.consts, xs)
    if name == "add":
        return [_map(lambda a, b: a + b, *xs)]
    if name == "sub":
        return [_map(lambda a, b: a - b, *xs)]
    if name == "mul":
        return [_map(lambda a, b: a * b, *xs)]
    if name == "neg":
        return [_map(lambda a: -a, xs[0])]
    if name == "div":
        return [_map(lambda a, b: a * _inverse(atoms, b), *xs)]
    if name == "integer_pow":
        return [_map(lambda a: _power(a, params["y"]), xs[0])]
    if name == "square":
        return [_map(lambda a: a * a, xs[0])]
    if name in ("sin", "cos"):
        return [_map(lambda a: _trig(atoms, name, a), xs[0])]
    if name == "iota":
        shape, dim = params["shape"], params["dimension"]
        return [constants(atoms, np.broadcast_to(
            np.arange(shape[dim]).reshape([-1 if i == dim else 1
                                           for i in range(len(shape))]), shape))]
    if name in _COMPARE:
        def compare(a, b):
            na, nb = a.number(), b.number()
            if na is None or nb is None:
                raise NotPolynomial(f"{name} of values that are not constants")
            return Poly.constant(atoms, float(_COMPARE[name](na, nb)))

        return [_map(compare, *xs)]
    if name in ("convert_element_type", "copy", "copy_p"):
        return [xs[0]]
    if name == "broadcast_in_dim":
        x, shape = xs[0], params["shape"]
        dims = params["broadcast_dimensions"]
        expanded = np.reshape(x, [x.shape[dims.index(i)] if i in dims else 1
                                  for i in range(len(shape))])
        return [np.broadcast_to(expanded, shape)]
    if name == "reshape":
        if params.get("dimensions") is not None:
            raise NotPolynomial(name)
        return [np.reshape(xs[0], params["new_sizes"])]
    if name == "squeeze":
        return [np.squeeze(xs[0], axis=tuple(params["dimensions"]))]
    if name == "expand_dims":
        return [np.expand_dims(xs[0], tuple(params["dimensions"]))]
    if name == "transpose":
        return [np.transpose(xs[0], params["permutation"])]
    if name == "slice":
        strides = params["strides"] or (1,) * len(params["start_indices"])
        return [xs[0][tuple(slice(a, b, s) for a, b, s in zip(
            params["start_indices"], params["limit_indices"], strides))]]
    if name == "concatenate":
        return [np.concatenate(xs, axis=params["dimension"])]
    if name == "stack":
        return [np.stack(xs, axis=params["axis"])]
    if name == "reduce_sum":
        return [np.sum(xs[0], axis=tuple(params["axes"])) + Poly(atoms, {})]
    if name == "select_n":
        which = _map(lambda p: p.number(), xs[0])
        if any(w is None for w in which.flat):
            raise NotPolynomial("select_n on a predicate that is not a constant")
        cases = np.broadcast_arrays(*xs[1:])
        out = np.empty(cases[0].shape, object)
        which = np.broadcast_to(which, out.shape)
        for idx in np.ndindex(*out.shape):
            out[idx] = cases[int(which[idx])][idx]
        return [out]
    if name == "pad":
        config = params["padding_config"]
        if any(lo < 0 or hi < 0 or inner for lo, hi, inner in config):
            raise NotPolynomial(name)
        pad_value = xs[1][()]
        out = np.empty(tuple(n + lo + hi for n, (lo, hi, _) in
                             zip(xs[0].shape, config)), object)
        out.fill(pad_value)
        out[tuple(slice(lo, lo + n) for n, (lo, _, _) in
                  zip(xs[0].shape, config))] = xs[0]
        return [out]
    if name == "dot_general":
        (lc, rc), (lb, rb) = params["dimension_numbers"]
        a, b = xs
        letters = iter("abcdefghijklmnopqrstuvwxyz")
        sa = [next(letters) for _ in range(a.ndim)]
        sb = [next(letters) for _ in range(b.ndim)]
        for i, j in zip(lc, rc):
            sb[j] = sa[i]
        for i, j in zip(lb, rb):
            sb[j] = sa[i]
        free_a = [sa[i] for i in range(a.ndim) if i not in lc and i not in lb]
        free_b = [sb[j] for j in range(b.ndim) if j not in rc and j not in rb]
        out = "".join([sa[i] for i in lb] + free_a + free_b)
        spec = f"{''.join(sa)},{''.join(sb)}->{out}"
        return [np.asarray(np.einsum(spec, a, b) + Poly(atoms, {}), object)
                .reshape([a.shape[i] for i in lb] + [a.shape[i] for i in range(a.ndim)
                          if i not in lc and i not in lb]
                         + [b.shape[j] for j in range(b.ndim)
                            if j not in rc and j not in rb])]
    raise NotPolynomial(name)


def _interpret(atoms, jaxpr, consts, args):
    env = {}
    for v, c in zip(jaxpr.constvars, consts):
        env[v] = constants(atoms, c)
    for v, x in zip(jaxpr.invars, args):
        env[v] = x

    def read(v):
        if hasattr(v, "val"):  # a literal
            return constants(atoms, v.val)
        return env[v]

    for eqn in jaxpr.eqns:
        outs = _equation(atoms, eqn, [read(v) for v in eqn.invars])
        for v, x in zip(eqn.outvars, outs):
            env[v] = np.asarray(x, object) if np.ndim(x) else _scalar(x)
    return [read(v) for v in jaxpr.outvars]


def _scalar(x):
    out = np.empty((), object)
    out[()] = x[()] if isinstance(x, np.ndarray) else x
    return out


def polynomials(fn, shapes, atoms: Atoms, inputs):
    """`fn(*inputs)` over polynomials.

    **Arguments:**

    - `fn`: a function of arrays of the given `shapes`, returning a list of arrays.
    - `shapes`: the inputs' shapes (float64).
    - `atoms`: the `Atoms` to use (shared with the caller, which names the inputs).
    - `inputs`: the inputs, object arrays of `Poly` of those shapes.

    **Returns:** the outputs, object arrays of `Poly`.

    **Raises:** `NotPolynomial` where the program leaves the algebra.
    """
    specs = [jax.ShapeDtypeStruct(s, np.float64) for s in shapes]
    closed = jax.make_jaxpr(fn)(*specs)
    return _interpret(atoms, closed.jaxpr, closed.consts, list(inputs))
