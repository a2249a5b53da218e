"""The package's layers, measured: what issue 34 asked to be true of `src/tdstar`.

Static (read from the source, as tests/test_layers.py reads it): the entries of
`src/tdstar`, the longest module, the import cycles, and imports of a dependency's
private modules. Dynamic: the walk of `args` from `tdstar.solve`. The README's
obstacle problem is solved once (from the direct seed, tracing and compiling
included) under `sys.setprofile`; every call of a tdstar function that has a
parameter named `args` is a step of the walk, and its caller is the nearest tdstar
frame below it on the stack (with or without `args`: a helper that receives
a closure over `args` passes it on as well). A step *climbs back* when the callee's
layer is above the caller's (a helper of a lower layer calling back into the layer
that called it, as `block_jacobian` in `_core` calls the shooting's flows); the
wrappers of `_core`'s decorators (`traced_once`, `scheduled_jit`) are the decorated
function entering itself and are looked through. Reported:
the modules the walk passes through and the distinct climbing steps (caller function
-> callee function).

`--source DIR` measures another checkout (its `src` put first on `sys.path`), with
`--layout flat` for the flat layout before the layers (its modules assigned to the
layers they moved to); `--write --compare DIR` writes the section of BENCHMARKS.md
with such a checkout measured in a child process. Run: `python
benchmarks/bench_layers.py [--write --compare DIR]`.
"""

import argparse
import ast
import os
import pathlib
import sys


LAYERS = ("_core", "_model", "_integrators", "_bvp", "_direct", "_shooting", "_sweeps")
# The wrappers of `_core`'s decorators: a call through one is the decorated
# function's own (it enters itself through its tracing cache or its compile
# options), not a step back into the layer above.
DECORATORS = ("scheduled_jit.", "traced_once.")
# The flat layout's modules, by the layer each moved to (git log --follow).
FLAT = {
    "_misc": "_core", "_results": "_core", "_custom_types": "_core",
    "_round_off": "_core", "_implicit": "_core", "_hamiltonian": "_model",
    "_nonholonomic": "_model", "_bounds": "_model", "_integrate": "_integrators",
    "_integrators": "_integrators", "_bvp": "_bvp", "_solution": "_bvp",
    "_guess": "_bvp", "_conjugate": "_shooting", "_direct": "_direct",
    "_shooting": "_shooting", "_multi_arc": "_shooting",
    "_continuation_newton": "_shooting", "_point": "_shooting",
    "_sensitivity": "_shooting", "_sweep": "_sweeps", "_arclength": "_sweeps",
    "_continuation": "_sweeps", "_batching": "_sweeps", "_progress": "_sweeps",
    "_sweep_args": "_sweeps",
}


def layer_of(module: str, layout: str) -> int:
    """The layer's height of a module `tdstar.X...`; the faces are above all."""
    head = module.split(".")[1] if "." in module else ""
    head = FLAT.get(head, head) if layout == "flat" else head
    return LAYERS.index(head) if head in LAYERS else len(LAYERS)


def static(package: pathlib.Path) -> dict:
    entries = [p.name for p in package.iterdir() if p.name != "__pycache__"]
    modules = {}
    for path in package.rglob("*.py"):
        name = ".".join(path.relative_to(package).with_suffix("").parts)
        modules[name] = path
    lines = {n: len(p.read_text().splitlines()) for n, p in modules.items()}
    graph, private = {}, []
    for name, path in modules.items():
        tree = ast.parse(path.read_text())
        pkg = name.split(".")[:-1]
        targets = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.level:
                base = pkg[: len(pkg) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
                targets.add(mod)
            elif isinstance(node, (ast.Import, ast.ImportFrom)):
                mods = ([a.name for a in node.names] if isinstance(node, ast.Import)
                        else [node.module or ""])
                private += [f"{name}: {m}" for m in mods
                            if "._src" in m or m.startswith("jax.extend")]
        graph[name] = {t for t in targets if t in modules and t != name}
    cycles = []
    state = {}

    def visit(n, stack):
        state[n] = 1
        for m in sorted(graph[n]):
            if state.get(m) == 1:
                cycles.append(" -> ".join(stack[stack.index(m):] + [m]))
            elif m not in state:
                visit(m, stack + [m])
        state[n] = 2

    for n in sorted(graph):
        if n not in state:
            visit(n, [n])
    longest = max(lines, key=lines.get)
    return dict(entries=len(entries), longest=(longest, lines[longest]),
                over_800=sorted(n for n, k in lines.items() if k > 800),
                cycles=cycles, private=private)


def walk(layout: str) -> dict:
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    import tdstar

    root = os.path.dirname(tdstar.__file__)
    problem = tdstar.chaplygin_obstacle_problem(m=1.0, J=1.0, b=0.1, x_C=0.5, y_C=0.5)
    bvp = tdstar.BVP(problem, 0.0, 1.0, tdstar.Fixed(q=[0.0, 0.0, 0.0], y=[0.0, 0.0]),
                     tdstar.Fixed(q=[1.0, 1.0, 0.0], y=[0.0, 0.0]))
    args = {"kappa": 0.25}

    def rough(t):
        return jnp.array([t + 0.2 * jnp.sin(jnp.pi * t),
                          t - 0.2 * jnp.sin(jnp.pi * t), 0.0])

    seed = tdstar.direct(bvp, args, nodes=64, guess=rough)

    def module_of(frame):
        path = frame.f_code.co_filename
        if not path.startswith(root):
            return None
        rel = os.path.relpath(path, root)[:-3].replace(os.sep, ".")
        return "tdstar." + rel

    def takes_args(code):
        n = code.co_argcount + code.co_kwonlyargcount
        return "args" in code.co_varnames[:n]

    modules, climbs = set(), set()

    def profile(frame, event, _):
        if event != "call" or not takes_args(frame.f_code):
            return
        callee = module_of(frame)
        if callee is None:
            return
        modules.add(callee)
        f = frame.f_back
        while f is not None and (not module_of(f)
                                 or f.f_code.co_qualname.startswith(DECORATORS)):
            f = f.f_back
        if f is None:
            return
        caller = module_of(f)
        if layer_of(callee, layout) > layer_of(caller, layout):
            climbs.add((f"{caller}.{f.f_code.co_qualname}",
                        f"{callee}.{frame.f_code.co_qualname}"))

    sys.setprofile(profile)
    try:
        sol = tdstar.solve(bvp, args, guess=seed, steps=16)
    finally:
        sys.setprofile(None)
    assert bool(sol.converged)
    return dict(modules=sorted(modules), climbs=sorted(climbs))


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--source", default=str(pathlib.Path(__file__).parents[1]))
    parser.add_argument("--layout", choices=("layers", "flat"), default="layers")
    parser.add_argument("--write", action="store_true",
                        help="write the section of BENCHMARKS.md")
    parser.add_argument("--compare", default=None,
                        help="a checkout of the flat layout, measured in a child")
    options = parser.parse_args()
    src = pathlib.Path(options.source).resolve() / "src"
    sys.path.insert(0, str(src))
    s = static(src / "tdstar")
    w = walk(options.layout)
    lines = [
        f"- entries of src/tdstar: {s['entries']}",
        f"- longest module: {s['longest'][0]} ({s['longest'][1]} lines); over 800 "
        f"lines: {', '.join(s['over_800']) or 'none'}",
        f"- import cycles: {'; '.join(s['cycles']) or 'none'}",
        f"- imports of a dependency's private modules: "
        f"{', '.join(s['private']) or 'none'}",
        f"- the walk of `args` from `solve`: {len(w['modules'])} modules, "
        f"{len(w['climbs'])} climbs back",
    ] + [f"  - `{caller}` -> `{callee}`" for caller, callee in w["climbs"]]
    text = "\n".join(lines)
    print(text)
    if options.write:
        sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
        from _common import machine, write_section

        before = ""
        if options.compare:
            import subprocess

            rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"],
                                 cwd=options.compare, capture_output=True,
                                 text=True).stdout.strip()
            out = subprocess.run(
                [sys.executable, __file__, "--source", options.compare, "--layout",
                 "flat"], capture_output=True, text=True, check=True).stdout
            before = f"\nThe flat layout before, at {rev}:\n\n{out.strip()}\n"
        write_section("bench_layers", f"""## The layers (`benchmarks/bench_layers.py`)

Machine: {machine()}.
Command: `python benchmarks/bench_layers.py --write --compare DIR`, DIR a checkout
of the last commit of the flat layout (604ea7c).

{text}
{before}""")


if __name__ == "__main__":
    main()
