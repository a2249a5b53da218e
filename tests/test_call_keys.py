"""Call keys (`tdstar._core.fingerprint`, issue 31): the key of a compiled program
known before tracing it. Equal calls have equal keys; whatever changes the traced
program changes the key (code, closures, globals, constants, static values, array
types); a value the walk cannot read refuses the key (`Unknown`, the traced path).
Without compiling anything, except `test_found_by_its_call_without_tracing`.
(The cross-process test, loaded by its call with the same bits and with the check
that traces it anyway, is in tests/test_cache.py.)"""

import functools as ft
import threading
import types

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tdstar._core import cache, fingerprint
from tdstar._core.tracing import persistent_jit


X = np.linspace(0.0, 1.0, 5)
SCALE = np.array([2.0, 3.0])


def key(*args, **kwargs):
    return fingerprint.call_key(_program, None, args, kwargs, "device").digest()


def _program(f, x, *rest):
    return f(x)


def make(c, w):
    def h(x):
        return jnp.sin(x) * c + w[0]

    return h


def uses_global(x):
    return x * SCALE[0]


def helper(x):
    return x + 1.0


def calls_helper(x):
    return helper(x) * 2.0


class Model(eqx.Module):
    weight: jax.Array
    power: int = eqx.field(static=True)
    fn: object = eqx.field(static=True)

    def __call__(self, x):
        return self.fn(x) ** self.power * self.weight


def test_equal_calls_equal_keys():
    w = np.array([1.0, 2.0])
    base = key(make(2.0, w), X)
    # Other objects of the same content; other array values (data, not program).
    assert key(make(2.0, w.copy()), X) == base
    assert key(make(2.0, w), X + 1.0) == base
    assert key(make(2.0, w), jnp.asarray(X)) != base  # a JAX array, not NumPy's


def test_what_changes_the_program_changes_the_key():
    w = np.array([1.0, 2.0])
    x = jnp.asarray(X)
    base = key(make(2.0, w), x, 3)
    for other in (
        key(make(2.5, w), x, 3),  # a closed-over float
        key(make(2.0, np.array([1.5, 2.0])), x, 3),  # a closed-over array's values
        key(make(2.0, w), x.astype(jnp.float32), 3),  # a dtype
        key(make(2.0, w), x[:3], 3),  # a shape
        key(make(2.0, w), x, 4),  # a static Python value
        key(make(2.0, w), x, 3.0),  # its type (3 == 3.0)
    ):
        assert other != base
    # A weakly typed array is another program.
    assert key(make(2.0, w), jnp.asarray(1.0)) != \
        key(make(2.0, w), jnp.asarray(np.float64(1.0)))


def test_globals_and_the_functions_they_call(monkeypatch):
    module = __import__(__name__)
    base = key(uses_global, X)
    monkeypatch.setattr(module, "SCALE", np.array([2.5, 3.0]))
    assert key(uses_global, X) != base
    base = key(calls_helper, X)
    monkeypatch.setattr(module, "helper", lambda x: x + 2.0)
    assert key(calls_helper, X) != base


def test_code_and_defaults():
    space = {"jnp": jnp}
    exec("def f(x, a=1.0):\n    return x + a\n", space)
    first = space["f"]
    exec("def f(x, a=1.0):\n    return x - a\n", space)
    second = space["f"]
    exec("def f(x, a=2.0):\n    return x + a\n", space)
    third = space["f"]
    assert len({key(first, X), key(second, X), key(third, X)}) == 3


def test_a_librarys_closure_by_what_it_closed_over():
    # A function tdstar (or JAX) returns closes over the user's values: its name is
    # not enough. (Two problems whose constraints tdstar had wrapped in one of its
    # closures had one key: the second, with one constraint instead of two, loaded
    # the first's program and failed on its argument shapes.)
    def wrap(g):
        def combined(x):
            return g(x)

        return combined

    wrap.__module__ = "tdstar._model.constraints"
    first, second = wrap(make(1.0, SCALE)), wrap(make(2.0, SCALE))
    first.__module__ = second.__module__ = "tdstar._model.constraints"
    assert key(first, X) != key(second, X)
    # A wrapper object holds its function and what it adds (a custom_jvp's rule).
    f = jax.custom_jvp(make(1.0, SCALE))
    f.defjvp(lambda p, t: (f(*p), t[0]))
    g = jax.custom_jvp(make(1.0, SCALE))
    g.defjvp(lambda p, t: (g(*p), 2 * t[0]))
    assert key(f, X) != key(g, X)


def test_modules_static_fields_and_partials():
    base = key(Model(jnp.ones(2), 2, jnp.sin), X)
    assert key(Model(jnp.zeros(2), 2, jnp.sin), X) == base  # an array field: data
    assert key(Model(jnp.ones(2), 3, jnp.sin), X) != base  # a static field
    assert key(Model(jnp.ones(2), 2, jnp.cos), X) != base  # a library function
    assert key(Model(jnp.ones(2), 2, make(1.0, SCALE)), X) != \
        key(Model(jnp.ones(2), 2, make(2.0, SCALE)), X)
    p = ft.partial(make(1.0, SCALE))
    assert key(p, X) == key(ft.partial(make(1.0, SCALE)), X)


def test_what_the_walk_cannot_read_refuses_the_key():
    user_module = types.ModuleType("users_own_model")

    def reads_a_module(x):
        return users_own_model.f(x)  # noqa: F821

    space = {"users_own_model": user_module}
    fn = types.FunctionType(reads_a_module.__code__, space)

    class Opaque:
        def __init__(self):
            self.lock = threading.Lock()

    for value in (fn, Opaque(), {1, object()}):
        with pytest.raises(fingerprint.Unknown):
            key(value, X)


TRACED = []
jax.monitoring.register_event_duration_secs_listener(
    lambda event, d, **kw: TRACED.append(kw.get("fun_name"))
    if event == "/jax/core/compile/jaxpr_trace_duration" else None)


def _body(f, x):
    return f(x) * 2.0


def test_found_by_its_call_without_tracing(tmp_path, monkeypatch):
    """Two 'processes' (fresh in-memory programs and a fresh `filter_jit`, JAX's
    tracing caches cleared): the second loads the first's executable by its call,
    without tracing or lowering, and computes the same bits."""
    monkeypatch.setenv(cache.CACHE_DIR_VARIABLE, str(tmp_path))
    monkeypatch.delenv(cache.CACHE_VARIABLE, raising=False)
    monkeypatch.delenv(cache.CHECK_VARIABLE, raising=False)
    cache._private.cache_clear()
    f = make(1.5, SCALE)
    TRACED.clear()
    first = np.asarray(persistent_jit(_body)(f, X))
    assert TRACED.count("_body") == 1
    folder = cache.cache_folder()
    assert len([e for e in sorted(__import__("os").listdir(folder))
                if e.endswith(".call")]) == 1
    jax.clear_caches()
    lowered = []
    monkeypatch.setattr(cache, "_compile_cached",
                        lambda *a, **k: lowered.append(1) or (None, None))
    second = np.asarray(persistent_jit(_body)(make(1.5, SCALE.copy()), X))
    assert TRACED.count("_body") == 1 and lowered == []
    assert first.tobytes() == second.tobytes()
    np.testing.assert_allclose(first, (np.sin(X) * 1.5 + 2.0) * 2.0, rtol=1e-15)
    # Off: traced again.
    monkeypatch.setenv(cache.CALLS_VARIABLE, "0")
    jax.clear_caches()
    persistent_jit(_body)(f, X)
    assert TRACED.count("_body") == 2
    cache._private.cache_clear()
