"""The analyses that the built Hamiltonian's structure is read off with: data flow
(`tdstar._core.dependence`) and exact algebra (`tdstar._core.polynomial`).

Expected values are read off the test functions themselves (which input each
output element is computed from), not from the code under test.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tdstar._core.dependence import dependence
from tdstar._core.polynomial import Atoms, NotPolynomial, Poly, polynomials


def depends(fn, *shapes):
    """The mask of `fn`'s single output over one column per input element."""
    count = sum(int(np.prod(s)) for s in shapes)
    inputs, columns, start = [], [], 0
    for s in shapes:
        n = int(np.prod(s))
        inputs.append(np.linspace(0.3, 0.9, n).reshape(s))
        columns.append(start + np.arange(n).reshape(s))
        start += n
    values, masks = dependence(lambda *xs: [fn(*xs)], tuple(inputs), tuple(columns),
                               count)
    return values[0], masks[0]


def test_data_movement_is_exact():
    # Entry i of the output is computed from the inputs listed (q has 3 entries).
    def fn(q):
        m = jnp.stack([q[2], 0.0 * q[0], jnp.sin(q[1]) ** 2, q[jnp.array([0, 2])][1],
                       jnp.zeros(3).at[1].set(q[0])[1], jnp.sum(q[:2]),
                       (jnp.eye(3) @ q)[1], jnp.diag(q)[0, 1], jnp.concatenate(
                           [q, jnp.ones(1)])[3]])
        return m

    value, mask = depends(fn, (3,))
    expected = [{2}, set(), {1}, {2}, {0}, {0, 1}, {1}, set(), set()]
    assert [set(np.flatnonzero(row)) for row in mask] == expected
    # Constants are exact: 0 * q0, the diagonal's zero, the appended 1.
    assert value[1] == 0.0 and value[7] == 0.0 and value[8] == 1.0


def test_switches_and_conservative_primitives():
    def fn(q, a):
        return jnp.stack([
            jnp.where(a[0] > 2, 4.0, 1.0),  # depends on a through the predicate
            jnp.where(a[0] > 2, 3.0, 3.0),  # the same constant either way
            jnp.where(True, q[0], q[1]),  # the predicate is a constant
            jnp.sort(q)[0],  # not modelled: every element of q
            jax.lax.cond(a[0] > 0, lambda: q[0], lambda: 1.0),  # likewise, with a
            jax.nn.relu(q[1] - 1),  # a custom_jvp function, looked into
        ])

    value, mask = depends(fn, (2,), (1,))
    expected = [{2}, set(), {0}, {0, 1}, {0, 1, 2}, {1}]
    assert [set(np.flatnonzero(row)) for row in mask] == expected
    assert value[1] == 3.0


def test_polynomial_identities():
    atoms = Atoms()
    th = Poly.of_atom(atoms, atoms.atom("input", "th"))
    m = Poly.of_atom(atoms, atoms.atom("input", "m"))
    th_atom = {atoms.atom("input", "th")}

    def program(x, mass):
        c, s = jnp.cos(x[0]), jnp.sin(x[0])
        return [c**2 + s**2, c * s / mass - s * c / mass, mass * (c / mass) ** 2
                + mass * (s / mass) ** 2, jnp.sin(x[0])]

    x = np.empty((1,), object)
    x[0] = th
    mass = np.empty((), object)
    mass[()] = m
    one, zero, metric, sine = polynomials(program, [(1,), ()], atoms, [x, mass])
    assert one[()].number() == 1
    assert zero[()].number() == 0
    # m (cos^2 + sin^2) / m^2: free of theta, not a number (it is 1/m).
    assert not metric[()].reaches(th_atom) and metric[()].number() is None
    # d sin(th) / d th = cos(th); d^2 = -sin(th).
    d1 = sine[()].derivative(atoms.atom("input", "th"))
    d2 = d1.derivative(atoms.atom("input", "th"))
    assert (d2 + sine[()]).number() == 0 and d1.reaches(th_atom)

    with pytest.raises(NotPolynomial, match="exp"):
        polynomials(lambda x, mass: [jnp.exp(x)], [(1,), ()], atoms, [x, mass])


def test_structure_of_a_problem_traced_whole():
    # A problem passed whole into `jax.jit` (as tdstar's programs and the torque-bound
    # example pass it) has its array leaves traced: the algebra takes them as
    # symbols (it raised a TracerArrayConversionError instead). The bounded sleigh's
    # H with the problem traced equals H with it concrete.
    import equinox as eqx

    import tdstar

    jax.config.update("jax_enable_x64", True)
    system = tdstar.chaplygin_sleigh_problem().system
    problem = tdstar.OptimalControlProblem(
        system, lambda q, y, u, args: 0.5 * jnp.sum(u**2), quadratic=True,
        bounds=(-jnp.array([0.5, 1.0]), jnp.array([0.5, 1.0])))
    q, y = jnp.array([0.1, 0.2, 0.3]), jnp.array([0.4, -0.2])
    pq, py = jnp.array([0.5, -1.0, 0.7]), jnp.array([2.0, -3.0])
    z = jnp.concatenate([q, y, pq, py])

    def value(p):
        return p.hamiltonian()(z)

    np.testing.assert_allclose(eqx.filter_jit(value)(problem), value(problem),
                               rtol=1e-14)
