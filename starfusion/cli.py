"""Command line: a thin layer over library calls (``starfusion --help``).

Errors starfusion raises on purpose are printed as one line naming the problem
and the process exits with status 2; warnings go to stderr as ``warning: ...``.
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from collections.abc import Callable, Sequence

from starfusion.errors import StarfusionError

EXIT_INPUT_ERROR = 2


def _print_warning(message, category, filename, lineno, file=None, line=None):
    print(f"warning: {message}", file=sys.stderr)


def _add_zenith(sub) -> None:
    p = sub.add_parser(
        "zenith",
        help="astronomical latitude/longitude from the ICRS direction of the zenith",
        description="Reduce the ICRS (astrometric, J2000 axes) direction of the zenith at a UTC "
        "instant to astronomical latitude and longitude (east positive).",
    )
    p.add_argument("--ra-deg", type=float, required=True, help="right ascension of the zenith, degrees [0, 360)")
    p.add_argument("--dec-deg", type=float, required=True, help="declination of the zenith, degrees [-90, 90]")
    p.add_argument("--time", required=True, help="UTC instant with a zone, e.g. 2018-07-10T18:21:13Z")
    p.add_argument("--method", choices=("rigorous", "usno"), default="rigorous",
                   help="rigorous (ERFA, default) or usno (the paper's method, for comparison)")
    p.add_argument("--sigma-arcsec", type=float, default=None, help="1-sigma of the zenith direction per axis")
    p.add_argument("--time-sigma-s", type=float, default=None, help="1-sigma of the time stamp, seconds")
    p.add_argument("--height-m", type=float, default=0.0, help="height above the ellipsoid (diurnal aberration)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd_zenith)


def _cmd_zenith(args) -> int:
    from starfusion.reduction import site_from_icrs_zenith
    from starfusion.timeutil import format_utc_ns, parse_utc_ns

    t_ns = parse_utc_ns(args.time)
    pos = site_from_icrs_zenith(
        args.ra_deg, args.dec_deg, t_ns, method=args.method, sigma_arcsec=args.sigma_arcsec,
        time_sigma_s=args.time_sigma_s, height_m=args.height_m,
    )
    out = pos.to_dict()
    out.update(ra_deg=args.ra_deg, dec_deg=args.dec_deg, time_utc=format_utc_ns(t_ns))
    if args.json:
        print(json.dumps(out))
    else:
        print(f"latitude  {out['latitude_deg']:+.7f} deg (astronomical)   1-sigma {out['sigma_north_m']:.1f} m north")
        print(f"longitude {out['longitude_deg']:+.7f} deg (east positive) 1-sigma {out['sigma_east_m']:.1f} m east")
        print(f"method {out['method']}; UT1-UTC {out['dut1_s']:+.4f} s +- {out['dut1_sigma_s']:.4f} s ({out['eop_source']})")
    return 0


def _add_demo(sub) -> None:
    p = sub.add_parser("demo", help="run the built-in demonstration")
    p.set_defaults(func=_cmd_demo)


def _cmd_demo(args) -> int:
    from starfusion.demo import run_demo

    run_demo(sys.stdout)
    return 0


COMMANDS: tuple[Callable, ...] = (_add_zenith, _add_demo)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="starfusion", description="Celestial navigation from star images.")
    sub = parser.add_subparsers(dest="command", required=True)
    for add in COMMANDS:
        add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    with warnings.catch_warnings():
        warnings.showwarning = _print_warning
        try:
            return int(args.func(args) or 0)
        except StarfusionError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return EXIT_INPUT_ERROR
        except BrokenPipeError:
            return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
