"""`starfusion smooth` / `run` / `evaluate` on a rendered flight (frames solved by the real solver)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from starfusion.cli import main
from starfusion.flightlog import read_flight_log
from starfusion.outputs import partial_path

pytestmark = pytest.mark.slow  # renders and fuses flights through the CLI


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    d = tmp_path_factory.mktemp("fusion_cli")
    path = d / "flight.mcap"
    rc = main(["simulate", "-o", str(path), "--profile", "small_drone", "--duration-s", "20", "--binning", "2",
               "--seed", "41", "--workers", "2"])
    assert rc == 0
    return d, path


def test_smooth_writes_both_estimators_with_covariances(rendered, capsys):
    d, path = rendered
    out = d / "smoothed.mcap"
    assert main(["smooth", str(path), "-o", str(out)]) == 0
    text = capsys.readouterr().out
    assert "online" in text and "smoothed" in text and "frames used" in text
    log = read_flight_log(out)
    assert set(log.trajectories) == {"online", "smoothed"}
    sm = log.trajectories["smoothed"]
    assert len(sm) >= 15 and np.all(np.isfinite(sm.covariance_m2))
    assert np.all(np.linalg.eigvalsh(sm.covariance_m2[:, :2, :2]) > 0)
    assert main(["evaluate", str(out), "--truth", str(path), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["trajectory_smoothed"]["matched"] == len(sm)
    # 20 s of a drone with a 1 mg bias and a 0.1 deg mount: kilometres, as the single fixes
    assert summary["trajectory_smoothed"]["horizontal_m"]["rms_m"] < 50_000


def test_smooth_format_ros2_on_a_rendered_flight(rendered, capsys):
    """The rosbag2 folder of a real run: rosbags lists and decodes Odometry and NavSatFix, one per state."""
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    d, path = rendered
    out = d / "fused_bag"
    assert main(["smooth", str(path), "-o", str(out), "--format", "ros2"]) == 0
    log = read_flight_log(out)
    n = {name: len(tr) for name, tr in log.trajectories.items()}
    store = get_typestore(Stores.ROS2_HUMBLE)
    with Reader(out) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
        assert counts == {"/starfusion/trajectory": n["online"] + n["smoothed"], "/tf_static": 1,
                          "/starfusion/odometry/online": n["online"], "/starfusion/odometry/smoothed": n["smoothed"]}
        odo = [store.deserialize_cdr(raw, c.msgtype) for c, _, raw in reader.messages()
               if c.topic == "/starfusion/odometry/smoothed"]
    assert len(odo) == n["smoothed"] and all(m.child_frame_id == "body" and m.header.frame_id == "map" for m in odo)
    # a 20-s drone flight stays within a few km of the first state in the map frame
    assert max(np.hypot(m.pose.pose.position.x, m.pose.pose.position.y) for m in odo) < 50_000


def test_run_online_with_fixed_lag_and_gnss_start(rendered, capsys):
    d, path = rendered
    out = d / "online.mcap"
    assert main(["run", str(path), "-o", str(out), "--fixed-lag-s", "10", "--start-from-gnss",
                 "--bias-model", "gauss_markov", "--gyro-calibration", "on", "--vehicle-accel-sigma-m-s2", "0.01",
                 "--no-estimate-vehicle-accel", "--no-star-flow", "--no-star-trails", "--manoeuvre-bias-walk", "off"]) == 0
    log = read_flight_log(out)
    assert set(log.trajectories) == {"online"}
    # the fixed-lag smoother estimates the whole flight (it once stopped when its window first slid)
    assert len(log.trajectories["online"]) >= 18, len(log.trajectories["online"])
    cfg = json.loads(log.metadata["starfusion"]["starfusion_fusion"])
    assert cfg["config.use_star_flow"] == "False" and cfg["config.use_star_trails"] == "False"
    assert cfg["config.manoeuvre_bias_walk"] == "off"
    assert not any(k.startswith("vehicle_accel") for k in log.metadata["starfusion_fusion.result"])
    # the in-flight gyro calibration is reported (s_x..m_yz and their sigmas, ppm)
    assert len(log.metadata["starfusion_fusion.result"]["gyro_scale_sigma_ppm"].split(",")) == 6
    assert main(["evaluate", str(out), "--truth", str(path), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    # started from GNSS (10 m) and 20 s of stars + IMU: stays within a few hundred metres
    assert summary["trajectory_online"]["horizontal_m"]["max_m"] < 500


def test_unwritable_output_is_a_clear_error(rendered, capsys):
    d, path = rendered
    assert main(["run", str(path), "-o", str(d / "no_such_folder" / "out.mcap")]) == 2
    assert "pass a path in an existing, writable folder" in capsys.readouterr().err


def test_smooth_refuses_a_log_without_frames(tmp_path, capsys):
    path = tmp_path / "noframes.mcap"
    assert main(["simulate", "-o", str(path), "--duration-s", "5", "--frame-rate-hz", "0"]) == 0
    assert main(["smooth", str(path), "-o", str(tmp_path / "x.mcap")]) == 2
    err = capsys.readouterr().err
    assert "no /star_camera/image frames" in err


def _interrupt_at_step(monkeypatch, n: int, action):
    from starfusion.fusion.online import OnlineEstimator

    real_step = OnlineEstimator.step
    calls = {"n": 0}

    def step(self, *a, **kw):
        calls["n"] += 1
        if calls["n"] == n:
            action()
        return real_step(self, *a, **kw)

    monkeypatch.setattr(OnlineEstimator, "step", step)


@pytest.mark.parametrize("how", ["sigint", "sigterm"])
def test_interrupted_run_keeps_the_states_so_far(rendered, monkeypatch, capsys, how):
    import os
    import signal

    d, path = rendered
    out = d / f"interrupted_{how}.mcap"

    def interrupt():
        if how == "sigint":
            raise KeyboardInterrupt
        os.kill(os.getpid(), signal.SIGTERM)  # the CLI turns it into an orderly stop

    before = signal.getsignal(signal.SIGTERM)
    _interrupt_at_step(monkeypatch, 10, interrupt)
    assert main(["smooth", str(path), "-o", str(out)]) == 130
    assert f"interrupted: {partial_path(out)} holds" in capsys.readouterr().err
    assert not out.exists()  # incomplete: it keeps its .partial name
    log = read_flight_log(partial_path(out))
    assert not [i for i in log.issues if i.kind != "missing_topic"], log.issues  # a complete file: no truncation
    assert 9 <= len(log.trajectories["online"]) <= 11
    assert "smoothed" not in log.trajectories
    assert log.metadata["starfusion_fusion.result"]["status"] == "interrupted"
    assert signal.getsignal(signal.SIGTERM) == before  # the CLI's handler is gone again


def test_killed_run_leaves_a_readable_file(rendered, monkeypatch, tmp_path):
    """A run killed outright (no cleanup): the bytes on disk at that moment are a readable, truncated log."""
    import shutil

    d, path = rendered
    out, snapshot = d / "killed.mcap", tmp_path / "at_kill.mcap"
    _interrupt_at_step(monkeypatch, 12, lambda: shutil.copyfile(partial_path(out), snapshot))
    assert main(["run", str(path), "-o", str(out)]) == 0
    log = read_flight_log(snapshot)
    assert any(i.kind == "truncated" for i in log.issues)
    # all but the states of the last second of flight time are on disk (chunks close every second)
    assert len(log.trajectories["online"]) >= 9
    full = read_flight_log(out)
    assert full.metadata["starfusion_fusion.result"]["status"] == "complete"
    np.testing.assert_array_equal(log.trajectories["online"].t_ns, full.trajectories["online"].t_ns[:len(log.trajectories["online"])])


def test_star_flow_and_trails_in_fast_turns_do_not_drag_the_estimate(tmp_path):
    """The demo's drone turning at 12 deg/s: smeared frames give biased flow, and the mount turns it
    further; the flow factor's sigma carries both, so the flow may not make the estimate worse
    (it did: 40 km smoothed with flow against 7 km without). The same for the trails within each
    exposure (the turns' frames have them)."""
    from pathlib import Path
    import warnings

    from starfusion.evaluate import evaluate_track
    from starfusion.fusion import FusionConfig
    from starfusion.fusion.flightlog_fusion import fuse_flight_log, write_fusion_output

    d, path = tmp_path, tmp_path / "sample_flight.mcap"
    config = Path(__file__).resolve().parents[1] / "datasets" / "sample_flight.json"
    assert main(["simulate", "--config", str(config), "-o", str(path), "--workers", "2"]) == 0
    log = read_flight_log(path)
    rms = {}
    for flow, trails in ((True, True), (False, True), (True, False)):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res, _ = fuse_flight_log(log, FusionConfig(use_star_flow=flow, use_star_trails=trails))
        out = d / f"flow_{flow}_{trails}.mcap"
        write_fusion_output(out, res)
        fused = read_flight_log(out)
        rms[flow, trails] = evaluate_track(fused.trajectories["smoothed"], log.gnss).horizontal.rms_m
        assert (res.flows_used > 0) == flow and (res.trails_used > 0) == trails
        if trails:  # each trail factor's gyro bias against the truth, 3 axes: chi-square mean 3 (7 factors)
            t_tb = np.array([t for t, _, _ in res.trail_biases])
            j = np.clip(np.searchsorted(log.truth.t_ns, t_tb), 0, len(log.truth.t_ns) - 1)
            err = np.array([b for _, b, _ in res.trail_biases]) - log.truth.gyro_bias_rad_s[j]
            assert np.mean([e @ np.linalg.solve(c, e) for e, (_, _, c) in zip(err, res.trail_biases)]) < 9.0
    assert rms[True, True] < 1.2 * rms[False, True] + 200.0, rms
    assert rms[True, True] < 1.2 * rms[True, False] + 200.0, rms
