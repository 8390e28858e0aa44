"""tools/bench_trails.py's trail measurement on a rendered frame turning at a known rate."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))

from bench_trails import EXPOSURE_S, trail_lengths_px, window_half_px  # noqa: E402

from starfusion.sim.simulate import camera_for  # noqa: E402
from starfusion.sim.sky import SkyScene, enu_R_cam_from, render_frame  # noqa: E402


def test_trail_length_from_second_moments_matches_the_rate():
    """0.2 deg/s across the boresight for 0.5 s: 11.6 px of trail (plus the sky's 15"/s).

    The 3-sigma threshold clips the trail's faint ends: the bench measures -1.5 % here, so
    the median of 20 stars is asked within 5 %; a still frame's "trail" is the noise floor,
    about 1 px.
    """
    camera, sensor = camera_for(1)
    f_px = float(camera.K[0, 0])
    rng = np.random.default_rng(3)
    expected = math.radians(0.2) * EXPOSURE_S * f_px
    lengths = {}
    for rate_deg_s in (0.0, 0.2):
        scene = SkyScene(t_utc_ns=1_764_014_400 * 10**9, latitude_deg=47.0, longitude_deg=8.0,
                         enu_R_cam=enu_R_cam_from(10.0, 30.0), exposure_s=EXPOSURE_S,
                         angular_velocity_cam_rad_s=np.array([math.radians(rate_deg_s), 0.0, 0.0]))
        fr = render_frame(scene, camera, sensor, rng)
        use = np.flatnonzero(fr.in_image & ~fr.saturated)[:20]
        half = window_half_px(expected if rate_deg_s else 0.0, sensor.psf_sigma_px)
        lengths[rate_deg_s] = trail_lengths_px(fr.image, fr.x_px[use], fr.y_px[use], half)
    assert len(lengths[0.2]) >= 15
    assert abs(np.median(lengths[0.2]) / expected - 1) < 0.05
    assert np.median(lengths[0.0]) < 2.0
