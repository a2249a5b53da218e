"""Where the test suite's time goes: programs compiled, and the seconds of tracing,
lowering and XLA compilation, against the wall clock and CPU time of the whole run
(issue 31, goal 3: the suite in at most 60 s on this machine).

Runs the README's test command (`python -m pytest -q`, the suite's own options: two
xdist workers) with a small pytest plugin (`_suite_plugin.py`, loaded with `-p`)
that registers JAX's monitoring listeners in each worker and writes what they saw
to a folder when the worker ends. Child processes started by tests (tests/test_cache.py's
fresh processes, tests/test_user_xla.py's pytest children, tests/test_import.py)
load the plugin only where they run pytest; their time is in the CPU total.

    python benchmarks/bench_suite.py [--write] [-- extra pytest arguments]
"""

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time


HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--write", action="store_true",
                        help="write the section of BENCHMARKS.md")
    parser.add_argument("pytest_args", nargs="*")
    options = parser.parse_args(argv)
    folder = tempfile.mkdtemp(prefix="tdstar-suite-")
    env = dict(os.environ, TDSTAR_SUITE_REPORT_DIR=folder,
               PYTHONPATH=os.pathsep.join(
                   p for p in (HERE, os.environ.get("PYTHONPATH")) if p))
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    run = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "_suite_plugin",
                          *options.pytest_args], cwd=ROOT, env=env,
                         capture_output=True, text=True)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    summary = run.stdout.strip().splitlines()[-1] if run.stdout.strip() else "?"
    reports = []
    for name in os.listdir(folder):
        with open(os.path.join(folder, name)) as f:
            reports.append(json.load(f))
    total = {}
    for report in reports:
        for key, value in report.items():
            total[key] = total.get(key, 0) + value
    programs = total.get("programs", 0)
    lines = [
        "## The test suite: where its time goes (`benchmarks/bench_suite.py`)",
        "",
        f"Machine: {_machine()}; load average {os.getloadavg()[0]:.1f} at the end of "
        "the run. Command: `python benchmarks/bench_suite.py --write`.",
        "",
        f"The README's test command, `python -m pytest -q` (two xdist workers): "
        f"{summary}.",
        "",
        "| | seconds |",
        "|---|---|",
        f"| wall clock | {wall:.0f} |",
        f"| CPU, all processes (user + system) | {cpu:.0f} |",
        f"| XLA compile in the workers ({programs} programs; "
        f"{total.get('loaded', 0)} more loaded from tdstar's cache) | "
        f"{total.get('compile', 0):.0f} |",
        f"| tracing in the workers | {total.get('trace', 0):.0f} |",
        f"| lowering in the workers | {total.get('lower', 0):.0f} |",
        f"| programs with an XLA compile over 1 s | "
        f"{total.get('big_programs', 0)} ({total.get('big_compile', 0):.0f} s) |",
        "",
        "Workers' tracing and compile times are wall-clock spans (JAX's monitoring "
        "events), summed over both workers; the CPU total includes the tests' child "
        "processes.",
    ]
    text = "\n".join(lines)
    print(text)
    if run.returncode != 0:
        print(run.stdout[-3000:], run.stderr[-3000:], file=sys.stderr)
    if options.write:
        sys.path.insert(0, HERE)
        from _common import write_section

        write_section("bench_suite", text)
    return run.returncode


def _machine() -> str:
    import platform

    rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT,
                         capture_output=True, text=True).stdout.strip()
    return (f"{platform.machine()}, {os.cpu_count()} cores, Python "
            f"{platform.python_version()}, commit {rev}")


if __name__ == "__main__":
    sys.exit(main())
