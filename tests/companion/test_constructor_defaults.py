"""One default per setting, defined once in the mission schema: every constructor the factories build from a
mission (``companion/policy.py``, ``service.py``, ``estimator.py``) either has no default for a setting the factory
passes, or has the schema's."""

import ast
import dataclasses
import importlib
import inspect
from pathlib import Path

import pytest

from dualnav.missions import schema

ROOT = Path(__file__).resolve().parents[2]
FACTORY_FILES = ("companion/policy.py", "companion/service.py", "companion/estimator.py")
#: Keywords a factory derives from the mission rather than copying a setting, whose constructor default
#: means something no mission says (so it is not a schema default): why.
OWN_DEFAULTS = {
    ("ParticleFilter", "n_acquisition"): "None: no acquisition phase; the service passes "
                                         "max(n_particles_acquisition, n_particles)",
    ("FisherDriftMpc", "seek_set"): "None: no seek set; fisher-drift's factory builds it from the map",
    ("LocalisationGate", "growth_m2_s"): "0: the 2σ does not grow; the service derives it from the plant noise",
    ("LocalisationGate", "margin_within_s"): "inf: no return margin; derived from the seek radius",
    ("LocalisationGate", "time_limit_s"): "inf: a gate with no mission has no return deadline",
    ("StreamClock", "rate"): "None: lockstep; derived from [sim] mode and realtime_factor",
    ("Estimator", "clock_rate"): "None: no bound on the vehicle clock's rate; derived from [sim] mode",
    ("Estimator", "checkpoint"): "None: a fresh filter; the service's checkpoint file, not a mission setting",
    ("Estimator", "resuming"): "False: a fresh start; the command line's --resume, not a mission setting",
    ("Estimator", "notify"): "None: no STATUSTEXT; the service's link, not a mission setting",
    ("ControlTicker", "wait_s"): "the service's own wait for late readings, not a mission setting",
}


def schema_fields() -> dict[str, list[tuple[type, dataclasses.Field]]]:
    """Every field of the schema's dataclasses, by name."""
    found: dict[str, list] = {}
    for cls in vars(schema).values():
        if isinstance(cls, type) and dataclasses.is_dataclass(cls) and cls.__module__ == schema.__name__:
            for fld in dataclasses.fields(cls):
                found.setdefault(fld.name, []).append((cls, fld))
    return found


def constructor_calls():
    """``(file, class, keyword, value node)`` for every keyword of every project-class call in the factory files."""
    for name in FACTORY_FILES:
        tree = ast.parse((ROOT / name).read_text())
        imported = {alias.asname or alias.name: node.module for node in ast.walk(tree)
                    if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("dualnav.")
                    for alias in node.names}
        for node in ast.walk(tree):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in imported:
                cls = getattr(importlib.import_module(imported[node.func.id]), node.func.id)
                if isinstance(cls, type) and not dataclasses.is_dataclass(cls):
                    for keyword in node.keywords:
                        if keyword.arg is not None:
                            yield name, cls, keyword.arg, keyword.value


CALLS = list(constructor_calls())


def parameter(cls: type, keyword: str) -> inspect.Parameter:
    """The constructor parameter ``keyword`` of ``cls``, or of the first base that takes it (``**settings``
    passed on to ``super().__init__``)."""
    for klass in cls.__mro__:
        parameters = inspect.signature(klass.__init__).parameters
        if keyword in parameters:
            return parameters[keyword]
    raise AssertionError(f"{cls.__name__} takes no {keyword!r}")


def test_the_factories_are_found():
    classes = {cls.__name__ for _, cls, _, _ in CALLS}
    assert {"ParticleFilter", "LqMpc", "FisherDriftMpc", "FisherDistanceMpc", "LocalisationGate"} <= classes, classes


@pytest.mark.parametrize("source, cls, keyword, value", CALLS,
                         ids=[f"{cls.__name__}.{keyword}" for _, cls, keyword, _ in CALLS])
def test_a_constructor_default_is_the_schemas_or_absent(source, cls, keyword, value):
    default = parameter(cls, keyword).default
    if default is inspect.Parameter.empty:
        return
    if (cls.__name__, keyword) in OWN_DEFAULTS:
        return
    assert isinstance(value, ast.Attribute), (
        f"{source}: {cls.__name__}({keyword}=...) derives the value but the constructor has its own default "
        f"{default!r}: remove it, or say in OWN_DEFAULTS why it is not a mission setting")
    candidates = schema_fields().get(value.attr, [])
    assert len(candidates) == 1, f"{source}: {keyword}=...{value.attr}: not one schema field ({candidates})"
    owner, fld = candidates[0]
    assert default == fld.default, (
        f"{cls.__name__}({keyword}={default!r}) but {owner.__name__}.{fld.name} = {fld.default!r}")
