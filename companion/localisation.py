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
  goes on until ``σ₂ ≤ L`` even where it leaves ``C``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["horizontal_two_sigma", "Localisation", "LocalisationGate"]


def horizontal_two_sigma(cov) -> float:
    """``σ₂ = 2 sqrt(P_nn + P_ee)`` of a (6, 6) (or at least (2, 2)) state covariance, metres."""
    p = np.asarray(cov, dtype=float)
    return float(2.0 * np.sqrt(max(p[0, 0] + p[1, 1], 0.0)))


@dataclass(frozen=True)
class Localisation:
    """The gate's verdict at one control step.

    two_sigma_m: ``σ₂`` of the posterior; localised: ``σ₂ ≤ L`` now; latched: localised with
    hysteresis (set at ``σ₂ ≤ L``, cleared at ``σ₂ > L_lost``); in_target_set: the estimate is in
    ``C``; arrived: in ``C`` and localised (or in ``C`` when localisation is not required);
    seeking: the dual policy should seek information rather than make progress; relocalising:
    seeking after the filter was localised once, or with the estimate in ``C``.
    """

    two_sigma_m: float
    localised: bool
    latched: bool
    in_target_set: bool
    arrived: bool
    seeking: bool
    relocalising: bool = False


class LocalisationGate:
    """Hysteresis on ``σ₂`` (module docstring): ``state = gate.update(cov, in_target_set)``.

    Args:
        two_sigma_m: ``L``, the localisation bound (m).
        lost_two_sigma_m: ``L_lost >= L``, above which a localised filter counts as lost again.
        required: arrival needs localisation (False: arriving is entering ``C``, as in the paper).
    """

    def __init__(self, two_sigma_m: float, lost_two_sigma_m: float, required: bool = True):
        if not (np.isfinite(two_sigma_m) and two_sigma_m > 0):
            raise ValueError(f"two_sigma_m: must be a positive number (got {two_sigma_m})")
        if not (np.isfinite(lost_two_sigma_m) and lost_two_sigma_m >= two_sigma_m):
            raise ValueError(f"lost_two_sigma_m: must be >= two_sigma_m = {two_sigma_m} (got {lost_two_sigma_m})")
        self.two_sigma_m = float(two_sigma_m)
        self.lost_two_sigma_m = float(lost_two_sigma_m)
        self.required = bool(required)
        self.latched = False
        self.ever_localised = False

    def update(self, cov, in_target_set: bool) -> Localisation:
        """The verdict for a posterior of covariance ``cov`` whose mean is (or is not) in ``C``."""
        sigma2 = horizontal_two_sigma(cov)
        localised = sigma2 <= self.two_sigma_m
        if localised:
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
        seeking = not self.latched
        arrived = in_c and (localised or not self.required)
        relocalising = seeking and (in_c or self.ever_localised)
        return Localisation(sigma2, localised, self.latched, in_c, arrived, seeking, relocalising)
