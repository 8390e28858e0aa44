"""The vehicle-acceleration variance component from fix residuals (starfusion.fusion.variance)."""

from __future__ import annotations

import numpy as np
import pytest

from starfusion.fusion.variance import estimate_variance_component

N = 2000
COEF = (6.371e6 / 9.8) ** 2  # (R/g)^2: m per m/s^2, squared


def _residuals(rng, sigma_a: float, n: int = N) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    other = rng.uniform(200.0, 800.0, n) ** 2  # plate and rate noise, 200-800 m
    coef = np.full(n, COEF) * rng.uniform(0.9, 1.1, n)
    r2 = rng.chisquare(2, n) * (coef * sigma_a**2 + other)
    return r2, coef, other


def test_recovers_the_component_within_its_statistical_spread():
    # the mean of N 2-DOF chi^2 has a relative sd of 1/sqrt(N) = 2.2 %; 4 sd at most
    rng = np.random.default_rng(1)
    for sigma_a in (0.001, 0.005, 0.05):
        va = estimate_variance_component(*_residuals(rng, sigma_a))
        assert va is not None and va.variance == pytest.approx(sigma_a**2, rel=4 / np.sqrt(N) * 1.5)
        assert va.mean_chi2 == pytest.approx(2.0, abs=1e-6)


def test_a_few_wild_fixes_do_not_set_the_noise_of_the_rest():
    rng = np.random.default_rng(2)
    r2, coef, other = _residuals(rng, 0.002)
    clean = estimate_variance_component(r2, coef, other)
    r2[:20] *= 1e4  # 1 % of the fixes 100 sigma off
    wild = estimate_variance_component(r2, coef, other)
    assert wild.left_out >= 20
    assert wild.variance == pytest.approx(clean.variance, rel=0.05)
    # kept in, they would have set it: mean of r2 / coef over the wild ones alone is ~1e4 x
    assert np.mean(r2 / coef) / 2 > 50 * clean.variance


def test_residuals_smaller_than_the_modelled_rest_give_zero():
    rng = np.random.default_rng(3)
    r2, coef, other = _residuals(rng, 0.0)
    va = estimate_variance_component(0.25 * r2, coef, other)
    assert va.variance == 0.0 and va.mean_chi2 == pytest.approx(0.5, rel=0.1)


def test_too_few_or_unusable_residuals_give_none():
    rng = np.random.default_rng(4)
    r2, coef, other = _residuals(rng, 0.005, n=10)
    assert estimate_variance_component(r2, coef, other) is None
    r2, coef, other = _residuals(rng, 0.005, n=100)
    r2[:80] = np.nan
    assert estimate_variance_component(r2, coef, other) is None


def test_no_modelled_rest_still_has_a_root():
    rng = np.random.default_rng(5)
    va = estimate_variance_component(rng.chisquare(2, N) * COEF * 0.003**2, np.full(N, COEF), np.zeros(N))
    assert va.sigma == pytest.approx(0.003, rel=0.05)
