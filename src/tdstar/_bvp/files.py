"""The `.npz` file of a `Solution`: what `Solution.save` writes, and every check that
`tdstar.load` makes before it builds anything from a file.

A file holds the Solution's arrays; `args`, with its structure as JSON beside its
arrays (no pickling); a description of the integrator, as JSON; the Hamiltonian's
fingerprint, its value and gradient at the saved nodes with the saved `args`; and a
checksum of every field. Reading checks each field's dtype, shape and range and their
consistency, then the checksums, so that a damaged or edited file is refused with the
field named instead of loading as a plausible Solution (or hanging `evaluate`).

The checksums (SHA-256) catch accidents and edits, not an adversary, who can write
them anew: the checks of each field are what keep such a file from reaching the
Solution's methods in a state they cannot handle.
"""

import contextlib
import hashlib
import json
import os
import secrets
import zipfile
import zlib

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._core.results import result_code, result_from_code, RESULTS
from .._core.tracing import persistent_jit
from .._integrators.integrate import (
    Adaptive,
    GaussLegendre,
    RungeKutta,
    SymplecticEuler,
)


# The marker of a tdstar solution file. Format 1 (before the fingerprint and the
# checksums) is still read: its node states load, without a Hamiltonian.
FORMAT = "tdstar.Solution 2"
_FORMAT_1 = "tdstar.Solution 1"
_BASE_KEYS = ("converged", "result", "iterations", "residual", "cost", "ts", "zs",
              "steps", "integrator", "args_tree")
_FINGERPRINT_KEYS = ("fingerprint.H", "fingerprint.dH")

# The most steps per segment a file may hold. A solve takes `steps` steps on each
# segment for every flow it evaluates, so beyond a million (seconds per flow on a CPU,
# minutes to hours per solve) no file comes from a real solve; past the checksum (a
# forged or format-1 file) this bounds the work of `evaluate`, which a count such as
# 10**10 would otherwise hang.
MAX_STEPS = 2**20

# How far the Hamiltonian given to `load` may be from the saved one at the saved nodes:
# relative to the size of the terms there (the largest of |H|, |dH| and sum |z_i dH_i|,
# the last bounding the terms of an H that is nearly zero by cancellation, as along a
# free-time extremal). The same function recompiled elsewhere (other XLA flags, another
# CPU) differs by a few ulps of that size; a different Hamiltonian by far more.
FINGERPRINT_RTOL = 1e-9


# ---------------------------------------------------------------------------------
# Writing.
# ---------------------------------------------------------------------------------


def npz_path(path) -> str:
    """`path` as `np.savez` names the file: `.npz` appended if it lacks it."""
    path = os.fspath(path)
    return path if path.endswith(".npz") else path + ".npz"


def write_atomically(path, arrays: dict) -> None:
    """Write `arrays` as the `.npz` file `path`, all or nothing.

    Into a new temporary file in the same folder (so that the rename stays on one file
    system), flushed to disk, then renamed over `path` with `os.replace`, which is
    atomic: a write that fails (a full disk, an interrupt) leaves the old file as it
    was and removes the temporary one. A symbolic link is written through, as
    `np.savez` would. The file gets the permissions a newly created file gets (the
    umask), as with `np.savez`.
    """
    target = os.path.realpath(npz_path(path))
    folder, name = os.path.split(target)
    temporary = None
    try:
        while True:
            candidate = os.path.join(folder, f".{name}.{secrets.token_hex(6)}.tmp")
            try:
                fd = os.open(candidate, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
            except FileExistsError:
                continue
            temporary = candidate
            break
        with os.fdopen(fd, "wb") as f:
            # Looked up at call time (`np.savez`), so that a test can make it fail.
            np.savez(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.replace(temporary, target)
        temporary = None
    finally:
        if temporary is not None:
            with contextlib.suppress(OSError):
                os.remove(temporary)


def digest(array: np.ndarray) -> str:
    """The SHA-256 of an array's dtype, shape and bytes."""
    array = np.ascontiguousarray(array)
    h = hashlib.sha256(f"{array.dtype.str}{array.shape}".encode())
    h.update(array.tobytes())
    return h.hexdigest()


def digests(arrays: dict) -> np.ndarray:
    """The field `digest`: the checksum of every other field, as JSON."""
    return np.asarray(json.dumps({k: digest(v) for k, v in sorted(arrays.items())}))


def encode_args(node, where, leaves):
    """A JSON description of the pytree `node`; its arrays appended to `leaves`.

    Only containers that rebuild exactly are accepted (dict with string keys, list,
    tuple, None), and arrays of booleans or numbers (not strings, not objects).
    """
    if node is None:
        return None
    if type(node) is dict:
        for key in node:
            if not isinstance(key, str):
                raise ValueError(
                    f"`Solution.save` stores dicts with string keys; `{where}` has "
                    f"the key {key!r}."
                )
        return {"dict": [[key, encode_args(value, f"{where}[{key!r}]", leaves)]
                         for key, value in node.items()]}
    if type(node) in (list, tuple):
        return {type(node).__name__: [
            encode_args(value, f"{where}[{i}]", leaves) for i, value in enumerate(node)
        ]}
    if isinstance(node, (bool, int, float, complex, np.generic, np.ndarray, jax.Array)):
        array = np.asarray(node)
        if array.dtype.kind in "biufc":
            leaves.append(array)
            return {"array": len(leaves) - 1}
    raise ValueError(
        f"`Solution.save` stores `args` made of arrays (in dicts, lists, tuples or "
        f"None); `{where}` is {type(node).__name__} {node!r:.60}, which cannot be "
        "saved without pickling. Keep such values out of `args`."
    )


# ---------------------------------------------------------------------------------
# The integrator: rebuilt from the file where its description determines it.
# ---------------------------------------------------------------------------------


def _qualified(x) -> str:
    return f"{type(x).__module__}.{type(x).__qualname__}"


def _diffrax_name(solver):
    """The name of `solver` in the `diffrax` namespace if `diffrax.<name>()` rebuilds
    it exactly (a default-constructed solver), else `None`."""
    name = type(solver).__name__
    if getattr(dfx, name, None) is not type(solver):
        return None
    try:
        same = eqx.tree_equal(type(solver)(), solver) is True
    except Exception:  # a solver that needs arguments, or arrays of other shapes
        return None
    return name if same else None


def _number(x):
    """A concrete real scalar as a Python float (exact through JSON), else `None`."""
    if isinstance(x, (bool, np.bool_)):
        return None
    try:
        array = np.asarray(x)
    except Exception:  # a tracer
        return None
    if array.shape != () or array.dtype.kind not in "iuf":
        return None
    return float(array)


def describe_integrator(integrator) -> dict | None:
    """A JSON description of `integrator`; `"rebuild": False` where the file cannot
    determine it (a user's own integrator, a diffrax solver with non-default
    settings), and then only its type is recorded."""
    if integrator is None:
        return None
    if type(integrator) is GaussLegendre:
        return {"kind": "GaussLegendre", "stages": integrator.stages,
                "max_newton": integrator.max_newton}
    if type(integrator) is SymplecticEuler:
        return {"kind": "SymplecticEuler", "max_newton": integrator.max_newton}
    if type(integrator) is RungeKutta:
        name = _diffrax_name(integrator.solver)
        if name is not None:
            return {"kind": "RungeKutta", "solver": name}
    if type(integrator) is Adaptive:
        name = _diffrax_name(integrator.solver)
        numbers = {k: _number(getattr(integrator, k))
                   for k in ("rtol", "atol", "pcoeff", "icoeff", "dcoeff")}
        dt0 = None if integrator.dt0 is None else _number(integrator.dt0)
        if name is not None and None not in numbers.values() and (
            dt0 is not None or integrator.dt0 is None
        ):
            return {"kind": "Adaptive", "solver": name, **numbers,
                    "max_steps": integrator.max_steps, "dt0": dt0}
    solver = getattr(integrator, "solver", None)
    return {"kind": "other", "type": _qualified(integrator)
            + (f"({_qualified(solver)})" if solver is not None else "")}


def _rebuild(description):
    """The integrator a (checked) description determines, or `None`."""
    kind = description["kind"]
    if kind == "GaussLegendre":
        return GaussLegendre(description["stages"], description["max_newton"])
    if kind == "SymplecticEuler":
        return SymplecticEuler(description["max_newton"])
    if kind == "RungeKutta":
        return RungeKutta(getattr(dfx, description["solver"])())
    if kind == "Adaptive":
        fields = {k: description[k] for k in
                  ("rtol", "atol", "pcoeff", "icoeff", "dcoeff", "max_steps", "dt0")}
        return Adaptive(getattr(dfx, description["solver"])(), **fields)
    return None


# The fields of each kind's description and what each must be.
_INT, _FLOAT, _FLOAT_OR_NONE, _NAME = "an int", "a number", "a number or null", "a name"
_KINDS = {
    "GaussLegendre": {"stages": _INT, "max_newton": _INT},
    "SymplecticEuler": {"max_newton": _INT},
    "RungeKutta": {"solver": _NAME},
    "Adaptive": {"solver": _NAME, "rtol": _FLOAT, "atol": _FLOAT, "pcoeff": _FLOAT,
                 "icoeff": _FLOAT, "dcoeff": _FLOAT, "max_steps": _INT,
                 "dt0": _FLOAT_OR_NONE},
    "other": {"type": _NAME},
}


def _is(value, what) -> bool:
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    return {_INT: isinstance(value, int) and not isinstance(value, bool),
            _FLOAT: number, _FLOAT_OR_NONE: value is None or number,
            _NAME: isinstance(value, str)}[what]


def _legacy_description(name: str):
    """The description of a format-1 integrator string (`"GaussLegendre:3:50"`)."""
    kind, *rest = name.split(":")
    try:
        if kind == "GaussLegendre" and len(rest) == 2:
            return {"kind": kind, "stages": int(rest[0]), "max_newton": int(rest[1])}
        if kind == "SymplecticEuler" and len(rest) == 1:
            return {"kind": kind, "max_newton": int(rest[0])}
    except ValueError:
        pass
    return None if name == "" else {"kind": "invalid"}


def read_integrator(text: str, legacy: bool, fail):
    """`(description, integrator)` from the field `integrator`: the integrator is
    `None` where the description does not determine it. `fail(field, why)` raises."""
    if legacy:
        description = _legacy_description(text)
    else:
        try:
            description = json.loads(text)
        except json.JSONDecodeError as e:
            fail("integrator", f"is not JSON ({e})")
    if description is None:
        return None, None
    fields = (_KINDS.get(description.get("kind"))
              if isinstance(description, dict) else None)
    if fields is None or set(description) != {"kind", *fields} or not all(
        _is(description[k], what) for k, what in fields.items()
    ):
        fail("integrator", f"is {text!r:.200}, not the description of an integrator "
             "that `Solution.save` writes")
    if description["kind"] in ("RungeKutta", "Adaptive"):
        solver = getattr(dfx, description["solver"], None)
        if not (isinstance(solver, type) and issubclass(solver, dfx.AbstractSolver)):
            fail("integrator", f"names the solver {description['solver']!r:.80}, "
                 "which is not a diffrax solver")
    try:
        return description, _rebuild(description)
    except (TypeError, ValueError) as e:  # the integrator's own checks (stages=0)
        fail("integrator", f"describes an invalid integrator: {e}")


def check_integrator_given(integrator, description, where):
    """Refuse an `integrator` passed to `load` that is not the one in the file."""
    given = describe_integrator(integrator)
    if description is None or given == description:
        return
    raise ValueError(
        f"{where}: `integrator` is {label(given)}, but the file was solved with "
        f"{label(description)}."
    )


def label(description) -> str:
    """An integrator's description in words: `GaussLegendre(stages=3, ...)`."""
    if description["kind"] == "other":
        return description["type"]
    fields = ", ".join(f"{k}={v!r}" for k, v in description.items() if k != "kind")
    return f"{description['kind']}({fields})"


def fixed_step(description) -> bool:
    if description is None:
        return False
    return description["kind"] in ("GaussLegendre", "SymplecticEuler", "RungeKutta")


# ---------------------------------------------------------------------------------
# The Hamiltonian's fingerprint.
# ---------------------------------------------------------------------------------


@persistent_jit
def _values_and_gradients(hamiltonian, zs, args):
    def at_nodes(hamiltonian, zs, args):
        return jax.vmap(lambda z: jax.value_and_grad(hamiltonian.__call__)(z, args))(zs)

    # A batch of Solutions (a sweep) carries its leading axes on every array, the
    # Hamiltonian's and `args`' included (`Solution.__getitem__`).
    for _ in range(zs.ndim - 2):
        at_nodes = eqx.filter_vmap(at_nodes)
    return at_nodes(hamiltonian, zs, args)


def fingerprint(hamiltonian, zs, args) -> dict:
    """The fields `fingerprint.H` and `fingerprint.dH`: H and its gradient in the flat
    state at every node of `zs`, with `args`."""
    values, gradients = _values_and_gradients(hamiltonian, jnp.asarray(zs), args)
    return {"fingerprint.H": np.asarray(values),
            "fingerprint.dH": np.asarray(gradients)}


def fingerprint_mismatch(saved: dict, new: dict, zs: np.ndarray) -> str | None:
    """Where the fingerprint `new` differs from `saved` beyond `FINGERPRINT_RTOL`
    (in words), or `None` if it does not."""
    H0, dH0 = saved["fingerprint.H"], saved["fingerprint.dH"]
    H1, dH1 = new["fingerprint.H"], new["fingerprint.dH"]
    finite0 = np.isfinite(H0) & np.all(np.isfinite(dH0), axis=-1)
    finite1 = np.isfinite(H1) & np.all(np.isfinite(dH1), axis=-1)
    # Per point of a batch: the size of the terms over its nodes.
    with np.errstate(invalid="ignore", over="ignore"):
        big = lambda a: np.where(np.isfinite(a), np.abs(a), 0.0)  # noqa: E731
        scale = np.maximum(np.maximum(big(H0).max(-1), big(dH0).max((-2, -1))),
                           (big(zs) * big(dH0)).sum(-1).max(-1))[..., None]
        tol = FINGERPRINT_RTOL * scale
        both = finite0 & finite1
        error = np.where(both, np.maximum(
            np.abs(H1 - H0), np.max(np.abs(dH1 - dH0), axis=-1)), 0.0)
    def where(at):
        return (f"at node {at[-1]}" if len(at) == 1
                else f"at point {at[:-1]}, node {at[-1]}")

    if np.any(finite0 != finite1):
        at = tuple(np.argwhere(finite0 != finite1)[0].tolist())
        return (f"{where(at)} H and its gradient are "
                + ("finite" if finite1[at] else "not finite")
                + ", the saved ones " + ("are" if finite0[at] else "are not"))
    if np.any(error > tol):
        at = tuple(np.argwhere(error > tol)[0].tolist())
        return (f"{where(at)} H or its gradient differs from the saved one by "
                f"{error[at]:.3e}, beyond {FINGERPRINT_RTOL:g} of the size of its "
                f"terms there ({float(np.broadcast_to(scale, error.shape)[at]):.3e})")
    return None


# ---------------------------------------------------------------------------------
# Reading.
# ---------------------------------------------------------------------------------


def read_arrays(path: str) -> dict:
    """Every array of the `.npz` file `path`, read eagerly and without pickling.

    **Raises:** `ValueError` for a file that numpy cannot read as an `.npz` (another
    format, a truncated or damaged one); the file not existing is Python's own error.
    """
    not_ours = (f"{path!r} is not a tdstar solution file (one written by "
                "`Solution.save`)")
    with open(path, "rb") as f:
        try:
            data = np.load(f, allow_pickle=False)
            if not isinstance(data, np.lib.npyio.NpzFile):
                raise ValueError(f"{not_ours}: it holds a single array (an .npy file).")
            with data:
                return {key: data[key] for key in data.files}
        except ValueError as e:
            if str(e).startswith(not_ours):
                raise
            raise ValueError(f"{not_ours}: {e}") from None
        # A truncated or damaged zip archive: what the zipfile module raises on its
        # directory, headers and CRCs, and on reading past the end.
        except (zipfile.BadZipFile, EOFError, zlib.error, NotImplementedError,
                OSError, KeyError, UnicodeDecodeError) as e:
            raise ValueError(
                f"{not_ours}: it cannot be read, it is truncated or damaged "
                f"({type(e).__name__}: {e})."
            ) from None


def check_fields(path: str, data: dict):
    """Check every field of a solution file; returns `(legacy, description, integrator,
    args_tree)` (legacy: a format-1 file).

    **Raises:** `ValueError` naming the file and the first field that is not what
    `Solution.save` writes, or that contradicts another.
    """
    def fail(field, why):
        raise ValueError(
            f"{path!r} is not a valid tdstar solution file: its field `{field}` {why}."
        )

    not_ours = (f"{path!r} is not a tdstar solution file (one written by "
                "`Solution.save`)")
    fmt = data.get("format")
    if fmt is None or fmt.dtype.kind != "U" or fmt.shape != () or str(fmt) not in (
        FORMAT, _FORMAT_1
    ):
        missing = [k for k in ("format",) + _BASE_KEYS if k not in data]
        raise ValueError(
            f"{not_ours}: "
            + (f"it lacks {', '.join(missing)}." if missing
               else f"its format is {str(fmt)!r:.80}, not {FORMAT!r}.")
        )
    legacy = str(fmt) == _FORMAT_1
    missing = [k for k in _BASE_KEYS + (() if legacy else ("digest",))
               if k not in data]
    if missing:
        raise ValueError(f"{not_ours}: it lacks {', '.join(missing)}.")

    def text(field):
        value = data[field]
        if value.dtype.kind != "U" or value.shape != ():
            fail(field, f"must be a string; it is {value.dtype} of shape {value.shape}")
        return str(value)

    def kind(field, kinds, what, shape):
        value = data[field]
        if value.dtype.kind not in kinds:
            fail(field, f"must hold {what}; it has dtype {value.dtype}")
        if shape is not None and value.shape != shape:
            fail(field, f"must have shape {shape}; it has shape {value.shape}")
        return value

    converged = kind("converged", "b", "booleans", None)
    batch = converged.shape
    code = data["result"]
    if code.dtype.kind not in "iu" or not np.all((0 <= code) & (code < len(RESULTS))):
        fail("result", f"holds the code {code.tolist()!r:.80}, which is not one of "
             f"`tdstar.RESULTS` (0..{len(RESULTS) - 1}): the file was altered or "
             "written by another version of tdstar")
    kind("result", "iu", "integer codes", batch)
    iterations = kind("iterations", "iu", "integers", batch)
    if np.any(iterations < 0):
        fail("iterations", "holds a negative count")
    residual = kind("residual", "f", "floats", batch)
    cost = kind("cost", "f", "floats", batch)
    ts = kind("ts", "f", "floats", None)
    if ts.ndim != len(batch) + 1 or ts.shape[:-1] != batch or ts.shape[-1] < 2:
        fail("ts", f"must have shape {batch} + (segments + 1,) with at least one "
             f"segment, as `converged` has shape {batch}; it has shape {ts.shape}")
    zs = kind("zs", "f", "floats", None)
    if zs.ndim != ts.ndim + 1 or zs.shape[:-1] != ts.shape or zs.shape[-1] < 4 or (
        zs.shape[-1] % 2
    ):
        fail("zs", f"must have shape {ts.shape} + (2 (nq + ny),), the shape of `ts` "
             f"and an even state size of at least 4; it has shape {zs.shape}")
    steps = kind("steps", "iu", "an integer", ())
    description, integrator = read_integrator(text("integrator"), legacy, fail)
    if not (int(steps) == -1 or 1 <= int(steps) <= MAX_STEPS) or (
        int(steps) == -1 and fixed_step(description)
    ):
        fail("steps", f"is {int(steps)}: it must be 1..{MAX_STEPS} steps per segment"
             + (" for a fixed-step integrator" if fixed_step(description)
                else ", or -1 (none: adaptive steps)"))
    args_tree = read_args_tree(text("args_tree"), data, fail)
    present = [k for k in _FINGERPRINT_KEYS if k in data]
    if present and legacy:
        fail(present[0], "is not part of a format-1 file")
    if len(present) == 1:
        (other,) = set(_FINGERPRINT_KEYS) - set(present)
        fail(present[0], f"comes without `{other}`")
    if present:
        kind("fingerprint.H", "f", "floats", ts.shape)
        kind("fingerprint.dH", "f", "floats", zs.shape)
    expected = set(_BASE_KEYS) | {"format"} | set(present) | {
        f"args.{i}" for i in range(_count_leaves(args_tree))} | (
        set() if legacy else {"digest"})
    extra = sorted(set(data) - expected)
    if extra:
        fail(extra[0], "is not one that `Solution.save` writes")

    # Consistency: what a successful solve must have.
    ok = code == int(result_code(RESULTS.successful))
    if np.any(converged != ok):
        at = tuple(np.argwhere(converged != ok)[0].tolist())
        message = (RESULTS[result_from_code(int(code[at]))].splitlines()
                   or ["successful"])[0]
        fail("converged", f"is {bool(converged[at])} where `result` is code "
             f"{int(code[at])} ({message!r:.80})" + (f" (point {at})" if batch else ""))
    with np.errstate(invalid="ignore"):
        for field, good in (
            ("residual", np.isfinite(residual) & (residual >= 0)),
            ("cost", np.isfinite(cost)),
            ("ts", np.all(np.isfinite(ts), axis=-1) & np.all(np.diff(ts) > 0, axis=-1)),
            ("zs", np.all(np.isfinite(zs), axis=(-2, -1))),
        ):
            bad = converged & ~good
            if np.any(bad):
                at = tuple(np.argwhere(bad)[0].tolist())
                fail(field, "is not " + ("finite and >= 0" if field == "residual"
                                         else "finite and increasing" if field == "ts"
                                         else "finite")
                     + " for a converged solve" + (f" (point {at})" if batch else ""))
        if np.any(residual < 0):
            fail("residual", "is negative")

    if not legacy:
        try:
            saved = json.loads(text("digest"))
        except json.JSONDecodeError:
            saved = None
        if not isinstance(saved, dict) or set(saved) != set(data) - {"digest"}:
            fail("digest", "does not list the file's other fields")
        for field in sorted(saved):
            if saved[field] != digest(data[field]):
                fail(field, "does not match its checksum in `digest`: the file was "
                     "altered or damaged after `Solution.save` wrote it")
    return legacy, description, integrator, args_tree


def read_args_tree(text: str, data: dict, fail):
    """The JSON structure of `args`, checked: every node one of the kinds `encode_args`
    writes, the array references exactly `args.0 .. args.{k-1}`, each once, each an
    array of booleans or numbers."""
    try:
        tree = json.loads(text)
    except json.JSONDecodeError as e:
        fail("args_tree", f"is not JSON ({e})")
    seen = []

    def walk(node):
        if node is None:
            return
        if not isinstance(node, dict) or len(node) != 1:
            fail("args_tree", f"holds {node!r:.60}, not a node that `Solution.save` "
                 "writes")
        (kind, content), = node.items()
        if kind == "array" and isinstance(content, int) and not isinstance(
            content, bool
        ):
            seen.append(content)
        elif kind == "dict" and isinstance(content, list) and all(
            isinstance(p, list) and len(p) == 2 and isinstance(p[0], str)
            for p in content
        ) and len({p[0] for p in content}) == len(content):
            for _, value in content:
                walk(value)
        elif kind in ("list", "tuple") and isinstance(content, list):
            for value in content:
                walk(value)
        else:
            fail("args_tree", f"holds {node!r:.60}, not a node that `Solution.save` "
                 "writes")

    walk(tree)
    if sorted(seen) != list(range(len(seen))):
        fail("args_tree", f"refers to the arrays {sorted(seen)!r:.60}, not to "
             f"args.0..args.{len(seen) - 1} once each")
    for i in seen:
        leaf = data.get(f"args.{i}")
        if leaf is None:
            fail("args_tree", f"refers to `args.{i}`, which the file lacks")
        if leaf.dtype.kind not in "biufc":
            fail(f"args.{i}", f"has dtype {leaf.dtype}, not booleans or numbers")
    return tree


def _count_leaves(tree) -> int:
    if tree is None:
        return 0
    (kind, content), = tree.items()
    if kind == "array":
        return 1
    if kind == "dict":
        return sum(_count_leaves(value) for _, value in content)
    return sum(_count_leaves(value) for value in content)


def decode_args(tree, data):
    """The `args` pytree from its checked JSON structure and the file's arrays."""
    if tree is None:
        return None
    (kind, content), = tree.items()
    if kind == "array":
        return jnp.asarray(data[f"args.{content}"])
    if kind == "dict":
        return {key: decode_args(value, data) for key, value in content}
    values = [decode_args(value, data) for value in content]
    return values if kind == "list" else tuple(values)
