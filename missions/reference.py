"""The mission reference, ``docs/missions.md``, generated from the schema's dataclasses: every key with its type,
default and one-line doc (the ``doc`` of :func:`missions.schema.setting`), section by section, and the keys that
were removed or moved.

Usage::

    python -m dualnav.missions.reference > docs/missions.md
"""

from __future__ import annotations

import dataclasses
import re
import sys

from dualnav.missions.dumping import toml_value
from dualnav.missions.mission import Mission
from dualnav.missions.retired_keys import MOVED_KEYS, REMOVED_KEYS, REMOVED_VALUES
from dualnav.missions.schema import (POLICY_TABLES, SECTIONS, TOP_LEVEL_KEYS, ChannelFaultSpec, LinkFaultSpec,
                                     WaypointSpec)

__all__ = ["reference_markdown", "documented_tables", "type_name"]

_HEADER = """# Mission reference

Generated from the mission schema (`missions/schema.py`, `missions/mission.py`) by
`python -m dualnav.missions.reference > docs/missions.md`: edit the fields' docs there, not this file
(`tests/missions/test_reference.py` checks that the two agree).

A mission is a TOML file; every key is optional except `[map]`, `[prior]`, `[target]` and the true start.
Unknown keys and bad values are errors that name the key (`mission.toml: plant.u_max_m_s2: must be > 0
(got -1)`); `--set SECTION.KEY=VALUE` sets any key from the command line (`--set policy.fisher-drift.theta=0.25`).
"""

_TYPES = {"float": "number", "int": "integer", "str": "string", "bool": "boolean", "tuple": "list"}


def type_name(annotation: str) -> str:
    """A field's annotation as a TOML reader would say it: ``float | None`` -> ``number (optional)``."""
    optional = annotation.endswith("| None")
    base = annotation.replace("| None", "").strip()
    if base.startswith("tuple[float"):
        name = "[" + ", ".join(["number"] * base.count("float")) + "]"
    else:
        name = _TYPES.get(base, base)
    return f"{name} (optional)" if optional else name


def _default(fld: dataclasses.Field) -> str:
    if fld.default is dataclasses.MISSING:
        return ""
    if fld.default is None:
        return "none"
    return f"`{toml_value(fld.default)}`"


def _summary(cls: type) -> str:
    """The first paragraph of a dataclass's docstring, in Markdown (``x`` -> `x`)."""
    paragraph = (cls.__doc__ or "").strip().split("\n\n")[0]
    text = re.sub(r":\w+:`([^`]+)`", r"`\1`", " ".join(paragraph.split()))  # :mod:`x` -> `x`
    return re.sub(r"``([^`]+)``", r"`\1`", text)


def _escape(text: str) -> str:
    return text.replace("|", "\\|")


def documented_tables() -> list[tuple[str, type, list[dataclasses.Field]]]:
    """``(TOML table, dataclass, its documented key fields)`` in the reference's order (sub-tables after their
    section; the top-level keys first as table ``""``)."""
    top = [f for f in dataclasses.fields(Mission) if f.name in TOP_LEVEL_KEYS]
    tables: list[tuple[str, type, list[dataclasses.Field]]] = [("", Mission, top)]
    for section, cls in SECTIONS.items():
        tables.append((section, cls, [f for f in dataclasses.fields(cls)
                                      if not (isinstance(f.type, str) and f.type.endswith("Spec"))]))
        if section == "policy":
            tables += [(f"policy.{name}", sub, list(dataclasses.fields(sub)))
                       for name, (_, sub) in POLICY_TABLES.items()]
        if section == "link":
            tables.append(("link.faults", LinkFaultSpec, [f for f in dataclasses.fields(LinkFaultSpec)
                                                           if f.type != "ChannelFaultSpec"]))
            tables.append(("link.faults]`, `[link.faults.to_vehicle]`, `[link.faults.to_companion", ChannelFaultSpec,
                           list(dataclasses.fields(ChannelFaultSpec))))
    tables.append(("[waypoints]", WaypointSpec, list(dataclasses.fields(WaypointSpec))))
    return tables


def reference_markdown() -> str:
    """``docs/missions.md``."""
    lines = [_HEADER]
    for table, cls, fields in documented_tables():
        lines.append(f"## {'Top-level keys' if not table else f'`[{table}]`'}")
        lines.append("")
        if table:
            lines += [_summary(cls), ""]
        if cls is ChannelFaultSpec:
            lines += ["These keys in `[link.faults]` apply to both directions; in a direction's table, to that one.",
                      ""]
        lines += ["| key | type | default | meaning |", "|---|---|---|---|"]
        for fld in fields:
            lines.append(f"| `{fld.name}` | {type_name(str(fld.type))} | {_default(fld)} | "
                         f"{_escape(fld.metadata.get('doc', ''))} |")
        lines.append("")
    lines += ["## Removed and moved keys", "", "A mission that still sets one of these fails with a one-line error "
              "saying so.", "", "| key | what became of it |", "|---|---|"]
    lines += [f"| `{key}` | {_escape(why)} |" for key, why in {**REMOVED_KEYS, **REMOVED_VALUES}.items()]
    lines += [f"| `{key}` | moved to `{new}` |" for key, new in MOVED_KEYS.items()]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.stdout.write(reference_markdown())
