"""What every control policy returns (:class:`PolicyResult`) and the interface it implements (:class:`Policy`).

Kept apart from the registry in :mod:`dualnav.companion.policy`, which builds the MPC policies, so that the MPC
modules can return a :class:`PolicyResult` without importing the registry that imports them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from dualnav.companion.localisation import Localisation
from dualnav.companion.particle_filter import Posterior

__all__ = ["PolicyResult", "Policy"]


@dataclass(frozen=True)
class PolicyResult:
    """What a policy decided for one control period.

    u_ned: (3,) acceleration in m/s², ``||u|| <= U_max``; mode: one of :data:`dualnav.link.diagnostics.MODE_CODES`;
    success: the policy produced its intended control (False means the caller should fall back);
    status: solver or policy status text; iterations: solver iterations (0 for feedback laws);
    solve_time_s: wall time spent in ``step``; cause: when ``success`` is False, why (a key of
    :data:`dualnav.link.diagnostics.FALLBACK_CAUSES`).
    """

    u_ned: np.ndarray
    mode: str
    success: bool = True
    status: str = "ok"
    iterations: int = 0
    solve_time_s: float = 0.0
    cause: str = ""


class Policy(Protocol):
    """The policy interface: a name and ``step(posterior, localisation=None) -> PolicyResult``."""

    name: str

    def step(self, posterior: Posterior, localisation: Localisation | None = None) -> PolicyResult: ...
