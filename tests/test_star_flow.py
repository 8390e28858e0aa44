"""Star flow between two frames: the rotation from shared stars, without a catalogue."""

from __future__ import annotations

import numpy as np

from starfusion.fusion.measurements.star_flow import star_flow
from starfusion.sim import asi178mm_16mm_camera
from starfusion.stars import StarList
from starfusion.strapdown import so3_exp, so3_log


def _stars(camera, rays, rng, sigma_px=0.05):
    xy = camera.rays_cam_to_pixels(rays)
    inside = (xy[:, 0] > 0) & (xy[:, 0] < camera.width_px - 1) & (xy[:, 1] > 0) & (xy[:, 1] < camera.height_px - 1)
    xy = xy[inside] + rng.normal(0, sigma_px, (inside.sum(), 2))
    n = len(xy)
    return StarList(xy[:, 0], xy[:, 1], np.full(n, 1e4), np.full(n, 100.0), np.full(n, sigma_px), np.zeros(n, bool),
                    camera.width_px, camera.height_px, 100.0, 5.0)


def test_flow_recovers_the_rotation_between_frames():
    rng = np.random.default_rng(5)
    camera = asi178mm_16mm_camera()
    v = rng.normal(size=(400, 3))
    v[:, 2] = np.abs(v[:, 2]) * 6
    sky = v / np.linalg.norm(v, axis=1, keepdims=True)  # stars near the boresight
    prev_R_cur = so3_exp(np.radians([0.3, -0.2, 1.5]))  # a turn: ~1.5 deg in one second
    a = _stars(camera, sky, rng)
    b = _stars(camera, sky @ prev_R_cur, rng)  # rays in the current camera: R^T u
    # the gyro's prediction is off by 20" (a bias): matching must still find the stars
    pred = prev_R_cur @ so3_exp(np.radians([20.0, -10.0, 5.0]) / 3600.0)
    sf = star_flow(a, b, camera, pred)
    assert sf is not None and sf.stars > 100
    err = so3_log(prev_R_cur.T @ sf.prev_R_cur) * 206264.8
    sig = np.sqrt(np.diag(sf.cov_rad2)) * 206264.8
    assert np.all(np.abs(err) < 5 * sig + 1e-3), (err, sig)
    assert sf.rms_px < 0.2


def test_flow_refuses_too_few_stars():
    rng = np.random.default_rng(6)
    camera = asi178mm_16mm_camera()
    sky = np.array([[0.0, 0.0, 1.0], [0.01, 0.0, 1.0], [0.0, 0.01, 1.0]])
    sky /= np.linalg.norm(sky, axis=1, keepdims=True)
    a = _stars(camera, sky, rng)
    assert star_flow(a, a, camera, np.eye(3)) is None
