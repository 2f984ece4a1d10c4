"""Ipopt's side of a policy's solve: the options that bound a solve (wall time or iterations) and the
fallback cause of an unsuccessful ``return_status``. Shared by the MPC policies (:mod:`dualnav.companion.mpc_lq`,
:mod:`dualnav.companion.mpc_fisher`)."""

from __future__ import annotations

__all__ = ["ipopt_budget_options", "ipopt_failure_cause"]

#: Ipopt return statuses by fallback cause (:data:`dualnav.link.diagnostics.FALLBACK_CAUSES`); any other
#: unsuccessful status is a ``solver_error``.
_IPOPT_CAUSES = {
    "Maximum_Iterations_Exceeded": "iteration_limit",
    "Maximum_WallTime_Exceeded": "deadline",
    "Maximum_CpuTime_Exceeded": "deadline",
    "Infeasible_Problem_Detected": "infeasible",
    "Restoration_Failed": "infeasible",
    "Not_Enough_Degrees_Of_Freedom": "infeasible",
}


def ipopt_budget_options(solve_budget: str, solve_deadline_s: float, reserve_s: float = 0.0) -> dict:
    """Ipopt options of a solve budget (``policy.solve_budget``, resolved).

    ``"wall"``: ``max_wall_time = max(D - r, D/2)`` with ``D`` the deadline and ``r`` = ``reserve_s`` the
    policy's own work around the solve (drawing the scenarios, recomputing the field's window), so that the
    whole step, and with it the tick's setpoint (the plan's, or ``α(x̂)`` when Ipopt stops at its wall
    time), is done within ``D`` of wall-clock time from the tick. ``"iterations"`` leaves only ``max_iter``
    (set by the caller), so that the solution does not depend on how busy the machine is (lockstep)."""
    if solve_budget == "wall":
        deadline = float(solve_deadline_s)
        return {"ipopt.max_wall_time": max(deadline - float(reserve_s), 0.5 * deadline)}
    if solve_budget == "iterations":
        return {}
    raise ValueError(f"solve_budget: must be 'wall' or 'iterations' (got {solve_budget!r})")


def ipopt_failure_cause(status: str) -> str:
    """The fallback cause of an unsuccessful Ipopt ``return_status`` (``solver_error`` if unknown)."""
    return _IPOPT_CAUSES.get(status, "solver_error")
