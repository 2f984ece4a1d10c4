"""Surviving a companion crash: the filter checkpoint, and re-initialisation after a restart.

While it flies, the service writes ``checkpoint.npz`` into its log folder after every control step
(the filter's state, :meth:`companion.particle_filter.ParticleFilter.state_dict`, and the mission's
identity), atomically: a temporary file renamed over the old one, so a crash mid-write leaves the
previous checkpoint intact.

A companion started with ``--resume`` waits for the first velocity reading ``v₁`` at time ``t₁``,
then re-initialises its filter in one of two ways (it logs which):

1. **from the checkpoint** (time ``t₀``, gap ``g = t₁ - t₀``): the vehicle's acceleration over the
   gap is unknown (it was braking and holding in a failsafe), but its velocity went from about the
   checkpoint's to ``v₁``. Each particle moves by the trapezoid of its own velocity and ``v₁``, and
   its position is spread by the uncertainty of that rule (:func:`bridge_gap`):

       p_l ← p_l + g (v_l + v₁)/2 + ε_l,   ε_l ~ N(0, s² I),
       s² = (g ‖v₁ - v̄₀‖)² / 12 + σ_p² g/Δ,

   where ``v̄₀`` is the cloud's mean velocity at the checkpoint: if the velocity changed at one
   unknown instant, uniformly in the gap, the trapezoid's error is uniform on ±g‖Δv‖/2 (variance
   ``(g‖Δv‖)²/12``); the second term is the model's own process noise over the gap. The velocities
   are left for the velocity update that follows to correct.
2. **from the prior widened by the elapsed time** (no usable checkpoint): the vehicle has flown at
   most ``v_max = U_max/c`` for ``t₁`` seconds, so the horizontal prior std grows to
   ``sqrt(σ² + (v_max t₁ / 2)²)`` (:func:`widened_prior`), with the velocity centred on ``v₁``.
   This is a weak restart: the filter must localise again from the terrain.
"""

from __future__ import annotations

import contextlib
import logging
import os
from pathlib import Path

import numpy as np

__all__ = ["bridge_gap", "widened_prior", "save_npz_atomically", "save_checkpoint", "load_checkpoint",
           "CheckpointError", "CHECKPOINT_NAME"]

log = logging.getLogger(__name__)

CHECKPOINT_NAME = "checkpoint.npz"


class CheckpointError(ValueError):
    """A checkpoint that cannot be used (missing, corrupt, or from another mission)."""


def bridge_gap(particles: np.ndarray, weights: np.ndarray, v_now: np.ndarray, gap_s: float, sigma_p_m: float,
               period_s: float, rng: np.random.Generator) -> np.ndarray:
    """Particles (N, 6) moved across a gap of ``gap_s`` seconds with unknown control (module docstring:
    trapezoid rule plus spread ``s² = (g ‖v₁ - v̄₀‖)²/12 + σ_p² g/Δ``). Returns a new (N, 6) array."""
    particles = np.asarray(particles, dtype=float)
    w = np.asarray(weights, dtype=float)
    w = w / w.sum()
    v_now = np.asarray(v_now, dtype=float).reshape(3)
    gap = max(float(gap_s), 0.0)
    out = particles.copy()
    if gap == 0.0:
        return out
    v_mean = w @ particles[:, 3:6]
    spread = np.sqrt((gap * np.linalg.norm(v_now - v_mean)) ** 2 / 12.0 + sigma_p_m**2 * gap / period_s)
    out[:, 0:3] += gap * 0.5 * (particles[:, 3:6] + v_now) + spread * rng.standard_normal((len(out), 3))
    return out


def widened_prior(prior_mean: np.ndarray, prior_std: np.ndarray, elapsed_s: float, v_max_m_s: float,
                  v_now: np.ndarray, velocity_sigma_m_s: float) -> tuple[np.ndarray, np.ndarray]:
    """``(mean, std)`` (6,) of the prior widened by ``elapsed_s`` of flight at up to ``v_max``:
    horizontal std ``sqrt(σ² + (v_max t / 2)²)``, down unchanged, velocity ``N(v₁, (3 σ_v)²)``."""
    mean = np.asarray(prior_mean, dtype=float).copy()
    std = np.asarray(prior_std, dtype=float).copy()
    growth = 0.5 * v_max_m_s * max(float(elapsed_s), 0.0)
    std[0:2] = np.sqrt(std[0:2] ** 2 + growth**2)
    mean[3:6] = np.asarray(v_now, dtype=float).reshape(3)
    std[3:6] = 3.0 * velocity_sigma_m_s
    return mean, std


def save_npz_atomically(path: str | Path, compressed: bool = False, **arrays) -> Path:
    """``np.savez`` to ``path`` through a temporary file renamed over it, so that a reader (or a restart)
    meets the old file or the new one, never half of one; on failure (a full disk) the temporary file
    is removed and the ``OSError`` raised."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as f:
            (np.savez_compressed if compressed else np.savez)(f, **arrays)
        os.replace(tmp, path)
    except OSError:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    return path


def save_checkpoint(directory: str | Path, filter_state: dict, identity: dict) -> Path:
    """Write ``checkpoint.npz`` atomically (:func:`save_npz_atomically`); returns its path."""
    arrays = {f"filter_{k}": np.asarray(v) for k, v in filter_state.items()}
    arrays.update({f"id_{k}": np.asarray(v) for k, v in identity.items()})
    # compressed=False given by position, so that (for mypy too) no key of arrays can stand for it
    return save_npz_atomically(Path(directory) / CHECKPOINT_NAME, False, **arrays)


def load_checkpoint(directory: str | Path, identity: dict) -> dict:
    """The filter state saved by :func:`save_checkpoint`, checked against ``identity`` (mission name,
    seed, number of particles...); raises :class:`CheckpointError` naming the problem."""
    path = Path(directory) / CHECKPOINT_NAME
    if path.is_dir():
        raise CheckpointError(f"{path}: is a directory, not a checkpoint file")
    if not path.exists():
        raise CheckpointError(f"{path}: no checkpoint")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError, EOFError) as exc:
        raise CheckpointError(f"{path}: unreadable checkpoint ({exc})") from None
    for key, expected in identity.items():
        stored = arrays.get(f"id_{key}")
        if stored is None or stored.item() != expected:
            got = None if stored is None else stored.item()
            raise CheckpointError(f"{path}: written for {key} = {got!r}, not {expected!r}")
    return {k[len("filter_"):]: v for k, v in arrays.items() if k.startswith("filter_")}
