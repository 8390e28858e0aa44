"""The online estimator: keyframes added in time order, each update by iSAM2 (or a fixed-lag smoother).

Each keyframe adds the IMU interval since the last one, the slow walks of the
mount and barometer offset, and what its frame says: the plate attitude
(gated against the prediction: a false match is refused), the zenith fix
(gated; its offset from the prediction also estimates the unmodelled vehicle
acceleration), the star flow from the frame before and the star trails. The
online estimate is the newest state after each update.

The re-solve: iSAM2 keeps each factor linearised where it was added and from
an unknown start the first seconds move the attitude by degrees and the
position by tens of km; so the graph so far is solved again by Gauss-Newton
(``batch``, only past data, fixes rebuilt at the estimate) and iSAM2 restarts
from it: every ``online_relinearise_s`` until ``online_relinearise_dense_s``,
then at each doubling (docs/fusion.md).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, C, G, M, V, X, Z

from starfusion import earth
from starfusion.errors import InputError
from starfusion.fusion.backends import FixedLagBackend, Isam2Backend
from starfusion.fusion.batch import gauss_newton, rebuilt_graph
from starfusion.fusion.calibration import NOMINAL_CHANGE_WARN_RAD
from starfusion.fusion.config import (ATTITUDE_RATE_HALF_WINDOW_S, ATTITUDE_SIGMA_START_ARCSEC, BARO_MATCH_S, VA_EVERY,
                                      VA_WINDOW, FusionConfig)
from starfusion.fusion.factors.baro_height import baro_height
from starfusion.fusion.factors.bias import bias_mean_link, gauss_markov_pull, is_gauss_markov
from starfusion.fusion.factors.camera_attitude import attitude_factor
from starfusion.fusion.factors.imu_link import gravitation_and_gradient, gravity_link, imu_factor
from starfusion.fusion.factors.star_flow import camera_rotation_predicted, flow_factor
from starfusion.fusion.factors.star_trail import trail_bias_prior
from starfusion.fusion.factors.start import start_priors
from starfusion.fusion.factors.walks import baro_offset_walk, mount_walk
from starfusion.fusion.fixes import FixBuilder
from starfusion.fusion.graph import KeyframeGraph
from starfusion.fusion.imu_model import ImuModel
from starfusion.fusion.measurements.speed_change import OnlineSpeedChange
from starfusion.fusion.measurements.zenith_fix import (STATE_COV_GYRO_BIAS, FixMeasurement, fix_point,
                                                        linearise_fix, predicted_fix_sigma_h, raw_fix_sigma_m)
from starfusion.fusion.preintegration import predict_state
from starfusion.fusion.types import FrameObservation, FusionWarning, KeyframeState, KnownState, pose_cov_ecef
from starfusion.fusion.variance import VarianceComponent, estimate_variance_component
from starfusion.strapdown import so3_log
from starfusion.timeutil import NS_PER_S


@dataclass(frozen=True)
class _Working:
    """The state the next keyframe's prediction starts from (GTSAM types)."""

    pose: gtsam.Pose3
    v: np.ndarray
    bias: gtsam.imuBias.ConstantBias
    M: np.ndarray  # mount misalignment, camera side
    z: float = 0.0  # barometer offset
    c: gtsam.imuBias.ConstantBias = gtsam.imuBias.ConstantBias()  # turn-on bias (Gauss-Markov)


class Warnings:
    """The warnings of one run: kept for the result and issued as ``FusionWarning`` (an IMU gap once)."""

    def __init__(self) -> None:
        self.messages: list[str] = []
        self._seen: set[str] = set()

    def __call__(self, message: str) -> None:
        key = message.split(" after ")[0] if message.startswith("IMU gap") else message
        self.messages.append(message)
        if key not in self._seen or not message.startswith("IMU gap"):
            warnings.warn(message, FusionWarning, stacklevel=3)
        self._seen.add(key)


def next_resolve_s(elapsed_s: float, scheduled_s: float, every_s: float, dense_s: float) -> float:
    """When the re-solve that ran at ``elapsed_s`` (scheduled for ``scheduled_s``) runs next, in s after the
    start: every ``every_s`` until ``dense_s``, then at each doubling of it."""
    if elapsed_s + every_s < dense_s:
        return elapsed_s + every_s
    if elapsed_s < dense_s:
        return dense_s
    return max(scheduled_s, dense_s) * 2.0


class OnlineEstimator:
    """Incremental estimate over a flight's keyframes (``initialise`` at the first solved frame, then ``step``)."""

    def __init__(self, config: FusionConfig, imu, body_R_cam_nominal: np.ndarray, *, baro=None):
        self.cfg = config
        self.warn = Warnings()
        self.R_bc0 = np.asarray(body_R_cam_nominal, dtype=np.float64)
        self.imu = ImuModel(config, imu, self.R_bc0, self.warn)
        self.graph = KeyframeGraph()
        self.fixes = FixBuilder(config, self.imu, self.R_bc0, self.graph)
        self.backend = FixedLagBackend(config.fixed_lag_s) if config.fixed_lag_s > 0 else Isam2Backend()
        self.baro = baro  # (t_ns, height_m, sigma_m) arrays or None
        self.gauss_markov = is_gauss_markov(self.imu.noise)
        self.speed = OnlineSpeedChange(config.speed_change_floor_m_s2)
        self.current: _Working | None = None
        self.relinearisations = 0
        self.fixes_rejected = 0
        self.attitudes_rejected = 0
        self.flows_used = 0
        self.vehicle_accel_online: VarianceComponent | None = None
        self._va_samples: list[tuple[float, float, float]] = []  # (offset^2, coef, other) of each gated fix
        self._next_resolve_s = config.ablations.online_relinearise_s
        self._attitude_known = False
        self._att_sigma_arcsec = ATTITUDE_SIGMA_START_ARCSEC
        self._last_sigma_h = math.inf
        self._last_state_cov: np.ndarray | None = None  # the last keyframe's joint marginal (the prediction's)
        self._height_hold: float | None = None  # without a barometer: the start's height, held loosely
        # the mount's start: identity +- mount_sigma_deg, or a calibration carried from an earlier flight
        self.mount0, self.mount0_cov, self._mount_prior = np.eye(3), np.eye(3) * math.radians(config.mount_sigma_deg) ** 2, None
        # and the accelerometer bias's: zero +- the turn-on, or the calibration's repeatable part
        self._accel_prior = config.calibration.accel_bias_prior() if config.calibration is not None else None
        self._b0 = np.zeros(6) if self._accel_prior is None else np.r_[self._accel_prior[0], np.zeros(3)]
        if config.calibration is not None:
            M0, cov, moved = config.calibration.mount_prior(self.R_bc0, math.radians(config.mount_stability_arcsec / 3600.0))
            self.mount0, self.mount0_cov, self._mount_prior = M0, cov, (M0, cov)
            if moved > NOMINAL_CHANGE_WARN_RAD:
                self.warn(f"the calibration's nominal camera mount differs from this flight's by "
                          f"{math.degrees(moved) * 3600:.0f} arcsec: its misalignment is taken against this flight's nominal "
                          "(the same mount, surveyed again); a mount that was moved needs a new calibration")

    # -- the first keyframe --------------------------------------------------------------

    def initialise(self, t_ns: int, obs: FrameObservation, frame_index: int, known: KnownState | None = None) -> bool:
        """First state at a solved frame: attitude from the plate, position from an uncorrected fix.

        known: position and velocity known at the start (e.g. the last GNSS solution before it
        was lost), with their sigmas. False if the frame cannot start the estimate (no IMU
        samples over its exposure, free fall).
        """
        R = obs.ecef_R_cam @ (self.R_bc0 if self._mount_prior is None else self.R_bc0 @ self.mount0).T
        zero_bias = gtsam.imuBias.ConstantBias() if self._accel_prior is None else \
            gtsam.imuBias.ConstantBias(self._b0[:3], self._b0[3:])
        m = self.imu.exposure_mean(obs)
        if m is None:
            return False
        b = self._baro_near(t_ns)
        h0 = b[0] if b is not None else 0.0
        # rough fix: the vertical from the raw accelerometer (no velocity known yet; bias and mount the
        # calibration's where one was carried, else none)
        p, g_mag, _ = fix_point(obs.ecef_R_cam, m[0], m[1], R, np.zeros(3), self._b0, so3_log(self.mount0), h0,
                                self.R_bc0)
        if g_mag < 1.0:
            return False
        v0, sv = np.zeros(3), self.cfg.initial_velocity_sigma_m_s
        s = self.cfg.initial_position_sigma_m
        if known is not None:
            p, s = np.asarray(known.position_ecef_m, dtype=np.float64), known.position_sigma_m
            v0, sv = np.asarray(known.velocity_ecef_m_s, dtype=np.float64), known.velocity_sigma_m_s
        pose = gtsam.Pose3(gtsam.Rot3(R), p)
        if s is None:  # the raw fix is off by what it could not take out: bias, mount, velocity (the turn term)
            s = self._raw_fix_sigma_m(obs, m, pose, v0, sv)
        graph, values, stamps, joint_cov = start_priors(t_ns, pose, v0, s, sv, self.imu.noise, self.cfg,
                                                        mount=self._mount_prior, accel_bias=self._accel_prior)
        self.graph.add_all(graph)  # the priors belong to the batch problem too
        self._last_sigma_h = s
        self._last_state_cov = joint_cov  # the first fix's prediction: the priors
        g = self.graph
        g.t = [t_ns]
        g.frames[0] = obs
        g.frame_used = [True]
        g.frame_index = [frame_index]
        self.current = _Working(pose, v0, zero_bias, self.mount0, c=zero_bias)
        self._add_frame_factors(0, obs, graph, gate=False)
        self.imu.calibrate(obs)
        self._add_baro(0, t_ns, graph)
        self.backend.add(graph, values, stamps)
        self._last_state_cov = self._state_cov(0)
        self._record(0, frame_used=True)
        return True

    def _raw_fix_sigma_m(self, obs: FrameObservation, m, pose: gtsam.Pose3, v0: np.ndarray, sv: float) -> float:
        """Per horizontal axis, the raw first fix's error from the start's own priors (``raw_fix_sigma_m``)."""
        R, p = pose.rotation().matrix(), np.asarray(pose.translation())
        fm = linearise_fix(obs.ecef_R_cam, obs.attitude_cov_cam_rad2, obs.exposure_s, m[0], m[1], R, p, v0,
                           self._b0, self.mount0, self.R_bc0,
                           gyro_noise_rad_s_rt_hz=self.imu.noise.gyro_noise_rad_s_rt_hz,
                           accel_noise_m_s2_rt_hz=self.imu.noise.accel_noise_m_s2_rt_hz,
                           vehicle_accel_var=self.fixes.vehicle_accel_var)
        assert fm is not None  # free fall was refused before
        prior_cov = start_priors(obs.t_ns, pose, v0, 1.0, sv, self.imu.noise, self.cfg, mount=self._mount_prior,
                                 accel_bias=self._accel_prior)[3]
        return raw_fix_sigma_m(fm, R, prior_cov)

    # -- each later keyframe -------------------------------------------------------------

    def step(self, t_ns: int, obs: FrameObservation | None, frame_index: int | None = None, flow=None,
             trail=None) -> None:
        """Add the keyframe at ``t_ns`` (with its frame, if solved) and update the online estimate.

        frame_index: the frame taken at this keyframe (solved or not); flow(i_prev, i, prev_R_cur_pred)
        -> StarFlow | None gives the camera's rotation between consecutive frames from their stars;
        trail(i, guess) -> TrailRate | None the camera's rate during frame i's exposure from its
        stars' smear, with guess(exposure_s) -> (the gyro's rate in camera axes, its sigma) or None.
        A GTSAM failure raises RuntimeError (``rollback`` then forgets the keyframe).
        """
        g = self.graph
        k = len(g.t)
        t_prev = g.t[-1]
        if t_ns <= t_prev:
            self.warn(f"keyframe at t={t_ns} ns is not after the last one ({t_prev} ns): skipped (stamp out of order)")
            return
        cur = self.current
        dt_s = (t_ns - t_prev) / NS_PER_S
        pim = self.imu.preintegrate(k, t_prev, t_ns, cur.bias)
        pose_i, v_i = cur.pose, cur.v
        self.speed.set_previous(t_prev, v_i)
        g_i = gravitation_and_gradient(np.asarray(pose_i.translation()))[0]
        pose_j, v_j = predict_state(pim, pose_i, v_i, cur.bias, g_i)
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        values.insert(X(k), pose_j)
        values.insert(V(k), v_j)
        values.insert(B(k), cur.bias)
        values.insert(G(k - 1), g_i)
        values.insert(M(k), gtsam.Rot3(cur.M))
        values.insert(Z(k), np.array([cur.z]))
        graph.add(mount_walk(k, dt_s, self.cfg.mount_rw_arcsec_rt_s))
        graph.add(baro_offset_walk(k, dt_s, self.cfg.baro_drift_m_rt_s))
        stamps = {X(k): t_ns, V(k): t_ns, B(k): t_ns, G(k - 1): t_prev, M(k): t_ns, Z(k): t_ns}
        if self.gauss_markov:
            values.insert(C(k), cur.c)
            graph.add(bias_mean_link(k, self.imu.noise, dt_s))
            graph.add(gauss_markov_pull(k, self.imu.noise, dt_s, first=False))
            stamps[C(k)] = t_ns
        g.add_all(graph)
        g.imu_factor_index[k] = g.factors.size()
        for f in (imu_factor(k, pim), gravity_link(X(k - 1), G(k - 1), self.cfg.gravity_sigma_m_s2)):
            graph.add(f)
            g.add(f)
        g.t.append(t_ns)
        g.frame_used.append(obs is not None)
        self.current = _Working(pose_j, v_j, cur.bias, cur.M, cur.z, cur.c)
        if obs is not None:
            g.frames[k] = obs
            if self._add_frame_factors(k, obs, graph, gate=True):
                self.imu.calibrate(obs)  # applies from the next interval on
        prev_frame = g.frame_index[-1] if g.frame_index else None
        g.frame_index.append(frame_index)
        if flow is not None and frame_index is not None and prev_frame is not None and frame_index == prev_frame + 1:
            body_R_cam = self.R_bc0 @ cur.M
            sf = flow(prev_frame, frame_index, camera_rotation_predicted(pim.deltaRij().matrix(), body_R_cam))
            if sf is not None:
                f = flow_factor(k, sf.prev_R_cur, sf.cov_rad2, pose_i, pose_j, pim.deltaTij(), body_R_cam,
                                self._mount_cov(k - 1), frame_time_sigma_s=self.cfg.frame_time_sigma_s,
                                huber_k=self.cfg.huber_k)
                graph.add(f)
                g.add(f)
                self.flows_used += 1
        if trail is not None and frame_index is not None:
            f = self._trail_factor(k, t_ns, cur, trail, frame_index)
            if f is not None:
                graph.add(f)
                g.add(f)
        self._add_baro(k, t_ns, graph)
        self.backend.add(graph, values, stamps)
        elapsed_s = (t_ns - g.t[0]) / NS_PER_S
        if self._next_resolve_s > 0 and self.backend.restartable and elapsed_s >= self._next_resolve_s:
            self._resolve()
            self._next_resolve_s = self._next_resolve_at(elapsed_s)
        self._record(k, obs is not None)

    def rollback(self) -> None:
        """Forget a keyframe whose update failed: its states and factors leave the batch graph."""
        t_dropped = self.graph.rollback()
        if t_dropped is not None:
            self.speed.forget(t_dropped)  # the dropped frame's change of speed

    @property
    def state_cov(self) -> np.ndarray | None:
        """The last keyframe's joint marginal of pose, velocity, bias and mount (18 x 18, GTSAM tangent order), or None."""
        return self._last_state_cov

    def predicted_up_cam(self) -> np.ndarray:
        """The estimate's vertical in the camera frame (for the next frame's refraction): the local normal."""
        cur = self.current
        R = cur.pose.rotation().matrix()
        lat, lon, _ = earth.geodetic_from_ecef(np.asarray(cur.pose.translation()))
        up_body = R.T @ earth.ecef_R_enu(float(lat), float(lon))[:, 2]
        return (self.R_bc0 @ cur.M).T @ up_body

    # -- what a frame adds ---------------------------------------------------------------

    def _add_frame_factors(self, k: int, obs: FrameObservation, graph, gate: bool) -> bool:
        """The frame's attitude and fix factors; False if its plate attitude was refused (a false match?)."""
        cur = self.current
        accepted = True
        if self.cfg.coupling == "loose":
            self.graph.attitude_ok.add(k)  # no attitude gate: every solved frame's plate counts
        else:
            half = int(ATTITUDE_RATE_HALF_WINDOW_S * NS_PER_S)
            m = self.imu.mean(obs.t_ns - half, obs.t_ns + half)
            omega = float(np.linalg.norm(m[1])) if m is not None else 0.0
            af = self._attitude_factor(k, obs, cur.pose.rotation().matrix(), cur.M, omega)
            accepted = af is not None
            if af is not None:
                self.graph.attitude_ok.add(k)
                graph.add(af)
                self.graph.add(af)
        self._add_fix_factors(k, obs, cur, graph, gate)
        return accepted

    def _attitude_factor(self, k: int, obs: FrameObservation, R_pred: np.ndarray, M_hat: np.ndarray, omega_cam: float):
        innov = math.degrees(float(np.linalg.norm(gtsam.Rot3.Logmap(gtsam.Rot3(obs.ecef_R_cam.T @ R_pred @ self.R_bc0 @ M_hat)))))
        innov *= 3600
        if self._attitude_known and innov > max(self.cfg.attitude_gate_arcsec, 6 * self._att_sigma_arcsec):
            self.attitudes_rejected += 1
            self.warn(f"plate attitude at t={obs.t_ns} ns rejected: {innov:.0f}\" from the prediction (false match?)")
            return None
        return attitude_factor(k, obs.ecef_R_cam, obs.attitude_cov_cam_rad2, self.R_bc0,
                               floor_rad=math.radians(self.cfg.attitude_floor_arcsec / 3600.0),
                               timing_rad=self.cfg.frame_time_sigma_s * omega_cam, huber_k=self.cfg.huber_k)

    def _add_fix_factors(self, k: int, obs: FrameObservation, state: _Working, graph, gate: bool) -> None:
        """The frame's fix (and transport-rate) factors, linearised at ``state``, the prediction at keyframe k."""
        abl = self.cfg.ablations
        if not (abl.use_fixes or abl.use_transport_rate):
            return
        g = self.graph
        ff = self._fix_factor(k, obs, state, gate)
        if ff is not None and abl.use_fixes:
            g.fix_factor_index[k] = g.add(ff)
            graph.add(ff)
        tf = self.fixes.transport(k) if ff is not None and abl.use_transport_rate else None
        if tf is not None:
            g.transport_factor_index[k] = g.add(tf)
            graph.add(tf)

    def _fix_factor(self, k: int, obs: FrameObservation, state: _Working, gate: bool):
        """The fix at the prediction; gated (and its offset fed to the vehicle-acceleration estimate) when ``gate``."""
        R, p = state.pose.rotation().matrix(), np.asarray(state.pose.translation())
        fm = self.fixes.measurement(k, obs, R, p, state.v, state.bias, state.M, self._speed_rate,
                                    state_cov=self._last_state_cov)
        if fm is None:
            return None
        if gate:
            self.fixes.gate_sigma_h[k] = self._predicted_fix_sigma_h(fm, R)
            passed, offset_m = self.fixes.passes_gate(k, fm, p)
            if self.cfg.estimate_vehicle_accel:
                self._vehicle_accel_innovation(offset_m, fm, self.fixes.gate_sigma_h[k])
            if not passed:
                self.fixes_rejected += 1
                self.warn(f"fix at t={obs.t_ns} ns rejected: {offset_m:.0f} m from the prediction "
                          f"(gate {self.cfg.fix_gate_sigma} sigma)")
                return None
        return self.fixes.accept(k, fm)

    def _speed_rate(self, k: int, v: np.ndarray, R: np.ndarray, state_cov: np.ndarray | None) -> float:
        """The prediction's change of speed at keyframe k (``OnlineSpeedChange``), kept for the re-solve."""
        if state_cov is None:
            return 0.0
        self.graph.speed_rate_online[k] = self.speed.rate(self.graph.t[k], v, R, state_cov)
        return self.graph.speed_rate_online[k]

    def _predicted_fix_sigma_h(self, fm: FixMeasurement, R: np.ndarray) -> float:
        """The prediction's sigma of the fix, from the last keyframe's joint marginal
        (``predicted_fix_sigma_h``); its position's alone where that marginal failed."""
        if self._last_state_cov is None:
            return self._last_sigma_h
        return predicted_fix_sigma_h(fm, R, self._last_state_cov)

    def _vehicle_accel_innovation(self, offset_m: float, fm: FixMeasurement, pred_sigma_h_m: float) -> None:
        """Online: the fix's offset from the prediction (refused fixes too); every VA_EVERY, a new sigma.

        The offset's variance is the fix's plus the prediction's (pred_sigma_h_m: both axes
        together), so nothing the later fixes do to the estimate enters it. Refused fixes count:
        in gusts after calm air the gate refuses the fixes that would widen it.
        """
        self._va_samples.append((offset_m**2, fm.var_coef, fm.var_other + (pred_sigma_h_m**2 + fm.var_along) / 2.0))
        if len(self._va_samples) % VA_EVERY == 0:
            va = estimate_variance_component(*np.array(self._va_samples[-VA_WINDOW:]).T)
            if va is not None:
                self.fixes.vehicle_accel_var = va.variance
                self.vehicle_accel_online = va

    def _trail_factor(self, k: int, t_ns: int, cur: _Working, trail, frame_index: int):
        """Star trails within the frame's exposure as a prior on the gyro bias B(k) (``factors.star_trail``)."""
        R_bc = self.R_bc0 @ cur.M
        b_g = np.asarray(cur.bias.gyroscope())
        sc = self._last_state_cov
        bg_var = 0.0 if sc is None else float(np.max(np.linalg.eigvalsh(sc[STATE_COV_GYRO_BIAS, STATE_COV_GYRO_BIAS])))
        seen: dict = {}

        def guess(exposure_s: float):
            half = int(0.5 * exposure_s * NS_PER_S)
            m = self.imu.mean(t_ns - half, t_ns + half)
            if m is None or not (exposure_s > 0):
                return None
            seen["w"], seen["white"] = m[1], self.imu.gyro_rate_sigma(exposure_s) ** 2
            return R_bc.T @ (m[1] - b_g), math.sqrt(seen["white"] + bg_var)

        try:
            tr = trail(frame_index, guess)
        except np.linalg.LinAlgError:  # a degenerate star field: no trail rate, not a failed run
            return None
        if tr is None or "w" not in seen:
            return None
        made = trail_bias_prior(k, t_ns, tr.rate_cam_rad_s, tr.cov_rad2_s2, seen["w"], cur.bias, R_bc,
                                self._mount_cov(k - 1), gyro_white_var=seen["white"],
                                gyro_scale_error=self.imu.noise.gyro_scale_error, bias_var=bg_var,
                                huber_k=self.cfg.huber_k)
        if made is None:
            return None
        factor, said = made
        self.graph.trail_biases.append(said)
        return factor

    def _add_baro(self, k: int, t_ns: int, graph) -> None:
        b = self._baro_near(t_ns)
        if b is None:
            if self.baro is not None and len(self.baro[0]):
                return  # a barometer gap: coast
            # no barometer at all: hold the height loosely at its start so the vertical channel cannot run away
            if self._height_hold is None:
                self._height_hold = float(earth.geodetic_from_ecef(np.asarray(self.current.pose.translation()))[2])
            b = (self._height_hold, self.cfg.no_baro_height_sigma_m)
        f = baro_height(X(k), Z(k), b[0], math.hypot(b[1], self.cfg.baro_sigma_m))
        graph.add(f)
        self.graph.add(f)

    def _baro_near(self, t_ns: int) -> tuple[float, float] | None:
        """The barometer's (height m, sigma m) nearest t_ns within BARO_MATCH_S, or None."""
        if self.baro is None or len(self.baro[0]) == 0:
            return None
        tb = self.baro[0]
        i = int(np.searchsorted(tb, t_ns))
        best = None
        for j in (i - 1, i):
            if 0 <= j < len(tb) and abs(int(tb[j]) - t_ns) <= BARO_MATCH_S * NS_PER_S:
                if best is None or abs(int(tb[j]) - t_ns) < abs(int(tb[best]) - t_ns):
                    best = j
        if best is None:
            return None
        return float(self.baro[1][best]), float(self.baro[2][best])

    # -- the estimate after each update --------------------------------------------------

    def _record(self, k: int, frame_used: bool) -> None:
        """Keyframe k's estimate: the online state, the gates' sigmas, the next prediction's start."""
        pose, v, bias, Mh, cov = self.backend.estimate(k)
        R = pose.rotation().matrix()
        cov_p = R @ cov[3:, 3:] @ R.T
        if not (np.all(np.isfinite(np.asarray(pose.translation()))) and np.all(np.isfinite(cov_p))):
            raise InputError("non-finite estimate")
        if k > 0:
            if frame_used and self.cfg.coupling == "tight":
                self._attitude_known = True
            # the attitude gate's sigma is the marginal at every keyframe, so it grows across a run of
            # refused or missing frames (a turn without stars) instead of staying at the last frame's
            self._att_sigma_arcsec = math.degrees(math.sqrt(max(np.max(np.linalg.eigvalsh(cov[:3, :3])), 0.0))) * 3600
            lat, lon, _ = earth.geodetic_from_ecef(np.asarray(pose.translation()))
            E = earth.ecef_R_enu(float(lat), float(lon))
            ce = E.T @ cov_p @ E
            self._last_sigma_h = math.sqrt(max(ce[0, 0] + ce[1, 1], 0.0))
            self._last_state_cov = self._state_cov(k)
        z = float(self.backend.vector(Z(k))[0])
        c = self.backend.bias(C(k)) if self.gauss_markov else gtsam.imuBias.ConstantBias()
        self.current = _Working(pose, v, bias, Mh, z, c)
        self.graph.states.append(KeyframeState(
            t_ns=self.graph.t[k], position_ecef_m=np.asarray(pose.translation()), velocity_ecef_m_s=v, ecef_R_body=R,
            accel_bias_m_s2=bias.accelerometer(), gyro_bias_rad_s=bias.gyroscope(), cov_position_ecef_m2=cov_p,
            frame_used=frame_used, mount_R_cam=Mh, baro_offset_m=z, bias_mean=np.r_[c.accelerometer(), c.gyroscope()],
            cov_pose_ecef=pose_cov_ecef(R, cov)))

    def _state_cov(self, k: int) -> np.ndarray | None:
        """Joint marginal covariance of keyframe k's pose, velocity, bias and mount (18 x 18), or None."""
        try:
            cov = self.backend.joint_marginal([X(k), V(k), B(k), M(k)])
        except RuntimeError:  # an indeterminate system: the gate falls back to the position's sigma
            return None
        return cov if np.all(np.isfinite(cov)) else None

    def _mount_cov(self, k: int) -> np.ndarray:
        """Marginal covariance of the mount misalignment M(k) (rad^2, camera side)."""
        try:
            return self.backend.marginal(M(k))
        except RuntimeError:  # e.g. already marginalised by the fixed-lag smoother
            return self.mount0_cov

    # -- the re-solve --------------------------------------------------------------------

    def _next_resolve_at(self, elapsed_s: float) -> float:
        abl = self.cfg.ablations
        return next_resolve_s(elapsed_s, self._next_resolve_s, abl.online_relinearise_s, abl.online_relinearise_dense_s)

    def _resolve(self) -> None:
        """Gauss-Newton over the graph so far from the online estimate, then iSAM2 restarted there.

        Causal: only the keyframes up to now. The fix factors are rebuilt at the estimate with the
        online speed changes (as the smoother's first pass); fixes the online gate refused are
        retried against it (as when smoothing). The online bias walk is kept.
        """
        try:
            values = self.backend.all_values()
            graph, _ = rebuilt_graph(self.graph, self.fixes, self.imu, self.cfg, values, keep_walk=True,
                                     speed=self.fixes.online_speed_rates())
            values, _ = gauss_newton(graph, values, len(self.graph), self.warn, label="online re-solve")
            k = len(self.graph) - 1
            newest = [key for key in (X(k), V(k), B(k), M(k), Z(k), C(k)) if values.exists(key)]
            backend = Isam2Backend()
            backend.add(graph, values, {}, newest)
        except RuntimeError as exc:  # e.g. an indeterminate system: the online estimate goes on without it
            self.warn(f"online re-solve at t={self.graph.t[-1]} ns failed ({str(exc).strip().splitlines()[0]}); "
                      "iSAM2 goes on as it was")
            return
        self.backend = backend
        self.relinearisations += 1

    def start_values(self) -> gtsam.Values:
        """Where the batch smoother starts: each state as last solved online.

        (A full linear solve at the online linearisation points was measured a worse start
        after a km-scale shift; the fixed-lag smoother has forgotten old states, so its
        online states are used.)
        """
        values = self.backend.all_values()
        return values if values is not None else self.graph.values_from_states(self.gauss_markov)


__all__ = ["OnlineEstimator", "Warnings", "next_resolve_s"]
