"""docs/missions.md is generated from the schema: every key documented, and the file up to date."""

import dataclasses
import tomllib
from pathlib import Path

from dualnav.missions import dump_mission, load_mission, with_fault_settings
from dualnav.missions import schema
from dualnav.missions.reference import documented_tables, reference_markdown

DOCS = Path(__file__).resolve().parents[2] / "docs" / "missions.md"


def test_every_key_has_a_one_line_doc():
    undocumented = [f"{table or '<top>'}.{fld.name}" for table, _, fields in documented_tables() for fld in fields
                    if not fld.metadata.get("doc", "").strip() or "\n" in fld.metadata["doc"]]
    assert not undocumented, undocumented


def test_every_schema_dataclass_is_in_the_reference():
    listed = {cls for _, cls, _ in documented_tables()}
    classes = {cls for cls in vars(schema).values()
               if isinstance(cls, type) and dataclasses.is_dataclass(cls) and cls.__module__ == schema.__name__}
    assert classes <= listed, classes - listed


def leaf_keys(table: dict, prefix: str = "") -> set[str]:
    keys = set()
    for key, value in table.items():
        if isinstance(value, dict):
            keys |= leaf_keys(value, f"{prefix}{key}.")
        elif isinstance(value, list) and value and isinstance(value[0], dict):
            for item in value:
                keys |= leaf_keys(item, f"{prefix}{key}.")
        else:
            keys.add(f"{prefix}{key}")
    return keys


def test_every_key_a_written_mission_holds_is_in_the_reference():
    """The keys of a mission written with faults and waypoints (``map.file`` and ``map.name`` both come from
    the schema) each have a row in their table's section."""
    mission = with_fault_settings(load_mission("detour"), ["loss_pct=1", "to_vehicle.latency_ms=5"])
    mission = mission.with_overrides(waypoints=(schema.WaypointSpec(position_ned_m=(0.0, 0.0, -100.0)),))
    text = reference_markdown()
    sections = {(f"[{table}]" if table else ""): {fld.name for fld in fields}
                for table, _, fields in documented_tables()}
    missing = []
    for key in sorted(leaf_keys(tomllib.loads(dump_mission(mission)))):
        table, _, name = key.rpartition(".")
        table = "[[waypoints]]" if table == "waypoints" else f"[{table}]" if table else ""
        if table in ("[link.faults.to_vehicle]", "[link.faults.to_companion]"):
            table = "[link.faults]`, `[link.faults.to_vehicle]`, `[link.faults.to_companion]"
        if name not in sections.get(table, set()) or f"| `{name}` |" not in text:
            missing.append(key)
    assert not missing, missing


def test_docs_missions_md_is_the_generators_output():
    assert DOCS.read_text(encoding="utf-8") == reference_markdown(), (
        "docs/missions.md is out of date: python -m dualnav.missions.reference > docs/missions.md")
