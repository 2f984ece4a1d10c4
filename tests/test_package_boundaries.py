"""``sim`` and ``companion`` never import each other (truth reaches the companion only over MAVLink);
``campaign`` is the offline layer that may read both."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def part(module: str) -> str:
    """The project part a module belongs to: ``dualnav.sim.runner`` -> ``sim``; other modules their top name."""
    names = module.split(".")
    return names[1] if names[0] == "dualnav" and len(names) > 1 else names[0]


def imported_packages(package: str) -> set[tuple[str, str]]:
    found = set()
    for path in (ROOT / package).glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.Import):
                found |= {(path.name, part(alias.name)) for alias in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                found.add((path.name, part(node.module)))
    return found


@pytest.mark.parametrize("package, forbidden", [("sim", "companion"), ("companion", "sim"),
                                                ("terrain", "sim"), ("terrain", "companion"),
                                                ("missions", "sim"), ("missions", "companion"),
                                                ("link", "sim"), ("link", "companion")])
def test_package_does_not_import(package, forbidden):
    offenders = sorted(name for name, module in imported_packages(package) if module == forbidden)
    assert not offenders, f"{package} imports {forbidden} in {offenders}"


def test_sim_does_not_import_campaign():
    """Campaigns run ``dualnav-sim fly`` processes (``dualnav-campaign``); the vehicle side knows nothing of them."""
    users = sorted(name for name, module in imported_packages("sim") if module == "campaign")
    assert not users, f"sim imports campaign in {users}"


def test_every_import_of_a_project_part_is_through_the_dualnav_namespace():
    """``import sim`` would find the source folder only from the checkout's root, never once installed."""
    parts = {"sim", "companion", "terrain", "missions", "link", "campaign"}
    offenders = []
    for path in [*ROOT.glob("*/*.py"), *ROOT.glob("tests/*/*.py"), *ROOT.glob("tests/*.py")]:
        if ".egg-info" in str(path):
            continue
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            names = ([alias.name for alias in node.names] if isinstance(node, ast.Import) else
                     [node.module] if isinstance(node, ast.ImportFrom) and node.module and node.level == 0 else [])
            offenders += [f"{path.relative_to(ROOT)}: {n}" for n in names if n.split(".")[0] in parts]
    assert not offenders, offenders


def module_imports() -> dict[str, set[str]]:
    """The project's modules (``dualnav.sim.runner``, ...) and the project modules each imports, at any depth of
    the file (function-level imports included: a cycle hidden in a function is still a cycle)."""
    modules = {}
    for package in ("sim", "companion", "terrain", "missions", "link", "campaign"):
        for path in (ROOT / package).glob("*.py"):
            modules[f"dualnav.{package}" + ("" if path.stem == "__init__" else f".{path.stem}")] = path
    graph = {}
    for name, path in modules.items():
        targets = set()
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                targets |= {f"{node.module}.{alias.name}" if f"{node.module}.{alias.name}" in modules else node.module
                            for alias in node.names}
            elif isinstance(node, ast.Import):
                targets |= {alias.name for alias in node.names}
        graph[name] = {target for target in targets if target in modules and target != name}
    return graph


def test_no_import_cycles():
    graph = module_imports()
    cycles, state = [], {}

    def visit(module, stack):
        state[module] = "open"
        for target in sorted(graph[module]):
            if state.get(target) == "open":
                cycles.append(" -> ".join(stack[stack.index(target):] + [target]))
            elif target not in state:
                visit(target, stack + [target])
        state[module] = "done"

    for module in sorted(graph):
        if module not in state:
            visit(module, [module])
    assert len(graph) > 60 and not cycles, cycles
