"""Write docs/modules.md: every module of the project with the first sentence of its docstring.

    python tools/module_map.py            # rewrite docs/modules.md
    python tools/module_map.py --check    # exit 1 if docs/modules.md is not what this would write

tests/test_docs.py runs the check, so the map cannot fall behind the code.
"""

from __future__ import annotations

import argparse
import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PARTS = {
    "terrain": "maps, loaders, the smooth interpolant both sides share",
    "link": "what both sides share: the MAVLink contract, logs, signing, the plant's discretisation",
    "sim": "the vehicle: JSBSim plant, autopilot, MAVLink endpoint, flight loop, runner (dualnav-sim)",
    "companion": "the companion computer: estimator, policies, the service loop (dualnav-companion)",
    "missions": "mission files: schema, parsing, validation, built-in missions, checks before flight",
    "campaign": "Monte Carlo campaigns over many flights (dualnav-campaign)",
}


def first_sentence(path: Path) -> str:
    """The docstring's first sentence (up to the first '. ' or blank line), on one line, '|' escaped."""
    doc = ast.get_docstring(ast.parse(path.read_text(encoding="utf-8"))) or ""
    paragraph = doc.split("\n\n")[0].replace("\n", " ").strip()
    cut = paragraph.find(". ")
    sentence = paragraph if cut < 0 else paragraph[:cut + 1]
    return sentence.replace("|", "\\|") or "(no docstring)"


def module_map() -> str:
    lines = ["# Module map", "",
             "Every module of the project, with the first sentence of its docstring (written by "
             "`python tools/module_map.py`; `tests/test_docs.py` checks it is up to date). The folders install as one "
             "namespace: `companion/estimator.py` is `dualnav.companion.estimator`. `sim` and `companion` never "
             "import each other; both may import `link`, `terrain` and `missions`; `campaign` sits above them all.",
             ""]
    for part, what in PARTS.items():
        lines += [f"## {part}/: {what}", "", "| module | what it is |", "|---|---|"]
        for path in sorted((ROOT / part).glob("*.py")):
            lines.append(f"| `{part}/{path.name}` | {first_sentence(path)} |")
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true", help="only compare with docs/modules.md")
    args = parser.parse_args(argv)
    target = ROOT / "docs" / "modules.md"
    text = module_map()
    if args.check:
        if not target.exists() or target.read_text(encoding="utf-8") != text:
            sys.stderr.write("docs/modules.md is out of date: run python tools/module_map.py\n")
            return 1
        return 0
    target.write_text(text, encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
