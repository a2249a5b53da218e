"""The documentation site (mkdocs.yml, docs/): every public name has its API entry,
every page is in the navigation, and every example page runs a script that exists.

These read files only (no compilation); `mkdocs build --strict`, run by `.ci/run`
after the tests, checks links and renders the pages.
"""

import pathlib
import re

import tdstar


ROOT = pathlib.Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"


def _public_names():
    return {n for n in dir(tdstar) if not n.startswith("_")} - {
        "hamiltonians", "shooting", "symplectic"}  # modules: faces of the layers


def test_every_public_name_is_in_the_api_reference():
    documented = set()
    for page in (DOCS / "api").glob("*.md"):
        documented |= set(re.findall(r"^::: tdstar\.(\w+)", page.read_text(), re.M))
    missing = sorted(_public_names() - documented)
    unknown = sorted(documented - _public_names())
    assert not missing, f"public names without an entry in docs/api/: {missing}"
    assert not unknown, f"docs/api/ documents names tdstar does not export: {unknown}"


def test_every_page_is_in_the_navigation():
    nav = (ROOT / "mkdocs.yml").read_text()
    listed = set(re.findall(r":\s*([\w/.-]+\.md)\s*$", nav, re.M))
    pages = {p.relative_to(DOCS).as_posix() for p in DOCS.rglob("*.md")}
    assert pages - listed == set(), f"pages not in mkdocs.yml's nav: {pages - listed}"
    assert listed - pages == set(), f"nav entries without a page: {listed - pages}"


def test_every_example_page_runs_an_existing_script():
    for page in (DOCS / "examples").glob("*.md"):
        commands = re.findall(r"^<!-- run: (\S+)", page.read_text(), re.M)
        assert commands, f"{page.name} runs no example"
        for script in commands:
            assert (ROOT / script).is_file(), f"{page.name} runs {script}: no such file"
