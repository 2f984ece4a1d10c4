"""Drift constraint (docs/design.md, 'Lyapunov drift'): M(θ), λ_min, the drift bound of α, validation, CasADi twin."""

import math

import casadi
import numpy as np
import pytest
from scipy.special import logsumexp

from dualnav.companion.drift import (DriftConstraint, DriftConstraintError, lambda_min, noise_moment,
                                      stopping_point_noise)
from dualnav.companion.plant_model import discretise

# The mission defaults (docs/design.md, 'Defaults').
C, DT, UMAX, R_M = 0.1, 1.0, 2.0, 20.0
SIGMA_P, SIGMA_V = 1.0, 0.1
THETA, LAM, N_DR = 0.2, 0.9, 100
TARGET = np.array([7000.0, 4000.0, -600.0])


@pytest.fixture(scope="module")
def drift():
    return DriftConstraint.from_parameters(TARGET, C, DT, UMAX, R_M, None, THETA, LAM, SIGMA_P, SIGMA_V, N_DR,
                                           np.random.default_rng(20261214))


def states_outside_target_set(rng, feedback, n):
    """``n`` states with ``s(x) > R``, ``|v_i| <= 20 m/s``: the first ``n // 2`` with positions uniform in a
    10 km ball around the target, the rest with the stopping point within ``3R`` of it (where the drift
    bound is tightest). Returns (n, 6)."""

    def draw(m, near):
        v = rng.uniform(-20.0, 20.0, size=(m, 3))
        direction = rng.standard_normal((m, 3))
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        x = np.zeros((m, 6))
        x[:, 3:] = v
        if near:
            x[:, :3] = TARGET + direction * 3 * feedback.target_radius_m * rng.uniform(size=(m, 1)) - v / C
        else:
            x[:, :3] = TARGET + direction * 10_000.0 * rng.uniform(size=(m, 1)) ** (1 / 3)
        return x[feedback.s(x) > feedback.target_radius_m]

    n_far = n // 2
    far = np.concatenate([draw(4 * n, near=False) for _ in range(2)])[:n_far]
    near = np.concatenate([draw(20 * n, near=True) for _ in range(2)])[: n - n_far]
    return np.concatenate([far, near])


def test_stopping_point_noise_matches_the_plant():
    """``z+ = z + b_z u + w_z`` with ``w_z = ξ_p + ξ_v/c``: step the plant and compare."""
    rng = np.random.default_rng(1)
    A, B = discretise(C, DT)
    x, u, xi = rng.normal(size=6) * 100, rng.normal(size=3), rng.normal(size=6)
    x_next = A @ x + B @ u + xi
    z = lambda s: s[:3] + s[3:] / C  # noqa: E731
    w_z, w_v = stopping_point_noise(xi, C)
    np.testing.assert_allclose(z(x_next), z(x) + (DT / C) * u + w_z, rtol=0, atol=1e-9)
    np.testing.assert_allclose(x_next[3:], math.exp(-C * DT) * x[3:] + (1 - math.exp(-C * DT)) / C * u + w_v,
                               atol=1e-12)


def moment_by_quadrature(theta, sigma_p, sigma_v, kappa, c):
    """``M(θ)`` without Monte Carlo: given ``ξ_v`` (``||ξ_v|| = σ_v q``, ``q ~ χ_3``), ``||w_z||/σ_p`` is a
    3-D non-central chi with offset ``μ = σ_v q /(c σ_p)``, density ``(r/μ)(φ(r-μ) - φ(r+μ))``."""
    q = np.linspace(1e-6, 9.0, 1500)
    r = np.linspace(0.0, 12.0 + 9.0 * sigma_v / (c * sigma_p), 4000)
    chi3 = math.sqrt(2 / math.pi) * q**2 * np.exp(-q**2 / 2)
    mu = (sigma_v * q / (c * sigma_p))[:, None]
    phi = lambda t: np.exp(-t**2 / 2) / math.sqrt(2 * math.pi)  # noqa: E731
    density = r[None, :] / mu * (phi(r[None, :] - mu) - phi(r[None, :] + mu))
    inner = np.trapezoid(density * np.exp(theta * sigma_p * r[None, :]), r, axis=1)
    return float(np.trapezoid(chi3 * inner * np.exp(theta * kappa * sigma_v * q), q))


def test_lambda_min_at_design_numbers(drift):
    """``M(θ)`` by Monte Carlo (2e5 draws, relative standard error 0.25/sqrt(2e5) ≈ 6e-4) agrees with a
    quadrature to 0.5 %; ``λ_min = exp(-θ ρ r) M ≈ 0.233`` (tolerance 0.003, ≈ 20 standard errors).

    The first estimate, "≈ 0.26", is the same M with ``ρ ≈ 0.5`` (``d_u ≈ Δ``); the exact ``ρ = 1 - κ d_u/b_z = 0.524``
    gives 0.233. Both are checked, so a change of either number shows here.
    """
    fb = drift.feedback
    reference = moment_by_quadrature(THETA, SIGMA_P, SIGMA_V, fb.kappa_s, C)
    assert drift.moment == pytest.approx(reference, rel=5e-3)
    assert noise_moment(THETA, SIGMA_P, SIGMA_V, fb.kappa_s, C, np.random.default_rng(3)) == pytest.approx(
        reference, rel=5e-3)
    assert fb.rho == pytest.approx(0.5242, abs=1e-4)
    assert drift.lam_min == pytest.approx(lambda_min(THETA, fb, drift.moment))
    assert drift.lam_min == pytest.approx(math.exp(-THETA * fb.rho * R_M) * reference, rel=5e-3)
    assert drift.lam_min == pytest.approx(0.233, abs=3e-3)
    assert math.exp(-THETA * 0.5 * R_M) * reference == pytest.approx(0.26, abs=5e-3)


def test_alpha_meets_the_drift_bound_outside_target_set(drift):
    """THE DRIFT CHECK: ``E[V(f(x, α(x), ξ))]/V(x) <= λ_min`` at 400 states outside ``C``.

    Fresh draws (not ``ξ̃``): 4000 per state. For every single draw the triangle inequality gives
    ``s(x+) - s(x) <= -ρ r + ||w_z|| + κ||w_v||``, so the estimated ratio is at most
    ``λ_min · M̂_i / M`` with ``M̂_i`` the sample moment of that state's draws, whose relative standard
    error is 0.25/sqrt(4000) ≈ 0.4 %; the largest of 400 such errors stays below ~4 standard errors,
    so we allow ``λ_min (1 + 5 · 0.25/sqrt(4000))`` (≈ +2 %). A policy or a ``λ_min`` that is off by
    more than a few per cent fails.
    """
    fb = drift.feedback
    rng = np.random.default_rng(77)
    x = states_outside_target_set(rng, fb, 400)
    assert x.shape == (400, 6) and np.all(fb.s(x) > fb.target_radius_m)
    assert np.max(np.linalg.norm(x[:200, :3] - TARGET, axis=1)) > 5000.0
    A, B = discretise(C, DT)
    u = fb.control(x)  # (400, 3)
    assert np.all(np.linalg.norm(u, axis=1) <= UMAX * (1 + 1e-12))
    n_draws = 4000
    xi = rng.standard_normal((400, n_draws, 6)) * np.array([SIGMA_P] * 3 + [SIGMA_V] * 3)
    x_next = (x @ A.T + u @ B.T)[:, None, :] + xi  # (400, n_draws, 6)
    log_ratio = logsumexp(THETA * (fb.s(x_next) - fb.s(x)[:, None]), axis=1) - math.log(n_draws)
    ratio = np.exp(log_ratio)
    rel_se = 0.25 / math.sqrt(n_draws)
    assert ratio.max() <= drift.lam_min * (1 + 5 * rel_se)
    # the bound is loose (triangle inequality, and the decay of v helps): measured max ≈ 0.06.
    # The check has teeth: coasting (u = 0) breaks it wherever the speed is too low for the
    # damping alone to shrink s fast enough (roughly κ(1 - a)||v|| < ρ r - log M/θ, i.e.
    # ||v|| ≲ 15 m/s; checked below 10 m/s).
    x_coast = (x @ A.T)[:, None, :] + xi
    coast = np.exp(logsumexp(THETA * (fb.s(x_coast) - fb.s(x)[:, None]), axis=1) - math.log(n_draws))
    slow = np.linalg.norm(x[:, 3:], axis=1) < 10.0
    assert slow.sum() >= 10
    assert np.all(coast[slow] > drift.lam_min * (1 + 5 * rel_se))


def test_alpha_satisfies_constraint_and_outward_push_violates(drift):
    """With the fixed ``ξ̃``: ``α(x̂)`` satisfies ``log ratio <= log 0.9`` outside ``C``; pushing the stopping
    point away at full ``U_max`` moves ``s`` up by ``b_z U_max = 20 m`` and violates it far away."""
    fb = drift.feedback
    rng = np.random.default_rng(5)
    x = states_outside_target_set(rng, fb, 100)
    for x_hat in x:
        assert drift.satisfied(x_hat, fb.control(x_hat))
        assert drift.log_drift_ratio(x_hat, fb.control(x_hat)) < math.log(drift.lam_min) + 0.2
    for x_hat in x[:50]:  # far states
        z = x_hat[:3] + x_hat[3:] / C - TARGET
        away = UMAX * z / np.linalg.norm(z)
        assert not drift.satisfied(x_hat, away)
        assert drift.log_drift_ratio(x_hat, away) > 0.0
    assert drift.progress_per_step_m == pytest.approx(-math.log(0.9) / THETA)


@pytest.mark.parametrize(
    ("changes", "named"),
    [
        ({"lam": 1.0}, "policy.fisher-drift.drift_lambda"),
        ({"lam": 1.5}, "policy.fisher-drift.drift_lambda"),
        ({"lam": 0.1}, "policy.fisher-drift.drift_lambda"),  # below λ_min ≈ 0.233
        ({"radius_m": 3.0}, "policy.r_m"),  # r < E[||w_z|| + κ||w_v||]/ρ ≈ 6 m: λ_min >= 1 for any θ
        ({"radius_m": 8.0, "theta": 5.0}, "policy.fisher-drift.theta"),  # at r = 8 m, θ = 0.2 works but θ = 5 does not
        ({"theta": 0.0}, "policy.fisher-drift.theta"),
        ({"radius_m": 25.0}, "policy.r_m"),  # r > b_z U_max: α not admissible
        ({"n_drift_samples": 0}, "policy.fisher-drift.n_drift_samples"),
    ],
)
def test_invalid_settings_name_the_parameter(changes, named):
    settings = dict(target=TARGET, damping_c=C, period_s=DT, u_max=UMAX, radius_m=R_M, kappa_s=None,
                    theta=THETA, lam=LAM, sigma_p=SIGMA_P, sigma_v=SIGMA_V, n_drift_samples=N_DR,
                    rng=np.random.default_rng(0), n_moment_samples=20_000)
    settings.update(changes)
    with pytest.raises(ValueError, match=named.replace(".", r"\.")):
        DriftConstraint.from_parameters(**settings)


def test_lambda_min_at_or_above_one_names_both_remedies():
    with pytest.raises(DriftConstraintError, match=r"λ_min = .* >= 1.*policy\.r_m.*policy\.fisher-drift\.theta"):
        DriftConstraint.from_parameters(TARGET, C, DT, UMAX, 3.0, None, THETA, LAM, SIGMA_P, SIGMA_V, N_DR,
                                        np.random.default_rng(0), n_moment_samples=20_000)


def test_casadi_expression_agrees_with_numpy(drift):
    """Each smoothed ``s`` exceeds the exact one by at most ``ε(1 + κ)``, so the two left-hand sides
    differ by at most ``2θε(1 + κ)`` (≈ 2.4e-3 at ε = 1 mm); checked also relatively (1e-3) where
    ``|lhs|`` is not small."""
    x_sym, u_sym = casadi.SX.sym("x", 6), casadi.SX.sym("u", 3)
    eps = 1e-3
    function = casadi.Function("lhs", [x_sym, u_sym], [drift.casadi_expression(x_sym, u_sym, eps)])
    rng = np.random.default_rng(9)
    fb = drift.feedback
    x = states_outside_target_set(rng, fb, 40)
    u = rng.uniform(-1.0, 1.0, size=(40, 3)) * UMAX / math.sqrt(3)
    bound = 2 * THETA * eps * (1 + fb.kappa_s)
    for x_hat, u0 in zip(x, u, strict=True):
        exact = drift.log_drift_ratio(x_hat, u0)
        smooth = float(function(x_hat, u0))
        assert abs(smooth - exact) <= bound
        if abs(exact) > 0.5:
            assert smooth == pytest.approx(exact, rel=1e-3)
    # the smoothing is what makes the two differ: at the target itself the gap is near its bound
    x0 = np.concatenate([TARGET, np.zeros(3)])
    assert float(function(x0, np.zeros(3))) - drift.log_drift_ratio(x0, np.zeros(3)) == pytest.approx(
        -THETA * eps * (1 + fb.kappa_s), abs=1e-4)
