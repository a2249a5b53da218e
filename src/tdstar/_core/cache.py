"""tdstar's persistent compilation cache: its own compiled programs kept on disk, so
that a second process loads what the first one compiled instead of compiling it again.

**Where.** `$TDSTAR_CACHE_DIR`, else `$XDG_CACHE_HOME/tdstar`, else
`~/.cache/tdstar`; inside it a subfolder per layout of this module, jax and jaxlib
version, and tdstar version (`cache_folder()`), so that an upgrade starts an empty one
and never reads another's files (an old subfolder may be deleted at any time, as may
the whole folder).

**What.** Only the programs tdstar compiles at the top level of a call (its solves,
direct solves, sweeps and structure analyses): `persistent_jit` and `compile_cached`.
JAX's own persistent cache (`jax_compilation_cache_dir`) is left alone: that one is
global, initialised once per process from the first directory it sees, and then
serves every program of the process, so that pointing it at tdstar's folder for
tdstar's compilations would have put the user's own programs there too, and later
ignored the user's own setting. Here tdstar lowers its program ahead of time
(`jax.stages`), looks for the executable under a key of its own, and either loads
it (`jax.experimental.serialize_executable`) or compiles it and writes it.

**The key.** A SHA-256 of the lowered program's text (StableHLO: the whole program,
its shapes, dtypes and constants), the XLA options it is compiled with, `XLA_FLAGS`,
the jax, jaxlib and tdstar versions, and the device (platform, platform version,
device kind, and on a CPU the processor's model and instruction-set flags, since
XLA:CPU compiles for the host's). An executable is loaded only for exactly the
program it was compiled from; it is the same executable, so that a loaded program
computes the same bits as a freshly compiled one.

**Safety.** An entry is written to a temporary file in the folder and renamed into
place (atomic on POSIX), so that concurrent processes see a whole entry or none (two
compiling the same program both write it, the last rename wins, both whole). Each
entry carries a digest of its contents, checked before it is loaded: a truncated or
damaged file, or one that does not load, counts as absent (compiled again and
rewritten). A failed write (a full disk, a read-only folder) is reported once per
process as a `RuntimeWarning` and otherwise ignored: the program just compiled is
used, and a later run compiles again. Entries are pickled executables, which run
code when loaded: the folder is created private to its user (mode 0700), like JAX's
own cache, and must not be writable by others.

**Off.** `TDSTAR_CACHE=0` (or `off`, `false`, `no`) in the environment, read at each
compilation: nothing is read or written, and every program is compiled as before.
Not cached either: programs staged into a caller's `jax.jit`, `grad` or `vmap`
(compiled with the caller's), programs with host callbacks (their callbacks live in
the process), and processes or arguments on more than one device, or on a device
other than the default backend's one.
"""

import collections
import functools as ft
import hashlib
import importlib.metadata
import io
import os
import pickle
import platform
import re
import sys
import tempfile
import threading
import time
import warnings
from collections.abc import Callable

import equinox as eqx
import jax
import jax.tree_util as jtu
import jaxlib

from .fingerprint import call_key


CACHE_VARIABLE = "TDSTAR_CACHE"
CACHE_DIR_VARIABLE = "TDSTAR_CACHE_DIR"
SIZE_VARIABLE = "TDSTAR_CACHE_MAX_MB"
CALLS_VARIABLE = "TDSTAR_CACHE_CALLS"
# Set (by the tests): a program found by its call is traced too, and its text key
# checked against the entry found (`_CallKeys.load`).
CHECK_VARIABLE = "TDSTAR_CACHE_CHECK_CALLS"
# The most the entries of all versions may take together, in MB, before the least
# recently used are deleted (down to 80% of it).
_MAX_MB = 1024
_OFF = ("0", "off", "false", "no")
# The layout of the folder and of its entries: a new one starts a new subfolder.
_LAYOUT = 1
_MAGIC = b"tdstar-xla-1\n"
_DIGEST = 32  # bytes of SHA-256
# A program whose lowered text calls back into Python (jax.debug.print,
# pure_callback): its callbacks are this process's objects.
_CALLBACK = re.compile(r"custom_call\s*@\w*callback")
# How many compiled signatures each cached function keeps in memory.
_MEMORY = 64


@ft.cache
def _tdstar_version() -> str:
    # The package's own `__version__` (imported by the time anything compiles), else
    # its metadata.
    version = getattr(sys.modules.get("tdstar"), "__version__", None)
    if version:
        return str(version)
    try:
        return importlib.metadata.version("tdstar")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def cache_folder() -> str | None:
    """The folder tdstar's compiled programs are kept in, or `None` where the cache is
    off (`TDSTAR_CACHE=0`).

    `$TDSTAR_CACHE_DIR`, else `$XDG_CACHE_HOME/tdstar` (an absolute
    `XDG_CACHE_HOME`), else `~/.cache/tdstar`; then a subfolder for this layout and
    the jax, jaxlib and tdstar versions.
    """
    if os.environ.get(CACHE_VARIABLE, "").strip().lower() in _OFF:
        return None
    root = os.environ.get(CACHE_DIR_VARIABLE)
    if not root:
        xdg = os.environ.get("XDG_CACHE_HOME", "")
        base = xdg if os.path.isabs(xdg) else os.path.join(os.path.expanduser("~"),
                                                             ".cache")
        root = os.path.join(base, "tdstar")
    return os.path.join(root, f"xla-{_LAYOUT}", f"jax-{jax.__version__}-jaxlib-"
                        f"{jaxlib.__version__}-tdstar-{_tdstar_version()}")


@ft.cache
def _host() -> str:
    """The processor XLA:CPU compiles for: its model and instruction-set flags."""
    try:
        with open("/proc/cpuinfo") as f:
            info = f.read(1 << 16)
        lines = [line for line in info.splitlines()
                 if line.startswith(("model name", "flags", "Features", "CPU part"))]
        return "\n".join(sorted(set(lines)))
    except OSError:
        return f"{platform.machine()} {platform.processor()}"


def _device():
    """The single device of the default backend, or `None` if there are several or
    another default device is set."""
    if jax.config.jax_default_device is not None or jax.device_count() != 1:
        return None
    return jax.devices()[0]


def _on(device, args) -> bool:
    """Whether every array among `args` is on `device` (or not a JAX array)."""
    for leaf in jtu.tree_leaves(args):
        if isinstance(leaf, jax.Array) and leaf.sharding.device_set != {device}:
            return False
    return True


def _device_key(device) -> str:
    """The versions, device and flags an executable is compiled for."""
    client = device.client
    return "\0".join((str(_LAYOUT), jax.__version__, jaxlib.__version__,
                      _tdstar_version(), device.platform, client.platform_version,
                      device.device_kind,
                      _host() if device.platform == "cpu" else "",
                      os.environ.get("XLA_FLAGS", "")))


def _key(text: str, options, device) -> str:
    h = hashlib.sha256()
    for part in (_device_key(device), repr(sorted((options or {}).items())), text):
        h.update(part.encode())
        h.update(b"\0")
    return h.hexdigest()


def _entry_name(text: str, layout: str | None, options, device) -> str:
    """The file name of a program's entry: its key from its text and the layout of
    its arguments (`_arguments`)."""
    return _key(text + (layout or ""), options, device) + ".xla"


_warned = threading.Event()


def _warn(what: str, folder: str, error: Exception) -> None:
    if not _warned.is_set():
        _warned.set()
        warnings.warn(
            f"tdstar could not {what} its compilation cache in {folder} ({error!r}); "
            f"its programs are compiled as without it. Set {CACHE_VARIABLE}=0 to turn "
            f"the cache off, or {CACHE_DIR_VARIABLE} to another folder.",
            RuntimeWarning, stacklevel=4)


@ft.cache
def _private(folder: str) -> bool:
    """Whether `folder` is this user's own and nobody else may write to it (entries
    are pickles, which run code when loaded): checked once per process; where it is
    not, nothing is read from it."""
    getuid = getattr(os, "getuid", None)
    if getuid is None:  # not POSIX: no owner to compare
        return True
    try:
        stat = os.stat(folder)
    except OSError:
        return True  # not there yet: created private when written
    if stat.st_uid == getuid() and not stat.st_mode & 0o022:
        return True
    warnings.warn(
        f"tdstar does not read its compilation cache in {folder}: the folder is not "
        "this user's own, or others may write to it (its entries run code when "
        f"loaded). Set {CACHE_DIR_VARIABLE} to a private folder.", RuntimeWarning,
        stacklevel=5)
    return False


def _read(path: str) -> bytes | None:
    """The entry at `path`, or `None` if there is none or it is not whole."""
    if not _private(os.path.dirname(path)):
        return None
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError:
        return None
    head = len(_MAGIC) + _DIGEST
    if not data.startswith(_MAGIC) or len(data) < head:
        return None
    payload = data[head:]
    if hashlib.sha256(payload).digest() != data[len(_MAGIC):head]:
        return None
    return payload


def _write(folder: str, path: str, payload: bytes) -> bool:
    """Write an entry whole or not at all (a temporary file renamed into place);
    whether it was written."""
    tmp = None
    try:
        os.makedirs(folder, mode=0o700, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp-")
        with os.fdopen(fd, "wb") as f:
            f.write(_MAGIC)
            f.write(hashlib.sha256(payload).digest())
            f.write(payload)
        os.replace(tmp, path)
        tmp = None
        return True
    except Exception as error:  # a full disk, a read-only folder, ...
        _warn("write", folder, error)
        return False
    finally:
        if tmp is not None:
            try:
                os.unlink(tmp)
            except OSError:
                pass


def _used(path: str) -> None:
    """Mark an entry as just used (its modification time orders the trimming)."""
    try:
        os.utime(path)
    except OSError:
        pass


def _trim(folder: str) -> None:
    """Delete the least recently used entries of every version's subfolder once they
    take more than `TDSTAR_CACHE_MAX_MB` (1024 by default) together."""
    try:
        limit = float(os.environ.get(SIZE_VARIABLE) or _MAX_MB) * 1e6
    except ValueError:
        limit = _MAX_MB * 1e6
    entries = []
    try:
        for sub in os.scandir(os.path.dirname(folder)):
            if sub.is_dir(follow_symlinks=False):
                for entry in os.scandir(sub.path):
                    stat = entry.stat(follow_symlinks=False)
                    if entry.name.endswith((".xla", ".call")):
                        entries.append((stat.st_mtime, stat.st_size, entry.path))
                    elif (entry.name.startswith(".tmp-")
                          and stat.st_mtime < time.time() - 3600):
                        # a write of a process killed before its rename
                        os.unlink(entry.path)
    except OSError:
        return
    total = sum(size for _, size, _ in entries)
    if total <= limit:
        return
    for _, size, path in sorted(entries):  # oldest first
        if total <= 0.8 * limit:
            break
        try:
            os.unlink(path)  # (a process reading it keeps its open file)
        except OSError:
            pass
        total -= size


def _span(event: str, start: float, name: str) -> None:
    jax.monitoring.record_event_time_span(event, start, time.time(), fun_name=name)


class _Loaded(eqx.Module):
    """A program loaded from the cache, called as `eqx.filter_jit`'s `Compiled` is:
    the call's arrays in, the outputs' static parts put back."""

    compiled: jax.stages.Compiled
    info: object
    preprocess: Callable
    postprocess: Callable

    def __call__(self, *args, **kwargs):
        return self.postprocess(self.compiled(*self.preprocess(self.info, args,
                                                                kwargs)))


def _arguments(lowered) -> str | None:
    """Which of the call's arguments the program reads, and the types of all of them;
    `None` where this JAX does not say.

    The program's text lists only the arguments it reads: JAX drops the others and
    keeps their indices beside the executable, which a loaded executable brings with
    it. Two programs of one function that read different arguments of the same
    types print alike (`f(which, a, b)` returning `a` or `b` by a static `which`),
    and without this in the key the second would load the first's executable and
    return the wrong argument's result."""
    compile_args = getattr(getattr(lowered, "_lowering", None), "compile_args", None)
    if not isinstance(compile_args, dict):
        return None
    kept = compile_args.get("kept_var_idx")
    # All the arguments' types, from `Lowered.in_avals` (public): JAX's
    # `global_in_avals` holds only those of the arguments read, whose types the text
    # has already, so that two calls differing only in an unread argument's shape
    # had one key, and the second loaded an executable that refused its arguments
    # (tests/test_cache.py).
    try:
        avals = jtu.tree_leaves(lowered.in_avals)
    except Exception:
        return None
    if kept is None:
        return None
    return f"\0kept {sorted(kept)}\0avals {[str(a) for a in avals]}"


def compile_cached(lowered, compiler_options=None, args=()):
    """`lowered.compile(compiler_options)` through tdstar's persistent cache
    (`_compile_cached`'s program)."""
    return _compile_cached(lowered, compiler_options, args)[0]


def _compile_cached(lowered, compiler_options=None, args=()):
    """`lowered.compile(compiler_options)` for an `eqx.filter_jit` function's
    `Lowered`, through tdstar's persistent cache (the module's docstring): loaded if
    this exact program was compiled before, else compiled and written; `None` where
    the cache does not serve this program (off, host callbacks, other devices), which
    the caller then compiles or calls as without the cache.

    `args` are the call's arguments, to check that they are on the one device the
    cache serves. A failure to read or write the cache falls back on compiling.

    **Returns:** `(program, entry)`, `entry` the entry's file and the program's text
    where it is on disk (read or just written), else `None`.
    """
    folder = cache_folder()
    device = _device() if folder is not None else None
    if device is None or not _on(device, args):
        return None, None
    from jax.experimental import serialize_executable

    inner = lowered.lowered
    start = time.time()
    try:
        text = inner.as_text()
    except Exception:
        return None, None
    if _CALLBACK.search(text):  # (equinox's runtime errors are callbacks too)
        return None, None
    layout = _arguments(inner)
    if layout is None:  # which arguments it reads unknown: not for the cache
        return None, None
    module = re.match(r"module @(?:jit_)?([\w.\-]+)", text)
    name = module.group(1) if module else "program"
    path = os.path.join(folder, _entry_name(text, layout, compiler_options, device))
    _span("/tdstar/cache/key", start, name)
    start = time.time()
    payload = _read(path)
    if payload is not None:
        try:
            loaded = serialize_executable.deserialize_and_load(
                payload, inner.in_tree, inner.out_tree)
        except Exception:  # damaged, or not loadable here: compiled again
            loaded = None
        if loaded is not None:
            _used(path)
            _span("/tdstar/cache/load", start, name)
            return _Loaded(loaded, lowered.info, lowered.preprocess,
                           lowered.postprocess), (path, text)
    compiled = lowered.compile(compiler_options)
    start = time.time()
    try:
        payload = serialize_executable.serialize(compiled.compiled)[0]
    except Exception:  # not serialisable (closed-over constants, a backend without)
        return compiled, None
    written = _write(folder, path, payload)
    if written:
        _trim(folder)
    _span("/tdstar/cache/write", start, name)
    return compiled, (path, text) if written else None


def _spec(leaf):
    """What of a leaf selects its compiled program: an array's shape, dtype, weak
    type and placement, any other value itself (with its type: `1 == 1.0 == True`)."""
    if isinstance(leaf, jax.Array):
        return (leaf.shape, leaf.dtype, leaf.weak_type, leaf.sharding)
    if eqx.is_array(leaf):
        return (leaf.shape, leaf.dtype, getattr(leaf, "weak_type", False))
    return (type(leaf), leaf)


class _Same:
    """A key part equal only to itself: the function a program is compiled from (held,
    so that its id is not reused while the key lives)."""

    __slots__ = ("obj",)

    def __init__(self, obj):
        self.obj = obj

    def __hash__(self):
        return id(self.obj)

    def __eq__(self, other):
        return isinstance(other, _Same) and other.obj is self.obj


class _Pickler(pickle.Pickler):
    """Pickles a loaded program's output structure with the objects of the call
    (`Walk.objects`) by their index: the later process puts its own in their place."""

    def __init__(self, file, walk):
        super().__init__(file, protocol=pickle.HIGHEST_PROTOCOL)
        self._index = {id(obj): i for i, obj in enumerate(walk.objects)}

    def persistent_id(self, obj):
        if isinstance(obj, (str, bytes, int, float, bool, type(None), tuple, list,
                            dict)):
            return None
        index = self._index.get(id(obj))
        if index is not None:
            return index
        # A library's own object that its module holds (equinox's `MISSING`
        # sentinel, compared by identity): by its name, not a copy.
        module = sys.modules.get(getattr(type(obj), "__module__", None) or "")
        if module is not None and not isinstance(obj, type):
            for name, value in vars(module).items():
                if value is obj:
                    return ("global", module.__name__, name)
        return None


class _Unpickler(pickle.Unpickler):
    def __init__(self, file, walk):
        super().__init__(file)
        self._objects = walk.objects

    def persistent_load(self, index):
        if isinstance(index, tuple):
            _, module, name = index
            return getattr(sys.modules[module], name)
        return self._objects[index]


# The targets of a program's custom calls, in its text.
_CUSTOM_CALL = re.compile(r"custom_call\s*@([\w.\-]+)")


@ft.cache
def _ready_lapack() -> None:
    """Ready LAPACK's kernels, as JAX's lowering of a LAPACK call does
    (`jaxlib.lapack.prepare_lapack_call`): once per process."""
    import numpy as np
    from jaxlib import lapack

    lapack.prepare_lapack_call("getrf_ffi", np.dtype(np.float64))


def _eqx_parts(jitted):
    """What `eqx.filter_jit`'s `Lowered` holds besides the program (its `info`,
    `preprocess` and `postprocess`), from the jitted function itself, or `None`
    where this equinox does not say (then no call is keyed: `_CallKeys`)."""
    try:
        from equinox import _jit as eqx_jit

        info = (jitted._signature, jitted._dynamic_fun, jitted._static_fun,
                jitted.donate_first, jitted.donate_rest)
        return info, eqx_jit._preprocess, eqx_jit._postprocess
    except (AttributeError, ImportError):
        return None


def _in_tree(parts, args, kwargs):
    info, preprocess, _ = parts
    return jtu.tree_structure((preprocess(info, args, kwargs), {}))


class _CallKeys:
    """Programs found by their call instead of their text (`fingerprint.py`): a
    second process loads the executable without tracing or lowering the function.

    Beside each entry `<text key>.xla`, an entry `<call key>.call` holds the text
    key's file name and the program's output structure (pickled, the call's
    objects by index). Written only where the parts that a later process rebuilds
    without the lowering (equinox's `info` and `preprocess`, the input structure)
    are checked equal to the lowering's own."""

    @staticmethod
    def key(fn, compiler_options, args, kwargs):
        """The call's `Walk`, or `None` where it is not keyed (cache off, other
        devices, a value the walk cannot read)."""
        folder = cache_folder()
        device = _device() if folder is not None else None
        if device is None or not _on(device, jtu.tree_leaves((args, kwargs))):
            return None
        start = time.time()
        try:
            walk = call_key(fn, compiler_options, args, kwargs, _device_key(device))
        except Exception as error:  # `Unknown`, or a walk that fails otherwise
            if os.environ.get("TDSTAR_CACHE_DEBUG"):
                print(f"tdstar cache: {getattr(fn, '__name__', fn)} not keyed by its "
                      f"call: {error!r}", file=sys.stderr)
            return None
        _span("/tdstar/cache/call_key", start, getattr(fn, "__name__", "program"))
        return walk

    @staticmethod
    def load(walk, jitted, compiler_options, args, kwargs):
        """The program of the call keyed `walk`, loaded, or `None`."""
        folder = cache_folder()
        parts = _eqx_parts(jitted)
        if folder is None or parts is None:
            return None
        start = time.time()
        data = _read(os.path.join(folder, walk.digest() + ".call"))
        if data is None:
            return None
        try:
            entry = _Unpickler(io.BytesIO(data), walk).load()
            path = os.path.join(folder, entry["entry"])
            payload = _read(path)
            if payload is None:
                return None
            if entry["lapack"]:
                _ready_lapack()
            from jax.experimental import serialize_executable

            loaded = serialize_executable.deserialize_and_load(
                payload, _in_tree(parts, args, kwargs), entry["out_tree"])
        except Exception:  # damaged, stale or not loadable here: traced instead
            return None
        if os.environ.get(CHECK_VARIABLE):
            # The check of the call keys (tests): the program traced after all,
            # its text key compared with the entry the call key found.
            inner = jitted.lower(*args, **kwargs).lowered
            if _entry_name(inner.as_text(), _arguments(inner), compiler_options,
                           _device()) != entry["entry"]:
                raise AssertionError(
                    f"tdstar's call key of {entry.get('name')} found the entry "
                    f"{entry['entry']} of another program")
        _used(path)
        _span("/tdstar/cache/load", start, entry.get("name", "program"))
        info, preprocess, postprocess = parts
        return _Loaded(loaded, info, preprocess, postprocess)

    @staticmethod
    def write(walk, path, text, lowered, jitted, args, kwargs):
        """Write the call entry of `walk` for the program at `path` (its `.xla`
        entry, `text` its program), where the later load can rebuild what it
        needs."""
        parts = _eqx_parts(jitted)
        if parts is None or _device().platform != "cpu":
            return
        # Calls into libraries that JAX readies while lowering (LAPACK's kernels on
        # a CPU, initialised by the lowering of its first LU, QR, ...): a program
        # loaded without lowering it calls them unreadied, and crashes. Only
        # LAPACK's are readied here (`_ready_lapack`); a program calling anything
        # else is not keyed by its call.
        targets = set(_CUSTOM_CALL.findall(text))
        if not all(t.startswith("lapack_") for t in targets):
            return
        info, preprocess, postprocess = parts
        try:
            same = (len(lowered.info) == len(info)
                    and all(a is b for a, b in zip(lowered.info, info))
                    and lowered.preprocess is preprocess
                    and lowered.postprocess is postprocess
                    and _in_tree(parts, args, kwargs) == lowered.lowered.in_tree)
        except Exception:
            same = False
        if not same:
            return
        buffer = io.BytesIO()
        try:
            _Pickler(buffer, walk).dump({"entry": os.path.basename(path),
                                         "out_tree": lowered.lowered.out_tree,
                                         "name": jitted.fn,
                                         "lapack": bool(targets)})
        except Exception:  # an output object that cannot be pickled: not keyed
            return
        folder = os.path.dirname(path)
        _write(folder, os.path.join(folder, walk.digest() + ".call"),
               buffer.getvalue())


class Programs:
    """Programs of `eqx.filter_jit` functions compiled in this process, by function
    and call signature (the arguments' structure, static values and array types),
    the last `_MEMORY` of them, each through `compile_cached` at its first call.

    With `fn`, the Python function `jitted` compiles, a program not in memory is
    first looked for by its call (`_CallKeys`: loaded without tracing), and a
    compiled one is recorded under its call too."""

    def __init__(self, fn: Callable | None = None):
        self._fn = fn
        self._programs = collections.OrderedDict()
        self._lock = threading.Lock()

    def __call__(self, jitted, compiler_options, fallback, args, kwargs):
        """`jitted(*args, **kwargs)`, compiled with `compiler_options`, for concrete
        arguments at the top level; `fallback(*args, **kwargs)` (the same program
        called as without the cache) where the cache does not serve it."""
        leaves, treedef = jtu.tree_flatten((args, kwargs))
        try:
            key = (_Same(jitted), treedef, tuple(map(_spec, leaves)),
                   None if compiler_options is None
                   else tuple(sorted(compiler_options.items())))
            hash(key)
        except TypeError:  # an unhashable static value: as equinox would say
            return fallback(*args, **kwargs)
        with self._lock:
            program = self._programs.get(key)
            if program is not None:
                self._programs.move_to_end(key)
        if program is None:
            walk = None
            if self._fn is not None and _call_keys_on():
                walk = _CallKeys.key(self._fn, compiler_options, args, kwargs)
                if walk is not None:
                    program = _CallKeys.load(walk, jitted, compiler_options, args,
                                             kwargs)
            if program is None:
                lowered = jitted.lower(*args, **kwargs)
                program, entry = _compile_cached(lowered, compiler_options, leaves)
                if walk is not None and entry is not None:
                    _CallKeys.write(walk, *entry, lowered, jitted, args, kwargs)
            if program is None:  # not for the cache: the call as without it
                program = fallback
            with self._lock:
                self._programs[key] = program
                while len(self._programs) > _MEMORY:
                    self._programs.popitem(last=False)
        return program(*args, **kwargs)


def _call_keys_on() -> bool:
    """Whether programs are looked for by their call (`TDSTAR_CACHE_CALLS=0` turns
    it off, the text-keyed cache staying on)."""
    return os.environ.get(CALLS_VARIABLE, "").strip().lower() not in _OFF
