"""The package's layers, read from its source (README, "Architecture").

Each folder of `src/tdstar` is a layer and imports only from the layers below it;
`_core` is the ground and imports from none. These tests read every module's import
statements (those inside functions too) with `ast`, so they need no compilation.
"""

import ast
import pathlib


PACKAGE = pathlib.Path(__file__).resolve().parents[1] / "src" / "tdstar"
# Bottom to top.
LAYERS = ("_core", "_model", "_integrators", "_bvp", "_direct", "_shooting", "_sweeps",
          "_control")
FACES = ("__init__", "hamiltonians", "shooting", "symplectic")
MAX_LINES = 800
MAX_ENTRIES = 13


def _modules() -> dict[str, pathlib.Path]:
    """Every module of the package by dotted name within it (`_core.checks`)."""
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(PACKAGE).with_suffix("").parts
        out[".".join(parts)] = path
    return out


def _imports(name: str, path: pathlib.Path):
    """`(target module, imported names, line)` of each import from within tdstar, and
    the dotted names of every other module imported."""
    tree = ast.parse(path.read_text())
    package = name.split(".")[:-1]
    inner, outer = [], []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level == 0:
                module = node.module or ""
                if module == "tdstar" or module.startswith("tdstar."):
                    inner.append((module[len("tdstar."):], [a.name for a in node.names],
                                  node.lineno))
                else:
                    outer.append((module, node.lineno))
                continue
            base = package[: len(package) - (node.level - 1)]
            module = ".".join(base + ([node.module] if node.module else []))
            names = [a.name for a in node.names]
            if node.module is None:  # `from . import x`: x is a module
                for n in names:
                    inner.append((".".join(base + [n]), [], node.lineno))
            else:
                inner.append((module, names, node.lineno))
        elif isinstance(node, ast.Import):
            for a in node.names:
                outer.append((a.name, node.lineno))
    return inner, outer


def _layer(name: str) -> str | None:
    head = name.split(".")[0]
    return head if head in LAYERS else None


MODULES = _modules()
IMPORTS = {name: _imports(name, path) for name, path in MODULES.items()}


def test_the_package_shows_its_layers():
    entries = sorted(p.name for p in PACKAGE.iterdir() if p.name != "__pycache__")
    assert len(entries) <= MAX_ENTRIES, entries
    folders = sorted(p.name for p in PACKAGE.iterdir()
                     if p.is_dir() and p.name != "__pycache__")
    assert folders == sorted(LAYERS)
    faces = sorted(p.stem for p in PACKAGE.glob("*.py"))
    assert faces == sorted(FACES)


def test_no_module_holds_two_ideas():
    long = {name: n for name, path in MODULES.items()
            if (n := len(path.read_text().splitlines())) > MAX_LINES}
    assert not long, f"modules over {MAX_LINES} lines: {long}"


def _layer_violations(name):
    here = LAYERS.index(_layer(name))
    for target, names, line in IMPORTS[name][0]:
        layer = _layer(target)
        if layer is None:
            yield f"{name}:{line} imports the face {target!r}"
        elif LAYERS.index(layer) > here:
            yield f"{name}:{line} imports {target} from a layer above its own"
        elif layer != _layer(name) and layer != "_core":
            private = [n for n in names if n.startswith("_")]
            if private:
                yield f"{name}:{line} takes the private {private} from {layer}"


def test_a_layer_imports_only_from_below():
    found = [v for name in sorted(MODULES) if _layer(name)
             for v in _layer_violations(name)]
    assert not found, "\n".join(found)


def test_no_import_cycle():
    graph = {name: {t for t, _, _ in IMPORTS[name][0] if t in MODULES and t != name}
             for name in MODULES if _layer(name)}
    state: dict[str, int] = {}

    def visit(node, stack):
        state[node] = 1
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                cycle = stack[stack.index(nxt):] + [nxt]
                raise AssertionError("import cycle: " + " -> ".join(cycle))
            if nxt not in state:
                visit(nxt, stack + [nxt])
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node, [node])


def test_no_private_module_of_a_dependency():
    found = [f"{name}:{line} imports {module}" for name in sorted(MODULES)
             for module, line in IMPORTS[name][1]
             if "._src" in module or module.startswith("jax.extend")]
    found += [name for name, path in MODULES.items()
              if "jax._src" in path.read_text() or "jax.extend" in path.read_text()]
    assert not found, found


def test_the_faces_reexport_only():
    for face in FACES:
        tree = ast.parse(MODULES[face].read_text())
        for node in tree.body:
            if isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant):
                continue  # the docstring
            if isinstance(node, ast.ImportFrom):
                assert all(a.asname == a.name or node.module is None
                           for a in node.names), (face, node.lineno)
                continue
            if face == "__init__" and isinstance(node, ast.Assign):
                continue  # __version__
            raise AssertionError(f"{face}.py:{node.lineno} holds code, not re-exports")
