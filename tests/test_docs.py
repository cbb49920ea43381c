"""The documentation holds together: a short README, links that lead somewhere, every page in the
site. (CI also builds the site with ``sphinx-build -W``, which checks the same links and more.)"""

from __future__ import annotations

import re

import pytest
from conftest import DOC_FILES, ROOT

LINK = re.compile(r"\]\(([^)\s]+)\)")


def _slug(heading: str) -> str:
    """GitHub's anchor of a heading (myst's ``myst_heading_anchors`` makes the same)."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower().replace("`", ""))
    return text.replace(" ", "-")


def _anchors(path) -> set[str]:
    out, fence = set(), False
    for line in path.read_text().splitlines():
        if line.startswith("```"):
            fence = not fence
        elif not fence and (m := re.match(r"#{1,6} (.+)", line)):
            out.add(_slug(m.group(1)))
    return out


def test_the_readme_is_a_front_page():
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= 350, f"README.md has {len(lines)} lines; move detail to docs/"
    text = "\n".join(lines)
    for needed in ("## Quick start", "OFDR_COMPILE=foreground python -m pytest", "pip install '.[fast]'",
                   "## Command line", "## Library", "## Options", "## Results", "## Limitations",
                   "![", "docs/limitations.md"):
        assert needed in text, needed


@pytest.mark.parametrize("page", DOC_FILES, ids=lambda p: p.name)
def test_every_relative_link_leads_to_a_file_and_heading(page):
    text = re.sub(r"```.*?```", "", page.read_text(), flags=re.S)
    for target in LINK.findall(text):
        if re.match(r"[a-z]+:", target):
            continue  # http(s), mailto: not checked offline
        file, _, anchor = target.partition("#")
        dest = (page.parent / file).resolve() if file else page
        assert dest.exists(), f"{page.name}: link to {target} leads nowhere"
        if anchor and dest.suffix == ".md":
            assert anchor in _anchors(dest), f"{page.name}: {target}: no such heading in {dest.name}"


def test_every_page_is_in_the_site():
    index = (ROOT / "docs" / "index.md").read_text()
    listed = set(re.findall(r"^([a-z][\w-]*)$", index, flags=re.M))
    pages = {p.stem for p in (ROOT / "docs").glob("*.md")} - {"index"}
    assert pages <= listed, f"pages missing from docs/index.md's toctrees: {sorted(pages - listed)}"


def test_the_slug_is_githubs():
    assert _slug("The union bound: the paper's guarantee without waste") == \
        "the-union-bound-the-papers-guarantee-without-waste"
    assert _slug("Closed loop: `ofdr run`") == "closed-loop-ofdr-run"
    assert _slug("Start-up and first use") == "start-up-and-first-use"


def test_every_public_name_is_in_the_api_reference():
    """Each name of ``ofdr.__all__`` has an entry in docs/api.md (under its own name or the module
    that defines it), so the generated reference covers the public API."""
    import types

    import ofdr

    api = (ROOT / "docs" / "api.md").read_text()
    missing = []
    for name in ofdr.__all__:
        if name == "__version__":
            continue
        obj = getattr(ofdr, name)
        where = {f"ofdr.{name}"}
        if isinstance(obj, types.ModuleType):
            where.add(obj.__name__)
        elif hasattr(obj, "__qualname__"):
            where.add(f"{obj.__module__}.{obj.__qualname__}")
        if not any(f":: {w}" in api or f":: {w}." in api for w in where):
            missing.append(name)
    assert not missing, f"not in docs/api.md: {missing}"
