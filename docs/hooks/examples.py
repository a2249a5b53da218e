"""mkdocs hook: the worked examples run when the site is built.

A page asks for an example's output with a marker on a line of its own,

    <!-- run: examples/cvt.py --out {out} -->

where `{out}` becomes a fresh folder. When the site is built the script runs once
(from the repository root, with the Python that runs mkdocs and matplotlib's Agg
backend), and the marker is replaced by what it printed and by every PNG figure it
wrote into that folder, so that the site shows what the code does today, not a figure
committed some time ago. A script that fails fails the build.

`TDSTAR_DOCS_EXAMPLES=skip` in the environment builds without running them (a quick
look at the prose); the markers then say so in the page.
"""

import os
import pathlib
import posixpath
import re
import shlex
import subprocess
import sys
import tempfile
import time

from mkdocs.exceptions import PluginError
from mkdocs.structure.files import File


MARKER = re.compile(r"^<!--\s*run:\s*(?P<command>[^>]*?)\s*-->\s*$", re.MULTILINE)
# Examples a build may wait for: the longest (direct_gauss, sleigh_min_time) take a
# few minutes on two cores.
TIMEOUT_S = 1800
_RUNS: dict[str, tuple[str, list[str], float]] = {}


def _skip() -> bool:
    return os.environ.get("TDSTAR_DOCS_EXAMPLES", "") == "skip"


def _slug(command: str) -> str:
    script = shlex.split(command)[0]
    return pathlib.Path(script).stem


def on_files(files, config):
    if _skip():
        return files
    docs = pathlib.Path(config["docs_dir"])
    root = docs.parent
    scratch = pathlib.Path(tempfile.mkdtemp(prefix="tdstar-docs-"))
    for page in list(files.documentation_pages()):
        text = pathlib.Path(page.abs_src_path).read_text()
        for match in MARKER.finditer(text):
            command = match["command"]
            if command in _RUNS:
                continue
            name = _slug(command)
            out = scratch / name
            out.mkdir(parents=True, exist_ok=True)
            argv = [sys.executable, *shlex.split(command.format(out=str(out)))]
            env = {**os.environ, "MPLBACKEND": "Agg"}
            start = time.perf_counter()
            try:
                proc = subprocess.run(argv, cwd=root, env=env, capture_output=True,
                                      text=True, timeout=TIMEOUT_S)
            except subprocess.TimeoutExpired as e:
                raise PluginError(f"{command!r} ({page.src_uri}) ran past "
                                  f"{TIMEOUT_S} s") from e
            elapsed = time.perf_counter() - start
            if proc.returncode != 0:
                raise PluginError(
                    f"{command!r} ({page.src_uri}) failed with exit status "
                    f"{proc.returncode}:\n{proc.stderr[-4000:]}")
            figures = []
            for png in sorted(out.rglob("*.png")):
                uri = f"examples/generated/{name}/{png.name}"
                files.append(File.generated(config, uri, abs_src_path=str(png)))
                figures.append(uri)
            _RUNS[command] = (proc.stdout, figures, elapsed)
    return files


def on_page_markdown(markdown, page, config, files):
    def replace(match):
        command = match["command"]
        shown = command.replace(" --out {out}", "").replace("{out}", "output")
        if _skip():
            return (f'!!! note "Not run in this build"\n    `python {shown}` runs '
                    "when the site is built without TDSTAR_DOCS_EXAMPLES=skip.\n")
        stdout, figures, elapsed = _RUNS[command]
        here = posixpath.dirname(page.file.src_uri)
        lines = [f"Output of `python {shown}`, run when this site was built "
                 f"({elapsed:.0f} s on the build machine):", ""]
        if stdout.strip():
            lines += ["```text", stdout.rstrip(), "```", ""]
        for uri in figures:
            rel = posixpath.relpath(uri, here)
            lines += [f"![{posixpath.basename(uri)}]({rel})", ""]
        return "\n".join(lines)

    return MARKER.sub(replace, markdown)
