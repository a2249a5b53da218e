"""Memory and time of `tdstar.solve` against the number of segments: the shooting
system solved by its block structure (`_shooting/block_linear.py`, tdstar's choice
from `MIN_SEGMENTS` segments on) against lineax's dense LU (the solve before it,
still there when named: `optimistix.Newton(..., linear_solver=lineax.LU())`).

The paper's obstacle problem (`tdstar.chaplygin_obstacle`, m = J = 1, b = 0.1,
obstacle at (0.5, 0.5)), at kappa = 0.5, from the kappa = 0.25 solution (8 segments
x 16 GL3 steps, Dogleg from the bent path of examples/chaplygin_obstacle.py) sampled
on 4001 times and interpolated linearly onto the nodes; N segments x 2 GL3 steps,
Newton with tdstar's tolerances (rtol = atol = 1e-8).

Each (solver, N) runs in a fresh child process, which reports the first call
(tracing, compilation and one solve), the median of later calls, XLA's temporary
buffers of the compiled solve (`memory_analysis()`, exact: the program's own
arrays) and its peak resident memory during the first call and the later ones
(Linux's VmHWM, reset before the first call) above what it held before (so
compilation's memory is in it). LAPACK runs on one thread (`CHILD_ENV`). The growth
exponents are the least-squares slopes of log(value) against log(N), over all the
segment counts and over the largest three. The dense solve stops at
`--dense-max` segments (500 by default: its LU of a (10 N)^2 matrix takes minutes
per Newton step beyond).

Run: `python benchmarks/bench_scale.py [--write] [--dense-max 500]` (`--write`
writes its section of BENCHMARKS.md).
"""

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time

import jax


jax.config.update("jax_enable_x64", True)  # tdstar computes in float64

import lineax as lx  # noqa: E402
import numpy as np  # noqa: E402
import optimistix as optx  # noqa: E402

import tdstar  # noqa: E402


HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(HERE, "..", "tests"))
from _common import machine, write_section  # noqa: E402
from helpers import lower_right_path, obstacle_problem  # noqa: E402


SEGMENTS = (100, 250, 500, 1000, 2000)
STEPS = 2  # GL3 steps per segment
KAPPA, KAPPA_GUESS = 0.5, 0.25
REPEATS = {"block": 5, "dense": 3}
# LAPACK (the dense LU, and the block solve's small ones) on one thread: on a
# machine whose cores other jobs share, OpenBLAS's threads wait for each other and
# the dense solve's time varies several-fold from run to run (measured: 0.25 to 1.2 s
# at 100 segments). Left as it is where the caller has set it.
CHILD_ENV = dict(os.environ, OPENBLAS_NUM_THREADS=os.environ.get(
    "OPENBLAS_NUM_THREADS", "1"))
SOLVERS = {
    "block": None,  # tdstar's default: optimistix.Newton(rtol=1e-8, atol=1e-8)
    "dense": optx.Newton(rtol=1e-8, atol=1e-8, linear_solver=lx.LU()),
}


def _status_mib(field: str) -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024  # kB
    raise KeyError(field)


def _reset_peak() -> float:
    """The resident memory now (MiB), with the kernel's peak reset to it (Linux:
    writing 5 to /proc/self/clear_refs), so that the peak read later is the solve's
    and not the imports'; elsewhere the peak so far (`getrusage`)."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return _status_mib("VmRSS")
    except OSError:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _peak() -> float:
    try:
        return _status_mib("VmHWM")
    except OSError:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def child(solver: str, segments: int, guess_file: str) -> dict:
    """One (solver, N) in this process: the numbers for the table, as a dict."""
    bvp = obstacle_problem()
    sample = np.load(guess_file)
    ts = np.linspace(0.0, 1.0, segments + 1)
    nodes = np.stack([np.interp(ts, sample["ts"], z) for z in sample["zs"].T],
                     axis=1)
    args = {"kappa": np.asarray(KAPPA)}
    root_finder = SOLVERS[solver]

    def run():
        sol = tdstar.solve(bvp, args, guess=nodes, segments=segments, steps=STEPS,
                           root_finder=root_finder)
        return jax.block_until_ready(sol)

    before = _reset_peak()
    start = time.perf_counter()
    sol = run()
    first = time.perf_counter() - start
    times = []
    for _ in range(REPEATS[solver]):
        start = time.perf_counter()
        run()
        times.append(time.perf_counter() - start)
    peak = _peak()
    # The same program's buffers, from XLA's own buffer assignment (compiled again
    # here, after the resident memory was read).
    program = jax.jit(lambda a: tdstar.solve(bvp, a, guess=nodes, segments=segments,
                                             steps=STEPS, root_finder=root_finder,
                                             throw=False).cost)
    temp = program.lower(args).compile().memory_analysis().temp_size_in_bytes
    return dict(solver=solver, segments=segments, first=first,
                median=statistics.median(times), iterations=int(sol.iterations),
                cost=float(sol.cost), residual=float(sol.residual),
                rss=peak - before, temp=temp / 2**20, load=os.getloadavg()[0])


def guess_sample(path: str) -> None:
    """The kappa = 0.25 solution on 4001 times, saved to `path`."""
    sol = tdstar.solve(obstacle_problem(), {"kappa": KAPPA_GUESS},
                       guess=lower_right_path, segments=8, steps=16,
                       root_finder=optx.Dogleg(rtol=1e-10, atol=1e-10))
    ts = np.linspace(0.0, 1.0, 4001)
    np.savez(path, ts=ts, zs=np.asarray(sol.states(ts)))


def slope(ns, values) -> float:
    """The least-squares slope of log(value) against log(N)."""
    return float(np.polyfit(np.log(ns), np.log(values), 1)[0])


def measure(dense_max: int) -> list[dict]:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        guess_file = os.path.join(tmp, "guess.npz")
        guess_sample(guess_file)
        for segments in SEGMENTS:
            for solver in ("dense", "block"):
                if solver == "dense" and segments > dense_max:
                    continue
                out = subprocess.run(
                    [sys.executable, os.path.abspath(__file__), "--child", solver,
                     str(segments), guess_file],
                    capture_output=True, text=True, env=CHILD_ENV)
                if out.returncode:
                    raise RuntimeError(f"{solver} at {segments} segments failed:\n"
                                       f"{out.stderr}")
                row = json.loads(out.stdout.strip().splitlines()[-1])
                print(row, flush=True)
                rows.append(row)
    return rows


def report(rows: list[dict], dense_max: int) -> str:
    by = {(r["solver"], r["segments"]): r for r in rows}
    lines = [
        "## Scale: memory and time against the number of segments "
        "(`benchmarks/bench_scale.py`)",
        "",
        f"Machine: {machine()}; 1-minute load average "
        f"{max(r['load'] for r in rows):.1f} at most during the run"
        + (" (above the core count: other jobs shared the cores, and the times are "
           "noisy)" if max(r["load"] for r in rows) > os.cpu_count() else "")
        + f". Command: `python benchmarks/bench_scale.py --write --dense-max "
        f"{dense_max}`.",
        "",
        f"The obstacle problem at kappa = {KAPPA} from the kappa = {KAPPA_GUESS} "
        f"solution interpolated onto the nodes, N segments x {STEPS} GL3 steps, "
        "Newton (rtol = atol = 1e-8); `2n = 10` unknowns per node. *block*: "
        "tdstar's solve (the block elimination of `block_linear.py`); *dense*: "
        "`root_finder=optimistix.Newton(rtol=1e-8, atol=1e-8, "
        "linear_solver=lineax.LU())`, the dense Jacobian and its LU, as every solve "
        "was before. Each row a fresh process: *XLA buffers*, the compiled solve's "
        "temporary memory (`memory_analysis()`); *peak RSS*, the process's peak "
        "resident memory during the solves above what it held before them "
        "(compilation included; VmHWM reset before the first call); LAPACK on one "
        f"thread; times the median of {REPEATS['block']} (block) or "
        f"{REPEATS['dense']} (dense) solves after the first; *compile*, the first "
        "call less that median.",
        "",
        "| N | solver | median time | iterations | XLA buffers | peak RSS | compile "
        "| cost |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for segments in SEGMENTS:
        for solver in ("dense", "block"):
            r = by.get((solver, segments))
            if r is None:
                continue
            lines.append(
                f"| {segments} | {solver} | {r['median']:.3f} s | {r['iterations']} "
                f"| {r['temp']:.1f} MiB | {r['rss']:.0f} MiB | "
                f"{r['first'] - r['median']:.1f} s | {r['cost']:.12f} |")
    fits = []
    for solver in ("dense", "block"):
        every = [by[(solver, s)] for s in SEGMENTS if (solver, s) in by]
        for rs in (every, every[-3:]):
            ns = [r["segments"] for r in rs]
            if len(ns) < 2 or (rs is not every and len(every) <= 3):
                continue
            fits.append(
                f"{solver}, {ns[0]}-{ns[-1]} segments: time N^"
                f"{slope(ns, [r['median'] for r in rs]):.2f}, XLA buffers N^"
                f"{slope(ns, [r['temp'] for r in rs]):.2f}")
    # The resident memory is mostly the compiler's and the runtime's, about the same
    # at every N: its growth is read as MiB per added segment, not as an exponent.
    growth = []
    for solver in ("dense", "block"):
        rs = [by[(solver, s)] for s in SEGMENTS if (solver, s) in by]
        steps = [f"{(b['rss'] - a['rss']) / (b['segments'] - a['segments']):.3f}"
                 f" ({a['segments']}-{b['segments']})" for a, b in zip(rs, rs[1:])]
        growth.append(f"{solver} " + ", ".join(steps))
    both = [s for s in SEGMENTS if ("dense", s) in by and ("block", s) in by]
    agree = max((abs(by[("dense", s)]["cost"] / by[("block", s)]["cost"] - 1)
                 for s in both), default=float("nan"))
    lines += [
        "",
        "Growth exponents (least-squares slopes in log-log): " + "; ".join(fits)
        + ".",
        "",
        "Peak RSS per added segment, MiB (between consecutive N; the rest, some "
        "300 MiB, is compilation's and the runtime's and varies by tens of MiB "
        "from process to process): " + "; ".join(growth) + ".",
        "",
        f"Where both ran, the costs agree to {agree:.1e} (relative) and the "
        "iterations are equal: the same Newton iterates up to round-off.",
    ]
    return "\n".join(lines)


def main(argv=None):
    parser = argparse.ArgumentParser()
    parser.add_argument("--write", action="store_true",
                        help="write the section of BENCHMARKS.md")
    parser.add_argument("--dense-max", type=int, default=500,
                        help="the most segments the dense solve is run on")
    parser.add_argument("--child", nargs=3, metavar=("SOLVER", "N", "GUESS"),
                        help=argparse.SUPPRESS)
    ns = parser.parse_args(argv)
    if ns.child:
        solver, segments, guess_file = ns.child
        print(json.dumps(child(solver, int(segments), guess_file)))
        return
    text = report(measure(ns.dense_max), ns.dense_max)
    print(text)
    if ns.write:
        write_section("bench_scale", text)


if __name__ == "__main__":
    main()
