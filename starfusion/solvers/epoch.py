"""Catalogue positions at the observation epoch, and a fast field query.

Pure math on numpy arrays (the catalogue comes in as a ``StarCatalog``).

Model: linear space motion at constant velocity, the catalogue proper motion
taken as the transverse velocity at the catalogue epoch; radial velocity is
not in the catalogue and parallax (there for Hipparcos stars) is not used:

    u(t) = normalise(u0 + dt * (pmra * e_ra + pmdec * e_dec))

This is what ``erfa.pmsafe`` does with zero radial velocity (tests check the
two agree to 1e-3"). Errors of the model, per star:

- radial velocity unknown: the perspective acceleration it causes is at most
  1.3e-3"/yr^2 (Barnard's star), i.e. 0.06" after ten years, and far less
  for every other star;
- parallax not applied: positions are barycentric, not geocentric; the annual
  parallax shift is at most 0.77" (Proxima), under 0.1" for all but a few
  hundred stars of the catalogue and under 0.01" for the median star. A plate
  fit over hundreds of stars averages it down to well below 0.01";
- time scale: the epoch is computed from UTC instead of TT/TCB (about 69 s,
  2e-6 yr), negligible for proper motion.

Epoch conventions: Julian years (``2000.0 + (JD - 2451545.0) / 365.25``).

The bundled catalogue (``starfusion.catalog``) has Hipparcos-2 proper motions
for its ~109k Hipparcos stars (``pm_known``); the other Gaia stars have zero
motion and stay at J2016.0. Why that matters, measured with Hipparcos-2
proper motions (stars Hp < 8.5, 200-300 random 26 x 18 deg fields): after 10
years a star has moved 0.25" (median; 1.05" at p90), and the field's mean
motion does not average out: it is 29 mas/yr (median; 45 at p95), the solar
reflex motion of stars ~200 pc away. A plate fit on stars without motion
would leave the attitude off by 0.28" across the boresight (median; 0.41" at
p95), about 9 m of zenith fix in 2026; fits therefore use the
``StarCatalog.precise`` stars only.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from starfusion.catalog import StarCatalog
from starfusion.earth import MAS_TO_RAD
from starfusion.errors import InputError
from starfusion.timeutil import as_utc_ns_array

# 2000-01-01T12:00:00 UTC as POSIX seconds (J2000.0 is that instant in TT; the
# 64 s difference is 2e-6 yr and irrelevant to proper motion).
_J2000_POSIX_S = 946_728_000.0
_JULIAN_YEAR_S = 365.25 * 86400.0


def has_proper_motion(catalog: StarCatalog) -> bool:
    """True when the catalogue knows the motion of at least one star (``catalog.pm_known``)."""
    return bool(np.any(catalog.pm_known))


def jyear_from_utc_ns(t_utc_ns: int) -> float:
    """POSIX/UTC nanoseconds -> Julian epoch in years (e.g. 2026.37)."""
    t = as_utc_ns_array(t_utc_ns)
    if t.ndim != 0:
        raise InputError(f"t_utc_ns has shape {t.shape}: pass one integer time")
    return 2000.0 + (int(t) * 1e-9 - _J2000_POSIX_S) / _JULIAN_YEAR_S


def radec_to_unit(ra_deg: np.ndarray, dec_deg: np.ndarray) -> np.ndarray:
    """(N,) RA, Dec in degrees -> (N, 3) unit vectors."""
    ra = np.radians(np.asarray(ra_deg, dtype=np.float64))
    dec = np.radians(np.asarray(dec_deg, dtype=np.float64))
    cd = np.cos(dec)
    return np.column_stack((cd * np.cos(ra), cd * np.sin(ra), np.sin(dec)))


def unit_to_radec_deg(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) unit vectors -> RA in [0, 360), Dec in degrees."""
    u = np.asarray(u, dtype=np.float64).reshape(-1, 3)
    ra = np.degrees(np.arctan2(u[:, 1], u[:, 0])) % 360.0
    dec = np.degrees(np.arctan2(u[:, 2], np.hypot(u[:, 0], u[:, 1])))
    return ra, dec


def propagate_unit_vectors(
    ra_deg: np.ndarray,
    dec_deg: np.ndarray,
    pmra_mas_yr: np.ndarray,
    pmdec_mas_yr: np.ndarray,
    dt_yr: float,
) -> np.ndarray:
    """Unit vectors after ``dt_yr`` years of linear space motion (see module notes).

    ``pmra_mas_yr`` includes the cos(dec) factor, as in Gaia.
    """
    ra = np.radians(np.asarray(ra_deg, dtype=np.float64))
    dec = np.radians(np.asarray(dec_deg, dtype=np.float64))
    sa, ca, sd, cd = np.sin(ra), np.cos(ra), np.sin(dec), np.cos(dec)
    u0 = np.column_stack((cd * ca, cd * sa, sd))
    e_ra = np.column_stack((-sa, ca, np.zeros_like(ra)))
    e_dec = np.column_stack((-sd * ca, -sd * sa, cd))
    mu_a = np.asarray(pmra_mas_yr, dtype=np.float64) * (MAS_TO_RAD * dt_yr)
    mu_d = np.asarray(pmdec_mas_yr, dtype=np.float64) * (MAS_TO_RAD * dt_yr)
    u = u0 + mu_a[:, None] * e_ra + mu_d[:, None] * e_dec
    return u / np.linalg.norm(u, axis=1, keepdims=True)


@dataclass(frozen=True)
class _EpochBase:
    """Per-catalogue work done once: unit vectors and KD-tree at the catalogue
    epoch, motion vectors, the id index. Any epoch is then ~20 ms away."""

    u0: np.ndarray
    du_per_yr: np.ndarray
    tree0: object
    max_motion_rad_yr: float
    sorted_ids: np.ndarray
    id_order: np.ndarray


_BASES: dict[int, tuple[StarCatalog, _EpochBase]] = {}


def _epoch_base(catalog: StarCatalog) -> _EpochBase:
    from scipy.spatial import cKDTree

    hit = _BASES.get(id(catalog))
    if hit is not None and hit[0] is catalog:
        return hit[1]
    ra = np.radians(catalog.ra_deg)
    dec = np.radians(catalog.dec_deg)
    sa, ca, sd, cd = np.sin(ra), np.cos(ra), np.sin(dec), np.cos(dec)
    u0 = np.column_stack((cd * ca, cd * sa, sd))
    if has_proper_motion(catalog):
        mu_a = np.where(catalog.pm_known, catalog.pmra_mas_yr, 0.0) * MAS_TO_RAD
        mu_d = np.where(catalog.pm_known, catalog.pmdec_mas_yr, 0.0) * MAS_TO_RAD
        du = mu_a[:, None] * np.column_stack((-sa, ca, np.zeros_like(ra))) + mu_d[:, None] * np.column_stack(
            (-sd * ca, -sd * sa, cd)
        )
    else:
        du = np.zeros_like(u0)
    order = np.argsort(catalog.source_id, kind="stable")
    base = _EpochBase(
        u0, du, cKDTree(u0), float(np.max(np.linalg.norm(du, axis=1), initial=0.0)),
        catalog.source_id[order], order,
    )
    _BASES.clear()  # one catalogue at a time in practice; do not pin old ones
    _BASES[id(catalog)] = (catalog, base)
    return base


def _chord(angle_rad: float) -> float:
    return 2.0 * np.sin(min(angle_rad, np.pi) / 2.0)


@dataclass(frozen=True)
class CatalogAtEpoch:
    """The catalogue propagated to ``epoch_jyear``, with fast field queries.

    ``dirs_icrs`` (N, 3): astrometric ICRS unit vectors, in the catalogue's
    order (brightest first), so a row index is a catalogue index.
    ``proper_motion_applied``: False when the catalogue has no proper motions;
    the positions are then those of the catalogue epoch
    (``position_epoch_jyear``), not of ``epoch_jyear``. When True, stars
    without a known motion (``~catalog.pm_known``) still sit at the catalogue
    epoch; ``catalog.precise`` marks the stars good to ~0.1" at the epoch.
    Queries search the catalogue-epoch KD-tree widened by the largest motion
    since then, and decide on the epoch positions.
    """

    catalog: StarCatalog
    epoch_jyear: float
    proper_motion_applied: bool
    _base: _EpochBase = field(repr=False, compare=False)

    def __len__(self) -> int:
        return int(len(self._base.u0))

    def dirs(self, index: np.ndarray) -> np.ndarray:
        """Unit vectors of catalogue rows ``index`` at the epoch (only those are propagated)."""
        idx = np.asarray(index, dtype=int)
        if not self.proper_motion_applied:
            return self._base.u0[idx]
        u = self._base.u0[idx] + (self.epoch_jyear - self.catalog.epoch_jyear) * self._base.du_per_yr[idx]
        return u / np.linalg.norm(u, axis=-1, keepdims=True)

    @cached_property
    def dirs_icrs(self) -> np.ndarray:
        """(N, 3) every star at the epoch (computed on first use, ~20 ms)."""
        return self.dirs(np.arange(len(self)))

    @property
    def _margin_rad(self) -> float:
        return self._base.max_motion_rad_yr * abs(self.epoch_jyear - self.catalog.epoch_jyear)

    @property
    def position_epoch_jyear(self) -> float:
        """Epoch the positions really refer to."""
        return self.epoch_jyear if self.proper_motion_applied else float(self.catalog.epoch_jyear)

    @property
    def mag_g(self) -> np.ndarray:
        return self.catalog.mag_g

    def ra_dec_deg(self, index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """RA, Dec (degrees, ICRS at the epoch) of catalogue rows ``index``."""
        return unit_to_radec_deg(self.dirs(index))

    def cone(self, center_icrs: np.ndarray, radius_deg: float, mag_limit: float | None = None) -> np.ndarray:
        """Catalogue rows within ``radius_deg`` of ``center_icrs`` (a unit vector), brightest first."""
        c = np.asarray(center_icrs, dtype=np.float64).reshape(3)
        n = np.linalg.norm(c)
        if not np.isfinite(n) or n == 0.0:
            raise InputError(f"cone centre {center_icrs}: pass a finite non-zero vector")
        if not 0.0 < radius_deg <= 180.0:
            raise InputError(f"cone radius {radius_deg} deg: pass a value in (0, 180]")
        c = c / n
        radius = np.radians(radius_deg)
        idx = np.asarray(self._base.tree0.query_ball_point(c, _chord(radius + self._margin_rad)), dtype=int)  # type: ignore[attr-defined]
        idx = idx[self.dirs(idx) @ c >= np.cos(radius)]
        idx.sort()  # rows are in brightness order
        if mag_limit is not None:
            idx = idx[self.catalog.mag_g[idx] <= mag_limit]
        return idx

    def nearest(self, dirs_icrs: np.ndarray, max_angle_arcsec: float) -> np.ndarray:
        """Catalogue row nearest to each direction (N, 3); -1 where none is within ``max_angle_arcsec``."""
        d = np.asarray(dirs_icrs, dtype=np.float64).reshape(-1, 3)
        angle = np.radians(max_angle_arcsec / 3600.0)
        k = min(8, len(self.dirs_icrs))
        dist, rows = self._base.tree0.query(d, k=k, distance_upper_bound=_chord(angle + self._margin_rad))  # type: ignore[attr-defined]
        rows = np.asarray(rows).reshape(len(d), k)
        valid = np.isfinite(np.asarray(dist).reshape(len(d), k))
        safe = np.where(valid, rows, 0)
        cosines = np.where(valid, np.einsum("nkj,nj->nk", self.dirs(safe), d), -2.0)
        best = np.argmax(cosines, axis=1)
        ok = cosines[np.arange(len(d)), best] >= np.cos(angle)
        return np.where(ok, safe[np.arange(len(d)), best], -1).astype(int)

    def index_of_source_id(self, source_id: np.ndarray) -> np.ndarray:
        """Catalogue rows of the given source ids; -1 where an id is not in the catalogue."""
        ids = np.asarray(source_id, dtype=np.int64).reshape(-1)
        sorted_ids = self._base.sorted_ids
        pos = np.clip(np.searchsorted(sorted_ids, ids), 0, len(sorted_ids) - 1)
        found = sorted_ids[pos] == ids
        return np.where(found, self._base.id_order[pos], -1)


def catalog_at_epoch(catalog: StarCatalog, epoch_jyear: float) -> CatalogAtEpoch:
    """The catalogue at ``epoch_jyear`` (linear space motion, applied to the stars a
    query touches; the first call per catalogue builds the index, ~0.6 s).

    Stars without a known proper motion stay at the catalogue epoch.
    """
    if not np.isfinite(epoch_jyear) or not 1900.0 <= epoch_jyear <= 2200.0:
        raise InputError(f"epoch {epoch_jyear}: pass a Julian year between 1900 and 2200")
    return CatalogAtEpoch(
        catalog=catalog, epoch_jyear=float(epoch_jyear), proper_motion_applied=has_proper_motion(catalog),
        _base=_epoch_base(catalog),
    )
