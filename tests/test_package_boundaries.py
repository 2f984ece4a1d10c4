"""``sim`` and ``companion`` never import each other (truth reaches the companion only over MAVLink);
``campaign`` is the offline layer that may read both."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def imported_packages(package: str) -> set[tuple[str, str]]:
    found = set()
    for path in (ROOT / package).glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.Import):
                found |= {(path.name, alias.name.split(".")[0]) for alias in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                found.add((path.name, node.module.split(".")[0]))
    return found


@pytest.mark.parametrize("package, forbidden", [("sim", "companion"), ("companion", "sim"),
                                                ("terrain", "sim"), ("terrain", "companion"),
                                                ("missions", "sim"), ("missions", "companion"),
                                                ("link", "sim"), ("link", "companion")])
def test_package_does_not_import(package, forbidden):
    offenders = sorted(name for name, module in imported_packages(package) if module == forbidden)
    assert not offenders, f"{package} imports {forbidden} in {offenders}"


def test_sim_reaches_campaign_only_from_its_command_line():
    users = sorted(name for name, module in imported_packages("sim") if module == "campaign")
    assert users == ["cli.py"]
