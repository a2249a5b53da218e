"""Time to a first answer: fresh processes, from their start to the converged answer.

Two cases (issue 31):

- `obstacle`: the README's "Using tdstar" snippet, the obstacle problem built from
  its mechanics (`tdstar.chaplygin_obstacle_problem`, m = J = 1, b = 0.1, centre
  (0.5, 0.5), kappa = 0.25), `tdstar.direct` from the rough path on 64 nodes, then
  `tdstar.solve` from it on 8 x 16 GL3 steps (the snippet of
  ../shared/tools/first_answer.py);
- `sleigh`: the sleigh built from its mechanics with other masses and another end
  (`tdstar.chaplygin_sleigh_problem(m=2, J=0.5, b=0.2)`, rest at the origin to rest
  at (1, 0.5, 0.3)), `tdstar.solve(bvp)` with no guess (which seeds itself with
  `tdstar.direct`).

Each tdstar row runs in a fresh child process whose HOME and XDG_CACHE_HOME point at
an empty temporary folder (and no JAX_ or XLA_ variable of this shell): "nothing
cached" is the first process there, "second process" the next one in the same
folder (whatever tdstar keeps between processes, it finds); "JAX's cache by hand" is
a second process with JAX's own persistent cache pointed at a folder of its own
(`JAX_COMPILATION_CACHE_DIR`, JAX's defaults otherwise: programs that took at least
1 s to compile), as a user would set it, filled by a first process before it.
Beside them, in the same rounds, the peers on the same problems in fresh processes:
scipy's `solve_bvp` (tol = 1e-8, the cost as an eleventh state) on Hamilton's
equations written out by hand (tests/helpers.py's `obstacle_rhs` and `sleigh_rhs`,
copied into the child so that it imports neither JAX nor tdstar), and CasADi +
IPOPT (tol 1e-10, exact Hessian) on the same midpoint transcription as
`tdstar.direct`'s at N = 64 (benchmarks/bench_direct.py's, the NLP built in the
process; skipped with a note if casadi is not installed: `pip install casadi`, a
benchmark-only dependency). Wall clock of each process from its start to its exit
(the answer printed), median of `--repeats` rounds; the CPU seconds (user + system)
beside it, which a busy machine inflates less.

Where the seconds go (the breakdown tables): import (jax and tdstar), then per
compiled program tracing, lowering to StableHLO and XLA's compilation (or loading
it from tdstar's cache), from JAX's own monitoring events (`jax.monitoring`,
`/jax/core/compile/*`) and tdstar's (`/tdstar/cache/*`), in the median round's
processes; the programs under 0.1 s in all summed in one row. Each program's size:
its HLO instructions as XLA receives it and after XLA's optimisations (read off
`--xla_dump_to` in a separate, untimed process with the cache off).

Run: `python benchmarks/bench_first_answer.py [--write] [--repeats 3] [--label L]`
(`--write` writes its section of BENCHMARKS.md; with `--label`, a record of its own,
`bench_first_answer_L`, which later runs leave alone: the "before" table of issue 31
is one, run at commit 636607f).
"""

import argparse
import glob
import inspect
import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time


HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(ROOT, "tests"))
from _common import machine, write_section  # noqa: E402
from helpers import obstacle_rhs, sleigh_rhs  # noqa: E402


# The sleigh case: other masses, another end.
SLEIGH = dict(m=2.0, J=0.5, b=0.2)
SLEIGH_END = (1.0, 0.5, 0.3)
# Programs whose trace + lower + compile sum to less than this are summed in one row.
SMALL = 0.1

# -- the tdstar children -----------------------------------------------------------

PRELUDE = r'''
import time
T0 = time.perf_counter()
W0 = time.time()
import json
import jax
SPANS = []
jax.monitoring.register_event_time_span_listener(
    lambda event, start, end, **kw: SPANS.append((event, start - W0, end - W0,
                                                  kw.get("fun_name", "?"))))
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import tdstar
T1 = time.perf_counter()
'''

POSTLUDE = r'''
T2 = time.perf_counter()
print(json.dumps(dict(cost=float(sol.cost), converged=bool(sol.converged),
                      t_import=T1 - T0, t_answer=T2 - T0, spans=SPANS)))
'''

# The README's snippet, as ../shared/tools/first_answer.py runs it.
OBSTACLE = r'''
problem = tdstar.chaplygin_obstacle_problem(m=1.0, J=1.0, b=0.1, x_C=0.5, y_C=0.5)
bvp = tdstar.BVP(problem, 0.0, 1.0, tdstar.Fixed(q=[0.0, 0.0, 0.0], y=[0.0, 0.0]),
                 tdstar.Fixed(q=[1.0, 1.0, 0.0], y=[0.0, 0.0]))
rough = lambda t: jnp.array([t + 0.2 * jnp.sin(jnp.pi * t), t - 0.2 * jnp.sin(jnp.pi * t), 0.0])
seed = tdstar.direct(bvp, {"kappa": 0.25}, nodes=64, guess=rough)
sol = tdstar.solve(bvp, {"kappa": 0.25}, guess=seed, steps=16)
'''

SLEIGH_SNIPPET = rf'''
problem = tdstar.chaplygin_sleigh_problem(m={SLEIGH["m"]}, J={SLEIGH["J"]}, b={SLEIGH["b"]})
bvp = tdstar.BVP(problem, 0.0, 1.0, tdstar.Fixed(q=[0.0, 0.0, 0.0], y=[0.0, 0.0]),
                 tdstar.Fixed(q={list(SLEIGH_END)}, y=[0.0, 0.0]))
sol = tdstar.solve(bvp)
'''

TDSTAR = {"obstacle": OBSTACLE, "sleigh": SLEIGH_SNIPPET}

# -- scipy's solve_bvp on the hand-written equations -------------------------------

SCIPY = r'''
import time
T0 = time.perf_counter()
import json
import numpy as np
import scipy.integrate
{equations}
CASE, m, J, b, kappa, end = {case!r}, {m}, {J}, {b}, {kappa}, np.array({end})
if CASE == "obstacle":
    rhs = obstacle_rhs(m=m, J=J, b=b, kappa=kappa)
else:
    rhs = lambda t, z: sleigh_rhs(z, m=m, J=J, b=b)

def running_cost(z):
    # (u1^2 + u2^2)/2 (+ kappa/(2 r^2)), u1 = m p2, u2 = J p1 / b (tests/helpers.py).
    r2 = (z[0] - 0.5) ** 2 + (z[1] - 0.5) ** 2
    return ((m * z[9]) ** 2 + (J * z[8] / b) ** 2) / 2 + kappa / (2 * r2)

def field(t, w):
    return np.vstack([rhs(t, w[:10]), running_cost(w[:10])])

def ends(za, zb):
    return np.concatenate([za[:5], zb[:5] - np.r_[end, 0.0, 0.0], za[10:]])

t = np.linspace(0.0, 1.0, 101)
one = np.ones_like(t)
if CASE == "obstacle":
    # tests/scipy_references.py's guess: the path below and to the right of the
    # obstacle, heading along the velocity, zero costates.
    d, dd, ddd = 0.3 * np.sin(np.pi * t), 0.3 * np.pi * np.cos(np.pi * t), \
        -0.3 * np.pi**2 * np.sin(np.pi * t)
    vx, vy = 1 + dd, 1 - dd
    z = np.vstack([t + d, t - d, np.arctan2(vy, vx),
                   (vx * -ddd - vy * ddd) / (vx**2 + vy**2), np.hypot(vx, vy),
                   np.zeros((6, t.size))])
else:
    # The straight line to the end, heading along it, zero costates.
    z = np.vstack([end[0] * t, end[1] * t, np.arctan2(end[1], end[0]) * one, 0 * one,
                   m * np.hypot(end[0], end[1]) * one, np.zeros((6, t.size))])
sol = scipy.integrate.solve_bvp(field, ends, t, z, tol=1e-8, max_nodes=100000)
print(json.dumps(dict(cost=float(sol.y[10, -1]), converged=sol.status == 0,
                      nodes=int(sol.x.size), t_answer=time.perf_counter() - T0)))
'''

# -- CasADi + IPOPT on tdstar.direct's midpoint transcription ----------------------

IPOPT = r'''
import time
T0 = time.perf_counter()
import json
import numpy as np
import casadi as ca
CASE, m, J, b, kappa, end, N = {case!r}, {m}, {J}, {b}, {kappa}, {end}, 64
# benchmarks/bench_direct.py's transcription (its docstring derives the Lagrangian):
# nodes X (5 x (N + 1)), the midpoint rule for the cost and for q' = rho(q) y, the
# frame X1 = (1/J) d/dtheta, X2 = (cos/m, sin/m, 0), the forces u1 = (b/J) ydot1,
# u2 = ydot2/m, L = (u1^2 + u2^2)/2 + kappa/(2 r^2).
h = 1.0 / N
X = ca.SX.sym("X", 5, N + 1)
f, g = 0, []
for k in range(N):
    a, c = X[:, k], X[:, k + 1]
    q, y, yd = (a[:3] + c[:3]) / 2, (a[3:] + c[3:]) / 2, (c[3:] - a[3:]) / h
    L = 0.5 * ((b / J * yd[0]) ** 2 + (yd[1] / m) ** 2)
    if kappa:
        L += kappa / (2 * ((q[0] - 0.5) ** 2 + (q[1] - 0.5) ** 2))
    f += h * L
    g.append(c[:3] - a[:3] - h * ca.vertcat(ca.cos(q[2]) / m * y[1],
                                            ca.sin(q[2]) / m * y[1], y[0] / J))
solver = ca.nlpsol("ipopt", "ipopt", {{"x": ca.reshape(X, -1, 1), "f": f,
                                       "g": ca.vertcat(*g)}},
                   {{"print_time": False, "ipopt.print_level": 0, "ipopt.tol": 1e-10,
                     "ipopt.sb": "yes"}})
# The start: the snippet's rough path (obstacle) or the straight line (sleigh), the
# velocities y by least squares from q' = rho(q) y; both ends at rest, prescribed.
t = np.linspace(0.0, 1.0, N + 1)
if CASE == "obstacle":
    s = 0.2 * np.sin(np.pi * t)
    qs = np.stack([t + s, t - s, 0 * t])
else:
    qs = np.outer(end, t)
qd = np.gradient(qs, t, axis=1)
ys = np.stack([J * qd[2], m * (np.cos(qs[2]) * qd[0] + np.sin(qs[2]) * qd[1])])
x0 = np.concatenate([qs, ys]).T.reshape(-1)
lbx, ubx = -np.inf * np.ones((N + 1, 5)), np.inf * np.ones((N + 1, 5))
lbx[0] = ubx[0] = 0.0
lbx[N] = ubx[N] = list(end) + [0.0, 0.0]
out = solver(x0=x0, lbx=lbx.reshape(-1), ubx=ubx.reshape(-1), lbg=0, ubg=0)
print(json.dumps(dict(cost=float(out["f"]), converged=solver.stats()["success"],
                      iterations=solver.stats()["iter_count"],
                      t_answer=time.perf_counter() - T0)))
'''


def case_params(case):
    if case == "obstacle":
        return dict(case=case, m=1.0, J=1.0, b=0.1, kappa=0.25, end=[1.0, 1.0, 0.0])
    return dict(case=case, kappa=0.0, end=list(SLEIGH_END), **SLEIGH)


def scipy_script(case):
    equations = inspect.getsource(obstacle_rhs) + "\n" + inspect.getsource(sleigh_rhs)
    return SCIPY.format(equations=equations, **case_params(case))


def ipopt_script(case):
    return IPOPT.format(**case_params(case))


def have_casadi():
    try:
        import casadi  # noqa: F401
    except ImportError:
        return False
    return True


# -- running children --------------------------------------------------------------


def child_env(home, extra=None):
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "XLA_"))}
    env.update(HOME=home, XDG_CACHE_HOME=os.path.join(home, ".cache"),
               PYTHONPATH=os.pathsep.join(
                   [os.path.join(ROOT, "src")]
                   + [p for p in [os.environ.get("PYTHONPATH")] if p]))
    env.update(extra or {})
    return env


def run_child(script, env, timeout=600):
    """`(wall s, CPU s, the JSON of the child's last line)`; wall from the start of
    the process to its exit."""
    start = time.perf_counter()
    p = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT)
    out, err = p.communicate(timeout=timeout)
    wall = time.perf_counter() - start
    # The child's CPU time: this process's children's rusage before and after.
    if p.returncode:
        raise RuntimeError(f"child failed ({p.returncode}):\n{err[-3000:]}")
    return wall, json.loads(out.strip().splitlines()[-1])


def cpu_of(fn):
    """`fn()` and the CPU seconds (user + system) of the children it waited for."""
    import resource

    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    out = fn()
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return out, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def timed(script, env):
    (wall, data), cpu = cpu_of(lambda: run_child(script, env))
    return dict(wall=wall, cpu=cpu, **data)


def round_of(case, casadi):
    """One round of every row of `case`, each in fresh processes."""
    out = {}
    home = tempfile.mkdtemp(prefix="tdstar-first-")
    jax_home = tempfile.mkdtemp(prefix="tdstar-first-jax-")
    try:
        script = PRELUDE + TDSTAR[case] + POSTLUDE
        out["first"] = timed(script, child_env(home))
        out["second"] = timed(script, child_env(home))
        jax_env = child_env(jax_home, {
            "JAX_COMPILATION_CACHE_DIR": os.path.join(jax_home, "jax-cache"),
            "TDSTAR_CACHE": "0"})
        timed(script, jax_env)  # fills JAX's cache
        out["jax"] = timed(script, jax_env)
        out["scipy"] = timed(scipy_script(case), child_env(home))
        if casadi:
            out["ipopt"] = timed(ipopt_script(case), child_env(home))
    finally:
        shutil.rmtree(home, ignore_errors=True)
        shutil.rmtree(jax_home, ignore_errors=True)
    return out


# -- the breakdown -----------------------------------------------------------------


def breakdown(run):
    """Per program `{name: {trace, lower, compile, load, write, count}}` from the
    child's monitoring spans (`load` and `write` with the cache's key), each span's time less that of the spans inside it (a
    program evaluated while another is traced, `evaluate_now`'s, is its own: its
    tracing, lowering and compilation are not counted again in the outer tracing).
    The tracing of a jitted function that is no program of its own (inlined into
    its caller) stays in its caller's."""
    kinds = {"/jax/core/compile/jaxpr_trace_duration": "trace",
             "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
             "/jax/core/compile/backend_compile_duration": "compile",
             "/tdstar/cache/load": "load", "/tdstar/cache/write": "write",
             "/tdstar/cache/key": "key"}
    spans = [(kinds[e], s, t, re.sub(r"^jit\((.*)\)$", r"\1", name))
             for e, s, t, name in run["spans"] if e in kinds]
    # The cache's key (the lowered text and its hash) is part of loading it, or of
    # writing it where it was compiled.
    loaded = {name for kind, _, _, name in spans if kind == "load"}
    spans = [("load" if name in loaded else "write", s, t, name) if kind == "key"
             else (kind, s, t, name) for kind, s, t, name in spans]
    compiled = {name for kind, _, _, name in spans if kind == "lower"}
    spans = [sp for sp in spans if sp[0] != "trace" or sp[3] in compiled]
    programs = {}
    for kind, s, t, name in spans:
        inside = [(s1, t1) for _, s1, t1, _ in spans
                  if s <= s1 and t1 <= t and (s1, t1) != (s, t)]
        # Only the outermost of the spans inside (they may nest further).
        outer = [(s1, t1) for s1, t1 in inside
                 if not any(s2 <= s1 and t1 <= t2 and (s2, t2) != (s1, t1)
                            for s2, t2 in inside)]
        entry = programs.setdefault(name, dict(trace=0.0, lower=0.0, compile=0.0,
                                               load=0.0, write=0.0, count=0))
        entry[kind] += (t - s) - sum(t1 - s1 for s1, t1 in outer)
        entry["count"] += kind == "lower"
    return programs


def hlo_sizes(case):
    """`{program: (HLO instructions as XLA receives it, after its optimisations)}`
    from `--xla_dump_to`, in a process of its own (untimed), tdstar's cache off."""
    home = tempfile.mkdtemp(prefix="tdstar-first-hlo-")
    dump = os.path.join(home, "dump")
    try:
        env = child_env(home, {"TDSTAR_CACHE": "0", "XLA_FLAGS": (
            f"--xla_dump_to={dump} --xla_dump_hlo_as_text "
            "--xla_dump_hlo_module_re=.*(compiled|_analysis).*")})
        run_child(PRELUDE + TDSTAR[case] + POSTLUDE, env)
        sizes = {}
        instruction = re.compile(r"^\s*(ROOT\s+)?%?[\w.\-]+\s*=\s", re.M)
        for before in sorted(glob.glob(os.path.join(dump, "*.before_optimizations.txt"))):
            stem = before[: -len(".before_optimizations.txt")]
            name = re.sub(r"^module_\d+\.jit_", "", os.path.basename(stem))
            after = [a for a in glob.glob(stem + ".*after_optimizations.txt")]
            n_before = len(instruction.findall(open(before).read()))
            n_after = len(instruction.findall(open(after[0]).read())) if after else 0
            sizes.setdefault(name, []).append((n_before, n_after))
        return sizes
    finally:
        shutil.rmtree(home, ignore_errors=True)


# -- tables ------------------------------------------------------------------------

COLUMNS = (("first", "tdstar, nothing cached"), ("second", "tdstar, second process"),
           ("jax", "tdstar, second process, JAX's cache by hand"),
           ("scipy", "scipy `solve_bvp`"), ("ipopt", "CasADi + IPOPT (N = 64)"))
NAMES = {"obstacle": "the README's obstacle (direct seed, then solve)",
         "sleigh": "a sleigh built from its mechanics (other masses, another end), "
                   "no guess"}


def median_round(rounds, key):
    walls = [r[key]["wall"] for r in rounds]
    return sorted(rounds, key=lambda r: r[key]["wall"])[len(walls) // 2][key]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--write", action="store_true",
                        help="write the section of BENCHMARKS.md")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--cases", default="obstacle,sleigh")
    parser.add_argument("--label", default="",
                        help="a record of its own: written to the section "
                             "bench_first_answer_LABEL, LABEL in its heading "
                             "(e.g. 'before')")
    options = parser.parse_args(argv)
    cases = options.cases.split(",")
    casadi = have_casadi()

    rounds = {case: [] for case in cases}
    for i in range(options.repeats):
        for case in cases:
            rounds[case].append(round_of(case, casadi))
            print(f"round {i + 1}, {case}: " + ", ".join(
                f"{k} {v['wall']:.2f} s" for k, v in rounds[case][-1].items()),
                flush=True)
    sizes = {case: hlo_sizes(case) for case in cases}
    load = os.getloadavg()[0]

    keys = [k for k, _ in COLUMNS if k != "ipopt" or casadi]
    lines = [
        "| case | " + " | ".join(n for k, n in COLUMNS if k in keys) + " |",
        "|---" * (len(keys) + 1) + "|"]
    answers = []
    for case in cases:
        cells = []
        for k in keys:
            walls = [r[k]["wall"] for r in rounds[case]]
            cpus = [r[k]["cpu"] for r in rounds[case]]
            cells.append(f"{statistics.median(walls):.2f} s "
                         f"({statistics.median(cpus):.2f} s CPU)")
        lines.append(f"| {NAMES[case]} | " + " | ".join(cells) + " |")
        ref = rounds[case][0]["scipy"]["cost"]
        answers.append(f"{case}: " + ", ".join(
            f"{k} {rounds[case][0][k]['cost']:.12g}"
            f"{'' if rounds[case][0][k]['converged'] else ' (not converged)'}"
            + ("" if k == "scipy" else
               f" ({abs(rounds[case][0][k]['cost'] - ref) / ref:.1e})")
            for k in keys))

    summary = []
    for case in cases:
        first = statistics.median(r["first"]["wall"] for r in rounds[case])
        second = median_round(rounds[case], "second")
        p = breakdown(second).values()
        parts = {k: sum(q[k] for q in p) for k in ("trace", "lower", "compile",
                                                  "load", "write")}
        summary.append(
            f"{case}: nothing cached {first:.2f} s (goal: at most 3 s), second "
            f"process {second['wall']:.2f} s (goal: at most 1.5 s), of which import "
            f"{second['t_import']:.2f} s, tracing {parts['trace']:.2f} s, lowering "
            f"{parts['lower']:.2f} s, compiling {parts['compile']:.2f} s, loading "
            f"{parts['load']:.2f} s")

    tables = []
    for case in cases:
        for key, title in (("first", "nothing cached"), ("second", "second process")):
            run = median_round(rounds[case], key)
            programs = breakdown(run)
            big = {n: p for n, p in programs.items()
                   if p["trace"] + p["lower"] + p["compile"] + p["load"] >= SMALL}
            small = [p for n, p in programs.items() if n not in big]
            rows = [f"| import (jax, tdstar) | {run['t_import']:.2f} s | | | |"]
            accounted = run["t_import"]
            for name, p in sorted(big.items(), key=lambda kv: -sum(
                    kv[1][k] for k in ("trace", "lower", "compile", "load"))):
                size = "; ".join(f"{a} / {b}" for a, b in sizes[case].get(name, []))
                xla = " + ".join(
                    ([f"{p['compile']:.2f} s"] if p["compile"] or not p["load"] else [])
                    + ([f"loaded in {p['load']:.2f} s"] if p["load"] else []))
                if p["write"]:
                    xla += f" (+ {p['write']:.2f} s written)"
                rows.append(f"| `{name}` | {p['trace']:.2f} s | {p['lower']:.2f} s | "
                            f"{xla} | {size or '-'} |")
                accounted += sum(p[k] for k in ("trace", "lower", "compile", "load",
                                                "write"))
            s = {k: sum(p[k] for p in small) for k in ("trace", "lower", "compile",
                                                       "load", "write")}
            n_small = sum(max(p["count"], 1) for p in small)
            rows.append(f"| {n_small} small programs (eager operations, helpers) | "
                        f"{s['trace']:.2f} s | {s['lower']:.2f} s | "
                        f"{s['compile'] + s['load'] + s['write']:.2f} s | |")
            accounted += sum(s.values())
            rows.append(f"| the rest (Python outside the programs, running them, "
                        f"interpreter start and exit) | {run['wall'] - accounted:.2f} s"
                        " | | | |")
            rows.append(f"| **total (wall)** | **{run['wall']:.2f} s** | | | |")
            tables.append(f"{NAMES[case]}, {title} ({run['wall']:.2f} s):\n\n"
                          "| program | tracing | lowering | XLA compile | HLO "
                          "instructions (in / optimised) |\n|---|---|---|---|---|\n"
                          + "\n".join(rows))

    heading = "## Time to a first answer, fresh processes (`benchmarks/bench_first_answer.py`)"
    text = "\n".join([
        heading + (f" ({options.label})" if options.label else ""), "",
        f"Machine: {machine()}; load average {load:.1f} at the end of the run. "
        f"Command: `python benchmarks/bench_first_answer.py --write "
        f"--repeats {options.repeats}"
        + (f" --label {options.label}" if options.label else "") + "`.", "",
        "Wall clock of a fresh process from its start to the converged answer "
        f"(median of {options.repeats} rounds; CPU seconds, user + system, beside "
        "it). tdstar's processes start with an empty cache home (HOME and "
        "XDG_CACHE_HOME at a new temporary folder); the second process runs in the "
        "same one. \"JAX's cache by hand\": a second process with "
        "`JAX_COMPILATION_CACHE_DIR` set (JAX's defaults otherwise) and "
        "`TDSTAR_CACHE=0`. scipy: `solve_bvp(tol=1e-8)` on the hand-written "
        "equations of tests/helpers.py. CasADi + IPOPT: the same midpoint "
        "transcription as `tdstar.direct`'s, N = 64, the NLP built in the process "
        "(a discrete answer: its cost differs from the continuous one by the "
        "midpoint rule's error)." + ("" if casadi else
                                     " (CasADi is not installed: no IPOPT column.)"),
        "",
        *lines, "",
        "Costs (relative difference to scipy's): " + "; ".join(answers) + ".", "",
        "Summary: " + "; ".join(summary) + ".", "",
        "Where the seconds go, the median round's processes (JAX's monitoring "
        "events; a program's tracing includes the programs traced inside it; "
        "\"loaded\": read from tdstar's cache instead of compiled; HLO "
        "instructions as XLA receives the program and after its optimisations, "
        "per compilation of it):", "",
        "\n\n".join(tables),
    ])
    print(text)
    if options.write:
        write_section("bench_first_answer"
                      + (f"_{options.label}" if options.label else ""), text)


if __name__ == "__main__":
    main()
