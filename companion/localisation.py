r"""Is the filter localised? The arrival criterion and the switch between seeking and progress.

The flight may end "arrived" only when the estimate is in the target set ``C`` *and* the filter
knows where it is. "Knows" is measured on the posterior's horizontal covariance ``P_h``:

.. math::  σ_{2}(P) = 2 \sqrt{P_{nn} + P_{ee}} \;\le\; L,

the same 2-sigma bound that ``errors.png`` draws and ``summary.json`` reports
(``final_filter_2sigma_m``); ``L = target.localised_2sigma_m`` (50 m by default: a consistent
filter with ``σ₂ = 50 m`` has a per-axis standard deviation of 17.7 m, and its horizontal error is
under 50 m with probability ``1 - exp(-4) ≈ 0.98``).

The dual policy also uses the verdict to decide between *seeking* information and *progress*
(:class:`LocalisationGate`), with hysteresis so that one noisy covariance does not flip it:

- the filter becomes *localised* when ``σ₂ ≤ L``, and stays so until ``σ₂ > L_lost``
  (``target.relocalise_2sigma_m``, 100 m by default: flying over flat ground the position
  uncertainty grows like a random walk, ``σ² ≈ σ₀² + σ_p² t/Δ`` per axis, so this is minutes);
- the policy *seeks* unless the filter is localised; and inside ``C`` with ``σ₂ > L`` the latch
  is released (arriving needs ``σ₂ ≤ L`` there, and waiting would not shrink it), so the search
  goes on until ``σ₂ ≤ L`` even where it leaves ``C``;
- *return margin*: the way back to ``C`` may be over flat ground, where ``σ₂²`` grows at
  ``g = 8 σ_p² / Δ`` (two axes, ``σ₂² = 4 (P_nn + P_ee)``, ``σ_p²`` of process noise per axis and period;
  measured over flat ground on detour and lake-front: 7.8-9.1 m²/s median against the model's 8). So
  the latch is set only at ``σ₂² ≤ L² - g t_go`` (``t_go`` the time to the target, passed by the
  service) where ``t_go`` is within ``margin_within_s`` (the dual policy's seek set: there it
  re-localises for the last time) and the bound is at least ``L²/4``; farther out the latch is set at
  ``L`` (the filter will re-localise near the target if it must: measured on detour, a margin
  applied 4.5 km out, 25 m there, kept the vehicle seeking at the drift's pace and cost 100-250 s).
  Without it a vehicle that re-localised 1.2 km from the target arrived at ``σ₂`` 52-60 m, six
  times over (detour seed 6, 1100 s);
- *return deadline*: a flight has an end (the mission's ``time_limit_s``: battery, airspace, a
  campaign's budget). The search stops, for good, once the time left is what the way back takes,
  ``t ≥ T_limit - t_go - t_reserve`` (``t_reserve`` = ``target.return_reserve_s``, to settle in ``C``):
  the vehicle then flies to the target with the fix it has, and holds there until the time limit
  (arriving, still, only if localised). The deadline is armed only if it has not passed at the first
  verdict: a flight too short to reach the target at all (a 90 s smoke test 6 km out) keeps its dual
  behaviour instead of flying ``α`` from the start. Without it a vehicle that found no terrain good enough on
  a 2 km grid ended 1500 s flights seeking 6 km from the target (lake-ridge-west).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dualnav.missions.schema import TargetSpec

__all__ = ["horizontal_two_sigma", "flat_ground_growth_m2_s", "time_to_go_s", "Localisation", "LocalisationGate"]


def horizontal_two_sigma(cov) -> float:
    """``σ₂ = 2 sqrt(P_nn + P_ee)`` of a (6, 6) (or at least (2, 2)) state covariance, metres."""
    p = np.asarray(cov, dtype=float)
    return float(2.0 * np.sqrt(max(p[0, 0] + p[1, 1], 0.0)))


def flat_ground_growth_m2_s(sigma_p_m: float, period_s: float) -> float:
    """``g = 8 σ_p² / Δ``: the growth rate of ``σ₂² = 4 (P_nn + P_ee)`` with no information (m²/s)."""
    return 8.0 * float(sigma_p_m) ** 2 / float(period_s)


def time_to_go_s(distance_m: float, u_max: float, damping_c: float) -> float:
    """``d c / U_max + 1 / c``: the time to fly ``distance_m`` at the top speed ``U_max / c`` from rest
    (the ``1 / c`` is the speed's time constant)."""
    return float(distance_m) * float(damping_c) / float(u_max) + 1.0 / float(damping_c)


@dataclass(frozen=True)
class Localisation:
    """The gate's verdict at one control step.

    two_sigma_m: ``σ₂`` of the posterior; localised: ``σ₂ ≤ L`` now; latched: localised with
    hysteresis (set at ``σ₂ ≤ L``, cleared at ``σ₂ > L_lost``); in_target_set: the estimate is in
    ``C``; arrived: in ``C`` and localised (or in ``C`` when localisation is not required);
    seeking: the dual policy should seek information rather than make progress; relocalising:
    seeking after the filter was localised once, or with the estimate in ``C``; returning: the return
    deadline has passed (no more seeking).
    """

    two_sigma_m: float
    localised: bool
    latched: bool
    in_target_set: bool
    arrived: bool
    seeking: bool
    relocalising: bool = False
    returning: bool = False


class LocalisationGate:
    """Hysteresis on ``σ₂`` (module docstring): ``state = gate.update(cov, in_target_set)``.

    Args:
        two_sigma_m: ``L``, the localisation bound (m).
        lost_two_sigma_m: ``L_lost >= L``, above which a localised filter counts as lost again.
        required: arrival needs localisation (False: arriving is entering ``C``, as in the paper).
        growth_m2_s: ``g``, the growth of ``σ₂²`` over flat ground (m²/s; 0: no return margin).
        margin_within_s: the margin applies only up to this time to go (s).
        time_limit_s: ``T_limit``, the flight's end (s; inf: no return deadline).
        return_reserve_s: ``t_reserve``, the return deadline's reserve (s).
    """

    def __init__(self, two_sigma_m: float, lost_two_sigma_m: float, required: bool = TargetSpec.require_localised,
                 growth_m2_s: float = 0.0, margin_within_s: float = float("inf"),
                 time_limit_s: float = float("inf"), return_reserve_s: float = TargetSpec.return_reserve_s):
        if not return_reserve_s >= 0:
            raise ValueError(f"return_reserve_s: must be >= 0 (got {return_reserve_s})")
        self.time_limit_s = float(time_limit_s)
        self.return_reserve_s = float(return_reserve_s)
        self.returning = False
        self._deadline_armed: bool | None = None
        if not (np.isfinite(growth_m2_s) and growth_m2_s >= 0):
            raise ValueError(f"growth_m2_s: must be >= 0 (got {growth_m2_s})")
        self.growth_m2_s = float(growth_m2_s)
        self.margin_within_s = float(margin_within_s)
        if not (np.isfinite(two_sigma_m) and two_sigma_m > 0):
            raise ValueError(f"two_sigma_m: must be a positive number (got {two_sigma_m})")
        if not (np.isfinite(lost_two_sigma_m) and lost_two_sigma_m >= two_sigma_m):
            raise ValueError(f"lost_two_sigma_m: must be >= two_sigma_m = {two_sigma_m} (got {lost_two_sigma_m})")
        self.two_sigma_m = float(two_sigma_m)
        self.lost_two_sigma_m = float(lost_two_sigma_m)
        self.required = bool(required)
        self.latched = False
        self.ever_localised = False

    def latch_bound_m(self, time_to_go_s: float) -> float:
        """The ``σ₂`` at which the latch is set ``time_to_go_s`` from the target (the return margin)."""
        to_go = max(float(time_to_go_s), 0.0)
        margin = self.two_sigma_m**2 - self.growth_m2_s * to_go
        if to_go > self.margin_within_s or margin < 0.25 * self.two_sigma_m**2:
            return self.two_sigma_m
        return float(np.sqrt(margin))

    def return_due(self, time_s: float, time_to_go_s: float) -> bool:
        """``t ≥ T_limit - t_go - t_reserve``: the time left is what the way back takes."""
        return float(time_s) >= self.time_limit_s - max(float(time_to_go_s), 0.0) - self.return_reserve_s

    def update(self, cov, in_target_set: bool, time_to_go_s: float = 0.0, time_s: float = 0.0) -> Localisation:
        """The verdict for a posterior of covariance ``cov`` whose mean is (or is not) in ``C``,
        ``time_to_go_s`` from the target, at flight time ``time_s``."""
        sigma2 = horizontal_two_sigma(cov)
        if self._deadline_armed is None:  # armed only if the flight starts with time to spare
            self._deadline_armed = not self.return_due(time_s, time_to_go_s)
        if self._deadline_armed and not self.returning and self.return_due(time_s, time_to_go_s):
            self.returning = True
        localised = sigma2 <= self.two_sigma_m
        if sigma2 <= self.latch_bound_m(time_to_go_s):
            self.latched = True
            self.ever_localised = True
        elif not sigma2 <= self.lost_two_sigma_m:  # also clears on NaN
            self.latched = False
        in_c = bool(in_target_set)
        if in_c and not localised:
            # Arrived unlocalised: seek until localised again, even once the search leaves C (else alpha,
            # still latched, flies back into C at once, and the two alternate at C's edge: measured on
            # lake-ridge-west, 600 s of it while 2σ grew from 61 to 100 m).
            self.latched = False
        seeking = not self.latched and not self.returning
        arrived = in_c and (localised or not self.required)
        relocalising = seeking and (in_c or self.ever_localised)
        return Localisation(sigma2, localised, self.latched, in_c, arrived, seeking, relocalising, self.returning)
