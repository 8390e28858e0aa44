"""A simulated star camera: renders the sky in real time for a simulated flight (or a fixed site) and
delivers the frames paced by a clock, as a live ``Source`` (docs/live.md, "Cameras").

Rendering is the simulator's own: ``starfusion.sim.simulate._frame_scene``
(the scene at a frame time from a trajectory and the camera mount: the plumb
line, the attitude path across the exposure and the readout, the air) and
``starfusion.sim.render_frame`` with the camera and sensor of
``simulate.camera_for``; nothing is copied, so the frames are the
simulator's.

``SimulatedCamera.from_log(log)``: a flight log written by ``starfusion
simulate``. With ``truth="auto"`` (default) and the log's ``simulation``
metadata (its SimulationConfig) the flight's trajectory is rebuilt exactly
(the simulator is deterministic for a seed; checked against /truth/state)
and each frame is rendered with the simulator's own random stream, so the
frames are the log's, bit for bit, when the simulator has not changed since
the log was written. Otherwise (``truth="logged"``, or no config, or a
mismatch) the attitude and position are interpolated from /truth/state
(position: cubic Hermite with the logged velocity; attitude: geodesic between
samples, its rate constant in between), with the camera mount from the truth
metadata ``body_R_cam`` and the camera from ``camera``. Frames are stamped
with the log's frame stamps (the simulated clock error included) and
rendered at their true mid-exposure times (``frame_true_t_ns``).

``SimulatedCamera.fixed(...)``: a camera at rest on the Earth at a site,
from a start time, at a fixed attitude (``enu_R_cam``), frame after frame.

Pacing: the flight's time ``t`` (the log's UTC) runs at ``speed`` x real
time from ``start_sim_ns`` at wall time ``start_wall_ns`` (default: when
``start()`` returns): flight time t is wall time ``wall_of(t)``. For a log,
``start_sim_ns`` defaults to its first IMU sample, as ``live.replay``'s t0,
so a ``ReplaySource(log, frames=False)`` started with the camera plays the
IMU in step (pass both the same start: ``start_wall_ns`` here); for
``fixed``, to the first exposure's start. A frame is delivered when its last
row has been read: at flight time mid-exposure + exposure/2 + readout/2.
``FrameEvent.received_ns`` and the statuses' ``t_ns`` are the host clock's
(wall) time, as the replay's are. When the frames run out (or ``frames``
are delivered) a ``SourceStatus`` with ``ended=True`` says so.
Each frame is rendered just before it is due; ``render_times_s`` holds the
time each took (reported in a SourceStatus every ``report_every`` frames,
unhealthy when rendering cannot keep up). A frame whose time has passed by
more than a frame interval before it could be rendered is dropped
(``drop_late``) and said so. The first render (star catalogue, caches: a
few seconds) is done in ``start()``.
"""

from __future__ import annotations

import json
import math
import os
import threading
import time
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Callable, Iterator, Sequence

import numpy as np

from starfusion import earth
from starfusion.errors import InputError
from starfusion.flightlog.types import CameraFrame
from starfusion.live.events import EventSink, FrameEvent, SourceStatus
from starfusion.timeutil import NS_PER_S

TRUTH_MODES = ("auto", "exact", "logged")
# The rebuilt trajectory must match /truth/state to this (m, rad) to be used as the flight's truth.
_EXACT_POSITION_M = 1e-3
_EXACT_ATTITUDE_RAD = 1e-8


@dataclass(frozen=True)
class Shot:
    """One frame to render: true mid-exposure (UTC ns), its stamp, seconds from the trajectory's start,
    the frame's random stream and whether it is overcast."""

    true_t_ns: int
    stamp_ns: int
    t_s: float
    seed: np.random.SeedSequence
    clouded: bool = False


class LoggedTruth:
    """A trajectory-like view of /truth/state for ``_frame_scene``: ``sample(t_s)`` (seconds from t0_ns)
    -> latitude_deg, longitude_deg, height_m, ecef_R_body, omega_ib_body_rad_s, interpolated."""

    def __init__(self, truth, t0_ns: int):
        from starfusion.strapdown import so3_log

        if len(truth) < 2:
            raise InputError("the log's /truth/state has fewer than 2 samples: pass a simulated flight log")
        self.t0_ns = int(t0_ns)
        self.t_s = (np.asarray(truth.t_ns, dtype=np.int64) - self.t0_ns) / NS_PER_S
        self.p = np.asarray(truth.position_ecef_m, dtype=np.float64)
        self.v = np.asarray(truth.velocity_ecef_m_s, dtype=np.float64)
        self.R = truth.ecef_R_body
        dt = np.diff(self.t_s)
        self._step = so3_log(np.swapaxes(self.R[:-1], -1, -2) @ self.R[1:])  # body rotation k -> k+1
        self._omega_eb = self._step / dt[:, None]

    def sample(self, t_s) -> SimpleNamespace:
        from starfusion.strapdown import so3_exp

        t = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        if t.min() < self.t_s[0] - 1e-9 or t.max() > self.t_s[-1] + 1e-9:
            raise InputError(f"time {t.min():.3f}..{t.max():.3f} s is outside the log's truth "
                             f"({self.t_s[0]:.3f}..{self.t_s[-1]:.3f} s)")
        k = np.clip(np.searchsorted(self.t_s, t, side="right") - 1, 0, len(self.t_s) - 2)
        h = self.t_s[k + 1] - self.t_s[k]
        u = ((t - self.t_s[k]) / h)[:, None]
        h2 = h[:, None]
        # cubic Hermite on position with the logged velocities
        p = ((2 * u**3 - 3 * u**2 + 1) * self.p[k] + (u**3 - 2 * u**2 + u) * h2 * self.v[k]
             + (-2 * u**3 + 3 * u**2) * self.p[k + 1] + (u**3 - u**2) * h2 * self.v[k + 1])
        R = self.R[k] @ so3_exp(u * self._step[k])
        omega_ib = self._omega_eb[k] + np.einsum("kji,j->ki", R, earth.EARTH_RATE_ECEF_RAD_S)
        lat, lon, hgt = earth.geodetic_from_ecef(p)
        return SimpleNamespace(latitude_deg=np.atleast_1d(lat), longitude_deg=np.atleast_1d(lon),
                               height_m=np.atleast_1d(hgt), ecef_R_body=R, omega_ib_body_rad_s=omega_ib)


class FixedPose:
    """A camera at rest on the Earth (``body`` = the camera: mount identity) for ``_frame_scene``."""

    def __init__(self, latitude_deg: float, longitude_deg: float, height_m: float, enu_R_cam):
        R = np.asarray(enu_R_cam, dtype=np.float64)
        if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-9) or np.linalg.det(R) < 0:
            raise InputError("enu_R_cam: pass a 3x3 rotation (camera -> local ENU), e.g. sim.enu_R_cam_from(tilt_deg=0)")
        self.lat, self.lon, self.h = float(latitude_deg), float(longitude_deg), float(height_m)
        self.ecef_R_cam = earth.ecef_R_enu(self.lat, self.lon) @ R
        self.omega = self.ecef_R_cam.T @ earth.EARTH_RATE_ECEF_RAD_S

    def sample(self, t_s) -> SimpleNamespace:
        n = np.atleast_1d(np.asarray(t_s, dtype=np.float64)).size
        return SimpleNamespace(latitude_deg=np.full(n, self.lat), longitude_deg=np.full(n, self.lon),
                               height_m=np.full(n, self.h), ecef_R_body=np.tile(self.ecef_R_cam, (n, 1, 1)),
                               omega_ib_body_rad_s=np.tile(self.omega, (n, 1)))


def _config_from_metadata(text: str):
    from dataclasses import fields

    from starfusion.sim.simulate import SimulationConfig

    data = json.loads(text)
    known = {f.name for f in fields(SimulationConfig)}
    data = {k: v for k, v in data.items() if k in known}
    if "cloud_gaps" in data:
        data["cloud_gaps"] = tuple(tuple(g) for g in data["cloud_gaps"])
    data["workers"] = 1
    return SimulationConfig(**data)


def _exact_trajectory(cfg, log):
    """The flight's trajectory rebuilt from its config, if it reproduces /truth/state; else None."""
    from starfusion.sim.flight import make_trajectory
    from starfusion.strapdown import rotation_angle_rad

    traj = make_trajectory(cfg.profile, cfg.duration_s, cfg.start_latitude_deg, cfg.start_longitude_deg,
                           cfg.start_heading_deg, cfg.seed, t0_utc_ns=cfg.start_utc_ns, start_height_m=cfg.start_height_m,
                           turbulence_m_s2=cfg.turbulence_m_s2, turbulence=cfg.turbulence)
    truth = log.truth
    idx = np.unique(np.linspace(0, len(truth) - 1, min(len(truth), 50)).astype(int))
    t_s = (truth.t_ns[idx] - int(cfg.start_utc_ns)) / NS_PER_S
    if t_s.min() < 0 or t_s.max() > cfg.duration_s + 1e-6:
        return None
    s = traj.sample(t_s)
    dp = np.max(np.linalg.norm(s.position_ecef_m - truth.position_ecef_m[idx], axis=1))
    da = np.max(rotation_angle_rad(s.ecef_R_body, truth.ecef_R_body[idx]))
    return traj if dp < _EXACT_POSITION_M and da < _EXACT_ATTITUDE_RAD else None


class SimulatedCamera:
    """Rendered star frames delivered in (``speed`` x) real time as a ``Source`` (module docstring).

    Build it with ``from_log`` or ``fixed``. clock: wall time, int ns (tests pass a fake one);
    sleep: a sleep (default: one that wakes on ``stop()``). ``sim_time_ns(wall_ns)`` maps wall time
    to the flight's time. ``render_times_s``: seconds per rendered frame. frames: stop after that many.
    """

    def __init__(
        self,
        shots: Sequence[Shot] | Iterator[Shot],
        traj,
        mount,
        config,
        *,
        binning: int | None = None,
        speed: float = 1.0,
        start_sim_ns: int | None = None,
        start_wall_ns: int | None = None,
        frames: int | None = None,
        drop_late: bool = True,
        report_every: int = 10,
        clock: Callable[[], int] = time.time_ns,
        sleep: Callable[[float], None] | None = None,
        name: str = "sim_camera",
        frame_id: str = "star_camera",
        clock_source: str = "simulated",
        sensor_temperature_c: float = math.nan,
        description: str = "",
        follow=None,
    ):
        from starfusion.sim.simulate import camera_for

        if not (math.isfinite(speed) and speed > 0):
            raise InputError(f"speed={speed!r}: pass a positive factor of real time (1 = real time)")
        if frames is not None and frames < 1:
            raise InputError(f"frames={frames!r}: pass 1 or more")
        self.config = config
        self.binning = int(config.binning if binning is None else binning)
        self.camera, self.sensor = camera_for(self.binning, config.readout_time_s)
        self.traj, self.mount = traj, mount
        self.shots: list[Shot] | None = list(shots) if isinstance(shots, Sequence) else None
        self._shots = iter(self.shots if self.shots is not None else shots)
        self._first: Shot | None = None
        self.exposure_s = float(config.exposure_s)
        self.readout_s = float(self.camera.readout_time_s)
        self.interval_s = 1.0 / config.frame_rate_hz if config.frame_rate_hz > 0 else self.exposure_s
        self.speed = float(speed)
        self.start_sim_ns, self.start_wall_ns = start_sim_ns, start_wall_ns
        self.frames = frames
        self.drop_late = drop_late
        self.report_every = int(report_every)
        self._clock, self._sleep = clock, sleep
        self.name, self.frame_id, self.clock_source = name, frame_id, clock_source
        self.sensor_temperature_c = float(sensor_temperature_c)
        self.description = description
        self.follow = follow
        self.render_times_s: list[float] = []
        self.warm_up_s = math.nan
        self.frames_delivered = self.frames_dropped = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._cached: tuple[Shot, np.ndarray] | None = None
        self.error: BaseException | None = None

    # -- construction -----------------------------------------------------------------------

    @classmethod
    def from_log(cls, log, *, truth: str = "auto", start_s: float = 0.0, binning: int | None = None, **kw) -> "SimulatedCamera":
        """The frames of a simulated flight log (a path or a FlightLog), from ``start_s`` seconds after
        its first frame. truth: "auto" (the rebuilt trajectory when it reproduces the log, else the
        logged truth), "exact" (refuse otherwise) or "logged". binning: render at another binning
        than the log's (then the frames differ from the log's)."""
        from starfusion.sim.imu import CameraMount
        from starfusion.sim.simulate import SimulationConfig

        if truth not in TRUTH_MODES:
            raise InputError(f"truth={truth!r}: pass one of {', '.join(TRUTH_MODES)}")
        if isinstance(log, (str, os.PathLike)):
            from starfusion.flightlog import read_flight_log

            log = read_flight_log(log)
        meta = log.truth.metadata
        if len(log.truth) < 2 or "body_R_cam" not in meta:
            raise InputError("the log has no simulator truth (/truth/state and the truth metadata body_R_cam): "
                             "pass a log written by starfusion simulate")
        sim_text = log.metadata.get("starfusion", {}).get("simulation")
        cfg = _config_from_metadata(sim_text) if sim_text else None
        traj = None
        how = "logged truth (/truth/state, interpolated)"
        if cfg is not None and truth in ("auto", "exact"):
            traj = _exact_trajectory(cfg, log)
            if traj is not None:
                how = "the flight's trajectory rebuilt from its simulation config (exact)"
        if traj is None and truth == "exact":
            raise InputError("truth='exact': the log's simulation config does not rebuild its /truth/state "
                             "(another simulator version, or no config); pass truth='logged'")
        true_t = np.asarray(meta.get("frame_true_t_ns", log.frame_times_ns), dtype=np.int64)
        stamps = np.asarray(log.frame_times_ns, dtype=np.int64)
        if len(stamps) != len(true_t):
            stamps = true_t
        if len(true_t) == 0:
            raise InputError("the log has no frames to render (frame_rate_hz 0?): pass a log with star-camera frames")
        if cfg is None:
            exp = np.asarray(log.frame_exposures_s, dtype=np.float64)
            exposure = float(np.nanmedian(exp)) if np.isfinite(exp).any() else math.nan
            cam = meta.get("camera", {})
            cfg = SimulationConfig(
                exposure_s=exposure if math.isfinite(exposure) else 0.5,
                readout_time_s=float(cam.get("line_time_s", 0.0)) * (int(cam.get("height_px", 1)) - 1),
                binning=2 if int(cam.get("width_px", 3096)) < 2000 else 1,
                deflection_xi_arcsec=float(meta.get("deflection_xi_arcsec", 0.0)),
                deflection_eta_arcsec=float(meta.get("deflection_eta_arcsec", 0.0)),
                frame_rate_hz=min(10.0, 1.0 / max(float(np.median(np.diff(true_t))) / NS_PER_S, 0.1))
                if len(true_t) > 1 else 1.0, workers=1)
            t0_ns = int(log.truth.t_ns[0])
        else:
            t0_ns = int(cfg.start_utc_ns)
        if traj is None:
            traj = LoggedTruth(log.truth, t0_ns)
        mount = CameraMount(body_R_cam=np.asarray(meta["body_R_cam"], dtype=np.float64),
                            misalignment_cam_rad=np.asarray(meta.get("camera_misalignment_cam_rad", (0.0, 0.0, 0.0))))
        seeds = np.random.SeedSequence(cfg.seed).spawn(4)[3].spawn(len(true_t))  # simulate_flight's frame streams
        t_s = (true_t - t0_ns) / NS_PER_S
        first = int(true_t[0])
        shots = [Shot(int(true_t[i]), int(stamps[i]), float(t_s[i]), seeds[i],
                      any(s <= t_s[i] < s + d for s, d in cfg.cloud_gaps))
                 for i in range(len(true_t)) if (true_t[i] - first) / NS_PER_S >= start_s - 1e-9]
        if not shots:
            raise InputError(f"start_s={start_s}: the log's frames end {(true_t[-1] - first) / NS_PER_S:.1f} s after the first")
        if "start_sim_ns" not in kw and start_s <= 0 and len(log.imu):
            kw["start_sim_ns"] = min(int(log.imu.t_ns[0]), shots[0].true_t_ns)
        return cls(shots, traj, mount, cfg, binning=binning, description=how, **kw)

    @classmethod
    def fixed(cls, latitude_deg: float, longitude_deg: float, *, start_utc_ns: int, enu_R_cam=None, height_m: float = 0.0,
              frame_rate_hz: float = 1.0, exposure_s: float = 0.5, binning: int = 2, readout_time_s: float = 0.016,
              seed: int = 1, **kw) -> "SimulatedCamera":
        """A camera at rest at a site (geodetic = astronomical here), from ``start_utc_ns`` (first
        mid-exposure), at the attitude ``enu_R_cam`` (default: level, looking at the zenith)."""
        from starfusion.sim.imu import CameraMount
        from starfusion.sim.simulate import SimulationConfig

        cfg = SimulationConfig(frame_rate_hz=frame_rate_hz, exposure_s=exposure_s, binning=binning,
                               readout_time_s=readout_time_s, seed=seed, workers=1, start_utc_ns=int(start_utc_ns))
        if frame_rate_hz <= 0:
            raise InputError(f"frame_rate_hz={frame_rate_hz}: pass a positive rate")
        pose = FixedPose(latitude_deg, longitude_deg, height_m, np.eye(3) if enu_R_cam is None else enu_R_cam)
        mount = CameraMount(body_R_cam=np.eye(3), misalignment_cam_rad=np.zeros(3))
        root = np.random.SeedSequence(seed)
        period_ns = int(round(NS_PER_S / frame_rate_hz))

        def shots() -> Iterator[Shot]:
            k = 0
            while True:
                t = int(start_utc_ns) + k * period_ns
                yield Shot(t, t, k / frame_rate_hz, root.spawn(1)[0])
                k += 1

        return cls(shots(), pose, mount, cfg, description=f"fixed camera at {latitude_deg:.5f}, {longitude_deg:.5f}", **kw)

    # -- rendering --------------------------------------------------------------------------

    def scene(self, shot: Shot) -> dict:
        """SkyScene keywords of a shot (the simulator's ``_frame_scene``)."""
        from starfusion.sim.simulate import _frame_scene

        return _frame_scene(self.config, self.traj, self.mount, shot.t_s, shot.true_t_ns, shot.clouded)

    def render(self, shot: Shot) -> np.ndarray:
        """The frame of one shot (uint16), as ``starfusion simulate`` renders it."""
        from starfusion.sim import SkyScene, render_frame

        if self._cached is not None and self._cached[0] is shot:
            return self._cached[1]
        return render_frame(SkyScene(**self.scene(shot)), self.camera, self.sensor, np.random.default_rng(shot.seed)).image

    def sim_time_ns(self, wall_ns: int) -> int:
        """The flight's time at wall time ``wall_ns`` (after ``start()``)."""
        return int(self.start_sim_ns + (wall_ns - self.start_wall_ns) * self.speed)

    def wall_of(self, t_ns: int) -> int:
        """The wall time (host UTC ns) at which flight time ``t_ns`` is played (after ``start()``)."""
        return int(self.start_wall_ns + (int(t_ns) - self.start_sim_ns) / self.speed)

    def _due_wall_ns(self, shot: Shot) -> int:
        return self.wall_of(shot.true_t_ns + int((self.exposure_s + self.readout_s) / 2 * NS_PER_S))

    # -- Source -----------------------------------------------------------------------------

    def start(self, sink: EventSink) -> None:
        if self._thread is not None:
            raise InputError(f"{self.name}: already started")
        first = next(self._shots, None)
        if first is None:
            raise InputError(f"{self.name}: no frames to render")
        self._first = first
        t = time.perf_counter()
        self._cached = (first, self.render(first))  # warm-up: catalogue, caches (its time is not a frame's)
        self.warm_up_s = time.perf_counter() - t
        if self.start_sim_ns is None:
            self.start_sim_ns = first.true_t_ns - int((self.exposure_s + self.readout_s) / 2 * NS_PER_S)
        if self.start_wall_ns is None:
            self.start_wall_ns = self._clock()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, args=(sink,), name=f"starfusion-{self.name}", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        t = self._thread
        if t is not None and t is not threading.current_thread():
            t.join(timeout=30.0)
        self._thread = None

    def join(self, timeout: float | None = None) -> bool:
        t = self._thread
        if t is not None:
            t.join(timeout)
            return not t.is_alive()
        return True

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    @property
    def mean_render_time_s(self) -> float:
        return float(np.mean(self.render_times_s)) if self.render_times_s else math.nan

    def _wait_until(self, wall_ns: int) -> None:
        while not self._stop.is_set():
            left = (wall_ns - self._clock()) / NS_PER_S
            if left <= 0:
                return
            if self._sleep is not None:
                self._sleep(left)
            else:
                self._stop.wait(min(left, 0.5))

    def _status(self, sink: EventSink, message: str, healthy: bool, ended: bool = False) -> None:
        sink(SourceStatus(self.name, message, healthy, self._clock(), ended=ended))

    def _follow(self) -> bool:
        """Take the pacing of ``follow`` (a ReplaySource: ``t0_ns``, ``wall0_ns`` once started, ``speed``)."""
        f = self.follow
        while getattr(f, "wall0_ns", None) is None:
            if self._stop.is_set():
                return False
            if self._sleep is not None:
                self._sleep(0.01)
            else:
                self._stop.wait(0.01)
        self.start_sim_ns, self.start_wall_ns = int(f.t0_ns), int(f.wall0_ns)
        self.speed = float(getattr(f, "speed", self.speed))
        return True

    def _run(self, sink: EventSink) -> None:
        if self.follow is not None and not self._follow():
            return
        budget_s = self.interval_s / self.speed
        behind = False
        try:
            self._status(sink, f"rendering {self.camera.width_px}x{self.camera.height_px} frames from {self.description} "
                               f"at {self.speed:g}x real time (first render {self.warm_up_s:.2f} s)", True)
            shot: Shot | None = self._first
            while shot is not None and not self._stop.is_set():
                if self.frames is not None and self.frames_delivered >= self.frames:
                    break
                due = self._due_wall_ns(shot)
                late_s = (self._clock() - due) / NS_PER_S
                if self.drop_late and late_s > self.interval_s / self.speed and self._cached is None:
                    self.frames_dropped += 1
                    self._status(sink, f"frame at {shot.true_t_ns} dropped: rendering is {late_s:.2f} s behind", False)
                    behind = True
                else:
                    t = time.perf_counter()
                    image = self.render(shot)
                    if self._cached is not None and self._cached[0] is shot:
                        self._cached = None
                    else:
                        self.render_times_s.append(time.perf_counter() - t)
                    self._wait_until(due)
                    if self._stop.is_set():
                        break
                    received = self._clock()
                    frame = CameraFrame(shot.stamp_ns, image, self.exposure_s, "mono16", self.frame_id, self.frames_delivered)
                    self.frames_delivered += 1
                    sink(FrameEvent(frame, received, self.sensor_temperature_c, self.clock_source))
                    n = len(self.render_times_s)
                    if n and (n % self.report_every == 0 or n == 1):
                        mean = self.mean_render_time_s
                        slow = mean > budget_s
                        self._status(sink, f"{n} frames rendered, {mean:.3f} s each (last {self.render_times_s[-1]:.3f} s; "
                                           f"{budget_s:.3f} s per frame at {self.speed:g}x)"
                                           + (": too slow to keep up" if slow else ""), not slow)
                        behind = slow
                    elif behind and (self._clock() - due) / NS_PER_S < budget_s:
                        self._status(sink, "rendering keeps up again", True)
                        behind = False
                shot = next(self._shots, None)
            if not self._stop.is_set():
                self._status(sink, f"{self.frames_delivered} frames delivered ({self.frames_dropped} dropped); "
                                   f"rendering took {self.mean_render_time_s:.3f} s per frame", False, ended=True)
        except BaseException as exc:
            self.error = exc
            try:
                self._status(sink, f"simulated camera stopped: {type(exc).__name__}: {exc}", False, ended=True)
            except BaseException:
                pass


def sim_camera_source(log, *, replay=None, **kw) -> SimulatedCamera:
    """``starfusion live --replay SIMULATED.mcap --camera sim``: the log's sky rendered live; with ``replay``
    (the ReplaySource playing the log's IMU) its clock: same t0, wall start and speed, whichever starts
    first. Other keywords go to ``SimulatedCamera.from_log``."""
    return SimulatedCamera.from_log(log, follow=replay, **kw)


__all__ = ["sim_camera_source", "FixedPose", "LoggedTruth", "Shot", "SimulatedCamera", "TRUTH_MODES"]
