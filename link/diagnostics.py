"""The companion's NAMED_VALUE_FLOAT diagnostics: the codes both sides read the same way.

The companion publishes, every control period, a ``mode`` (what it applied), and on a step that fell
back to ``α(x̂)`` a ``fb_cause`` (why). The vehicle's flight summary counts them by name, so the two
tables live here, in the link both sides import, and nowhere else.
"""

from __future__ import annotations

__all__ = ["MODE_CODES", "FALLBACK_CAUSES", "mode_name", "fallback_cause_name"]

#: ``mode``: 0 ``α(x̂)`` (the alpha policy), 1 inside the target set, 2 an MPC solution, 3 ``α(x̂)``
#: after a failed, late or rejected solve, 4 ``α(x̂)`` because the filter is localised (fisher-drift's
#: progress phase), 5 ``α(x̂)`` after the return deadline (fisher-drift stopped seeking to reach the target
#: before the time limit, :mod:`companion.localisation`), 6 standing by: the vehicle is in a mode a ground
#: station chose (Hold, Return, Land), so the companion estimates but does not fly (:mod:`companion.offboard`).
MODE_CODES = {"alpha": 0.0, "inside_target": 1.0, "mpc": 2.0, "fallback": 3.0, "localised": 4.0, "returning": 5.0,
              "standby": 6.0}

#: ``fb_cause``: why a step fell back to ``α(x̂)``.
#:
#: - ``iteration_limit``: Ipopt stopped at ``max_iter``;
#: - ``deadline``: the solve ran past ``policy.solve_deadline_s`` of wall time (Ipopt's
#:   ``max_wall_time``, or measured by the service);
#: - ``infeasible``: Ipopt declared the problem (locally) infeasible or its restoration failed;
#: - ``drift_check``: the solution's ``u0`` violates the drift constraint checked again in numpy;
#: - ``bound``: ``u0`` is not finite or exceeds ``U_max``;
#: - ``solver_error``: the solver raised or returned any other status.
FALLBACK_CAUSES = {"iteration_limit": 1.0, "deadline": 2.0, "infeasible": 3.0, "drift_check": 4.0, "bound": 5.0,
                   "solver_error": 6.0}


def _name_of(table: dict[str, float], code: float) -> str:
    for name, value in table.items():
        if value == code:
            return name
    return f"unknown ({code:g})"


def mode_name(code: float) -> str:
    """The :data:`MODE_CODES` name of a published ``mode`` value."""
    return _name_of(MODE_CODES, code)


def fallback_cause_name(code: float) -> str:
    """The :data:`FALLBACK_CAUSES` name of a published ``fb_cause`` value."""
    return _name_of(FALLBACK_CAUSES, code)
