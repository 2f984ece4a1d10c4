"""Finding and reading a mission: the built-in missions (the ``.toml`` files of this package) by name, or
a file by path."""

from __future__ import annotations

import tomllib
from importlib import resources
from pathlib import Path

from dualnav.missions.errors import MissionError
from dualnav.missions.mission import Mission
from dualnav.missions.parsing import parse_mission

__all__ = ["builtin_missions", "load_mission"]


def builtin_missions() -> dict[str, str]:
    """Built-in mission names and their package resource file names."""
    names = {}
    for entry in resources.files("dualnav.missions").iterdir():
        if entry.name.endswith(".toml"):
            names[entry.name[: -len(".toml")]] = entry.name
    return dict(sorted(names.items()))


def load_mission(spec: str | Path | None = None) -> Mission:
    """Load a mission by built-in name (``"detour"``, ``"jacksboro"``) or from a ``.toml`` path.

    ``None`` gives the default mission (``detour``).
    """
    spec = "detour" if spec is None else spec
    builtin = builtin_missions()
    if isinstance(spec, str) and spec in builtin:
        text = resources.files("dualnav.missions").joinpath(builtin[spec]).read_text(encoding="utf-8")
        source = f"builtin:{spec}"
    else:
        path = Path(spec)
        if not path.exists():
            raise MissionError(f"{path}: no such mission file (built-in missions: {', '.join(builtin)})")
        if path.is_dir():
            raise MissionError(f"{path}: is a directory, not a mission file")
        try:
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise MissionError(f"{path}: cannot read ({exc})") from None
        source = str(path)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise MissionError(f"{source}: not valid TOML ({exc})") from None
    return parse_mission(data, source)
