"""Every CLI command, through the same entry point the console script uses."""

import json
import subprocess
import sys

import pytest

from starfusion.cli import main
from starfusion.reduction import icrs_zenith_from_site
from starfusion.timeutil import parse_utc_ns

TIME = "2018-07-10T18:21:13Z"


def _zenith_args():
    z = icrs_zenith_from_site(38.9, -77.0, parse_utc_ns(TIME))
    return ["zenith", "--ra-deg", repr(float(z.ra_deg)), "--dec-deg", repr(float(z.dec_deg)), "--time", TIME]


def test_zenith_json(capsys):
    assert main(_zenith_args() + ["--sigma-arcsec", "1", "--time-sigma-s", "0.01", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["method"] == "rigorous"
    assert out["latitude_deg"] == pytest.approx(38.9, abs=1e-7)
    assert out["longitude_deg"] == pytest.approx(-77.0, abs=1e-7)
    assert 30.0 < out["sigma_north_m"] < 32.0
    assert len(out["covariance_ne_m2"]) == 2


def test_zenith_usno_text(capsys):
    assert main(_zenith_args() + ["--method", "usno"]) == 0
    out = capsys.readouterr().out
    assert "method usno" in out and "latitude" in out


@pytest.mark.parametrize(
    "argv,message",
    [
        (["zenith", "--ra-deg", "10", "--dec-deg", "20", "--time", "2018-07-10T18:21:13"], "no time zone"),
        (["zenith", "--ra-deg", "400", "--dec-deg", "20", "--time", TIME], "RA 400.0"),
        (["zenith", "--ra-deg", "nan", "--dec-deg", "20", "--time", TIME], "finite"),
        (["zenith", "--ra-deg", "10", "--dec-deg", "-95", "--time", TIME], "Dec -95.0"),
        (["zenith", "--ra-deg", "10", "--dec-deg", "20", "--time", TIME, "--sigma-arcsec", "-2"], "sigma_arcsec"),
    ],
)
def test_zenith_bad_input_exits_nonzero(capsys, argv, message):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err
    assert "Traceback" not in err


def test_zenith_outside_iers_table_warns(capsys):
    assert main(["zenith", "--ra-deg", "10", "--dec-deg", "20", "--time", "2031-01-01T00:00:00Z", "--json"]) == 0
    captured = capsys.readouterr()
    assert "warning: " in captured.err and "IERS" in captured.err
    assert json.loads(captured.out)["eop_source"] == "unknown"


def test_console_script_runs_as_module():
    proc = subprocess.run([sys.executable, "-m", "starfusion", "zenith", "--ra-deg", "1", "--dec-deg", "2",
                           "--time", "2018-07-10T18:21:13"], capture_output=True, text=True)
    assert proc.returncode == 2 and "no time zone" in proc.stderr


def test_every_documented_command_line_parses():
    """The command lines of the README and docs/ are valid for today's parser: the '$ starfusion ...'
    examples parse whole, and every --option an inline `starfusion CMD ...` names exists for CMD."""
    import re
    import shlex
    from pathlib import Path

    from starfusion.cli import build_parser

    root = Path(__file__).resolve().parents[1]
    parser = build_parser()
    commands = next(a for a in parser._actions if a.dest == "command").choices  # argparse keeps subparsers here
    examples, inline = 0, 0
    for path in [root / "README.md", *sorted((root / "docs").glob("*.md"))]:
        text = path.read_text()
        for line in re.findall(r"^\$ starfusion (.+)$", text, flags=re.M):
            parser.parse_args(shlex.split(line))
            examples += 1
        for cmd, rest in re.findall(r"`starfusion ([a-z-]+)((?: [^`]*)?)`", text):
            assert cmd in commands, f"{path.name}: `starfusion {cmd}` is not a command"
            known = {s for a in commands[cmd]._actions for s in a.option_strings}
            for opt in re.findall(r"(--[a-z][a-z0-9-]*)", rest):
                assert opt in known or opt.replace("--no-", "--") in known, f"{path.name}: `starfusion {cmd}` has no {opt}"
            inline += 1
    assert examples >= 10 and inline >= 10, (examples, inline)
