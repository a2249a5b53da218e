"""tdstar's persistent compilation cache (`tdstar._core.cache`): where it lives, that a
loaded program computes the same bits as a compiled one (in this process and across
processes), that damaged entries, failed writes and concurrent writers never break a
run, the opt-out, and that the user's own JAX programs are left alone."""

import errno
import json
import os
import subprocess
import sys
import textwrap
import threading
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tdstar._core import cache
from tdstar._core.tracing import ONE_THREAD, persistent_jit, SEQUENTIAL


EVENTS = []
jax.monitoring.register_event_time_span_listener(
    lambda event, start, end, **kw: EVENTS.append((event, kw.get("fun_name")))
    if event.startswith("/tdstar/cache/") else None)


def events(kind):
    return [name for event, name in EVENTS if event == f"/tdstar/cache/{kind}"]


@pytest.fixture
def folder(tmp_path, monkeypatch):
    """The cache in a fresh folder of its own, on, its warning not yet given."""
    monkeypatch.setenv(cache.CACHE_DIR_VARIABLE, str(tmp_path))
    monkeypatch.delenv(cache.CACHE_VARIABLE, raising=False)
    monkeypatch.setattr(cache, "_warned", threading.Event())
    cache._private.cache_clear()
    EVENTS.clear()
    yield cache.cache_folder()
    cache._private.cache_clear()


def entries(folder, kind=".xla"):
    """The entries of `kind`: `.xla` the programs, `.call` their call keys."""
    return sorted(e for e in os.listdir(folder) if e.endswith(kind)) \
        if os.path.isdir(folder) else []


def raw(x, n):
    # `n` a Python int: static, part of the program.
    return jnp.sin(x) * n + jnp.cumsum(x) ** 2


program = eqx.filter_jit(raw)


X = np.linspace(-1.0, 2.0, 7)


def call(x=X, n=3):
    """The program through a fresh in-process memory: from the disk cache if there."""
    return cache.Programs()(program, None, program, (x, n), {})


def test_folder_from_the_environment(monkeypatch, tmp_path):
    for name in (cache.CACHE_VARIABLE, cache.CACHE_DIR_VARIABLE, "XDG_CACHE_HOME"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    versions = (f"jax-{jax.__version__}-jaxlib-{__import__('jaxlib').__version__}-"
                f"tdstar-{__import__('tdstar').__version__}")
    home = os.path.join(str(tmp_path), ".cache", "tdstar", f"xla-{cache._LAYOUT}")
    assert cache.cache_folder() == os.path.join(home, versions)
    monkeypatch.setenv("XDG_CACHE_HOME", "relative/ignored")  # the spec: absolute only
    assert cache.cache_folder() == os.path.join(home, versions)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache.cache_folder().startswith(str(tmp_path / "xdg" / "tdstar"))
    monkeypatch.setenv(cache.CACHE_DIR_VARIABLE, str(tmp_path / "own"))
    assert cache.cache_folder().startswith(str(tmp_path / "own"))
    for off in ("0", "off", "False", " no "):
        monkeypatch.setenv(cache.CACHE_VARIABLE, off)
        assert cache.cache_folder() is None


def test_written_then_loaded_with_the_same_bits(folder):
    expected = np.asarray(program(X, 3))  # equinox's own call, no cache
    first = np.asarray(call())
    assert events("write") == ["raw"] and not events("load")
    assert [e.endswith(".xla") for e in entries(folder)] == [True]
    second = np.asarray(call())
    assert events("load") == ["raw"] and events("write") == ["raw"]
    # Bit for bit: the loaded executable is the one compiled.
    assert first.tobytes() == expected.tobytes() == second.tobytes()


def test_memory_within_a_process(folder):
    programs = cache.Programs()
    a = programs(program, None, program, (X, 3), {})
    b = programs(program, None, program, (X + 1.0, 3), {})  # new values: same program
    assert len(events("write")) == 1 and not events("load")
    np.testing.assert_array_equal(b, program(X + 1.0, 3))
    programs(program, None, program, (X, 4), {})  # a new static value: another one
    programs(program, None, program, (X[:3], 3), {})  # another shape: another one
    assert len(events("write")) == 3 and len(entries(folder)) == 3
    np.testing.assert_array_equal(a, program(X, 3))


@eqx.filter_jit
def _one_of(which, a, b):
    return (a if which == 0 else b) * 2.0


def test_programs_that_read_other_arguments_are_kept_apart(folder):
    # JAX drops the arguments a program does not read from its text: `_one_of(0, ...)`
    # and `_one_of(1, ...)` print alike, and the second loaded the first's executable
    # and returned 2 a instead of 2 b (a silently wrong result, found through the
    # structure analysis of two problems in one process).
    a, b = jnp.ones(3), jnp.full(3, 5.0)
    for which, expected in ((0, 2.0), (1, 10.0), (0, 2.0)):
        out = cache.Programs()(_one_of, None, _one_of, (which, a, b), {})
        np.testing.assert_array_equal(out, np.full(3, expected))
    assert len(events("write")) == 2 and len(events("load")) == 1


def test_programs_whose_unread_arguments_differ_in_shape_are_kept_apart(folder):
    # An argument the program does not read is left out of its text, and JAX's
    # `global_in_avals` lists only the arguments read: keyed by those, `_one_of(0, a,
    # b)` with `b` of shape (2,) and then (1,) had one entry, and the second call
    # loaded an executable compiled for the other shape ("compiled with float64[2]
    # and called with float64[1]": the structure analysis of a problem with one
    # constraint after one with two, in another process).
    a = jnp.ones(3)
    for b in (jnp.ones(2), jnp.ones(1), jnp.ones(2)):
        out = cache.Programs()(_one_of, None, _one_of, (0, a, b), {})
        np.testing.assert_array_equal(out, np.full(3, 2.0))
    assert len(events("write")) == 2 and len(events("load")) == 1


def test_compiler_options_are_passed_on_and_keyed(folder):
    # The per-program options of tdstar.direct on two cores (`scheduled_jit`).
    options = dict(SEQUENTIAL, **ONE_THREAD)
    expected = np.asarray(eqx.filter_jit(raw, compiler_options=options)(X, 3))
    for _ in range(2):  # compiled and written, then loaded
        out = cache.Programs()(program, options, program, (X, 3), {})
        assert np.asarray(out).tobytes() == expected.tobytes()
    assert len(events("write")) == 1 and len(events("load")) == 1
    call()  # without the options: a program of its own
    assert len(events("write")) == 2 and len(entries(folder)) == 2
    # They reach XLA: one it does not know is refused.
    with pytest.raises(Exception, match="no_such_option"):
        cache.Programs()(program, {"xla_no_such_option": True}, program, (X, 3), {})


@pytest.mark.parametrize("damage", ["truncate", "flip", "garbage"])
def test_a_damaged_entry_is_compiled_again(folder, damage):
    expected = np.asarray(call())
    (name,) = entries(folder)
    path = os.path.join(folder, name)
    data = bytearray(open(path, "rb").read())
    if damage == "truncate":
        data = data[: len(data) // 2]
    elif damage == "flip":
        data[-100] ^= 0xFF
    else:
        data = bytearray(b"not an entry")
    open(path, "wb").write(bytes(data))
    EVENTS.clear()
    assert np.asarray(call()).tobytes() == expected.tobytes()
    assert not events("load") and events("write") == ["raw"]  # rewritten
    EVENTS.clear()
    assert np.asarray(call()).tobytes() == expected.tobytes()
    assert events("load") == ["raw"]


def test_a_failed_write_breaks_nothing(folder):
    expected = np.asarray(program(X, 3))

    def full_disk(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    # The disk full at the rename, after the data: the temporary file is removed.
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(cache.os, "replace", full_disk)
        with pytest.warns(RuntimeWarning, match="could not write its compilation"):
            out = call()
        assert np.asarray(out).tobytes() == expected.tobytes()
        assert entries(folder) == []
        with warnings.catch_warnings():  # warned once per process
            warnings.simplefilter("error")
            call()
    # A later run finds no entry, compiles, writes, and then loads it.
    EVENTS.clear()
    assert np.asarray(call()).tobytes() == expected.tobytes()
    assert events("write") == ["raw"] and len(entries(folder)) == 1
    assert np.asarray(call()).tobytes() == expected.tobytes()
    assert events("load") == ["raw"]


@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() == 0,
                    reason="root writes to read-only folders")
def test_a_read_only_folder(folder):
    os.makedirs(folder)
    os.chmod(folder, 0o500)
    try:
        with pytest.warns(RuntimeWarning, match="could not write"):
            out = call()
        np.testing.assert_array_equal(out, program(X, 3))
        assert entries(folder) == []
    finally:
        os.chmod(folder, 0o700)


def test_a_folder_others_may_write_to_is_not_read(folder):
    call()
    os.chmod(folder, 0o777)
    cache._private.cache_clear()
    EVENTS.clear()
    with pytest.warns(RuntimeWarning, match="does not read its compilation cache"):
        out = call()
    np.testing.assert_array_equal(out, program(X, 3))
    assert not events("load")


def test_concurrent_writers_leave_whole_entries(folder):
    os.makedirs(folder)
    path = os.path.join(folder, "entry.xla")
    payloads = [bytes([i]) * (200_000 + 1000 * i) for i in range(4)]
    seen, stop = [], threading.Event()

    def write(payload):
        for _ in range(25):
            cache._write(folder, path, payload)

    def read():
        while not stop.is_set():
            seen.append(cache._read(path))

    reader = threading.Thread(target=read)
    reader.start()
    writers = [threading.Thread(target=write, args=(p,)) for p in payloads]
    for w in writers:
        w.start()
    for w in writers:
        w.join()
    stop.set()
    reader.join()
    assert cache._read(path) in payloads
    assert all(s is None or s in payloads for s in seen)
    assert entries(folder) == ["entry.xla"]  # no temporary file left


def test_trimmed_to_its_size(folder, monkeypatch):
    os.makedirs(folder)
    old = os.path.join(os.path.dirname(folder), "an-older-version")
    os.makedirs(old)
    for i, where in enumerate([old, folder, folder, folder]):
        path = os.path.join(where, f"{i}.xla")
        cache._write(where, path, b"x" * 390_000)
        os.utime(path, (1000 + i, 1000 + i))  # 0 least recently used
    monkeypatch.setenv(cache.SIZE_VARIABLE, "1")  # 1 MB: at most 0.8 MB kept
    cache._trim(folder)
    assert entries(old) == [] and entries(folder) == ["2.xla", "3.xla"]


def test_off(folder, monkeypatch):
    monkeypatch.setenv(cache.CACHE_VARIABLE, "0")
    jitted = persistent_jit(lambda x: jnp.cos(x) + 1.0)
    np.testing.assert_array_equal(jitted(X), np.cos(X) + 1.0)
    assert cache.compile_cached(program.lower(X, 3), None, (X,)) is None
    assert entries(os.environ[cache.CACHE_DIR_VARIABLE]) == []


def test_host_callbacks_are_not_cached(folder):
    @eqx.filter_jit
    def checked(x):
        return eqx.error_if(x, x > 1.5, "too large")

    programs = cache.Programs()
    np.testing.assert_array_equal(
        programs(checked, None, checked, (X[:3],), {}), X[:3])
    assert entries(folder) == []
    # The call as without the cache: equinox's runtime error, its message.
    with pytest.raises(eqx.EquinoxRuntimeError, match="too large"):
        programs(checked, None, checked, (X,), {})


def test_staged_calls_and_the_users_jax_are_left_alone(folder):
    before = jax.config.jax_compilation_cache_dir
    jitted = persistent_jit(lambda x: jnp.tan(x) * 2.0)
    # Inside a caller's jit: staged into it, not compiled on its own.
    out = jax.jit(lambda x: jitted(x) + 1.0)(X)
    np.testing.assert_allclose(out, np.tan(X) * 2.0 + 1.0, rtol=1e-15)
    assert entries(folder) == []
    jitted(X)
    assert len(entries(folder)) == 1
    # The user's own program afterwards: JAX's settings unchanged, nothing written.
    jax.jit(lambda x: jnp.arctan(x) - 3.0)(X)
    assert jax.config.jax_compilation_cache_dir == before
    assert len(entries(folder)) == 1


CHILD = textwrap.dedent("""
    import json, sys
    import jax
    jax.config.update("jax_enable_x64", True)
    loads, traced = [], []
    jax.monitoring.register_event_time_span_listener(
        lambda event, s, t, **kw: loads.append(kw.get("fun_name"))
        if event == "/tdstar/cache/load" else None)
    jax.monitoring.register_event_duration_secs_listener(
        lambda event, d, **kw: traced.append(kw.get("fun_name"))
        if event == "/jax/core/compile/jaxpr_trace_duration" else None)
    import numpy as np
    import tdstar
    bvp = tdstar.BVP(tdstar.chaplygin_sleigh(1.2, 0.8, 0.5), 0.0, 1.0,
                     tdstar.Fixed(q=[0.0, 0.0, 0.0], y=[0.0, 1.0]),
                     tdstar.Fixed(q=[1.0, 0.5, 0.3], y=[0.0, 1.0]))
    sol = tdstar.solve(bvp, segments=2, steps=4)
    zs = np.asarray(sol.zs)
    print(json.dumps(dict(loads=loads, traced=traced, cost=float(sol.cost).hex(),
                          zs=[float(v).hex() for v in zs.ravel()])))
""")


def test_same_bits_from_a_cached_and_an_uncached_process(tmp_path):
    """A solve in fresh processes: without the cache, with an empty one (compiled,
    written), and with it filled: loaded by its call without tracing it
    (`_core/fingerprint.py`), loaded by its call with the check that traces it and
    compares its text key with the entry found, and loaded by its text with call
    keys off. The same bits in all."""

    def start(**env):
        full = {k: v for k, v in os.environ.items()
                if k not in (cache.CACHE_VARIABLE, cache.CHECK_VARIABLE)}
        full.update({cache.CACHE_DIR_VARIABLE: str(tmp_path)}, **env)
        return subprocess.Popen([sys.executable, "-c", CHILD], env=full, text=True,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE)

    def result(process):
        out, err = process.communicate(timeout=600)
        assert process.returncode == 0, err[-3000:]
        return json.loads(out.strip().splitlines()[-1])

    # (The first two side by side: they share nothing.)
    uncached, writing = start(TDSTAR_CACHE="0"), start()
    uncached, writing = result(uncached), result(writing)
    loading, checked, by_text = start(), start(**{cache.CHECK_VARIABLE: "1"}), \
        start(**{cache.CALLS_VARIABLE: "0"})
    loading, checked, by_text = result(loading), result(checked), result(by_text)
    assert uncached["loads"] == [] and writing["loads"] == []
    assert "compiled_solve" in writing["traced"]
    for run in (loading, checked, by_text):
        assert "compiled_solve" in run["loads"]
        assert uncached["cost"] == run["cost"] and uncached["zs"] == run["zs"]
    # Found by its call: not traced (nor is any other program it loaded; what it
    # traces are the few eager operations around them).
    assert not set(loading["loads"]) & set(loading["traced"])
    assert "compiled_solve" in checked["traced"]
    assert "compiled_solve" in by_text["traced"]
    assert uncached["cost"] == writing["cost"] and uncached["zs"] == writing["zs"]
