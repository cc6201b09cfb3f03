"""The documentation site: it builds with warnings as errors, and it documents every public name.

One build (``bash scripts/docs.sh`` into a temporary folder, session-scoped) serves every test.
The build itself is the check of most things: ``nitpicky`` makes a broken reference a warning and
``-W`` a warning an error; the tutorials run during it, so a failing one fails it. The tests
below read what it produced. No list of names or pages is written here: they come from the
packages' ``__all__`` and from the files in ``docs/``.
"""
from __future__ import annotations

import importlib
import os
import pkgutil
import re
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import pytest
from sphinx.util.inventory import InventoryFile

import torchrl_cady

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"


def public_packages() -> list[str]:
    names = ["torchrl_cady"]
    for info in pkgutil.walk_packages(torchrl_cady.__path__, prefix="torchrl_cady."):
        if info.ispkg and not any(part.startswith("_") for part in info.name.split(".")):
            names.append(info.name)
    return names


def load_inventory(path: Path) -> dict[str, dict]:
    return InventoryFile.loads(path.read_bytes(), uri="").data


class _Links(HTMLParser):
    def __init__(self):
        super().__init__()
        self.hrefs: set[str] = set()

    def handle_starttag(self, tag, attrs):
        href = dict(attrs).get("href")
        if tag == "a" and href and "://" not in href:
            self.hrefs.add(href.split("#")[0])


@pytest.fixture(scope="session")
def site(tmp_path_factory) -> dict:
    out = tmp_path_factory.mktemp("docs") / "html"
    env = {**os.environ, "WANDB_MODE": "offline", "WANDB_SILENT": "true"}
    proc = subprocess.run(["bash", str(ROOT / "scripts" / "docs.sh"), str(out)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=900)
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, f"bash scripts/docs.sh failed (rc {proc.returncode}):\n{log[-6000:]}"
    return {"html": out, "log": log}


def test_builds_with_no_warning_and_no_network(site):
    sphinx_log = site["log"][site["log"].index("Running Sphinx"):]  # not pip's, should env.sh install
    assert "build succeeded" in sphinx_log
    assert "WARNING" not in sphinx_log and "ERROR" not in sphinx_log, sphinx_log[-4000:]
    loads = [line for line in site["log"].splitlines() if "loading intersphinx inventory" in line]
    assert len(loads) == 3 and all(f"from {DOCS / '_inv'}/" in line for line in loads), loads


def test_inventory_has_every_name_of_every_all(site):
    inventory = load_inventory(site["html"] / "objects.inv")
    documented = {name for role, entries in inventory.items() if role.startswith("py:") for name in entries}
    missing, count = [], 0
    for package in public_packages():
        module = importlib.import_module(package)
        assert hasattr(module, "__all__"), f"{package} has no __all__"
        for name in module.__all__:
            count += 1
            if f"{package}.{name}" not in documented:
                missing.append(f"{package}.{name}")
    assert count > 50 and not missing, f"not in objects.inv: {missing}"
    assert {p for p in public_packages()} <= inventory["py:module"].keys()


def test_index_links_every_page(site):
    parser = _Links()
    parser.feed((site["html"] / "index.html").read_text())
    pages = {p.stem for p in DOCS.glob("*.md") if p.stem != "index"}
    pages |= {f"tutorials/{p.stem}" for p in (DOCS / "tutorials_src").glob("*.py")} | {"tutorials/index"}
    pages |= {f"api/{package}" for package in public_packages()}
    missing = sorted(p for p in pages if f"{p}.html" not in parser.hrefs)
    assert not missing, f"index.html does not link {missing}"


def test_tutorials_ran_and_show_their_output(site):
    sources = sorted((DOCS / "tutorials_src").glob("*.py"))
    assert len(sources) >= 3
    for source in sources:
        html = (site["html"] / "tutorials" / f"{source.stem}.html").read_text()
        assert "sphx-glr-script-out" in html, f"{source.name} shows no output"
        assert re.search(r"Total running time of the script:.*?\d+ seconds", html, re.S), source.name
    assert "sphx-glr-single-img" in (site["html"] / "tutorials" / "run_folder.html").read_text()  # the structure


def test_result_pages_keep_their_figures_and_say_how_they_were_made(site):
    index = (DOCS / "index.md").read_text()
    results = re.search(r":caption: Results\n(?::\w+:.*\n)*\n((?:[\w/]+\n)+)```", index).group(1).split()
    assert len(results) >= 7
    for page in results:
        text = (DOCS / f"{page}.md").read_text()
        assert "```" in text, f"{page}.md shows no command"
        assert re.search(r"Code version:\**\s[^\n]*(\n[^\n]+)*?`[0-9a-f]{7,40}`", text), f"{page}.md does not say its code version"
        html = (site["html"] / f"{page}.html").read_text()
        for figure in re.findall(r"!\[[^\]]*\]\(([^)]+\.png)\)", text):
            name = Path(figure).name
            assert (DOCS / figure).exists(), f"{page}.md: {figure} does not exist"
            assert (site["html"] / "_images" / name).exists() and name in html, f"{page}.html lost {figure}"


def test_committed_inventories_match_the_installed_versions():
    for project in ("torch", "tensordict", "torchrl"):
        header = (DOCS / "_inv" / f"{project}.inv").read_bytes().split(b"\n")[2].decode()
        installed = importlib.import_module(project).__version__.split("+")[0]
        assert header == f"# Version: {installed}", \
            f"docs/_inv/{project}.inv is for another {project}: rerun python docs/_inv/make_inventories.py"


def test_readme_links_resolve():
    readme = (ROOT / "README.md").read_text()
    targets = re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", readme)
    assert targets, "the README links nothing"
    broken = [t for t in targets if "://" not in t and not (ROOT / t).exists()]
    assert not broken, f"README links to missing files: {broken}"
