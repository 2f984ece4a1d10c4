r"""Posterior Fisher information for terrain-aided navigation (docs/design.md, 'Fisher information').

Tichavský, Muravchik and Nehorai (1998) give a recursion for the posterior (Bayesian) information
matrix ``J_k`` whose inverse bounds the mean square error of any estimator,
``E[(x̂_k - x_k)(x̂_k - x_k)ᵀ] >= J_k^{-1}`` (the posterior Cramér–Rao bound, PCRB). For linear
dynamics with additive Gaussian noise, ``x+ = A x + B u + ξ``, ``ξ ~ N(0, Q)``, and a measurement
``y = h(x) + η``, ``η ~ N(0, R)``, it reads

.. math::

    J_{k+1} = (Q + A J_k^{-1} A^T)^{-1} + E\left[H_{k+1}^T R^{-1} H_{k+1}\right],
    \qquad H = \partial h / \partial x,

a form that needs no ``Q^{-1}`` and therefore holds for singular ``Q``. Its first term is the
information left after the prediction (the inverse of the predicted covariance), the second the
information that the measurement adds; with a constant ``H`` it is exactly the Kalman filter's
information-form Riccati recursion, ``J_k^{-1} = P_k``.

Our observation ``y = (alt, vn, ve, vd)`` with ``alt = -d - h_m(n, e)`` gives, for the state
``x = (n, e, d, vn, ve, vd)``,

.. math::

    H = \begin{pmatrix} -\partial h_m/\partial n & -\partial h_m/\partial e & -1 & 0 & 0 & 0 \\
                        0_{3\times 3} & & & I_3 \end{pmatrix} \quad (4 \times 6).

The expectation over the state is taken as an average over sampled states (the MPC's scenarios):
``E[HᵀR⁻¹H] ≈ (1/S) Σ_s H_sᵀ R⁻¹ H_s`` -- an average of outer products, which keeps the
information of rough terrain whose gradients change sign (the outer product of the averaged
gradient would see none).

Scalar costs of ``J`` (``g_fish``, :data:`G_FISH_KINDS`): ``"A"`` (default) ``tr([J⁻¹]_ne)``, the
bound on the horizontal mean square error; ``"D"`` ``-log det J``; ``"T"`` ``-tr J``.

Rough floor (derived): a horizontal axis following a random walk of variance
``σ_p²`` per step, observed through slopes of mean square ``ḡ²`` with altimeter noise ``σ_alt``,
settles at variance ``P`` solving ``P² + σ_p² P = σ_p² σ_alt²/ḡ²``, i.e. ``P ≈ σ_p σ_alt / ḡ``; for an
isotropic slope of magnitude ``g`` (``ḡ² = g²/2`` per axis) the std is ``(2 σ_p² σ_alt² / g²)^{1/4}``.
A single constant plane gradient does not give this floor: the altimeter then sees only
``d + g·p_ne`` and the orthogonal combination of height and horizontal position is unobservable.

Shapes: states ``(6,)``, information matrices ``(6, 6)``, ``R`` ``(4, 4)``.
The CasADi twins (:func:`casadi_information_step`, :func:`casadi_expected_measurement_information`,
:func:`casadi_g_fish`) build the same expressions on SX or MX symbols for the MPC.

Usage::

    from dualnav.companion.fisher import expected_measurement_information, information_step, g_fish
    info = expected_measurement_information(grad_n, grad_e, R)     # (S,), (S,), (4, 4) -> (6, 6)
    J1 = information_step(J0, A, Q, info)
    cost = g_fish(J1, "A")
"""

from __future__ import annotations

import math

import casadi
import numpy as np
import scipy.linalg

__all__ = [
    "FisherError",
    "G_FISH_KINDS",
    "HORIZONTAL",
    "measurement_jacobian",
    "expected_measurement_information",
    "information_step",
    "information_recursion",
    "g_fish",
    "initial_information",
    "pcrb_along_trajectory",
    "casadi_measurement_information",
    "casadi_expected_measurement_information",
    "casadi_information_step",
    "casadi_g_fish",
]

STATE_DIM = 6
MEASUREMENT_DIM = 4
HORIZONTAL = slice(0, 2)
"""The ``(n, e)`` block of the state."""

G_FISH_KINDS = ("A", "D", "T")
"""``A``: ``tr([J⁻¹]_ne)`` (default); ``D``: ``-log det J``; ``T``: ``-tr J``."""


class FisherError(ValueError):
    """An argument the information recursion cannot use; the message names it."""


def _symmetrise(matrix):
    """``(M + Mᵀ)/2`` on the last two axes (numpy) or of a CasADi matrix."""
    if isinstance(matrix, np.ndarray):
        return 0.5 * (matrix + np.swapaxes(matrix, -1, -2))
    return 0.5 * (matrix + matrix.T)


def _check_square(name: str, matrix, size: int) -> np.ndarray:
    matrix = np.asarray(matrix, dtype=float)
    if matrix.shape != (size, size):
        raise FisherError(f"{name}: expected shape ({size}, {size}) (got {matrix.shape})")
    if not np.all(np.isfinite(matrix)):
        raise FisherError(f"{name}: contains non-finite values")
    return matrix


def _inverse_spd(matrix: np.ndarray, name: str) -> np.ndarray:
    """``M⁻¹`` of a symmetric positive-definite ``M`` by Cholesky, symmetrised."""
    try:
        factor = scipy.linalg.cho_factor(_symmetrise(matrix), lower=True)
    except np.linalg.LinAlgError as error:
        raise FisherError(f"{name}: not positive definite ({error})") from None
    return _symmetrise(scipy.linalg.cho_solve(factor, np.eye(matrix.shape[0])))


# -------------------------------------------------------------------------------------------------
# numpy
# -------------------------------------------------------------------------------------------------


def measurement_jacobian(grad_n, grad_e) -> np.ndarray:
    """``H = [[-∂h/∂n, -∂h/∂e, -1, 0, 0, 0], [0₃ₓ₃, I₃]]`` of ``y = (-d - h_m(n, e), vn, ve, vd)``.

    Args:
        grad_n, grad_e: terrain gradient ``∂h_m/∂n``, ``∂h_m/∂e`` (dimensionless), broadcastable
            shapes ``(...)``.

    Returns:
        ``H`` of shape ``(..., 4, 6)``.
    """
    grad_n, grad_e = np.broadcast_arrays(np.asarray(grad_n, dtype=float), np.asarray(grad_e, dtype=float))
    jacobian = np.zeros(grad_n.shape + (MEASUREMENT_DIM, STATE_DIM))
    jacobian[..., 0, 0] = -grad_n
    jacobian[..., 0, 1] = -grad_e
    jacobian[..., 0, 2] = -1.0
    jacobian[..., 1:, 3:] = np.eye(3)
    return jacobian


def expected_measurement_information(grad_n, grad_e, measurement_cov) -> np.ndarray:
    """``E[Hᵀ R⁻¹ H] ≈ (1/S) Σ_s H_sᵀ R⁻¹ H_s``: the average of the outer products at ``S`` states.

    Not ``H̄ᵀ R⁻¹ H̄`` of the averaged gradient: gradients of opposite sign both inform.

    Args:
        grad_n, grad_e: terrain gradients at the ``S`` scenario states, shape ``(S,)`` (or scalars).
        measurement_cov: ``R`` of ``(alt, vn, ve, vd)``, shape (4, 4), symmetric positive definite.

    Returns:
        shape (6, 6), symmetric positive semi-definite.
    """
    grad_n = np.atleast_1d(np.asarray(grad_n, dtype=float))
    grad_e = np.atleast_1d(np.asarray(grad_e, dtype=float))
    if grad_n.shape != grad_e.shape or grad_n.ndim != 1 or grad_n.size == 0:
        raise FisherError(f"grad_n, grad_e: expected two non-empty (S,) arrays (got {grad_n.shape}, {grad_e.shape})")
    if not (np.all(np.isfinite(grad_n)) and np.all(np.isfinite(grad_e))):
        raise FisherError("grad_n, grad_e: non-finite gradient (a scenario state off the map?)")
    r_inv = _inverse_spd(_check_square("measurement_cov", measurement_cov, MEASUREMENT_DIM), "measurement_cov")
    jacobian = measurement_jacobian(grad_n, grad_e)  # (S, 4, 6)
    information = np.einsum("sji,jk,skl->il", jacobian, r_inv, jacobian) / grad_n.size
    return _symmetrise(information)


def information_step(information, transition, process_cov, measurement_information) -> np.ndarray:
    """One step ``J+ = (Q + A J⁻¹ Aᵀ)⁻¹ + E[Hᵀ R⁻¹ H]`` (valid for singular ``Q``).

    ``J⁻¹`` and ``(Q + A J⁻¹ Aᵀ)⁻¹`` are computed by Cholesky solves (they are symmetric positive
    definite when ``J`` is and ``A`` is invertible) and symmetrised.

    Args:
        information: ``J`` (6, 6), symmetric positive definite.
        transition: ``A`` (6, 6).
        process_cov: ``Q`` (6, 6), symmetric positive semi-definite.
        measurement_information: ``E[Hᵀ R⁻¹ H]`` (6, 6).

    Returns:
        ``J+`` (6, 6).
    """
    information = _check_square("information", information, STATE_DIM)
    transition = _check_square("transition", transition, STATE_DIM)
    process_cov = _check_square("process_cov", process_cov, STATE_DIM)
    measurement_information = _check_square("measurement_information", measurement_information, STATE_DIM)
    covariance = _inverse_spd(information, "information")
    predicted_cov = _symmetrise(process_cov + transition @ covariance @ transition.T)
    return _symmetrise(_inverse_spd(predicted_cov, "Q + A J^-1 A^T") + measurement_information)


def information_recursion(initial, transition, process_cov, measurement_informations) -> list[np.ndarray]:
    """``J_1, …, J_T`` from ``J_0`` by :func:`information_step` with ``E[Hᵀ R⁻¹ H]`` of each stage.

    Args:
        initial: ``J_0`` (6, 6).
        transition, process_cov: ``A``, ``Q`` (6, 6), the same at every stage.
        measurement_informations: sequence of ``T`` matrices (6, 6), stage ``i = 1 … T``.

    Returns:
        list of ``T`` matrices (6, 6) (``J_0`` not included).
    """
    informations = []
    current = initial
    for measurement_information in measurement_informations:
        current = information_step(current, transition, process_cov, measurement_information)
        informations.append(current)
    return informations


def g_fish(information, kind: str = "A") -> float:
    """Scalar cost of ``J`` (6, 6): ``"A"`` ``tr([J⁻¹]_ne)`` (m²), ``"D"`` ``-log det J``, ``"T"`` ``-tr J``.

    Smaller is better in every case (more information).
    """
    information = _check_square("information", information, STATE_DIM)
    if kind == "A":
        return float(np.trace(_inverse_spd(information, "information")[HORIZONTAL, HORIZONTAL]))
    if kind == "D":
        sign, log_det = np.linalg.slogdet(_symmetrise(information))
        if sign <= 0:
            raise FisherError("information: not positive definite (det <= 0)")
        return float(-log_det)
    if kind == "T":
        return float(-np.trace(information))
    raise FisherError(f"kind: expected one of {G_FISH_KINDS} (got {kind!r})")


def initial_information(covariance, floor: float = 1e-9) -> np.ndarray:
    """``J_0 = Σ⁻¹`` of the weighted particle covariance ``Σ`` (6, 6), regularised.

    Regularisation: with ``Σ = V diag(λ) Vᵀ`` (after symmetrising), every eigenvalue is raised to at
    least ``floor · max(λ_max, 1)`` and ``J_0 = V diag(1/λ) Vᵀ``. So a collapsed or rank-deficient
    cloud (e.g. equal velocities after resampling) gives a finite ``J_0`` whose condition number is
    at most ``1/floor`` for clouds wider than 1 (m², (m/s)²), and at most ``1/floor`` in absolute
    terms (``λ >= floor``) for smaller ones.

    Args:
        covariance: ``Σ`` (6, 6), symmetric positive semi-definite.
        floor: relative (and, below 1, absolute) eigenvalue floor, > 0.

    Returns:
        ``J_0`` (6, 6), symmetric positive definite.
    """
    covariance = _check_square("covariance", covariance, STATE_DIM)
    if not (math.isfinite(floor) and floor > 0.0):
        raise FisherError(f"floor: must be a finite number > 0 (got {floor!r})")
    eigenvalues, eigenvectors = np.linalg.eigh(_symmetrise(covariance))
    if eigenvalues[0] < -1e-6 * max(abs(eigenvalues[-1]), 1.0):
        raise FisherError(f"covariance: not positive semi-definite (smallest eigenvalue {eigenvalues[0]:.3g})")
    floored = np.maximum(eigenvalues, floor * max(eigenvalues[-1], 1.0))
    return _symmetrise((eigenvectors / floored) @ eigenvectors.T)


def pcrb_along_trajectory(states, terrain, transition, process_cov, measurement_cov, initial) -> np.ndarray:
    """Horizontal posterior Cramér–Rao bound ``sqrt(tr([J_k⁻¹]_ne))`` (m) along true trajectories.

    ``J_0 = initial`` holds at step 0; for ``k >= 1``,
    ``J_k = (Q + A J_{k-1}⁻¹ Aᵀ)⁻¹ + E[H_kᵀ R⁻¹ H_k]``, the expectation being the value at ``states[k]``
    for one trajectory, and the mean over the trajectories for several (Tichavský's recursion with the
    expected measurement information estimated from an ensemble of true trajectories, e.g. the runs of
    a campaign: a bound on the RMSE over those runs, not on each run).

    Args:
        states: true states, shape (K, 6) for one trajectory or (R, K, 6) for R of them, one row per
            measurement interval that ``A``, ``Q`` describe.
        terrain: object with ``elevation_and_gradient(north, east) -> (h, dh_dn, dh_de)``
            (e.g. :class:`terrain.TerrainMap`; NaN off the map).
        transition, process_cov: ``A``, ``Q`` (6, 6).
        measurement_cov: ``R`` (4, 4).
        initial: ``J_0`` (6, 6).

    Returns:
        shape (K,), metres; entry 0 is the bound of ``J_0``.
    """
    states = np.asarray(states, dtype=float)
    if states.ndim == 2:
        states = states[None]
    if states.ndim != 3 or states.shape[2] != STATE_DIM or states.shape[1] == 0 or states.shape[0] == 0:
        raise FisherError(f"states: expected shape (K, 6) or (R, K, 6) with K, R >= 1 (got {states.shape})")
    _, grad_n, grad_e = terrain.elevation_and_gradient(states[:, :, 0].ravel(), states[:, :, 1].ravel())
    grad_n = np.asarray(grad_n, dtype=float).reshape(states.shape[:2])
    grad_e = np.asarray(grad_e, dtype=float).reshape(states.shape[:2])
    off_map = ~(np.isfinite(grad_n) & np.isfinite(grad_e))
    if np.any(off_map[:, 1:]):
        run, row = (int(v) for v in np.argwhere(off_map[:, 1:])[0])
        raise FisherError(f"states: row {row + 1} (trajectory {run}) is off the terrain map")
    measurement_cov = _check_square("measurement_cov", measurement_cov, MEASUREMENT_DIM)
    r_inv = _inverse_spd(measurement_cov, "measurement_cov")
    jacobians = measurement_jacobian(grad_n[:, 1:], grad_e[:, 1:])  # (R, K-1, 4, 6)
    measurement_informations = np.einsum("rkji,jl,rklm->kim", jacobians, r_inv, jacobians) / states.shape[0]
    informations = [np.asarray(initial, dtype=float)]
    informations += information_recursion(initial, transition, process_cov, measurement_informations)
    return np.sqrt(np.array([g_fish(information, "A") for information in informations]))


# -------------------------------------------------------------------------------------------------
# CasADi twins
# -------------------------------------------------------------------------------------------------


def casadi_measurement_information(grad_n, grad_e, measurement_cov):
    """``Hᵀ R⁻¹ H`` (6×6 CasADi matrix) for symbolic scalars ``∂h/∂n``, ``∂h/∂e`` (SX or MX)."""
    r_inv = _inverse_spd(_check_square("measurement_cov", measurement_cov, MEASUREMENT_DIM), "measurement_cov")
    altimeter_row = casadi.horzcat(-grad_n, -grad_e, -1.0, 0.0, 0.0, 0.0)
    velocity_rows = casadi.DM(np.hstack([np.zeros((3, 3)), np.eye(3)]))
    jacobian = casadi.vertcat(altimeter_row, velocity_rows)
    return casadi.mtimes([jacobian.T, casadi.DM(r_inv), jacobian])


def casadi_expected_measurement_information(gradients, measurement_cov):
    """CasADi twin of :func:`expected_measurement_information`: ``(1/S) Σ_s H_sᵀ R⁻¹ H_s``.

    Args:
        gradients: sequence of ``S`` pairs ``(∂h/∂n, ∂h/∂e)`` of CasADi scalars (SX or MX) or floats,
            e.g. from ``terrain.casadi_function()`` differentiated at the scenario states.
        measurement_cov: ``R`` (4, 4), numeric.

    Returns:
        6×6 CasADi matrix.
    """
    gradients = list(gradients)
    if not gradients:
        raise FisherError("gradients: expected at least one (grad_n, grad_e) pair")
    total = 0
    for grad_n, grad_e in gradients:
        total = total + casadi_measurement_information(grad_n, grad_e, measurement_cov)
    return total / len(gradients)


def casadi_information_step(information, transition, process_cov, measurement_information):
    """CasADi twin of :func:`information_step`: ``J+ = (Q + A J⁻¹ Aᵀ)⁻¹ + E[Hᵀ R⁻¹ H]``.

    ``J⁻¹ Aᵀ`` and ``(Q + A J⁻¹ Aᵀ)⁻¹`` are ``casadi.solve`` calls (no explicit inverse), each
    symmetrised.

    Args:
        information: ``J`` 6×6 (SX, MX or DM).
        transition, process_cov: ``A``, ``Q`` (6, 6), numeric.
        measurement_information: ``E[Hᵀ R⁻¹ H]`` 6×6 (CasADi or numeric).

    Returns:
        6×6 CasADi matrix of the same symbolic type as the inputs.
    """
    transition = casadi.DM(_check_square("transition", transition, STATE_DIM))
    process_cov = casadi.DM(_check_square("process_cov", process_cov, STATE_DIM))
    predicted_cov = _symmetrise(process_cov + casadi.mtimes(transition, casadi.solve(information, transition.T)))
    identity = casadi.DM.eye(STATE_DIM)
    return _symmetrise(casadi.solve(predicted_cov, identity) + measurement_information)


def casadi_g_fish(information, kind: str = "A"):
    """CasADi twin of :func:`g_fish` (scalar expression): ``tr([J⁻¹]_ne)``, ``-log det J`` or ``-tr J``."""
    if kind == "A":
        selector = casadi.DM(np.eye(STATE_DIM)[:, HORIZONTAL])
        return casadi.trace(casadi.mtimes(selector.T, casadi.solve(information, selector)))
    if kind == "D":
        return -casadi.log(casadi.det(information))
    if kind == "T":
        return -casadi.trace(information)
    raise FisherError(f"kind: expected one of {G_FISH_KINDS} (got {kind!r})")
