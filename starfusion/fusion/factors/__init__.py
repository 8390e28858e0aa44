"""The factors of the star-inertial graph (Earth-fixed frame, ITRS/ECEF), one module per measurement.

Pose3 tangent order in GTSAM is (rotation, translation), both in the body
frame: ``T.retract([w, v])`` = ``(R Exp(w), p + R v)``. Keys: ``X`` pose
(ECEF <- body), ``V`` velocity (ECEF), ``B`` IMU bias, ``G`` the gravitation
over the following IMU interval, ``M`` camera-mount misalignment (camera
side), ``Z`` barometer offset, ``C`` turn-on bias (Gauss-Markov model), each
indexed by keyframe. Built-in GTSAM factors are used wherever the measurement
can be written with one; the custom ones (Python callbacks, frozen inside
iSAM2 by ``fusion.frozen``) are only what GTSAM has no factor for.

- ``imu_link``: IMU preintegration between keyframes, and gravity tied to position.
- ``camera_attitude``: a plate's Earth-fixed camera attitude through the mount.
- ``zenith_fix``: the zenith fix (horizontal position), and its change (transport rate).
- ``baro_height``: barometric height with an unknown offset.
- ``star_flow``: the camera's rotation between consecutive frames from their stars.
- ``star_trail``: the camera's rate during an exposure as a gyro-bias prior.
- ``bias``: the IMU bias model's priors and links (turn-on, Gauss-Markov).
- ``walks``: the slow random walks of the mount and the barometer offset.
- ``start``: the priors of the first keyframe.
"""

from __future__ import annotations

import gtsam


def robust(base: gtsam.noiseModel.Base, huber_k: float) -> gtsam.noiseModel.Base:
    """Huber loss on a noise model: a measurement far off its prediction weighs linearly, not quadratically."""
    return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(huber_k), base)
