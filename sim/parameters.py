"""The vehicle's parameters, as a ground station reads and sets them (MAVLink's parameter protocol).

===================  ==========  ========================================================  ===============
name                 unit        meaning                                                   set?
===================  ==========  ========================================================  ===============
``FS_SP_TIMEOUT``    s           setpoint loss: brake and hold after this long without     0.1-60
                                 a valid setpoint (``Autopilot.setpoint_timeout_s``)
``FS_HB_TIMEOUT``    s           companion lost: hold after this long without its          0.5-300
                                 HEARTBEAT (``Autopilot.heartbeat_timeout_s``)
``FS_LAND_AFTER``    s           land this long after the companion was lost; -1: never    -1, or 0-3600
``COM_DISARM_LAND``  s           disarm this long after touching down; -1: only when told  -1, or 0-3600
``U_MAX``            m/s²        the acceleration bound                                    read-only
``DAMPING_C``        1/s         the plant's linear drag ``c``                             read-only
===================  ==========  ========================================================  ===============

Every ``PARAM_SET`` gets exactly one answer (:meth:`ParameterTable.set`): the ``PARAM_VALUE`` of the
parameter (its new value when set, its unchanged value when refused, which is how the protocol says
"not set"), or, for a name the vehicle does not have, a warning STATUSTEXT. A refusal also says why.
Values are ``MAV_PARAM_TYPE_REAL32``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

__all__ = ["Parameter", "ParameterTable", "SetResult"]


@dataclass(frozen=True)
class Parameter:
    """One parameter: ``get()``, and ``set(value)`` when writable within ``[low, high]`` (or ``value in
    also`` for a special value such as -1 = off)."""

    name: str
    get: Callable[[], float]
    set: Callable[[float], None] | None = None
    low: float = -math.inf
    high: float = math.inf
    also: tuple[float, ...] = ()

    @property
    def writable(self) -> bool:
        return self.set is not None


@dataclass(frozen=True)
class SetResult:
    """The outcome of a PARAM_SET: ``index`` (None: no such parameter), the value now in force,
    whether it changed, and ``problem`` (why not) when refused."""

    name: str
    index: int | None
    value: float
    accepted: bool
    problem: str = ""


class ParameterTable:
    """The vehicle's parameters in a fixed order (``PARAM_VALUE.param_index``)."""

    def __init__(self, parameters: list[Parameter]):
        self.parameters = list(parameters)
        self._index = {p.name: i for i, p in enumerate(self.parameters)}

    def __len__(self) -> int:
        return len(self.parameters)

    def names(self) -> list[str]:
        return [p.name for p in self.parameters]

    def index_of(self, name: str) -> int | None:
        return self._index.get(name)

    def value(self, index: int) -> float:
        return float(self.parameters[index].get())

    def lookup(self, name: str, index: int) -> int | None:
        """PARAM_REQUEST_READ: by ``index`` when it is ``>= 0`` (the protocol's rule), else by ``name``."""
        if index >= 0:
            return index if index < len(self.parameters) else None
        return self.index_of(name)

    def set(self, name: str, value: float) -> SetResult:
        """Set ``name`` to ``value`` if it is writable and the value is allowed; never raises."""
        index = self.index_of(name)
        if index is None:
            return SetResult(name, None, math.nan, False, f"no parameter {name!r}")
        p = self.parameters[index]
        current = float(p.get())
        setter = p.set
        if setter is None:  # not p.writable
            return SetResult(name, index, current, False, f"{name} is read-only")
        value = float(value)
        if not (math.isfinite(value) and (p.low <= value <= p.high or value in p.also)):
            allowed = f"{p.low:g}-{p.high:g}" + "".join(f" or {v:g}" for v in p.also)
            return SetResult(name, index, current, False, f"{name} = {value:g} refused: allowed {allowed}")
        setter(value)
        return SetResult(name, index, float(p.get()), True)
