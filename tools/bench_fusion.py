"""Fusion benchmark: star-inertial GTSAM estimates of simulated flights against their truth.

    .venv/bin/python tools/bench_fusion.py --ablation # all scenarios (~50 min, one core)
    .venv/bin/python tools/bench_fusion.py --quick    # 10-minute flights only (~2 min)
    --only-short / --only-long / --only-rendered      # the 30-min flights (calm and turbulent) / 2 h, 1 h and cloud gap / rendered frames
    --only-consistency                                # the NEES pooled over 5 flights per IMU grade (seeds 2111-2115)
    --only-floor                                      # online vs the batch over the data up to each time (~8 min)

Flights are simulated with seeds not used while tuning (tuning: 101, 104, 8, 31).
Long flights use modelled plate solutions (starfusion.fusion.plate_model):
rendering and solving full frames runs at ~2x real time here. The model's
noise and refusals are checked against rendered, solved frames of a flight in
the same run (section "plate model vs rendered frames"), and the same flight
goes through `starfusion smooth`'s frame path.

Printed beside each estimate: single-frame fixes (vertical from the
accelerometer alone, the same plate solutions) and IMU-only dead reckoning
from the true initial state (its best case).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from starfusion import earth  # noqa: E402
from starfusion.flightlog import read_flight_log  # noqa: E402
from starfusion.fusion import Ablations, FrameObservation, FusionConfig, run_fusion  # noqa: E402
from starfusion.fusion.flightlog_fusion import baro_heights  # noqa: E402
from starfusion.fusion.plate_model import (TURNS_POINT_SOURCES_BINNED, TURNS_TRAILS_BINNED, PlateModel,  # noqa: E402
                                           modelled_observations)
from starfusion.sim.imu import NOMINAL_BODY_R_CAM  # noqa: E402
from starfusion.sim.simulate import SimulationConfig, simulate_flight  # noqa: E402

NS = 1_000_000_000


def simulate(tmp: Path, name: str, **kw) -> object:
    path = tmp / f"{name}.mcap"
    cfg = SimulationConfig(**{"profile": "fixed_wing", "frame_rate_hz": 0, "truth_rate_hz": 50, **kw})
    simulate_flight(cfg, path, progress=None)
    return read_flight_log(path)


def frame_schedule(log, rng, gaps=()) -> tuple[np.ndarray, np.ndarray]:
    """True mid-exposure times every second (as the simulator's camera) and their stamps (1 ms jitter)."""
    t0, t1 = int(log.imu.t_ns[0]), int(log.imu.t_ns[-1])
    t_true = np.arange(t0 + NS // 2, t1 - NS // 2, NS, dtype=np.int64)
    stamps = t_true + np.round(rng.standard_normal(len(t_true)) * 1e6).astype(np.int64)
    return t_true, stamps


def observations(log, rng, gaps=(), model: PlateModel = PlateModel()):
    t_true, stamps = frame_schedule(log, rng)
    t0 = int(log.imu.t_ns[0])

    def clouded(t):
        s = (t - t0) / NS
        return any(a <= s < a + d for a, d in gaps)

    obs = modelled_observations(log, t_true, rng, model, clouded)
    obs = [None if o is None else FrameObservation(int(s), o.ecef_R_cam, o.attitude_cov_cam_rad2, o.exposure_s,
                                                   o.stars_matched) for o, s in zip(obs, stamps)]
    return stamps, obs


def truth_at(log, t_ns):
    tr = log.truth
    i = np.clip(np.searchsorted(tr.t_ns, t_ns), 1, len(tr.t_ns) - 1)
    w = ((t_ns - tr.t_ns[i - 1]) / (tr.t_ns[i] - tr.t_ns[i - 1]))[:, None]
    return tr.position_ecef_m[i - 1] * (1 - w) + tr.position_ecef_m[i] * w, i


def horizontal_errors(log, t_ns, p_ecef, cov_ecef=None):
    pt, _ = truth_at(log, t_ns)
    lat_t, lon_t, h_t = earth.geodetic_from_ecef(pt)
    lat, lon, h = earth.geodetic_from_ecef(p_ecef)
    n, e = earth.north_east_error_m(lat_t, lon_t, lat, lon)
    nees = None
    if cov_ecef is not None:
        E = np.array([earth.ecef_R_enu(a, b) for a, b in zip(lat, lon)])
        ce = np.einsum("nji,njk,nkl->nil", E, cov_ecef, E)[:, :2, :2]
        d = np.stack((e, n), -1)
        nees = np.einsum("ni,ni->n", d, np.linalg.solve(ce, d[..., None])[..., 0])
    return np.hypot(n, e), h - h_t, nees


def single_frame_fixes(log, stamps, obs):
    """The baseline: each frame's zenith with the raw accelerometer vertical (no fusion)."""
    from starfusion.fusion.flightlog_fusion import single_frame_fixes as fixes

    return fixes(log.imu, stamps, obs, NOMINAL_BODY_R_CAM)


def dead_reckoning(log, t_start_ns, t_end_ns, p0=None, v0=None, R0=None):
    """IMU-only strapdown (starfusion.strapdown) from the true state at t_start (or the one given)."""
    from starfusion.strapdown import NavState, integrate_strapdown

    imu = log.imu
    lo, hi = np.searchsorted(imu.t_ns, [t_start_ns, t_end_ns])
    tr = log.truth
    j = int(np.searchsorted(tr.t_ns, imu.t_ns[lo]))
    t_s = (imu.t_ns[lo:hi] - imu.t_ns[lo]) / NS
    init = NavState(t_s=0.0, position_ecef_m=tr.position_ecef_m[j] if p0 is None else p0,
                    velocity_ecef_m_s=tr.velocity_ecef_m_s[j] if v0 is None else v0,
                    ecef_R_body=tr.ecef_R_body[j] if R0 is None else R0)
    states = integrate_strapdown(t_s, imu.accel_body_m_s2[lo:hi], imu.gyro_body_rad_s[lo:hi], init)
    return imu.t_ns[lo:hi], states.position_ecef_m


def rms(x):
    x = np.asarray(x)
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x**2))) if len(x) else float("nan")


def fuse(log, stamps, obs, cfg, smooth=True, from_gnss=False):
    from starfusion.fusion.flightlog_fusion import known_start_from_gnss

    baro = baro_heights(log)
    known = known_start_from_gnss(log) if from_gnss else None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return run_fusion(log.imu, stamps, lambda i, up: obs[i], NOMINAL_BODY_R_CAM, cfg, baro=baro, smooth=smooth,
                          known_start=known)


def report_fusion(label, log, res, t_from_s=0.0):
    t0 = int(log.imu.t_ns[0])
    rows = {}
    for traj in (res.online, res.smoothed):
        if traj is None:
            continue
        hz, up, nees = horizontal_errors(log, traj.t_ns, traj.position_ecef_m, traj.cov_position_ecef_m2)
        keep = (traj.t_ns - t0) / NS >= t_from_s
        rows[traj.estimator] = (rms(hz[keep]), float(np.median(hz[keep])), float(np.percentile(hz[keep], 95)),
                                float(hz[keep].max()), rms(up[keep]), float(np.mean(nees[keep])))
        r = rows[traj.estimator]
        print(f"  {label:34s} {traj.estimator:9s} horizontal RMS {r[0]:8.0f} m  median {r[1]:7.0f}  95th {r[2]:7.0f}  "
              f"max {r[3]:7.0f} | vertical RMS {r[4]:6.1f} m | mean NEES {r[5]:5.2f}")
    return rows


def scenario_30min(tmp, grade, seed, minutes, args):
    print(f"\n== {minutes}-minute fixed-wing flight, 1 Hz frames, {grade} IMU (seed {seed}) ==")
    log = simulate(tmp, f"fw_{grade}_{seed}", duration_s=minutes * 60.0, imu_grade=grade, seed=seed)
    rng = np.random.default_rng(seed)
    stamps, obs = observations(log, rng)
    print(f"  frames: {len(obs)}, solved (model): {sum(o is not None for o in obs)}")
    t = time.perf_counter()
    res = fuse(log, stamps, obs, FusionConfig(imu_grade=grade))
    wall = time.perf_counter() - t
    rows = report_fusion("stars+IMU+baro (tight)", log, res)
    # the same flight with the plate model measured on rendered frames in turns (2x2 binned, trails solved
    # with the gyro, and before that: point sources only; tools/bench_shutter.py --flight): the headline's
    # model above treats every frame up to 3 deg/s as a still one
    for model in (TURNS_TRAILS_BINNED, TURNS_POINT_SOURCES_BINNED):
        st, ob = observations(log, np.random.default_rng(seed), model=model)
        r = fuse(log, st, ob, FusionConfig(imu_grade=grade))
        report_fusion(f"plate model: {model.name}", log, r)
        print(f"  {'':34s} frames solved (model) {sum(o is not None for o in ob)} of {len(ob)}")
    vehicle_accel_report(res)
    est_rt = minutes * 60.0 / max(res.timing_s["estimate_s"], 1e-9)
    print(f"  online estimator {res.timing_s['estimate_s']:.1f} s for {minutes * 60:.0f} s of flight = "
          f"{est_rt:.0f}x real time (aim >= 20x); batch smoothing {res.timing_s['smooth_s']:.1f} s; wall {wall:.0f} s")
    # the previous start (a 30 km prior, the first online re-solve at 120 s) in the same run: its
    # online accuracy and speed beside today's (docs/fusion.md "The first two minutes")
    prev = fuse(log, stamps, obs, FusionConfig(imu_grade=grade, ablations=Ablations(online_relinearise_s=120.0),
                                               initial_position_sigma_m=30e3), smooth=False)
    report_fusion("previous start (30 km, 120 s)", log, prev)
    print(f"  online speed {est_rt:.0f}x real time; with the previous start "
          f"{minutes * 60.0 / max(prev.timing_s['estimate_s'], 1e-9):.0f}x ({prev.online_relinearisations} re-solves "
          f"against {res.online_relinearisations})")
    tf, pf = single_frame_fixes(log, stamps, obs)
    hz, _, _ = horizontal_errors(log, tf, pf)
    print(f"  {'single-frame fixes (accel vertical)':34s} {'baseline':9s} horizontal RMS {rms(hz):8.0f} m  median {np.median(hz):7.0f}")
    online_floor(log, tf, hz, minutes * 60.0)
    td, pd = dead_reckoning(log, int(log.imu.t_ns[0]), int(log.imu.t_ns[-1]))
    hz, _, _ = horizontal_errors(log, td[::100], pd[::100])
    print(f"  {'IMU-only dead reckoning (true start)':34s} {'baseline':9s} horizontal RMS {rms(hz):8.0f} m  final {hz[-1]:7.0f}")
    r = fuse(log, stamps, obs, FusionConfig(imu_grade=grade), from_gnss=True)
    report_fusion("known start (GNSS, then denied)", log, r)
    print(f"  known start: online {minutes * 60.0 / max(r.timing_s['estimate_s'], 1e-9):.0f}x real time; "
          f"batch smoothing {r.timing_s['smooth_s']:.1f} s")
    # the fixes' noise as configured (smooth cruise) instead of estimated from their residuals
    r = fuse(log, stamps, obs, FusionConfig(imu_grade=grade, estimate_vehicle_accel=False))
    report_fusion("vehicle accel fixed (not estimated)", log, r)
    # the bias walk's widening for the accelerometer's scale factor in manoeuvres ("auto": online
    # only for consumer MEMS, off for tactical): the other settings (docs/fusion.md)
    for walk in [w for w in ("off", "online", "both") if w != FusionConfig(imu_grade=grade).bias_walk_in_manoeuvres]:
        r = fuse(log, stamps, obs, FusionConfig(imu_grade=grade, manoeuvre_bias_walk=walk), smooth=walk == "both")
        report_fusion(f"manoeuvre bias walk {walk}", log, r)
    if grade == "consumer_mems" or args.ablation:
        # the in-run bias as a Gauss-Markov process about an estimated turn-on bias (bounded) instead of
        # a random walk (unbounded): docs/fusion.md
        for gnss in (False, True):
            r = fuse(log, stamps, obs, FusionConfig(imu_grade=grade, bias_model="gauss_markov"), from_gnss=gnss)
            report_fusion("Gauss-Markov bias" + (", known start" if gnss else ""), log, r)
        # ablation of the in-flight gyro calibration (gyro_calibration.py; "auto": on for consumer only)
        cal = "off" if FusionConfig(imu_grade=grade).calibrates_gyro else "on"
        r = fuse(log, stamps, obs, FusionConfig(imu_grade=grade, gyro_calibration=cal))
        report_fusion(f"gyro calibration {cal}", log, r)
        # ablation of the fix's body rate from the plates either side (measurements.plate_rate)
        r = fuse(log, stamps, obs, FusionConfig(imu_grade=grade, ablations=Ablations(fix_rate="gyro")))
        report_fusion("fix rate from the gyro", log, r)
        # ablation of the smoother's speed changes in the fix (measurements.speed_change)
        r = fuse(log, stamps, obs, FusionConfig(imu_grade=grade, ablations=Ablations(fix_speed_changes=False)))
        report_fusion("constant speed in every fix", log, r)
    if args.ablation and grade == "tactical":
        tr = FusionConfig(imu_grade=grade, ablations=Ablations(use_fixes=False, use_transport_rate=True))
        for label, cfg, gnss in [("loose (fix factors only)", FusionConfig(imu_grade=grade, coupling="loose"), False),
                                 ("tight, no fix factors", FusionConfig(imu_grade=grade, ablations=Ablations(use_fixes=False)), False),
                                 ("tight, transport rate, no fixes", tr, False),
                                 ("same, known start", tr, True)]:
            r = fuse(log, stamps, obs, cfg, from_gnss=gnss)
            report_fusion(label, log, r)
    mis = np.degrees(res.mount_misalignment_rad) * 3600
    true_mis = np.degrees(np.asarray(log.truth.metadata["camera_misalignment_cam_rad"])) * 3600
    print(f"  camera mount misalignment estimate {np.round(mis, 0)}\" vs truth {np.round(true_mis, 0)}\"")
    if res.gyro_scale is not None:
        g = res.gyro_scale
        true_sf = np.asarray(log.truth.metadata["gyro_scale_factor"]) * 1e6
        print(f"  gyro scale factor estimate x, y, z {np.round(np.diag(g.S) * 1e6)} +- {np.round(g.sigma[:3] * 1e6)} ppm "
              f"vs truth {np.round(true_sf)} ppm ({g.intervals} plate-to-plate intervals)")
    return rows, res, log


def vehicle_accel_report(res) -> None:
    """The unmodelled vehicle acceleration the fixes' residuals gave (variance.py), beside the configured start."""
    start = FusionConfig().vehicle_accel_sigma_m_s2
    parts = []
    for name, va in (("online (last window)", res.vehicle_accel_online), ("smoothed", res.vehicle_accel_smoothed)):
        parts.append(f"{name} {va.sigma:.4f} m/s^2 (fix chi^2 {va.mean_chi2:.2f}, {va.left_out} left out)"
                     if va is not None else f"{name} -")
    print(f"  vehicle acceleration from the fixes' residuals: {'; '.join(parts)}; configured start {start} m/s^2")


def scenario_turbulence(tmp, seed, args, turbulence_m_s2=0.01):
    """The same kind of flight in gusts: the fixes' noise is estimated from their residuals, not assumed."""
    minutes = 10 if args.quick else 30
    print(f"\n== {minutes}-minute fixed-wing flight in turbulence ({turbulence_m_s2} m/s^2 RMS gusts along, across "
          f"and up), tactical IMU (seed {seed}) ==")
    log = simulate(tmp, f"turb_{seed}", duration_s=minutes * 60.0, imu_grade="tactical", seed=seed,
                   turbulence_m_s2=turbulence_m_s2)
    rng = np.random.default_rng(seed)
    stamps, obs = observations(log, rng)
    res = fuse(log, stamps, obs, FusionConfig(imu_grade="tactical"))
    report_fusion("stars+IMU+baro (tight)", log, res)
    for model in (TURNS_TRAILS_BINNED, TURNS_POINT_SOURCES_BINNED):  # as in scenario_30min
        st, ob = observations(log, np.random.default_rng(seed), model=model)
        report_fusion(f"plate model: {model.name}", log, fuse(log, st, ob, FusionConfig(imu_grade="tactical")))
        print(f"  {'':34s} frames solved (model) {sum(o is not None for o in ob)} of {len(ob)}")
    vehicle_accel_report(res)
    r = fuse(log, stamps, obs, FusionConfig(imu_grade="tactical", estimate_vehicle_accel=False))
    report_fusion("vehicle accel fixed (not estimated)", log, r)


def scenario_consistency(tmp, seeds, args):
    """Mean NEES over several flights: one flight's mean NEES is nearly one draw.

    The smoothed error is dominated by one slow mode (the position/bias Schuler pair the turns
    pin down), so a 30-minute flight's mean NEES has few degrees of freedom and scatters
    widely from flight to flight (measured 0.58-2.04 tactical, 0.48-6.14 consumer, smoothed).
    The pooled mean over flights is the figure the [1, 4] aim is checked against.
    """
    minutes = 10 if args.quick else 30
    print(f"\n== consistency: mean horizontal NEES over {len(seeds)} {minutes}-minute flights per IMU grade "
          f"(seeds {seeds[0]}-{seeds[-1]}; 2 is ideal) ==")
    for grade in ("tactical", "consumer_mems"):
        per = {"online": [], "smoothed": []}
        errs = {"online": [], "smoothed": []}
        for seed in seeds:
            log = simulate(tmp, f"nees_{grade}_{seed}", duration_s=minutes * 60.0, imu_grade=grade, seed=seed)
            rng = np.random.default_rng(seed)
            stamps, obs = observations(log, rng)
            res = fuse(log, stamps, obs, FusionConfig(imu_grade=grade))
            for traj in (res.online, res.smoothed):
                hz, _, nees = horizontal_errors(log, traj.t_ns, traj.position_ecef_m, traj.cov_position_ecef_m2)
                per[traj.estimator].append(float(np.mean(nees)))
                errs[traj.estimator].append(rms(hz))
            (Path(tmp) / f"nees_{grade}_{seed}.mcap").unlink(missing_ok=True)
        for name in ("smoothed", "online"):
            v = np.array(per[name])
            print(f"  {grade:13s} {name:9s} mean NEES pooled {np.mean(v):5.2f} (per flight "
                  f"{', '.join(f'{x:.2f}' for x in v)}); horizontal RMS per flight "
                  f"{', '.join(f'{x:.0f}' for x in errs[name])} m")


def online_floor(log, t_fix_ns, fix_err_m, duration_s, turn_deg=30.0):
    """What no online estimate from an unknown start can beat: before the first heading change the
    body-fixed error (accelerometer bias + axis misalignment x 1 g + camera-mount tilt, the single
    fixes' error) is not observable, so the online error is about the single fixes' until then."""
    tr = log.truth
    lat, lon, _ = earth.geodetic_from_ecef(tr.position_ecef_m)
    E = np.array([earth.ecef_R_enu(a, b) for a, b in zip(lat, lon)])
    ve = np.einsum("nji,nj->ni", E, tr.velocity_ecef_m_s)
    hdg = np.unwrap(np.arctan2(ve[:, 0], ve[:, 1]))
    i = int(np.argmax(np.abs(hdg - hdg[0]) > np.radians(turn_deg)))
    t_turn_s = (tr.t_ns[i] - tr.t_ns[0]) / NS
    before = (t_fix_ns - tr.t_ns[0]) / NS < t_turn_s
    m = float(np.median(fix_err_m[before])) if before.any() else 0.0
    floor = m * math.sqrt(t_turn_s / duration_s)
    print(f"  unknown start: first {turn_deg:.0f} deg heading change at {t_turn_s:.0f} s; single-fix error before it "
          f"median {m:.0f} m -> online RMS over the flight of about {floor:.0f} m at best (estimate: median x sqrt(t_turn / T); aim 200 m)")
    return floor


def causal_floor(tmp, grade, seed, minutes):
    """The online estimate beside the batch smoother run on the data up to each time (the best any
    online estimator with these models can do there: it is the smoothed estimate of the newest state).

    The online estimate is compared with it at the same times; both RMS figures weight each time by
    the interval it stands for (dense in the first two minutes, where the error is largest)."""
    from starfusion.flightlog.types import ImuStream

    print(f"\n== causal floor: online vs batch over the data up to t, {minutes}-minute flight, {grade} IMU "
          f"(seed {seed}, unknown start) ==")
    log = simulate(tmp, f"fw_{grade}_{seed}", duration_s=minutes * 60.0, imu_grade=grade, seed=seed)
    stamps, obs = observations(log, np.random.default_rng(seed))
    cfg = FusionConfig(imu_grade=grade)
    # the batch with the online estimate's model (its bias walk for manoeuvres, if any, kept)
    batch_cfg = dataclasses.replace(cfg, manoeuvre_bias_walk="both" if cfg.bias_walk_in_manoeuvres != "off" else "off")
    on = fuse(log, stamps, obs, cfg, smooth=False).online
    hz_on, _, nees_on = horizontal_errors(log, on.t_ns, on.position_ecef_m, on.cov_position_ecef_m2)
    t0, T = int(log.imu.t_ns[0]), minutes * 60.0
    baro = baro_heights(log)
    times = [s for s in list(range(10, 121, 10)) + [180, 300, 450, 600, 900, 1200, 1500, 1800] if s <= T]
    rows = []
    for s in times:
        # the data up to the frame nearest t0 + s: the IMU to the first sample at or after it, so the
        # batch's newest state is that frame's, as online
        k = min(int(np.searchsorted(stamps, t0 + int(s * NS))), len(stamps) - 1)
        n_imu = min(int(np.searchsorted(log.imu.t_ns, stamps[k])) + 1, len(log.imu))
        imu = ImuStream(log.imu.t_ns[:n_imu], log.imu.accel_body_m_s2[:n_imu], log.imu.gyro_body_rad_s[:n_imu],
                        log.imu.frame_id)
        part = obs[:k + 1]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sm = run_fusion(imu, stamps[:k + 1], lambda i, up: part[i], NOMINAL_BODY_R_CAM, batch_cfg, baro=baro).smoothed
        hz, _, nees = horizontal_errors(log, sm.t_ns[-1:], sm.position_ecef_m[-1:], sm.cov_position_ecef_m2[-1:])
        j = int(np.argmin(np.abs(on.t_ns - sm.t_ns[-1])))
        rows.append((s, hz[0], nees[0], hz_on[j], nees_on[j]))
        print(f"  t = {s:5.0f} s  batch over [0, t] {hz[0]:8.0f} m (NEES {nees[0]:6.2f}) | online {hz_on[j]:8.0f} m "
              f"(NEES {nees_on[j]:6.2f})", flush=True)
    r = np.array(rows)
    edges = np.concatenate(([0.0], (r[1:, 0] + r[:-1, 0]) / 2, [T]))
    w = np.diff(edges) / T
    floor, online = math.sqrt(np.sum(w * r[:, 1] ** 2)), math.sqrt(np.sum(w * r[:, 3] ** 2))
    print(f"  over the flight (each time weighted by its interval): batch over [0, t] {floor:.0f} m, online {online:.0f} m "
          f"(ratio {online / floor:.2f}); online RMS over every state {rms(hz_on):.0f} m (target: online 200 m, tactical)")
    return floor, online


def bias_report(log, res):
    tr = log.truth
    traj = res.smoothed
    j = np.clip(np.searchsorted(tr.t_ns, traj.t_ns), 0, len(tr.t_ns) - 1)
    err = (traj.accel_bias_m_s2 - tr.accel_bias_m_s2[j]) / 9.80665e-6
    n = len(err)
    for name, sl in (("first 10 min", slice(0, min(n, 600))), ("last half", slice(n // 2, n))):
        e = err[sl]
        print(f"  accel bias error (smoothed, {name}): RMS per body axis x/y/z "
              f"{rms(e[:, 0]):.0f} / {rms(e[:, 1]):.0f} / {rms(e[:, 2]):.0f} ug")
    b0 = tr.accel_bias_m_s2[0] / 9.80665e-6
    print(f"  true turn-on accel bias {np.round(b0, 0)} ug; estimate at the end {np.round(traj.accel_bias_m_s2[-1] / 9.80665e-6, 0)} ug "
          f"(truth at the end {np.round(tr.accel_bias_m_s2[-1] / 9.80665e-6, 0)} ug; the estimate also carries "
          "axis misalignment x 1 g, which the simulator keeps out of its 'bias')")


def _gyro_bias_report(log, res, label):
    tr = log.truth
    traj = res.smoothed
    j = np.clip(np.searchsorted(tr.t_ns, traj.t_ns), 0, len(tr.t_ns) - 1)
    err = np.degrees(traj.gyro_bias_rad_s - tr.gyro_bias_rad_s[j]) * 3600
    print(f"  gyro bias error (smoothed, {label}): RMS x/y/z {rms(err[:, 0]):.2f} / {rms(err[:, 1]):.2f} / "
          f"{rms(err[:, 2]):.2f} deg/h")


def scenario_long(tmp, seed, hours, args):
    print(f"\n== {hours:g}-hour fixed-wing flight, tactical IMU, 1 mg turn-on accel bias (seed {seed}) ==")
    log = simulate(tmp, f"fw_long_{seed}", duration_s=hours * 3600.0, imu_grade="tactical", seed=seed)
    rng = np.random.default_rng(seed)
    stamps, obs = observations(log, rng)
    res = fuse(log, stamps, obs, FusionConfig(imu_grade="tactical"))
    report_fusion("stars+IMU+baro (tight)", log, res)
    t0 = int(log.imu.t_ns[0])
    for traj in (res.online, res.smoothed):
        hz, _, _ = horizontal_errors(log, traj.t_ns, traj.position_ecef_m)
        tm = (traj.t_ns - t0) / NS / 60.0
        blocks = [rms(hz[(tm >= a) & (tm < a + 20)]) for a in range(0, int(hours * 60), 20)]
        late = tm >= 30
        slope = np.polyfit(tm[late], hz[late], 1)[0] * 60 if late.sum() > 10 else float("nan")
        print(f"  {traj.estimator:9s} RMS per 20-min block: {' '.join(f'{b:.0f}' for b in blocks)} m; "
              f"trend after 30 min {slope:+.0f} m/h")
    bias_report(log, res)
    hrs = hours * 3600.0
    print(f"  online {res.timing_s['estimate_s']:.0f} s ({hrs / res.timing_s['estimate_s']:.0f}x real time); "
          f"batch smoothing of {hours:g} h: {res.timing_s['smooth_s']:.0f} s (aim: 1 h in <= 120 s)")


def scenario_cloud(tmp, seed, args):
    gap_start, gap_len = 12 * 60.0, 10 * 60.0
    print(f"\n== 30-minute flight with a 10-minute cloud gap at {gap_start / 60:.0f} min, tactical IMU (seed {seed}) ==")
    log = simulate(tmp, f"fw_cloud_{seed}", duration_s=1800.0, imu_grade="tactical", seed=seed)
    rng = np.random.default_rng(seed)
    stamps, obs = observations(log, rng, gaps=((gap_start, gap_len),))
    res = fuse(log, stamps, obs, FusionConfig(imu_grade="tactical"))
    t0 = int(log.imu.t_ns[0])
    for traj in (res.online, res.smoothed):
        hz, _, _ = horizontal_errors(log, traj.t_ns, traj.position_ecef_m)
        tm = (traj.t_ns - t0) / NS
        before = rms(hz[(tm > gap_start - 120) & (tm < gap_start)])
        in_gap = (tm >= gap_start) & (tm < gap_start + gap_len)
        growth = hz[in_gap][-1] - hz[in_gap][0]
        after = tm >= gap_start + gap_len
        level = max(2 * before, before + 100)
        back = tm[after][hz[after] < level]
        reconv = (back[0] - gap_start - gap_len) if len(back) else float("nan")
        print(f"  {traj.estimator:9s} before the gap {before:.0f} m RMS; error growth over the gap {growth:+.0f} m "
              f"(max in gap {hz[in_gap].max():.0f} m); back under {level:.0f} m {reconv:.0f} s after stars return")
    # IMU-only from the online estimate at the gap start (what coasting alone would do)
    on = res.online
    k = int(np.searchsorted((on.t_ns - t0) / NS, gap_start))
    td, pd = dead_reckoning(log, int(on.t_ns[k]), int(on.t_ns[k]) + int(gap_len * NS), on.position_ecef_m[k],
                            on.velocity_ecef_m_s[k], on.ecef_R_body[k])
    hz, _, _ = horizontal_errors(log, td[::100], pd[::100])
    print(f"  IMU-only from the online state at the gap start: growth over the gap {hz[-1] - hz[0]:+.0f} m")


def scenario_rendered(tmp, seed, args):
    """Rendered, solved frames vs the plate model on the same flight; and the CLI's frame path."""
    from starfusion.fusion.flightlog_fusion import fuse_flight_log
    from starfusion.fusion.plate_model import _slerp_R

    secs = args.render_seconds
    print(f"\n== plate model vs rendered frames: {secs:.0f} s fixed-wing, full-resolution frames (seed {seed}) ==")
    path = tmp / "rendered.mcap"
    t = time.perf_counter()
    simulate_flight(SimulationConfig(profile="fixed_wing", duration_s=secs, imu_grade="tactical", seed=seed,
                                     truth_rate_hz=50, workers=2), path, progress=None)
    print(f"  simulated with frames in {time.perf_counter() - t:.0f} s")
    log = read_flight_log(path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res, fixes = fuse_flight_log(log, FusionConfig(imu_grade="tactical"))
    true_t = np.asarray(log.truth.metadata["frame_true_t_ns"], dtype=np.int64)
    R_b = _slerp_R(true_t, log.truth.t_ns, log.truth.ecef_quat_wxyz_body)
    bRc = np.asarray(log.truth.metadata["body_R_cam"])
    from starfusion.strapdown import so3_log

    errs, rates_ok, rates_bad = [], [], []
    imu = log.imu
    for f, Rb, t_ns in zip(fixes, R_b, true_t):
        lo = int(np.searchsorted(imu.t_ns, int(t_ns) - NS // 4))
        hi = int(np.searchsorted(imu.t_ns, int(t_ns) + NS // 4))
        rate = math.degrees(float(np.linalg.norm(imu.gyro_body_rad_s[lo:max(hi, lo + 1)].mean(axis=0))))
        if f is not None and f.ok:
            errs.append(so3_log((Rb @ bRc).T @ f.ecef_R_cam) * 206264.8)
            rates_ok.append(rate)
        else:
            rates_bad.append(rate)
    errs = np.array(errs)
    print(f"  rendered: {len(errs)}/{len(fixes)} solved; attitude error RMS per camera axis x/y/z "
          f"{rms(errs[:, 0]):.2f} / {rms(errs[:, 1]):.2f} / {rms(errs[:, 2]):.2f}\" (model {PlateModel().sigma_cam_arcsec})")
    if rates_bad:
        print(f"  refused frames' body rate: min {min(rates_bad):.2f} deg/s, median {np.median(rates_bad):.2f}; solved up to "
              f"{max(rates_ok):.2f} deg/s (model refuses above {PlateModel().max_rate_deg_s} deg/s)")
    rng = np.random.default_rng(seed)
    obs = modelled_observations(log, true_t, rng)
    print(f"  model: {sum(o is not None for o in obs)}/{len(obs)} solved")
    report_fusion("rendered frames -> fusion", log, res)
    print(f"  star-flow factors: {res.flows_used} (relative rotation between consecutive frames)")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res_nf, _ = fuse_flight_log(log, FusionConfig(imu_grade="tactical", use_star_flow=False))
    report_fusion("rendered, without star flow", log, res_nf)
    print(f"  star-trail factors: {res.trails_used} (the rate during an exposure from its stars' smear)")
    if res.trail_biases:
        tb_t = np.array([t for t, _, _ in res.trail_biases])
        j = np.clip(np.searchsorted(log.truth.t_ns, tb_t), 0, len(log.truth.t_ns) - 1)
        e = np.array([b for _, b, _ in res.trail_biases]) - log.truth.gyro_bias_rad_s[j]
        nees = [float(d @ np.linalg.solve(c, d)) for d, (_, _, c) in zip(e, res.trail_biases)]
        sig = np.array([np.sqrt(np.diag(c)) for _, _, c in res.trail_biases])
        deg_h = math.degrees(1.0) * 3600.0
        print(f"  trail factors' gyro bias vs truth: error RMS x/y/z {rms(e[:, 0]) * deg_h:.0f} / {rms(e[:, 1]) * deg_h:.0f} / "
              f"{rms(e[:, 2]) * deg_h:.0f} deg/h, median sigma {np.median(sig[:, 0]) * deg_h:.0f} / "
              f"{np.median(sig[:, 1]) * deg_h:.0f} / {np.median(sig[:, 2]) * deg_h:.0f} deg/h, mean NEES (3 axes) "
              f"{np.mean(nees):.2f} (3 ideal)")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res_nt, _ = fuse_flight_log(log, FusionConfig(imu_grade="tactical", use_star_trails=False))
    report_fusion("rendered, without star trails", log, res_nt)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res_g, _ = fuse_flight_log(log, FusionConfig(imu_grade="tactical"), start_from_gnss=True)
        res_gn, _ = fuse_flight_log(log, FusionConfig(imu_grade="tactical", use_star_flow=False), start_from_gnss=True)
        res_gt, _ = fuse_flight_log(log, FusionConfig(imu_grade="tactical", use_star_trails=False), start_from_gnss=True)
        res_g0, _ = fuse_flight_log(log, FusionConfig(imu_grade="tactical", use_star_flow=False, use_star_trails=False),
                                    start_from_gnss=True)
    report_fusion("rendered, GNSS start", log, res_g)
    report_fusion("rendered, GNSS start, no star flow", log, res_gn)
    report_fusion("rendered, GNSS start, no star trails", log, res_gt)
    report_fusion("rendered, GNSS start, neither", log, res_g0)
    _gyro_bias_report(log, res_g, "with star flow and trails")
    _gyro_bias_report(log, res_gn, "without star flow")
    _gyro_bias_report(log, res_gt, "without star trails")
    _gyro_bias_report(log, res_g0, "without either")
    stamps = np.asarray(log.frame_times_ns)
    obs = [None if o is None else FrameObservation(int(s), o.ecef_R_cam, o.attitude_cov_cam_rad2, 0.5, 100)
           for o, s in zip(obs, stamps)]
    res2 = fuse(log, stamps, obs, FusionConfig(imu_grade="tactical"))
    report_fusion("plate model -> fusion", log, res2)
    print(f"  frame path: plate solving {res.timing_s['solve_s']:.1f} s for {len(fixes)} frames "
          f"({1e3 * res.timing_s['solve_s'] / len(fixes):.0f} ms/frame, measured separately from the estimator)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="10-minute flights, no 2-hour flight")
    ap.add_argument("--ablation", action="store_true", help="also loose coupling and no-fix runs")
    ap.add_argument("--render-seconds", type=float, default=120.0)
    ap.add_argument("--skip-render", action="store_true")
    ap.add_argument("--only-consumer", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--only-rendered", action="store_true", help="only the rendered-frame section")
    ap.add_argument("--only-long", action="store_true", help="only the 2-hour and cloud-gap flights")
    ap.add_argument("--only-short", action="store_true", help="only the 30-minute flights")
    ap.add_argument("--only-consistency", action="store_true", help="only the NEES over several flights")
    ap.add_argument("--only-floor", action="store_true",
                    help="only the causal floor: online vs the batch over the data up to each time")
    ap.add_argument("--consistency-flights", type=int, default=5, help="flights per IMU grade for the pooled NEES")
    args = ap.parse_args(argv)
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    with tempfile.TemporaryDirectory(prefix="bench_fusion_") as d:
        tmp = Path(d)
        minutes = 10 if args.quick else 30
        only = {"short": args.only_short or args.only_consumer, "long": args.only_long,
                "rendered": args.only_rendered, "consistency": args.only_consistency,
                "floor": args.only_floor}
        chosen = {name for name, on in only.items() if on} or set(only)
        if "short" in chosen:
            if not args.only_consumer:
                scenario_30min(tmp, "tactical", 2101, minutes, args)
            scenario_30min(tmp, "consumer_mems", 2102, minutes, args)
            if not args.only_consumer:
                scenario_turbulence(tmp, 2107, args)
        if "floor" in chosen:
            causal_floor(tmp, "tactical", 2101, minutes)
            causal_floor(tmp, "consumer_mems", 2102, minutes)
        if "consistency" in chosen:
            scenario_consistency(tmp, list(range(2111, 2111 + args.consistency_flights)), args)
        if "long" in chosen and not args.quick:
            scenario_long(tmp, 2103, 2.0, args)
            scenario_long(tmp, 2106, 1.0, args)
            scenario_cloud(tmp, 2104, args)
        if "rendered" in chosen and not args.skip_render:
            scenario_rendered(tmp, 2105, args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
