"""Nothing lost, nothing hidden: outputs never replace inputs, damage is reported, exit statuses mean what they say.

Each test reproduces a report first (the bad behaviour it names), then checks the fix.
The fuzzing test runs every command that reads a flight log on seeded damaged copies.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import shutil
import signal
import struct

import numpy as np
import pytest

from starfusion.cli import main
from starfusion.flightlog import read_flight_log
from starfusion.flightlog.types import IssueKind
from starfusion.flightlog.writer import SOURCE_METADATA
from starfusion.outputs import partial_path

READING_COMMANDS = ("log-info", "fix-log", "smooth", "run", "evaluate")


@pytest.fixture(scope="module")
def small_log(tmp_path_factory):
    """A 3-s drone flight with three 2x2-binned frames (~3 MB): the log every test here damages."""
    d = tmp_path_factory.mktemp("integrity")
    path = d / "small.mcap"
    assert main(["simulate", "-o", str(path), "--profile", "small_drone", "--duration-s", "3", "--binning", "2",
                 "--seed", "5", "--workers", "1"]) == 0
    fixes = d / "fixes.mcap"
    assert main(["fix-log", str(path), "-o", str(fixes), "--vertical", "truth"]) == 0
    return d, path, fixes


def _digest(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


# -- 1. an output path that is an input --------------------------------------------------------------


@pytest.mark.parametrize("command", ["smooth", "run", "fix-log"])
def test_output_equal_to_the_input_is_refused_and_the_input_kept(small_log, tmp_path, capsys, command):
    _, path, _ = small_log
    log = tmp_path / "flight.mcap"
    shutil.copyfile(path, log)
    before = _digest(log)
    (tmp_path / "sub").mkdir()
    os.symlink(log, tmp_path / "link.mcap")
    os.link(log, tmp_path / "hard.mcap")
    for out in (log, tmp_path / "link.mcap", tmp_path / "hard.mcap", tmp_path / "sub" / ".." / "flight.mcap"):
        assert main([command, str(log), "-o", str(out)]) == 2, out
        err = capsys.readouterr().err
        assert "would overwrite the input" in err and "pass an output path that is not one of the inputs" in err
    # the output's partial name may not be the input either
    part = tmp_path / "x.partial.mcap"
    shutil.copyfile(log, part)
    assert main([command, str(part), "-o", str(tmp_path / "x.mcap")]) == 2
    assert "written as" in capsys.readouterr().err
    assert _digest(log) == before and _digest(part) == before


def test_simulate_and_calibrate_do_not_overwrite_their_inputs(tmp_path, capsys):
    from pathlib import Path

    config = Path(__file__).resolve().parents[1] / "datasets" / "sample_flight.json"
    cfg = tmp_path / "cfg.json"
    shutil.copyfile(config, cfg)
    assert main(["simulate", "--config", str(cfg), "-o", str(cfg)]) == 2
    assert "would overwrite the input" in capsys.readouterr().err
    manifest = tmp_path / "frames.csv"
    manifest.write_text("image,utc\nframe0.png,2018-07-10T03:21:13.25Z\n")
    assert main(["calibrate", "--manifest", str(manifest), "--focal-px", "6650", "-o", str(manifest)]) == 2
    assert "would overwrite the input" in capsys.readouterr().err
    assert cfg.read_bytes() == config.read_bytes() and manifest.read_text().startswith("image,utc")


def test_complete_output_appears_only_when_done_and_replaces_the_old_one(small_log, tmp_path):
    _, path, _ = small_log
    out = tmp_path / "fixes.mcap"
    out.write_bytes(b"an earlier output")
    assert main(["fix-log", str(path), "-o", str(out), "--vertical", "truth"]) == 0
    assert not partial_path(out).exists()
    log = read_flight_log(out)
    assert len(log.zenith_fixes) == 3 and log.metadata["starfusion.fix_log"]["status"] == "complete"


def test_interrupted_fix_log_keeps_its_fixes_under_the_partial_name(small_log, tmp_path, monkeypatch, capsys):
    import starfusion.logfix as logfix

    _, path, _ = small_log
    out = tmp_path / "fixes.mcap"
    out.write_bytes(b"an earlier output")
    real = logfix.zenith_fix
    calls = {"n": 0}

    def fix_then_interrupt(*a, **kw):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real(*a, **kw)

    monkeypatch.setattr(logfix, "zenith_fix", fix_then_interrupt)
    assert main(["fix-log", str(path), "-o", str(out), "--vertical", "truth"]) == 130
    assert f"interrupted: {partial_path(out)} holds the fixes made so far" in capsys.readouterr().err
    assert out.read_bytes() == b"an earlier output"  # the complete output of an earlier run is untouched
    kept = read_flight_log(partial_path(out))
    assert len(kept.zenith_fixes) == 2 and "starfusion.fix_log" not in kept.metadata


# -- 2. damage is reported by every command that reads a log ------------------------------------------


def test_fix_log_of_a_truncated_log_says_so_and_exits_1(small_log, tmp_path, capsys):
    _, path, _ = small_log
    data = path.read_bytes()
    cut = tmp_path / "trunc90.mcap"
    cut.write_bytes(data[: int(len(data) * 0.9)])
    out = tmp_path / "fixes.mcap"
    assert main(["fix-log", str(cut), "-o", str(out), "--vertical", "truth"]) == 1
    captured = capsys.readouterr()
    assert "[truncated]" in captured.err and "data lost: yes" in captured.err
    assert "the log lost data" in captured.out
    source = read_flight_log(out).metadata[SOURCE_METADATA]
    assert source["data_lost"] == "true" and "truncated" in source["issues"]
    assert not read_flight_log(out).issues_of(IssueKind.TRUNCATED)  # the output itself is complete


def test_smooth_says_why_no_frame_can_start_the_estimate(small_log, tmp_path, capsys):
    _, path, _ = small_log
    data = path.read_bytes()
    lo, hi = 0, len(data)  # the shortest prefix that holds the first frame: IMU samples only before it
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (lo, mid) if read_flight_log(io.BytesIO(data[:mid])).n_frames else (mid, hi)
    cut = tmp_path / "trunc.mcap"
    cut.write_bytes(data[:hi])
    log = read_flight_log(cut)
    assert log.n_frames == 1 and log.imu.t_ns[-1] < log.frame_times_ns[0]
    assert main(["smooth", str(cut), "-o", str(tmp_path / "s.mcap")]) == 2
    err = capsys.readouterr().err
    assert "no frame lies within the IMU's time span" in err and "truncated" in err
    assert not (tmp_path / "s.mcap").exists() and not partial_path(tmp_path / "s.mcap").exists()


# -- 3. log-info's exit 1 means data were lost ---------------------------------------------------------


def _summary_start(data: bytes) -> int:
    return struct.unpack_from("<Q", data, len(data) - 8 - 20)[0]


def test_log_info_exits_0_for_damage_that_loses_nothing(small_log, tmp_path, capsys):
    _, path, _ = small_log
    data = bytearray(path.read_bytes())
    magic = bytearray(data)
    magic[0:8] = b"XXXXXXXX"
    summary = bytearray(data)
    summary[_summary_start(data) + 20] ^= 0xFF  # inside the summary section: its CRC fails
    for name, damaged in (("magic", magic), ("summary", summary)):
        f = tmp_path / f"{name}.mcap"
        f.write_bytes(bytes(damaged))
        log = read_flight_log(f)
        assert len(log.imu) == 301 and log.n_frames == 3, name  # everything read
        assert main(["log-info", str(f)]) == 0, name
        out = capsys.readouterr().out
        assert "[damaged]" in out and "data lost: none" in out, out
    f = tmp_path / "cut.mcap"
    f.write_bytes(bytes(data[: len(data) // 2]))
    assert main(["log-info", str(f)]) == 1
    assert "data lost: yes (truncated)" in capsys.readouterr().out


# -- 4. manifests and tiny images ---------------------------------------------------------------------


def test_manifest_with_a_byte_order_mark_and_a_bad_number(tmp_path, capsys):
    from starfusion.sim import SkyScene, asi178mm_16mm_camera, render_frame
    from starfusion.sim.sensor import SensorModel
    from starfusion.timeutil import parse_utc_ns
    import cv2

    t = "2025-02-01T03:00:00Z"
    cam = asi178mm_16mm_camera()
    frame = render_frame(SkyScene(t_utc_ns=parse_utc_ns(t), latitude_deg=35.0, longitude_deg=-106.0), cam,
                         SensorModel(), np.random.default_rng(3))
    cv2.imwrite(str(tmp_path / "f.png"), frame.image)
    manifest = tmp_path / "m.csv"
    manifest.write_bytes(("\ufeffimage,utc,focal_px\n" f"f.png,{t},{cam.fx_px}\n" f"f.png,{t},abc\n").encode("utf-8"))
    assert main(["fix", "--manifest", str(manifest)]) == 1
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert rows[0]["status"] == "ok"
    assert rows[1]["status"] == "refused"
    assert "column focal_px is 'abc', not a number" in rows[1]["reason"]


def test_one_pixel_image_is_refused_as_too_small(tmp_path, capsys):
    from starfusion.camera import CameraModel
    from starfusion.fix import zenith_fix

    fix = zenith_fix(np.full((1, 1), 1000, np.uint16), 1_740_000_000 * 10**9, CameraModel.from_focal(1, 1, 100.0))
    assert fix.status == "refused" and "too small to hold a star field" in fix.reason


# -- 5. times outside the span where UTC and UT1 are known ---------------------------------------------


def test_times_outside_the_known_span_are_refused_or_widened(capsys):
    from starfusion.reduction import icrs_zenith_from_site, site_from_icrs_zenith
    from starfusion.timeutil import parse_utc_ns

    for t in ("1900-06-01T03:00:00Z", "2100-06-01T03:00:00Z"):
        assert main(["zenith", "--ra-deg", "10", "--dec-deg", "35", "--time", t]) == 2
        assert "outside 1960-01-01 .. 2099-12-31" in capsys.readouterr().err
    # after leap seconds end (2035) UT1-UTC drifts: by 2090 a sigma of tens of kilometres east, never 12 m
    t = parse_utc_ns("2090-06-01T03:00:00Z")
    z = icrs_zenith_from_site(35.0, -106.0, t)
    with pytest.warns(Warning, match="outside the bundled IERS table"):
        pos = site_from_icrs_zenith(z.ra_deg, z.dec_deg, t, sigma_arcsec=1.0)
    # 1.1 s/yr for 55 years of UT1 drift: 60 s = 900" of longitude, x cos(35 deg) x 31 m/"
    assert pos.sigma_east_m > 20_000 and pos.sigma_north_m < 100


# -- 6. line features -----------------------------------------------------------------------------------


def test_four_satellite_streaks_do_not_cost_the_frame():
    import cv2

    from starfusion.detect import detect_stars
    from starfusion.fix import zenith_fix
    from starfusion.sim import SkyScene, render_frame
    from starfusion.sim.simulate import camera_for
    from starfusion.timeutil import parse_utc_ns

    camera, sensor = camera_for(2)
    rng = np.random.default_rng(0)
    t_ns = parse_utc_ns("2025-02-01T03:00:00Z")
    frame = render_frame(SkyScene(t_utc_ns=t_ns, latitude_deg=35.0, longitude_deg=-106.0), camera, sensor, rng)
    layer = np.zeros(frame.image.shape, np.float32)
    for (x0, y0, x1, y1), amp, width in zip(((0, 430, 1290, 0), (820, 0, 1245, 1039), (510, 1039, 1547, 215),
                                             (1170, 1039, 1547, 235)), (2500, 800, 1500, 400), (3, 1, 2, 2)):
        cv2.line(layer, (x0, y0), (x1, y1), float(amp), thickness=width, lineType=cv2.LINE_AA)
    image = np.clip(frame.image + cv2.GaussianBlur(layer, (0, 0), 0.8), 0, 65535).astype(np.uint16)
    stars = detect_stars(image, saturation_adu=65535)
    # no detection lies on a streak (checked against the drawn lines themselves)
    on_line = cv2.GaussianBlur(layer, (0, 0), 0.8)[np.rint(stars.y_px).astype(int), np.rint(stars.x_px).astype(int)] > 50
    assert np.count_nonzero(on_line) <= 2, np.count_nonzero(on_line)
    fix = zenith_fix(image, t_ns, camera)
    assert fix.ok, fix.reason
    err_m = np.hypot((fix.latitude_deg - 35.0) * 111_000, (fix.longitude_deg + 106.0) * 111_000 * np.cos(np.radians(35)))
    assert err_m < 5 * max(fix.sigma_north_m, fix.sigma_east_m)


# -- 7. SIGTERM ----------------------------------------------------------------------------------------


def test_sigterm_after_the_command_finished_does_not_change_its_status(capsys):
    before = signal.getsignal(signal.SIGTERM)
    try:
        status = main(["zenith", "--ra-deg", "10", "--dec-deg", "35", "--time", "2020-01-01T00:00:00Z"],
                       ignore_sigterm_after=True)
        assert status == 0 and signal.getsignal(signal.SIGTERM) is signal.SIG_IGN
        os.kill(os.getpid(), signal.SIGTERM)  # as the console command exits: ignored, status stays 0
    finally:
        signal.signal(signal.SIGTERM, before)
    assert main(["zenith", "--ra-deg", "10", "--dec-deg", "35", "--time", "2020-01-01T00:00:00Z"]) == 0
    assert signal.getsignal(signal.SIGTERM) == before  # called as a library: the handler is put back


# -- fuzzing: every reading command on damaged copies of one log ----------------------------------------


def _damaged_copies(data: bytes, n: int, seed: int):
    """Seeded truncations, byte flips and zeroed blocks (each copy one kind, at a random place)."""
    rng = np.random.default_rng(seed)
    kinds = ("truncate", "flip", "zero")
    for case in range(n):
        kind = kinds[case % len(kinds)]
        b = bytearray(data)
        if kind == "truncate":
            b = b[: int(rng.integers(64, len(b) - 1))]
        elif kind == "flip":
            for _ in range(int(rng.integers(1, 6))):
                p = int(rng.integers(0, len(b)))
                b[p] ^= 1 << int(rng.integers(0, 8))
        else:
            start = int(rng.integers(0, len(b) - 4096))
            b[start : start + int(rng.integers(16, 4096))] = bytes(1)
        yield f"{kind}-{case}", bytes(b)


def _command(name: str, log, out, fixes) -> list[str]:
    if name == "log-info":
        return ["log-info", str(log)]
    if name == "evaluate":
        return ["evaluate", str(fixes), "--truth", str(log)]
    if name == "fix-log":
        return ["fix-log", str(log), "-o", str(out), "--vertical", "truth"]
    return [name, str(log), "-o", str(out)]


@pytest.mark.slow
def test_fuzzed_logs_never_crash_never_hide_a_loss_and_outputs_read_back(small_log, tmp_path, capsys):
    _, path, fixes = small_log
    outcomes: dict[str, int] = {}
    cases = list(_damaged_copies(path.read_bytes(), 12, seed=27))
    for name, data in cases:
        f = tmp_path / f"{name}.mcap"
        f.write_bytes(data)
        try:
            lost = read_flight_log(f).data_lost
        except Exception as exc:  # the reader refuses only what is no MCAP file at all
            from starfusion.errors import InputError

            assert isinstance(exc, InputError), exc
            lost = None
        for command in READING_COMMANDS:
            out = tmp_path / f"{name}.{command}.mcap"
            status = main(_command(command, f, out, fixes))  # any exception other than ours fails the test
            err = capsys.readouterr().err
            assert "Traceback" not in err
            assert status in (0, 1, 2), (name, command, status)
            if lost:
                assert status != 0, (name, command, err)
            if lost is None:
                assert status == 2, (name, command)
            if out.exists():
                back = read_flight_log(out)
                assert not back.data_lost and not back.issues_of(IssueKind.DAMAGED), (name, command, back.issues)
                if lost:
                    assert back.metadata[SOURCE_METADATA]["data_lost"] == "true"
            assert not partial_path(out).exists(), (name, command)
            key = f"{command}: exit {status}"
            outcomes[key] = outcomes.get(key, 0) + 1
    assert sum(outcomes.values()) == len(cases) * len(READING_COMMANDS), outcomes
