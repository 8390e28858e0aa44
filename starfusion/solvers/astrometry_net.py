"""astrometry.net plate solver adapter (Debian's ``solve-field``).

solve-field runs on an xylist of our centroids, in a temporary directory, with
scale hints from the camera, ``--crpix-center`` (a wide field's WCS about the
image centre), no plots and a CPU-time limit. From its ``.corr`` output we take
the verified star correspondences; the attitude then comes from
``refine_solution`` against our Gaia catalogue at the observation epoch: the
Tycho-2 index files are J2000 positions without proper motion, so their stars
are only used to find the Gaia stars they are (nearest within 10").

Seam conversions: FITS pixels are 1-based, so the xylist holds
``X = col + 1, Y = row + 1``. In astrometry.net's terms a camera with our axes
(docs/conventions.md: +x right, +y down, +z to the sky) has parity "neg", so
only that parity is searched.

Install: ``bash tools/install_astrometry.sh`` (Debian packages ``astrometry.net``
and ``astrometry-data-tycho2-10-19``: index scales 60'-2000', for fields of
about 2-60 deg).
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from starfusion.camera import CameraModel
from starfusion.catalog import StarCatalog, load_catalog
from starfusion.errors import DependencyMissingError, InputError
from starfusion.solvers.base import PlateSolution, plate_solution_from_matches, refused
from starfusion.solvers.epoch import CatalogAtEpoch, catalog_at_epoch, jyear_from_utc_ns, radec_to_unit
from starfusion.solvers.refit import RAD_TO_ARCSEC, RefitOptions, kabsch_rotation, pixels_to_rays
from starfusion.stars import StarList

INSTALL_HINT = (
    "install it with: bash tools/install_astrometry.sh "
    "(Debian packages astrometry.net and astrometry-data-tycho2-10-19)"
)
_DEFAULT_CONFIG = Path("/etc/astrometry.cfg")
_DEFAULT_INDEX_DIR = Path("/usr/share/astrometry")
# Tycho-2 (J2000, no proper motion) vs Gaia at the epoch: 99 % of stars within
# 2" after 26 years; 10" keeps nearly all and cannot reach a neighbour (31"/px).
_INDEX_TO_GAIA_ARCSEC = 10.0
_REPROPAGATE_YEARS = 1e-3
# Wall-clock slack over the time limit before the process group is killed.
_GRACE_S = 5.0


def index_dirs_from_config(config: Path = _DEFAULT_CONFIG) -> list[Path]:
    """Directories named by ``add_path`` in an astrometry.net config (default the Debian one)."""
    dirs: list[Path] = []
    try:
        for line in config.read_text().splitlines():
            parts = line.split("#", 1)[0].split()
            if len(parts) == 2 and parts[0] == "add_path":
                dirs.append(Path(parts[1]))
    except OSError:
        pass
    return dirs or [_DEFAULT_INDEX_DIR]


def find_index_files(dirs: list[Path]) -> list[Path]:
    return sorted(p for d in dirs if d.is_dir() for p in d.glob("index-*.fits"))


def check_installed(config: Path | None = None) -> tuple[str, list[Path]]:
    """Path of solve-field and the index files, or ``DependencyMissingError`` naming what to install."""
    exe = shutil.which("solve-field")
    if exe is None:
        raise DependencyMissingError(f"astrometry.net's solve-field is not on PATH; {INSTALL_HINT}")
    files = find_index_files(index_dirs_from_config(config or _DEFAULT_CONFIG))
    if not files:
        raise DependencyMissingError(f"astrometry.net has no index files (index-*.fits); {INSTALL_HINT}")
    return exe, files


def write_xylist(path: Path, stars: StarList, index: np.ndarray) -> None:
    """FITS binary table X, Y (1-based FITS pixels), FLUX of the stars ``index``, brightest first."""
    from astropy.io import fits

    flux = np.where(np.isfinite(stars.flux_adu[index]), stars.flux_adu[index], 0.0)
    cols = [
        fits.Column(name="X", format="D", array=stars.x_px[index] + 1.0),
        fits.Column(name="Y", format="D", array=stars.y_px[index] + 1.0),
        fits.Column(name="FLUX", format="D", array=flux),
    ]
    hdu = fits.BinTableHDU.from_columns(cols)
    hdu.header["IMAGEW"] = int(stars.width_px)
    hdu.header["IMAGEH"] = int(stars.height_px)
    hdu.writeto(path, overwrite=True)


def read_correspondences(corr_file) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``.corr`` table -> (field_x_px, field_y_px) 0-based, and index RA, Dec (deg, J2000)."""
    from astropy.io import fits

    with fits.open(corr_file) as h:
        d = h[1].data
        return (
            np.asarray(d["field_x"], dtype=np.float64) - 1.0,
            np.asarray(d["field_y"], dtype=np.float64) - 1.0,
            np.asarray(d["index_ra"], dtype=np.float64),
            np.asarray(d["index_dec"], dtype=np.float64),
        )


def read_log_odds(match_file) -> float:
    """Log-odds of the accepted match from the ``.match`` table."""
    from astropy.io import fits

    with fits.open(match_file) as h:
        return float(h[1].data["LOGODDS"][0])


def _run_with_deadline(cmd: list[str], cwd: Path, wall_limit_s: float) -> tuple[int | None, str]:
    """Run solve-field in its own process group; kill the group at the deadline.

    solve-field's own --cpulimit is not reliably honoured (astrometry.net
    issue #114: a random 200-star field ran 48 s with --cpulimit 5), and it
    spawns astrometry-engine, which a plain timeout would leave running.
    Returns (exit code or None when killed, combined output).
    """
    proc = subprocess.Popen(
        cmd, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True
    )
    try:
        out, _ = proc.communicate(timeout=wall_limit_s)
        return proc.returncode, out or ""
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        return None, ""


class AstrometryNetSolver:
    """Plate solver: astrometry.net identification + ``refine_solution``.

    time_limit_s: solve-field's CPU limit (--cpulimit); the process group is
    killed 5 s after it in wall time (its own limit is not always honoured).
    scale_tolerance: the pixel-scale hint is the camera's 206265/fx "/px +- this fraction.
    max_stars: brightest detections written to the xylist. The search time of
    a field that does not solve grows fast with it (measured, 26 deg field:
    2.4 s at 60 stars, 7.4 s at 100, 48 s at 200); a real field solves from
    its 10-20 brightest. The refit re-matches all stars anyway.
    config: an astrometry.net config file; default /etc/astrometry.cfg.
    """

    name = "astrometry"

    def __init__(
        self,
        *,
        time_limit_s: float = 10.0,
        scale_tolerance: float = 0.05,
        min_stars: int = 8,
        max_stars: int = 60,
        refit_options: RefitOptions = RefitOptions(),
        catalog: StarCatalog | None = None,
        config: str | Path | None = None,
    ) -> None:
        self.time_limit_s = float(time_limit_s)
        self.scale_tolerance = float(scale_tolerance)
        self.min_stars = int(min_stars)
        self.max_stars = int(max_stars)
        self.refit_options = refit_options
        self.config = None if config is None else Path(config)
        self._catalog = catalog
        self._cat: CatalogAtEpoch | None = None

    @property
    def catalog(self) -> StarCatalog:
        if self._catalog is None:
            self._catalog = load_catalog()
        return self._catalog

    def catalog_at(self, epoch_jyear: float) -> CatalogAtEpoch:
        if self._cat is None or abs(self._cat.epoch_jyear - epoch_jyear) > _REPROPAGATE_YEARS:
            self._cat = catalog_at_epoch(self.catalog, epoch_jyear)
        return self._cat

    def _command(self, exe: str, xyls: Path, outdir: Path, camera: CameraModel) -> list[str]:
        scale = RAD_TO_ARCSEC / np.sqrt(camera.fx_px * camera.fy_px)
        cmd = [
            exe,
            str(xyls),
            "--dir", str(outdir),
            "--width", str(camera.width_px),
            "--height", str(camera.height_px),
            "--x-column", "X",
            "--y-column", "Y",
            "--sort-column", "FLUX",
            "--scale-units", "arcsecperpix",
            "--scale-low", f"{scale * (1 - self.scale_tolerance):.6f}",
            "--scale-high", f"{scale * (1 + self.scale_tolerance):.6f}",
            "--parity", "neg",
            "--crpix-center",
            "--no-plots",
            "--overwrite",
            "--cpulimit", f"{self.time_limit_s:g}",
            "--new-fits", "none",
            "--rdls", "none",
            "--index-xyls", "none",
        ]
        if self.config is not None:
            cmd += ["--config", str(self.config)]
        return cmd

    def solve(self, stars: StarList, camera: CameraModel, t_utc_ns: int) -> PlateSolution:
        """Solve one frame; see ``PlateSolver``. Raises ``DependencyMissingError`` when not installed."""
        t0 = time.perf_counter()

        def ms() -> float:
            return (time.perf_counter() - t0) * 1e3

        exe, _ = check_installed(self.config)
        if stars.width_px != camera.width_px or stars.height_px != camera.height_px:
            raise InputError(
                f"stars come from a {stars.width_px}x{stars.height_px} image but the camera is "
                f"{camera.width_px}x{camera.height_px}: pass the camera model of that image"
            )
        good = np.flatnonzero(np.all(np.isfinite(stars.xy_px), axis=1) & np.isfinite(stars.sigma_px))
        if len(good) < self.min_stars:
            return refused(self.name, f"too few stars: {len(good)} usable, need at least {self.min_stars}", ms())
        flux = np.where(np.isfinite(stars.flux_adu[good]), stars.flux_adu[good], 0.0)
        use = good[np.argsort(-flux, kind="stable")][: self.max_stars]

        epoch = jyear_from_utc_ns(t_utc_ns)
        cat = self.catalog_at(epoch)
        with tempfile.TemporaryDirectory(prefix="starfusion-astrometry-") as tmp:
            tmpdir = Path(tmp)
            xyls = tmpdir / "field.xyls"
            write_xylist(xyls, stars, use)
            cmd = self._command(exe, xyls, tmpdir, camera)
            returncode, output = _run_with_deadline(cmd, tmpdir, self.time_limit_s + _GRACE_S)
            solved = tmpdir / "field.solved"
            if returncode is None:
                return refused(self.name, f"astrometry.net found no match within {self.time_limit_s:g} s (stopped)", ms())
            if returncode != 0 and not solved.exists():
                tail = output.strip().splitlines()[-3:]
                return refused(self.name, f"solve-field failed (exit {returncode}): {' | '.join(tail)}", ms())
            if not solved.exists():
                return refused(
                    self.name, f"astrometry.net found no match among the {len(use)} brightest stars", ms()
                )
            fx, fy, ira, idec = read_correspondences(tmpdir / "field.corr")
            log_odds = read_log_odds(tmpdir / "field.match")

        # Back to our stars: solve-field echoes the xylist coordinates exactly.
        from scipy.spatial import cKDTree

        d, k = cKDTree(stars.xy_px[use]).query(np.column_stack((fx, fy)), k=1)
        ok = d < 1e-3
        star_idx = use[k[ok]]
        index_dirs = radec_to_unit(ira[ok], idec[ok])
        if len(star_idx) < 3:
            return refused(self.name, f"astrometry.net reported only {len(star_idx)} correspondences", ms())
        icrs_R_cam0 = kabsch_rotation(pixels_to_rays(camera, stars.xy_px[star_idx]), index_dirs)
        # Tycho-2 index star -> Gaia star at the epoch (nearest within 10").
        rows = cat.nearest(index_dirs, _INDEX_TO_GAIA_ARCSEC)
        found = rows >= 0
        prob = float(np.exp(-log_odds)) if np.isfinite(log_odds) else float("nan")
        return plate_solution_from_matches(
            self.name,
            stars,
            camera,
            cat,
            icrs_R_cam0,
            star_idx[found],
            rows[found],
            self.refit_options,
            t0,
            false_match_probability=prob,
        )
