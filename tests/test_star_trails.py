"""Star trails within one exposure: the camera's rate from the stars' smear."""

from __future__ import annotations

import math

import numpy as np
import pytest

from starfusion import earth
from starfusion.detect import detect_stars
from starfusion.fusion.measurements.star_trail import TrailMoments, fit_trail_rate, trail_design, trail_rate
from starfusion.sim.simulate import camera_for
from starfusion.sim.sky import SkyScene, enu_R_cam_from, render_frame

DEG_H = math.radians(1.0 / 3600.0)  # rad/s per deg/h


def _synthetic(camera, w, rng, n=60, noise_px2=0.0):
    xy = np.column_stack((rng.uniform(50, camera.width_px - 50, n), rng.uniform(50, camera.height_px - 50, n)))
    d = trail_design(camera, xy[:, 0], xy[:, 1], 0.5) @ w
    m = np.column_stack(((d[:, 0] ** 2 - d[:, 1] ** 2) / 24.0, d[:, 0] * d[:, 1] / 12.0))
    return TrailMoments(xy[:, 0], xy[:, 1], m + rng.normal(0.0, noise_px2, m.shape) if noise_px2 else m)


def test_fit_recovers_the_rate_from_exact_moments_and_takes_the_sign_from_the_guess():
    camera, _ = camera_for(1)
    rng = np.random.default_rng(1)
    w = np.radians([0.3, -0.2, 0.5])
    m = _synthetic(camera, w, rng)
    for sign in (1.0, -1.0):  # a trail has no arrow: the guess picks the branch
        guess = sign * (w + np.radians([0.02, 0.01, -0.05]))
        tr = fit_trail_rate(m, camera, 0.5, guess, 20 * DEG_H)
        assert tr is not None
        np.testing.assert_allclose(tr.rate_cam_rad_s, sign * w, atol=1e-9)


def test_fit_refuses_short_trails_and_an_uncertain_sign():
    camera, _ = camera_for(1)
    rng = np.random.default_rng(2)
    slow = np.radians([0.01, 0.0, 0.0])  # 0.6 px of trail at the boresight
    assert fit_trail_rate(_synthetic(camera, slow, rng), camera, 0.5, slow, 20 * DEG_H) is None
    w = np.radians([0.3, 0.0, 0.0])
    # the gyro's uncertainty is as large as the rate: which way the camera turned is not known
    assert fit_trail_rate(_synthetic(camera, w, rng), camera, 0.5, w, math.radians(0.2)) is None
    assert fit_trail_rate(_synthetic(camera, w, rng, n=5), camera, 0.5, w, 20 * DEG_H) is None


@pytest.mark.slow
@pytest.mark.parametrize("rate_deg_s", [0.2, 1.0])
def test_rate_from_a_rendered_frame_agrees_with_the_truth_within_its_sigma(rate_deg_s):
    """Rendered full-resolution frames turning about random axes: the fitted rate's error against
    its own covariance (3 axes) is chi-square; over 6 frames its mean is asked under 3 x 2.5
    (tools/bench_trails.py measures 2.4-2.9 at these rates), each axis' error under 5 sigma."""
    camera, sensor = camera_for(1)
    rng = np.random.default_rng(11)
    enu_R_cam = enu_R_cam_from(10.0, 30.0)
    lat = math.radians(47.0)
    earth_cam = enu_R_cam.T @ (earth.WGS84_OMEGA_RAD_S * np.array([0.0, math.cos(lat), math.sin(lat)]))
    nees = []
    for rep in range(6):
        axis = rng.normal(size=3)
        axis[2] *= 0.3
        w_cam = math.radians(rate_deg_s) * axis / np.linalg.norm(axis)
        scene = SkyScene(t_utc_ns=(1_764_014_400 + 60 * rep) * 10**9, latitude_deg=47.0, longitude_deg=8.0,
                         enu_R_cam=enu_R_cam, exposure_s=0.5, angular_velocity_cam_rad_s=w_cam)
        fr = render_frame(scene, camera, sensor, rng)
        w_true = w_cam + earth_cam  # the renderer turns the sky too: the camera's inertial rate
        guess = w_true + rng.normal(0.0, 13 * DEG_H, 3)  # a tactical gyro over the exposure
        tr = trail_rate(fr.image, detect_stars(fr.image), camera, 0.5, guess, 20 * DEG_H)
        assert tr is not None and tr.stars >= 12
        e = tr.rate_cam_rad_s - w_true
        assert np.all(np.abs(e) < 5.0 * np.sqrt(np.diag(tr.cov_rad2_s2))), (e / DEG_H, rep)
        nees.append(float(e @ np.linalg.solve(tr.cov_rad2_s2, e)))
    assert 0.3 < np.mean(nees) < 7.5, nees
