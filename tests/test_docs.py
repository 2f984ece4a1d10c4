"""The README and ``docs/`` stand on their own and stay true to the tree.

- every relative link in ``README.md`` and ``docs/**/*.md`` points to a file or folder that exists
  (and, for ``page.md#anchor``, to a heading of that page, as GitHub slugs it);
- every module path they name (``companion/drift.py``, ``dualnav.companion.drift``) exists;
- no ``.py`` file and no page cites the design document that is not in the repository (the
  mathematics is ``docs/design.md``) or a folder outside it;
- the README stays short (at most 200 lines).
"""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("sim", "companion", "terrain", "missions", "link", "campaign")
#: Pages another branch generates (``docs/missions.md``, from the mission dataclasses): a link to one
#: may precede it. Remove an entry once the page is in the tree.
PENDING: set[str] = set()  # docs/missions.md is generated now (missions/reference.py)
README_MAX_LINES = 200

#: Citations of documents outside the repository (built by concatenation so that this file does not
#: match itself).
_DESIGN = "DES" + "IGN"
FORBIDDEN = [re.compile(rf"\b{_DESIGN}\b"), re.compile(re.escape(".." + "/shared"))]

LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
FENCE = re.compile(r"^(```|~~~).*?^\1", re.S | re.M)
CODE_SPAN = re.compile(r"`[^`\n]*`")
_PACKAGES = "|".join(PACKAGES)
FILE_PATH = re.compile(rf"(?<![\w./-])((?:{_PACKAGES}|tests|benchmarks|examples)/[\w/.-]*\w\."
                       r"(?:py|toml|xml|md|png|json))")
MODULE = re.compile(rf"\bdualnav\.({_PACKAGES})(?:\.([a-z_][a-z0-9_]*))?")


def pages() -> list[Path]:
    return [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]


def page_id(path: Path) -> str:
    return path.relative_to(ROOT).as_posix()


def slugs(path: Path) -> set[str]:
    """GitHub's heading anchors of a Markdown page: lower case, punctuation dropped, spaces to hyphens,
    repeats numbered ``-1``, ``-2``, ..."""
    seen: dict[str, int] = {}
    found = set()
    for line in FENCE.sub("", path.read_text(encoding="utf-8")).splitlines():
        heading = re.match(r"^#{1,6}\s+(.*?)\s*#*\s*$", line)
        if not heading:
            continue
        slug = re.sub(r"[^\w\- ]", "", heading.group(1).lower()).replace(" ", "-")
        n = seen.get(slug, 0)
        seen[slug] = n + 1
        found.add(slug if n == 0 else f"{slug}-{n}")
    return found


def links(path: Path) -> list[str]:
    text = CODE_SPAN.sub("", FENCE.sub("", path.read_text(encoding="utf-8")))
    return [m.group(1) for m in LINK.finditer(text)]


def broken_links(path: Path) -> list[str]:
    """The relative links of one page whose file, folder or heading does not exist."""
    broken = []
    for target in links(path):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target):  # http:, https:, mailto:
            continue
        file_part, _, anchor = target.partition("#")
        linked = (path.parent / file_part).resolve() if file_part else path
        try:
            relative = linked.relative_to(ROOT).as_posix()
        except ValueError:
            broken.append(f"{target} (outside the repository)")
            continue
        if not linked.exists():
            if relative not in PENDING:
                broken.append(target)
            continue
        if anchor and linked.suffix == ".md" and anchor not in slugs(linked):
            broken.append(f"{target} (no such heading)")
    return broken


def missing_modules(text: str) -> list[str]:
    """File paths (``companion/drift.py``) and modules (``dualnav.companion.drift``) that do not exist."""
    missing = [p for p in FILE_PATH.findall(text) if not (ROOT / p).exists() and p not in PENDING]
    for package, module in MODULE.findall(text):
        if not (ROOT / package).is_dir():
            missing.append(f"dualnav.{package}")
        elif module and not ((ROOT / package / f"{module}.py").exists() or (ROOT / package / module).is_dir()):
            missing.append(f"dualnav.{package}.{module}")
    return missing


@pytest.mark.parametrize("path", pages(), ids=page_id)
def test_relative_links_exist(path):
    assert broken_links(path) == []


@pytest.mark.parametrize("path", pages(), ids=page_id)
def test_module_paths_exist(path):
    assert missing_modules(path.read_text(encoding="utf-8")) == []


def sources() -> list[Path]:
    found = list(pages())
    for folder in (*PACKAGES, "tests", "benchmarks", "examples"):
        found += sorted((ROOT / folder).rglob("*.py"))
    return found


def test_nothing_cites_a_document_outside_the_repository():
    citing = [f"{page_id(path)}:{n}: {line.strip()}"
              for path in sources()
              for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1)
              if any(pattern.search(line) for pattern in FORBIDDEN)]
    assert citing == []


def test_readme_is_short():
    n_lines = len((ROOT / "README.md").read_text(encoding="utf-8").splitlines())
    assert n_lines <= README_MAX_LINES


def test_the_checks_catch_what_they_claim(tmp_path):
    """The helpers above fail on a broken link, a missing heading and a module that is not there."""
    page = ROOT / "docs" / "design.md"
    assert "#plant" in "".join(f"#{s}" for s in slugs(page))
    fake = ROOT / "docs" / "_test_docs_probe.md"
    try:
        fake.write_text("[a](design.md) [b](nowhere.md) [c](design.md#no-such-heading) `[d](skipped.md)`\n",
                        encoding="utf-8")
        assert broken_links(fake) == ["nowhere.md", "design.md#no-such-heading (no such heading)"]
    finally:
        fake.unlink()
    assert missing_modules("companion/drift.py dualnav.companion.drift") == []
    assert missing_modules("companion/no_such.py and dualnav.sim.no_such") == ["companion/no_such.py",
                                                                            "dualnav.sim.no_such"]


def test_the_module_map_is_up_to_date():
    """docs/modules.md lists every module with its docstring's first sentence (python tools/module_map.py)."""
    import subprocess
    import sys

    result = subprocess.run([sys.executable, str(ROOT / "tools" / "module_map.py"), "--check"], capture_output=True,
                            text=True)
    assert result.returncode == 0, result.stderr
