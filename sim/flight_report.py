"""What a flight's logs say: estimation errors, the summary, and reading a flight folder back.

Figures of merit (docs/design.md, 'Figures of merit'):

- estimation error ``e(t) = ||p̂_ne(t) - p_ne(t)||``: the companion's published estimate (ODOMETRY)
  against the truth at the same sim time;
- the filter's own 2-sigma bound on it, ``2 sqrt(P_nn + P_ee)``;
- miss distance ``||p_ne - p*_ne||`` at the end of the flight;
- horizontal RMSE ``sqrt(mean_t e(t)²)`` over the control ticks that have an estimate.

Only what an outsider could read is used: the ``.tlog`` and ``truth.csv``.
"""

from __future__ import annotations

import csv
import logging
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

__all__ = ["ErrorSeries", "estimation_errors", "read_truth_csv", "read_particle_snapshots"]


@dataclass(frozen=True)
class ErrorSeries:
    """Estimation error against time. t_s, error_m, sigma2_m: (K,) arrays; truth_ne, estimate_ne: (K, 2)."""

    t_s: np.ndarray
    error_m: np.ndarray
    sigma2_m: np.ndarray
    truth_ne: np.ndarray
    estimate_ne: np.ndarray

    @property
    def rmse_m(self) -> float:
        """``sqrt(mean e²)``; NaN for an empty series."""
        return float(np.sqrt(np.mean(self.error_m ** 2))) if len(self.error_m) else float("nan")


def estimation_errors(truth_t: np.ndarray, truth_ne: np.ndarray, est_t: np.ndarray, est_mean: np.ndarray,
                      est_cov: np.ndarray) -> ErrorSeries:
    """Pair each estimate with the truth at the same sim time (to the millisecond) and measure.

    truth_t (K,), truth_ne (K, 2); est_t (M,), est_mean (M, 6), est_cov (M, 6, 6).
    """
    truth_index = {int(round(t * 1000)): i for i, t in enumerate(truth_t)}
    rows = [(i, truth_index[int(round(t * 1000))]) for i, t in enumerate(est_t) if int(round(t * 1000)) in truth_index]
    if not rows:
        empty = np.zeros(0)
        return ErrorSeries(empty, empty, empty, np.zeros((0, 2)), np.zeros((0, 2)))
    ei, ti = (np.array(v) for v in zip(*rows))
    est_ne = est_mean[ei, :2]
    tru_ne = truth_ne[ti]
    err = np.linalg.norm(est_ne - tru_ne, axis=1)
    sigma2 = 2.0 * np.sqrt(np.maximum(est_cov[ei, 0, 0] + est_cov[ei, 1, 1], 0.0))
    return ErrorSeries(np.asarray(est_t)[ei], err, sigma2, tru_ne, est_ne)


def read_truth_csv(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """``truth.csv`` as a dict of column arrays."""
    with open(path, newline="") as fh:
        reader = csv.reader(fh)
        header = next(reader)
        rows = [list(map(float, row)) for row in reader if row]
    data = np.array(rows, dtype=float).reshape(-1, len(header))
    return {name: data[:, i] for i, name in enumerate(header)}


def read_particle_snapshots(folder: str | os.PathLike) -> list[tuple[float, np.ndarray]]:
    """The companion's particle snapshots ``(t_s, particles (n, 6))``, in time order; a snapshot that
    cannot be read (cut short by a full disk or a kill) is left out with a warning."""
    folder = Path(folder)
    out = []
    for path in sorted(folder.glob("t_*.npz")):
        try:
            with np.load(path) as data:
                out.append((float(data["time_s"]), np.array(data["particles"])))
        except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as exc:
            log.warning("%s: unreadable particle snapshot left out (%s)", path, exc)
    out.sort(key=lambda item: item[0])
    return out
