"""A key for a compiled program that is known before tracing it: what makes a second
process skip tracing and lowering (issue 31).

tdstar's persistent cache (`cache.py`) keys a program by its lowered text: exact,
but the text exists only after the program is traced and lowered, which for a
solve takes longer than loading its executable (the obstacle's solve and direct
seed: 1.9 s of tracing and 0.7 s of lowering in a second process, against 0.4 s of
loading). Here the call itself is keyed: the function, and its arguments as
`eqx.filter_jit` sees them (arrays by shape, dtype and weak type; every other value
by its content). A program traced from equal keys is the same program, since
tracing is a function of exactly these: the code that runs (tdstar's, by the hash
of its source files; the user's functions, by their compiled code, defaults,
closures and the globals they name) and the values it reads (the non-array
leaves, and the arrays held in functions and static fields, by their bytes), for
the same versions, settings and machine.

**Conservative by design.** A value whose content cannot be read with certainty
stops the walk (`Unknown`): then the call goes the traced way, as without this
module, and is only slower. Such values are instances of classes the walk does not
know (a user's class that is not a pytree or a dataclass, a file, a lock), modules
other than the libraries' (a user's `import mymodel` read by `mymodel.f` inside a
function: which attribute is read is not known), and functions whose globals hold
one of those. The libraries (JAX, NumPy, equinox, diffrax, optimistix, lineax, the
standard library's functional modules, tdstar) are taken by name, their versions
being part of the key, tdstar's by the hash of its sources (a changed source file
in a development checkout is a new key).

**What can still differ.** A function that reads state the walk cannot see:
Python randomness or the clock at trace time, a global reached other than by
name (`globals()[...]`), a mutable global of a library module. Such a function
would trace to a different program each time anyway; `TDSTAR_CACHE=0` turns
the whole cache off.
"""

import builtins
import dataclasses
import enum
import functools as ft
import hashlib
import importlib.metadata
import os
import sys
import types

import equinox as eqx
import jax
import jax.tree_util as jtu
import numpy as np


# The top-level packages taken by name: their versions (or, for tdstar, the hash of
# its sources) are in the key.
_LIBRARIES = frozenset({
    "jax", "jaxlib", "numpy", "equinox", "diffrax", "optimistix", "lineax",
    "jaxtyping", "typing_extensions", "tdstar", "builtins", "math", "cmath",
    "functools", "operator", "itertools", "collections", "typing", "dataclasses",
    "abc", "enum", "numbers", "types", "fractions", "warnings", "inspect",
})
_VERSIONED = ("jax", "jaxlib", "numpy", "equinox", "diffrax", "optimistix",
              "lineax", "jaxtyping")
# The environment that tdstar, JAX or XLA read while tracing or compiling.
_ENVIRONMENT = ("TDSTAR_", "JAX_", "XLA_", "EQX_", "LINEAX_", "OPTIMISTIX_",
                "DIFFRAX_")
_PRIMITIVE = (type(None), bool, int, float, complex, str, bytes, type(Ellipsis),
              type(NotImplemented))


# The attributes of a wrapper that `functools.update_wrapper` copies from the function
# it wraps (walked as that function).
_WRAPPER_NAMES = frozenset({"__wrapped__", "__module__", "__name__", "__qualname__",
                            "__doc__", "__annotations__", "__type_params__",
                            "__signature__", "__text_signature__"})
# How deep plain containers may nest (a deeper one, or a cycle, is `Unknown`).
_DEPTH = 100


class Unknown(Exception):
    """A value whose content the walk cannot read with certainty."""


@ft.cache
def _sources() -> str:
    """A hash of tdstar's source files (every `.py` under the package)."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    h = hashlib.sha256()
    for folder, subfolders, files in sorted(os.walk(root)):
        subfolders.sort()
        for name in sorted(files):
            if name.endswith(".py"):
                path = os.path.join(folder, name)
                h.update(os.path.relpath(path, root).encode())
                with open(path, "rb") as f:
                    h.update(hashlib.sha256(f.read()).digest())
    return h.hexdigest()


@ft.cache
def _versions() -> str:
    parts = [sys.version]
    for name in _VERSIONED:
        try:
            parts.append(f"{name} {importlib.metadata.version(name)}")
        except importlib.metadata.PackageNotFoundError:
            parts.append(f"{name} -")
    return "\0".join(parts)


# The cache's own settings, which change no program.
_CACHE_SETTINGS = frozenset({
    "TDSTAR_CACHE", "TDSTAR_CACHE_DIR", "TDSTAR_CACHE_MAX_MB", "TDSTAR_CACHE_CALLS",
    "TDSTAR_CACHE_CHECK_CALLS", "TDSTAR_CACHE_DEBUG", "TDSTAR_TEST_CACHE_DIR",
    "JAX_COMPILATION_CACHE_DIR",
})


def _settings() -> str:
    """JAX's configuration and the environment it and tdstar read (at each call:
    either may change within a process), but for the caches' own settings."""
    config = sorted((k, repr(v)) for k, v in jax.config.values.items()
                    if k != "jax_compilation_cache_dir")
    environment = sorted((k, v) for k, v in os.environ.items()
                         if k.startswith(_ENVIRONMENT) and k not in _CACHE_SETTINGS)
    return repr((config, environment))


def _library(module: str | None) -> bool:
    return bool(module) and module.split(".")[0] in _LIBRARIES


def _all_names(code: types.CodeType) -> set:
    """The global (and attribute) names a code object and its nested ones read."""
    names = set(code.co_names)
    for const in code.co_consts:
        if isinstance(const, types.CodeType):
            names |= _all_names(const)
    return names


class Walk:
    """The key of a call, and the objects met on the way, in the order met (a later
    process that computes the same key meets the corresponding objects in the same
    order: `objects[i]` there stands for `objects[i]` here)."""

    def __init__(self):
        self._hash = hashlib.sha256()
        self.objects = []
        self._seen = {}
        self._depth = 0

    def digest(self) -> str:
        return self._hash.hexdigest()

    def _put(self, *tokens) -> None:
        for token in tokens:
            self._hash.update(repr(token).encode())
            self._hash.update(b"\0")

    def _first(self, obj) -> bool:
        """Whether `obj` is met for the first time (else its index is put)."""
        index = self._seen.get(id(obj))
        if index is not None:
            self._put("seen", index)
            return False
        self._seen[id(obj)] = len(self.objects)
        self.objects.append(obj)
        return True

    # -- a call's arguments, as `eqx.filter_jit` sees them ------------------------

    def tree(self, obj) -> None:
        """A pytree of the call: its arrays by type (they are the program's inputs),
        every other leaf by value (a constant of the program)."""
        if eqx.is_array(obj):
            if isinstance(obj, jax.core.Tracer):
                raise Unknown("a traced argument")
            self._put("array", type(obj).__name__, obj.shape, str(obj.dtype),
                      bool(getattr(obj, "weak_type", False)),
                      str(getattr(obj, "sharding", "")))
            return
        children, node = self._node(obj)
        if node is None:
            self.value(obj)
            return
        # (Plain containers by their items alone, shared or not, as in `value`.)
        if type(obj) not in (tuple, list, dict) and not self._first(obj):
            return
        kind, data = node
        self._put("node", len(children))
        self.type(kind)
        self.value(data)
        for child in children:
            self.tree(child)

    def _node(self, obj):
        """`obj`'s children and `(type, aux data)` if it is a pytree node, else
        `(None, None)`."""
        if obj is None or isinstance(obj, _PRIMITIVE):
            return None, None
        treedef = jtu.tree_structure(obj)
        if jtu.treedef_is_leaf(treedef):
            return None, None
        children, treedef = jtu.tree_flatten(obj, is_leaf=lambda x: x is not obj)
        return children, treedef.node_data()

    # -- values -------------------------------------------------------------------

    def value(self, obj) -> None:
        """A value by its content; `Unknown` where it cannot be read."""
        if obj is None or isinstance(obj, _PRIMITIVE):
            self._put(type(obj).__name__, obj)
            return
        if isinstance(obj, np.generic):
            self._put("scalar", str(obj.dtype), obj.tobytes())
            return
        if isinstance(obj, (np.ndarray, jax.Array)):
            if isinstance(obj, jax.core.Tracer):
                raise Unknown("a traced constant")
            array = np.asarray(obj)
            if array.dtype == object:
                raise Unknown("an object array")
            self._put("constant", type(obj).__name__, array.shape, str(array.dtype),
                      bool(getattr(obj, "weak_type", False)),
                      hashlib.sha256(np.ascontiguousarray(array).tobytes()).digest())
            return
        if isinstance(obj, type):
            self.type(obj)
            return
        if isinstance(obj, types.ModuleType):
            if not _library(obj.__name__):
                raise Unknown(f"the module {obj.__name__}")
            self._put("module", obj.__name__)
            return
        if isinstance(obj, enum.Enum):
            self.type(type(obj))
            self._put("member", obj.name)
            return
        if type(obj) in (tuple, list, dict):
            # Containers by their items alone, shared or not: which equal tuples
            # Python shares (constants, a module loaded from its bytecode file or
            # compiled afresh) is not the program's business.
            self._depth += 1
            if self._depth > _DEPTH:
                raise Unknown("a structure nested too deep")
            self._put(type(obj).__name__, len(obj))
            for item in (obj.items() if type(obj) is dict else obj):
                self.value(item)
            self._depth -= 1
            return
        if not self._first(obj):
            return
        if isinstance(obj, (frozenset, set)):
            items = sorted(obj, key=repr)
            if not all(isinstance(x, _PRIMITIVE) for x in items):
                raise Unknown("a set of non-primitive values")
            self._put(type(obj).__name__, items)
            return
        if isinstance(obj, types.FunctionType):
            self.function(obj)
            return
        if isinstance(obj, ft.partial):
            self._put("partial")
            self.value(obj.func)
            self.value(obj.args)
            self.value(obj.keywords)
            return
        if isinstance(obj, types.MethodType):
            self._put("method")
            self.value(obj.__self__)
            self.value(obj.__func__)
            return
        if isinstance(obj, (staticmethod, classmethod, property)):
            self._put(type(obj).__name__)
            for part in ("__func__", "fget", "fset", "fdel"):
                if hasattr(obj, part):
                    self.value(getattr(obj, part))
            return
        if isinstance(obj, types.CodeType):
            self.code(obj)
            return
        fingerprint = getattr(type(obj), "__fingerprint__", None)
        if fingerprint is not None:
            self.type(type(obj))
            self.value(fingerprint(obj))
            return
        children, node = self._node(obj)
        if node is not None:
            kind, data = node
            self._put("pytree", len(children))
            self.type(kind)
            self.value(data)
            for child in children:
                self.value(child)
            return
        if dataclasses.is_dataclass(obj):
            self.type(type(obj))
            for field in dataclasses.fields(obj):
                self._put(field.name)
                self.value(getattr(obj, field.name))
            return
        module = getattr(obj, "__module__", None)
        name = getattr(obj, "__qualname__", None) or getattr(obj, "__name__", None)
        if isinstance(obj, (types.BuiltinFunctionType, np.ufunc)) and \
                isinstance(module, str) and name and _library(module):
            # A library's compiled function (NumPy's ufuncs, C functions): by name.
            self._put("callable", module, name)
            return
        wrapped = getattr(obj, "__wrapped__", None)
        info = getattr(obj, "_jit_info", None)
        if callable(obj) and wrapped is not None and info is not None:
            # A `jax.jit` function: the function and the options that change how
            # it is staged; placements given by hand are not read.
            try:
                options = (info.static_argnums, info.static_argnames,
                           info.donate_argnums, info.donate_argnames, info.inline,
                           info.keep_unused, info.compiler_options_kvs)
                placed = info.user_specified_in_shardings or any(
                    x is not None for x in info.in_layouts_leaves
                    + info.out_layouts_leaves) or info.device is not None \
                    or info.backend is not None
            except AttributeError as error:
                raise Unknown("a jitted function of another JAX") from error
            if placed:
                raise Unknown("a jitted function with placements")
            self._put("jitted", repr(options))
            self.value(wrapped)
            return
        if callable(obj) and wrapped is not None:
            # A function wrapped by an object (a jitted function, a `custom_jvp`):
            # the wrapper's type, the function, and what the wrapper holds beside
            # it (a `custom_jvp`'s rule).
            self._put("wrapper", type(obj).__module__, type(obj).__qualname__)
            self.value(wrapped)
            for key, item in sorted(getattr(obj, "__dict__", {}).items()):
                if key not in _WRAPPER_NAMES:
                    self._put(key)
                    self.value(item)
            return
        if _library(type(obj).__module__) and not getattr(obj, "__dict__", None) \
                and not getattr(type(obj), "__slots__", None):
            # A library's stateless instance (a sentinel such as equinox's
            # `MISSING`): its type says it all.
            self.type(type(obj))
            return
        raise Unknown(f"a {type(obj).__qualname__}")

    def type(self, cls: type) -> None:
        """A class: a library's by name; a user's by name, bases and the functions
        and values of its body."""
        module = getattr(cls, "__module__", None)
        if _library(module):
            self._put("type", module, cls.__qualname__)
            return
        if not self._first(cls):
            return
        self._put("user type", module, cls.__qualname__)
        for base in cls.__bases__:
            self.type(base)
        for name, item in sorted(vars(cls).items()):
            if name in ("__dict__", "__weakref__", "__doc__", "__module__",
                        "__qualname__", "__annotations__", "__slots__",
                        "__abstractmethods__", "_abc_impl", "__parameters__",
                        "__orig_bases__", "__dataclass_params__",
                        "__dataclass_fields__", "__match_args__"):
                continue
            if isinstance(item, types.FunctionType) and not \
                    item.__qualname__.startswith(cls.__qualname__ + "."):
                # Generated methods (a dataclass's `__init__`, `__eq__`): functions
                # of the fields, which are part of the instances' values.
                self._put("generated", name)
                continue
            self._put(name)
            self.value(item)
        fields = getattr(cls, "__dataclass_fields__", None)
        if fields is not None:
            for name, field in fields.items():
                self._put("field", name, bool(field.metadata.get("static", False)))

    def function(self, fn: types.FunctionType) -> None:
        """A Python function: a library's by name; a user's by its code, defaults,
        closure and the globals it names."""
        library = _library(fn.__module__)
        if library:
            # A library's code by name (its version or source hash is in the key);
            # what it closed over is a value of the call all the same (a closure
            # that a library function returned, over a user's function or numbers).
            self._put("library function", fn.__module__, fn.__qualname__)
        else:
            self._put("function", fn.__qualname__)
            self.code(fn.__code__)
        self.value(fn.__defaults__)
        self.value(fn.__kwdefaults__)
        for cell in fn.__closure__ or ():
            try:
                contents = cell.cell_contents
            except ValueError:  # an empty cell (a name bound later)
                self._put("empty cell")
                continue
            self.value(contents)
        if library:
            return
        space = fn.__globals__
        for name in sorted(_all_names(fn.__code__)):
            if name in space:
                self._put("global", name)
                self.value(space[name])
            elif hasattr(builtins, name):
                self._put("builtin", name)
            # (else an attribute's name, in the code already)

    def code(self, code: types.CodeType) -> None:
        self._put("code", code.co_code, code.co_argcount, code.co_posonlyargcount,
                  code.co_kwonlyargcount, code.co_flags, code.co_varnames,
                  code.co_freevars, code.co_cellvars, code.co_names)
        for const in code.co_consts:
            if isinstance(const, types.CodeType):
                self.code(const)
            else:
                self.value(const)


def call_key(fn, compiler_options, args, kwargs, device_key: str) -> Walk:
    """The key of `fn(*args, **kwargs)` compiled with `compiler_options` for the
    device `device_key` describes (`Walk.digest()`), with the objects met.

    **Raises:** `Unknown` where a value cannot be read with certainty.
    """
    walk = Walk()
    walk._put("tdstar call key 1", _versions(), _sources(), _settings(),
              device_key, sorted((compiler_options or {}).items()))
    walk.value(fn)
    walk._put("arguments")
    walk.tree(args)
    walk._put("keywords")
    walk.tree(kwargs)
    return walk
