"""The dashboard's files: self-contained (no CDN, no runtime download), every module and asset it
references exists and is installed as package data."""

from __future__ import annotations

import fnmatch
import re
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
WEB = REPO / "web"
SHIPPED = [p for p in WEB.rglob("*") if p.is_file() and "__pycache__" not in p.parts]
TEXT = [p for p in SHIPPED if p.suffix in {".html", ".js", ".css", ".svg"}]

# Any absolute URL is a download at run time, except loopback and XML namespace identifiers.
URL = re.compile(r"""(?:https?:)?//[A-Za-z0-9.-]+\.[A-Za-z]{2,}[^\s"'`)]*""")
ALLOWED_URL = re.compile(r"^(?:https?:)?//(?:127\.0\.0\.1|localhost|www\.w3\.org/)")


def test_web_has_the_page_and_its_modules() -> None:
    names = {p.name for p in SHIPPED}
    assert {"index.html", "app.js", "style.css", "__init__.py"} <= names


@pytest.mark.parametrize("path", TEXT, ids=lambda p: p.name)
def test_no_external_resources(path: Path) -> None:
    text = path.read_text(encoding="utf-8")
    hits = [u for u in URL.findall(text) if not ALLOWED_URL.match(u)]
    assert not hits, f"{path.name} references the network: {hits}"


def test_every_import_resolves() -> None:
    for js in WEB.glob("*.js"):
        for spec in re.findall(
            r"""^\s*import\s[^;]*?from\s+["']([^"']+)["']""", js.read_text(), re.M
        ):
            assert spec.startswith("./"), f"{js.name}: bare import {spec!r} needs a bundler"
            assert (js.parent / spec).is_file(), f"{js.name} imports missing {spec}"


def test_index_references_exist() -> None:
    html = (WEB / "index.html").read_text()
    refs = re.findall(r"""(?:src|href)=["']([^"'#]+)["']""", html)
    assert "app.js" in refs and "style.css" in refs
    for ref in refs:
        assert (WEB / ref).is_file(), f"index.html references missing {ref}"


def test_ids_used_by_scripts_exist_in_the_page() -> None:
    html = (WEB / "index.html").read_text()
    ids = set(re.findall(r'id="([^"]+)"', html))
    for js in WEB.glob("*.js"):
        for used in re.findall(r"""\$\(["']([\w-]+)["']\)""", js.read_text()):
            assert used in ids, f"{js.name} looks up #{used}, which index.html does not have"


def test_all_files_are_package_data() -> None:
    config = tomllib.loads((REPO / "pyproject.toml").read_text())
    globs = config["tool"]["setuptools"]["package-data"]["web"]
    for path in SHIPPED:
        rel = path.relative_to(WEB).as_posix()
        if path.suffix == ".py":
            continue
        matched = any(
            fnmatch.fnmatch(rel, g) if "**" not in g else rel.startswith(g.split("**")[0])
            for g in globs
        )
        assert matched, f"web/{rel} would not be installed (package-data globs {globs})"
