"""`starfusion simulate`: a flight with ground truth, written as an MCAP flight log.

Joins the pieces: trajectory truth (``sim.flight``) -> IMU samples
(``sim.imu``) -> star-camera frames rendered at the true camera attitude with
motion smear (``sim.sky``) -> GNSS truth -> barometer (``starfusion.baro``,
standard atmosphere with a drifting offset) -> ``flightlog.FlightLogWriter``.
Messages are written in time order and the file is flushed every few frames,
so an interrupted run leaves a readable log. Deterministic for a seed: every
frame has its own random stream, so parallel rendering gives the same file.
"""

from __future__ import annotations

import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from starfusion import earth
from starfusion.camera import CameraModel
from starfusion.errors import InputError
from starfusion.timeutil import NS_PER_S

Progress = Callable[[str], None]


BINNINGS = (1, 2)  # the star camera read out at full resolution or 2x2 binned


@dataclass(frozen=True)
class SimulationConfig:
    """What to fly and how the sensors behave (docs/sensors.md defaults).

    frame_rate_hz 0 writes no frames (IMU/GNSS only). cloud_gaps: (start_s,
    duration_s) windows with overcast (stars hidden). clock_offset_s and
    frame_jitter_s: error of the frame stamps (stamp = true mid-exposure +
    offset + jitter). deflection_*_arcsec: deflection of the vertical applied
    to gravity and to the sky seen (the plumb line defines the zenith).
    binning: 1 or 2 (2x2 binning of the star camera: a quarter of the pixels).
    readout_time_s: the rolling shutter's first row to last (the ASI178MM's ~16 ms; 0 = a global
    shutter); the log's camera_info carries the row time (docs/flight_log.md).
    baro_rate_hz 0 writes no /baro topic. The barometer measures
    ``starfusion.baro.pressure_pa_from_height_m(h + offset(t)) + noise``: h
    the true geodetic height, offset(t) a weather/QNH offset in m drawn once
    per flight from N(0, baro_offset_sigma_m) that drifts as a random walk of
    baro_drift_m_per_h per sqrt(hour), noise white with baro_noise_pa 1-sigma.
    airframe_seed: what belongs to the airframe rather than the flight, drawn from this seed
    instead of ``seed`` (None, the default: from ``seed``, as before): the camera mount's
    misalignment (``camera_misalignment_deg`` per axis) and the IMU's repeatable errors (scale
    factors and axis misalignments of both triads). Two flights with one airframe_seed and
    different seeds are two flights of one airframe: the turn-on biases (a new power cycle),
    the noise and the route differ.
    """

    profile: str = "fixed_wing"
    duration_s: float = 600.0
    start_utc_ns: int = 1_764_000_000 * NS_PER_S  # 2025-11-24T16:00:00Z; pass your own
    start_latitude_deg: float = 47.0
    start_longitude_deg: float = 8.0
    start_heading_deg: float = 0.0
    start_height_m: float = 0.0
    imu_grade: str = "tactical"
    imu_rate_hz: float = 100.0
    frame_rate_hz: float = 1.0
    exposure_s: float = 0.5
    gnss_rate_hz: float = 10.0
    truth_rate_hz: float = 10.0
    camera_misalignment_deg: float = 0.1
    clock_offset_s: float = 0.0
    frame_jitter_s: float = 0.001
    cloud_gaps: tuple[tuple[float, float], ...] = ()
    turbulence_m_s2: float = 0.0  # RMS gust acceleration per axis (flight.make_trajectory); 0 = calm air
    turbulence: str = "calm"  # or Dryden "light" / "moderate" / "severe" (sim.turbulence; not for the ship)
    deflection_xi_arcsec: float = 0.0
    deflection_eta_arcsec: float = 0.0
    binning: int = 1
    readout_time_s: float = 0.016
    baro_rate_hz: float = 10.0
    baro_noise_pa: float = 3.0
    baro_offset_sigma_m: float = 30.0
    baro_drift_m_per_h: float = 5.0
    frame_format: str = "raw"
    compression: str = "zstd"
    seed: int = 1
    workers: int = 2
    airframe_seed: int | None = None

    def __post_init__(self) -> None:
        for name in ("duration_s", "imu_rate_hz", "exposure_s", "gnss_rate_hz", "truth_rate_hz"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise InputError(f"{name}={v}: pass a positive number")
        if not (math.isfinite(self.frame_rate_hz) and 0 <= self.frame_rate_hz <= 10):
            raise InputError(f"frame_rate_hz={self.frame_rate_hz}: pass 0 (no frames) to 10 Hz")
        if self.frame_rate_hz and self.exposure_s >= 1.0 / self.frame_rate_hz:
            raise InputError(f"exposure {self.exposure_s} s does not fit a {self.frame_rate_hz} Hz frame rate")
        if not (math.isfinite(self.baro_rate_hz) and 0 <= self.baro_rate_hz <= 1000):
            raise InputError(f"baro_rate_hz={self.baro_rate_hz}: pass 0 (no barometer) to 1000 Hz")
        if not (math.isfinite(self.readout_time_s) and 0 <= self.readout_time_s <= min(0.5, self.exposure_s)):
            raise InputError(f"readout_time_s={self.readout_time_s}: pass the rolling shutter's readout, 0 (global) "
                             "to the exposure time (and at most 0.5 s)")
        for name in ("baro_noise_pa", "baro_offset_sigma_m", "baro_drift_m_per_h", "turbulence_m_s2"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise InputError(f"{name}={v}: pass a finite number >= 0")
        from starfusion.sim.turbulence import check_turbulence

        check_turbulence(self.profile, self.turbulence, self.turbulence_m_s2)  # here too: refused before any output
        if self.binning not in BINNINGS:
            raise InputError(f"binning={self.binning}: pass one of {', '.join(map(str, BINNINGS))}")
        for start, dur in self.cloud_gaps:
            if not (start >= 0 and dur > 0):
                raise InputError(f"cloud gap ({start}, {dur}): pass start_s >= 0 and duration_s > 0")
        if int(self.workers) < 1:
            raise InputError(f"workers={self.workers}: pass 1 or more")
        if self.airframe_seed is not None and (isinstance(self.airframe_seed, bool) or not isinstance(self.airframe_seed, int)
                                               or self.airframe_seed < 0):
            raise InputError(f"airframe_seed={self.airframe_seed!r}: pass a whole number >= 0, or None (from seed)")


@dataclass(frozen=True)
class SimulationSummary:
    path: str
    duration_s: float
    frames: int
    imu_samples: int
    gnss_samples: int
    wall_time_s: float
    file_size_bytes: int
    body_R_cam: np.ndarray = field(repr=False)
    baro_samples: int = 0

    @property
    def real_time_factor(self) -> float:
        return self.duration_s / self.wall_time_s


def config_from_json(source) -> SimulationConfig:
    """A SimulationConfig from a JSON manifest (datasets/sample_flight.json): its fields,
    with ``start_utc`` as ISO 8601 text; ``name`` and ``description`` are ignored."""
    import json
    from dataclasses import fields

    from starfusion.timeutil import parse_utc_ns

    try:
        data = json.load(source) if hasattr(source, "read") else json.loads(Path(source).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise InputError(f"simulation config {source}: cannot read it as JSON ({exc})") from exc
    data = {k: v for k, v in data.items() if k not in ("name", "description")}
    if "start_utc" in data:
        data["start_utc_ns"] = parse_utc_ns(data.pop("start_utc"))
    known = {f.name for f in fields(SimulationConfig)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise InputError(f"simulation config {source}: unknown key(s) {unknown}; see SimulationConfig")
    if "cloud_gaps" in data:
        data["cloud_gaps"] = tuple(tuple(g) for g in data["cloud_gaps"])
    return SimulationConfig(**data)


def truth_at(log, t_ns: int) -> tuple[float, float, float, np.ndarray]:
    """Geodetic truth (lat_deg, lon_deg, height_m) nearest ``t_ns`` in a simulated log, and the
    true zenith in the camera frame (from the truth attitude and the log's body->star_camera)."""
    k = int(np.argmin(np.abs(log.truth.t_ns - int(t_ns))))
    cam_R = log.truth.ecef_R_body[k] @ log.require_mounting().body_R_cam
    lat, lon, h = earth.geodetic_from_ecef(log.truth.position_ecef_m[k])
    up_cam = cam_R.T @ (earth.ecef_R_enu(lat, lon) @ np.array([0.0, 0.0, 1.0]))
    return float(lat), float(lon), float(h), up_cam


def stderr_progress(message: str) -> None:
    print(f"\r{message}", end="", file=sys.stderr, flush=True)


def camera_for(binning: int, readout_time_s: float | None = None) -> tuple[CameraModel, object]:
    """The ZWO ASI178MM + 16 mm star camera (binned 2x2 on request) and its sensor model; readout_time_s
    replaces the sensor's rolling-shutter readout (0: a global shutter)."""
    from dataclasses import replace

    from starfusion.sim import SensorModel

    sensor = SensorModel()
    if readout_time_s is not None:
        sensor = replace(sensor, readout_time_s=float(readout_time_s))
    if binning == 2:
        # 2x2 binning: 4.8 um pixels, 4x the charge per pixel, same read noise per read
        sensor = replace(sensor, name=sensor.name + ", 2x2 binned", width_px=sensor.width_px // 2,
                         height_px=sensor.height_px // 2, pixel_pitch_um=sensor.pixel_pitch_um * 2,
                         full_well_e=sensor.full_well_e * 4, psf_sigma_px=sensor.psf_sigma_px / 2)
    return sensor.camera_model(), sensor


# --- frame rendering (runs in worker processes) ---------------------------------

_WORKER: dict = {}
# Set (by the CLI and benchmarks) before numpy loads: each rendering process
# then runs single-threaded instead of oversubscribing the cores.
THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def _render_job(job):
    from starfusion.sim import SkyScene, render_frame

    scene_kwargs, seed_seq = job
    camera, sensor = _WORKER["camera"], _WORKER["sensor"]
    scene = SkyScene(**scene_kwargs)
    frame = render_frame(scene, camera, sensor, np.random.default_rng(seed_seq))
    return frame.image


def _worker_init(camera, sensor):
    _WORKER["camera"] = camera
    _WORKER["sensor"] = sensor


def _pool_worker_init(camera, sensor):
    """A render worker: forked, it inherits the command's SIGTERM handler (which raises
    KeyboardInterrupt so that outputs are closed), but the pool ends its workers with SIGTERM and
    waits for them to die (with the handler a worker could survive it, and the pool hung at the end
    of a flight); Ctrl-C is the parent's to handle."""
    import signal

    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _worker_init(camera, sensor)


def _frame_scene(cfg: SimulationConfig, traj, mount, t_s: float, t_ns: int, clouded: bool) -> dict:
    truth = traj.sample(np.array([t_s]))
    lat, lon, h = float(truth.latitude_deg[0]), float(truth.longitude_deg[0]), float(truth.height_m[0])
    ecef_R_body = truth.ecef_R_body[0]
    # the camera sees the sky about the plumb line: astronomical = geodetic + deflection
    lat_astro = lat + cfg.deflection_xi_arcsec / 3600.0
    lon_astro = lon + cfg.deflection_eta_arcsec / 3600.0 / math.cos(math.radians(lat))
    enu_R_cam = earth.ecef_R_enu(lat_astro, lon_astro).T @ ecef_R_body @ mount.body_R_cam
    # rate relative to the Earth: the renderer adds the sky's diurnal motion itself
    omega_rel_body = truth.omega_ib_body_rad_s[0] - ecef_R_body.T @ earth.EARTH_RATE_ECEF_RAD_S
    omega_cam = mount.body_R_cam.T @ omega_rel_body
    kwargs = dict(
        t_utc_ns=int(t_ns), latitude_deg=lat_astro, longitude_deg=(lon_astro + 180.0) % 360.0 - 180.0, height_m=h,
        enu_R_cam=enu_R_cam, exposure_s=cfg.exposure_s, angular_velocity_cam_rad_s=omega_cam,
        rotation_path_cam_rad=_camera_path(traj, mount, t_s, cfg.exposure_s + cfg.readout_time_s),
        pressure_hpa=1013.25 * math.exp(-max(h, 0.0) / 8434.5),
    )
    if clouded:
        kwargs.update(cloud_cover_fraction=1.0, cloud_transmission=0.003)
    return kwargs


# Attitude samples across one exposure for the renderer (linear in between): a quadratic angle's chord
# error is alpha h^2 / 8, so 64 steps follow a small drone's roll-in (35 deg/s^2 over 0.5 s) to 1"
# (16 steps: 16", and the exposure's ends, inside the span widened by a rolling shutter's readout, fall
# between samples).
_PATH_SAMPLES = 65


def _camera_path(traj, mount, t_s: float, span_s: float) -> np.ndarray:
    """The camera's true rotation relative to the ground from mid-exposure to _PATH_SAMPLES times
    across span_s (the exposure and the rolling shutter's readout; rotation vectors in the mid-exposure
    camera frame; SkyScene.rotation_path_cam_rad)."""
    taus = np.linspace(-0.5, 0.5, _PATH_SAMPLES) * span_s
    s = traj.sample(t_s + taus)
    ecef_R_cam = s.ecef_R_body @ mount.body_R_cam
    mid = ecef_R_cam[_PATH_SAMPLES // 2]
    # the ground (ECEF) turns with the Earth; the renderer adds the sky's diurnal motion itself
    rel = np.einsum("ji,kjl->kil", mid, ecef_R_cam)  # cam(0) <- cam(t), relative to ECEF
    path = _rotvec_of(rel)
    path[_PATH_SAMPLES // 2] = 0.0
    return path


def _rotvec_of(R: np.ndarray) -> np.ndarray:
    """Rotation vectors of (K, 3, 3) rotations (angles below pi)."""
    c = np.clip((np.trace(R, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    angle = np.arccos(c)
    axis = np.stack((R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]), axis=1)
    s = np.sin(angle)
    scale = np.where(s > 1e-12, angle / (2.0 * np.where(s > 1e-12, s, 1.0)), 0.5)
    return axis * scale[:, None]


def _baro_samples(cfg: SimulationConfig, traj, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Barometer sample times (s from the start), pressures (Pa) and the true height offset (m) at each."""
    from starfusion.baro import pressure_pa_from_height_m

    if cfg.baro_rate_hz <= 0:
        z = np.zeros(0)
        return z, z, z
    t = np.arange(0.0, cfg.duration_s + 1e-9, 1.0 / cfg.baro_rate_hz)
    offset0 = cfg.baro_offset_sigma_m * rng.standard_normal()
    steps = cfg.baro_drift_m_per_h * np.sqrt(np.diff(t) / 3600.0) * rng.standard_normal(len(t) - 1)
    offset = offset0 + np.concatenate([[0.0], np.cumsum(steps)])
    noise = cfg.baro_noise_pa * rng.standard_normal(len(t))
    h = traj.sample(t).height_m
    return t, pressure_pa_from_height_m(h + offset) + noise, offset


def simulate_flight(config: SimulationConfig, path: str | os.PathLike, *, progress: Progress | None = stderr_progress) -> SimulationSummary:
    """Simulate ``config`` and write the flight log to ``path`` (docs/flight_log.md)."""
    from starfusion.flightlog.types import CameraInfo, StaticTransform
    from starfusion.flightlog.writer import FlightLogWriter
    from starfusion.sim.flight import make_trajectory
    from starfusion.sim.imu import camera_mount, synthesize_imu

    t_wall = time.perf_counter()
    cfg = config
    root = np.random.SeedSequence(cfg.seed)
    ss_imu, ss_mount, ss_stamp, ss_frames = root.spawn(4)
    # spawned after the first four (spawn key (4,)): those, and so IMU, mount, stamps and
    # frames, are bit-identical to flights simulated before the barometer existed
    (ss_baro,) = root.spawn(1)
    gravity = earth.GravityModel(cfg.deflection_xi_arcsec, cfg.deflection_eta_arcsec)
    traj = make_trajectory(cfg.profile, cfg.duration_s, cfg.start_latitude_deg, cfg.start_longitude_deg,
                           cfg.start_heading_deg, cfg.seed, t0_utc_ns=cfg.start_utc_ns, start_height_m=cfg.start_height_m,
                           turbulence_m_s2=cfg.turbulence_m_s2, turbulence=cfg.turbulence)
    repeatable = None
    if cfg.airframe_seed is not None:  # the airframe's own streams: its IMU's repeatable errors, its mount
        ss_air_imu, ss_mount = np.random.SeedSequence(cfg.airframe_seed).spawn(2)
        repeatable = np.random.default_rng(ss_air_imu)
    imu = synthesize_imu(traj, cfg.imu_rate_hz, cfg.imu_grade, np.random.default_rng(ss_imu), gravity=gravity,
                         repeatable_rng=repeatable)
    mount = camera_mount(np.random.default_rng(ss_mount), cfg.camera_misalignment_deg)
    camera, sensor = camera_for(cfg.binning, cfg.readout_time_s)

    # frames: true mid-exposure times, from one exposure after the start
    if cfg.frame_rate_hz > 0:
        t_frames = np.arange(cfg.exposure_s, cfg.duration_s - cfg.exposure_s / 2, 1.0 / cfg.frame_rate_hz)
    else:
        t_frames = np.zeros(0)
    stamp_rng = np.random.default_rng(ss_stamp)
    stamp_err_s = cfg.clock_offset_s + cfg.frame_jitter_s * stamp_rng.standard_normal(len(t_frames))
    frame_seeds = ss_frames.spawn(len(t_frames))
    clouded = [any(s <= t < s + d for s, d in cfg.cloud_gaps) for t in t_frames]

    t_gnss = np.arange(0.0, cfg.duration_s + 1e-9, 1.0 / cfg.gnss_rate_hz)
    gnss = traj.sample(t_gnss)
    t_truth = np.arange(0.0, cfg.duration_s + 1e-9, 1.0 / cfg.truth_rate_hz)
    truth = traj.sample(t_truth)
    bias_idx = np.clip(np.searchsorted(imu.t_s, t_truth), 0, len(imu.t_s) - 1)
    t_baro, baro_pa, baro_offset_m = _baro_samples(cfg, traj, np.random.default_rng(ss_baro))
    t0 = int(cfg.start_utc_ns)

    def ns(t_s):
        return t0 + np.round(np.asarray(t_s) * NS_PER_S).astype(np.int64)

    # airframe_seed only where given: a default flight's metadata is as it was
    meta = {k: v for k, v in asdict(cfg).items() if not (k == "airframe_seed" and v is None)}
    with FlightLogWriter(path, frame_format=cfg.frame_format, compression=cfg.compression,
                         metadata={"simulation": meta}) as log:
        from starfusion.strapdown import quat_wxyz_from_matrix

        log.write_truth_metadata(
            imu_grade=cfg.imu_grade, body_R_cam=mount.body_R_cam, camera_misalignment_cam_rad=mount.misalignment_cam_rad,
            clock_offset_s=cfg.clock_offset_s, frame_jitter_s=cfg.frame_jitter_s, seed=cfg.seed, profile=cfg.profile,
            deflection_xi_arcsec=cfg.deflection_xi_arcsec, deflection_eta_arcsec=cfg.deflection_eta_arcsec,
            accel_turn_on_bias_m_s2=imu.errors.accel_turn_on_bias_m_s2, gyro_turn_on_bias_rad_s=imu.errors.gyro_turn_on_bias_rad_s,
            accel_scale_factor=imu.errors.accel_scale_factor, gyro_scale_factor=imu.errors.gyro_scale_factor,
            camera=camera.to_dict(), frame_true_t_ns=[int(x) for x in ns(t_frames)],
            **({"baro_offset_m_start": float(baro_offset_m[0]), "baro_offset_m_end": float(baro_offset_m[-1])} if len(t_baro) else {}),
        )
        log.write_camera_info(t0, CameraInfo.from_camera_model(camera))
        log.write_static_transforms(t0, [
            StaticTransform.from_rotation("body", "star_camera", mount.body_R_cam),
            StaticTransform.from_rotation("body", "imu", np.eye(3)),
        ])
        cursor = {"imu": 0, "gnss": 0, "baro": 0, "truth": 0}
        imu_ns = imu.t_utc_ns
        gnss_ns, baro_ns, truth_ns = ns(t_gnss), ns(t_baro), ns(t_truth)
        baro_var = float(cfg.baro_noise_pa) ** 2
        q_truth = quat_wxyz_from_matrix(truth.ecef_R_body)

        def write_until(t_end_ns: int) -> None:
            i = cursor["imu"]
            while i < len(imu_ns) and imu_ns[i] <= t_end_ns:
                log.write_imu(int(imu_ns[i]), imu.accel_body_m_s2[i], imu.gyro_body_rad_s[i])
                i += 1
            cursor["imu"] = i
            j = cursor["gnss"]
            while j < len(gnss_ns) and gnss_ns[j] <= t_end_ns:
                log.write_gnss(int(gnss_ns[j]), gnss.latitude_deg[j], gnss.longitude_deg[j], gnss.height_m[j],
                               np.diag([0.01, 0.01, 0.04]))
                j += 1
            cursor["gnss"] = j
            m = cursor["baro"]
            while m < len(baro_ns) and baro_ns[m] <= t_end_ns:
                log.write_baro(int(baro_ns[m]), baro_pa[m], baro_var)
                m += 1
            cursor["baro"] = m
            k = cursor["truth"]
            while k < len(truth_ns) and truth_ns[k] <= t_end_ns:
                b = bias_idx[k]
                log.write_truth(int(truth_ns[k]), truth.position_ecef_m[k], truth.velocity_ecef_m_s[k], q_truth[k],
                                imu.accel_bias_body_m_s2[b], imu.gyro_bias_body_rad_s[b])
                k += 1
            cursor["truth"] = k

        jobs = (
            (_frame_scene(cfg, traj, mount, float(t), int(ns(t)), clouded[n]), frame_seeds[n])
            for n, t in enumerate(t_frames)
        )
        stamps = ns(t_frames + stamp_err_s)
        if cfg.workers > 1 and len(t_frames) > 1:
            import multiprocessing as mp

            pool = mp.get_context("fork").Pool(int(cfg.workers), initializer=_pool_worker_init, initargs=(camera, sensor))
            images = pool.imap(_render_job, jobs, chunksize=1)
        else:
            pool = None
            _worker_init(camera, sensor)
            images = map(_render_job, jobs)
        try:
            last = time.perf_counter()
            for n, image in enumerate(images):
                write_until(int(stamps[n]))
                log.write_frame(int(stamps[n]), image, exposure_s=cfg.exposure_s)
                if n % 10 == 9:
                    log.flush()
                if progress and (time.perf_counter() - last > 1.0 or n == len(t_frames) - 1):
                    last = time.perf_counter()
                    done_s = float(t_frames[n])
                    rate = done_s / max(last - t_wall, 1e-9)
                    progress(f"simulate: frame {n + 1}/{len(t_frames)}, {done_s:.0f}/{cfg.duration_s:.0f} s flown, "
                             f"{rate:.1f}x real time")
        finally:
            if pool is not None:
                pool.terminate()
        write_until(t0 + int(cfg.duration_s * NS_PER_S) + 1)
    if progress:
        progress("\n")
    return SimulationSummary(
        path=str(path), duration_s=cfg.duration_s, frames=len(t_frames), imu_samples=len(imu.t_s),
        gnss_samples=len(t_gnss), wall_time_s=time.perf_counter() - t_wall, file_size_bytes=Path(path).stat().st_size,
        body_R_cam=mount.body_R_cam, baro_samples=len(t_baro),
    )
