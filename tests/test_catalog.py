"""Star catalogue: Hipparcos-2 parsing against published values, the Gaia x Hipparcos-2
merge rules on stars with a known answer, the bundled merge against physics, and
refusal of broken files."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from starfusion.catalog import (
    CATALOG_EPOCH_JYEAR,
    Hipparcos2Catalog,
    StarCatalog,
    catalog_file,
    hipparcos2_file,
    load_catalog,
    load_hipparcos2,
    merge_hipparcos2,
    parse_catalog,
    parse_hipparcos2,
)
from starfusion.errors import InputError
from starfusion.solvers.epoch import propagate_unit_vectors, radec_to_unit

RAD_TO_MAS = 180.0 / math.pi * 3.6e6
DT_HIP_GAIA_YR = CATALOG_EPOCH_JYEAR - 1991.25


def sep_mas(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return np.arctan2(np.linalg.norm(np.cross(u, v), axis=1), np.sum(u * v, axis=1)) * RAD_TO_MAS


def hip_row(hip: Hipparcos2Catalog, hip_id: int) -> int:
    rows = np.flatnonzero(hip.hip_id == hip_id)
    assert len(rows) == 1, hip_id
    return int(rows[0])


# --- Hipparcos-2 parsing ------------------------------------------------------------------


def test_hip2_records_match_the_published_catalogue():
    hip = load_hipparcos2()
    assert len(hip) == 117955  # I/311 ReadMe (corrected version)
    assert np.all(np.diff(hip.hip_id) > 0)
    # I/311 values of Barnard's star and Arcturus.
    b = hip_row(hip, 87937)
    assert (hip.pmra_mas_yr[b], hip.pmdec_mas_yr[b], hip.parallax_mas[b]) == (-798.58, 10328.12, 548.31)
    assert (hip.sigma_pmra_mas_yr[b], hip.sigma_pmdec_mas_yr[b], hip.hp_mag[b]) == (1.72, 1.22, 9.4901)
    a = hip_row(hip, 69673)
    assert (hip.pmra_mas_yr[a], hip.pmdec_mas_yr[a], hip.parallax_mas[a]) == (-1093.39, -2000.06, 88.83)
    assert (hip.hp_mag[a], hip.v_minus_i_mag[a], hip.sigma_ra_mas[a]) == (0.1114, 1.22, 0.4)
    assert hip.dec_deg[a] == pytest.approx(math.degrees(0.3348810440), abs=1e-12)
    # Arcturus moved to J2000 lands on SIMBAD's ICRS J2000 place (14 15 39.67207 +19 10 56.6730).
    u2000 = propagate_unit_vectors(hip.ra_deg[[a]], hip.dec_deg[[a]], hip.pmra_mas_yr[[a]], hip.pmdec_mas_yr[[a]], 8.75)
    simbad = radec_to_unit([15.0 * (14 + 15 / 60 + 39.67207 / 3600)], [19 + 10 / 60 + 56.6730 / 3600])
    assert sep_mas(u2000, simbad)[0] < 1.0
    # Barnard's star against Gaia DR3 (-801.551, +10362.394 mas/yr): within the
    # ~32 mas/yr its perspective acceleration adds between 1991.25 and 2016.
    assert np.hypot(hip.pmra_mas_yr[b] + 801.551, hip.pmdec_mas_yr[b] - 10362.394) < 40.0


def _hip2_line(hip_id: int, ra_rad: float, dec_rad: float, pmra: float, pmdec: float, hp: float) -> bytes:
    """One hip2.dat record in the I/311 byte layout (unused columns blank or zero)."""
    line = bytearray(b" " * 276)

    def put(first: int, last: int, text: str) -> None:
        assert len(text) == last - first + 1, text
        line[first - 1 : last] = text.encode()

    put(1, 6, f"{hip_id:6d}")
    put(16, 28, f"{ra_rad:13.10f}")
    put(30, 42, f"{dec_rad:13.10f}")
    put(44, 50, f"{12.5:7.2f}")
    put(52, 59, f"{pmra:8.2f}")
    put(61, 68, f"{pmdec:8.2f}")
    for first, last in ((70, 75), (77, 82), (84, 89), (91, 96), (98, 103)):
        put(first, last, f"{0.5:6.2f}")
    put(130, 136, f"{hp:7.4f}")
    put(166, 171, f"{-0.123:6.3f}")
    return bytes(line) + b"\n"


def test_hip2_parser_reads_the_byte_columns():
    data = _hip2_line(7, 1.25, -0.5, -12.34, 5678.9, 6.5) + _hip2_line(120404, 6.2831853071, 1.5707963268, 0.0, -0.01, -1.0876)
    hip = parse_hipparcos2(data)
    np.testing.assert_array_equal(hip.hip_id, [7, 120404])
    np.testing.assert_allclose(hip.ra_deg, np.degrees([1.25, 6.2831853071]), rtol=0, atol=1e-12)
    np.testing.assert_allclose(hip.dec_deg, np.degrees([-0.5, 1.5707963268]), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(hip.pmra_mas_yr, [-12.34, 0.0])
    np.testing.assert_array_equal(hip.pmdec_mas_yr, [5678.9, -0.01])
    np.testing.assert_array_equal(hip.hp_mag, [6.5, -1.0876])
    np.testing.assert_array_equal(hip.v_minus_i_mag, [-0.123, -0.123])
    np.testing.assert_array_equal(hip.parallax_mas, [12.5, 12.5])
    # CRLF line ends read the same.
    crlf = parse_hipparcos2(data.replace(b"\n", b"\r\n"))
    np.testing.assert_array_equal(crlf.pmdec_mas_yr, hip.pmdec_mas_yr)


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda d: d[:-100], "whole number"),  # truncated
        (lambda d: b"", "no complete line"),
        (lambda d: d[:60] + b"x" + d[61:], "pmdec_mas_yr"),  # letter in pmDE
        (lambda d: d[:54] + b"1 " + d[56:], "pmra_mas_yr"),  # blank inside a number
        (lambda d: d[:17] + b"0" + d[18:21] + b"." + d[22:], "ra_rad"),  # decimal point moved
        (lambda d: d[:417] + d[418:] + b" ", "line 2"),  # a byte lost in line 2
        (lambda d: b"GDR3" + d, "first line"),
    ],
)
def test_broken_hip2_bytes_are_refused(mutate, message):
    data = _hip2_line(7, 1.25, -0.5, -12.34, 5678.9, 6.5) * 3
    parse_hipparcos2(data)
    with pytest.raises(InputError, match=message):
        parse_hipparcos2(mutate(data))


def test_broken_gaia_bytes_are_refused():
    data = catalog_file().read_bytes()[: 16 + 36 * 100]
    with pytest.raises(InputError, match="truncated"):
        parse_catalog(data)
    with pytest.raises(InputError, match="bad header"):
        parse_catalog(b"GDR2" + data[4:])
    with pytest.raises(InputError, match="version"):
        parse_catalog(data[:4] + (2).to_bytes(4, "little") + data[8:])
    with pytest.raises(InputError, match="bad header"):
        parse_catalog(hipparcos2_file().read_bytes()[:4096])


# --- merge rules on a synthetic sky --------------------------------------------------------


def _offset(ra_deg: float, dec_deg: float, east_arcsec: float, north_arcsec: float) -> tuple[float, float]:
    return ra_deg + east_arcsec / 3600.0 / math.cos(math.radians(dec_deg)), dec_deg + north_arcsec / 3600.0


def test_merge_rules_on_stars_with_known_answers():
    # Hipparcos stars at J1991.25, one per degree along dec 20; Gaia stars placed at J2016.0.
    pm = {1: (1000.0, -500.0), 2: (0.0, 0.0), 3: (0.0, 0.0), 4: (0.0, 0.0), 5: (0.0, 0.0), 6: (0.0, 0.0), 8: (44.5, -11.9)}
    hp = {1: 6.0, 2: 7.0, 3: 7.0, 4: 7.0, 5: 7.0, 6: 8.6, 8: 2.1}
    v_i = {1: 0.5, 2: 0.5, 3: 0.5, 4: 0.5, 5: 0.5, 6: 3.5, 8: 0.6}
    ids = sorted(pm)
    ra91 = {i: 100.0 + i for i in ids}
    n = len(ids)
    hip = Hipparcos2Catalog(
        hip_id=np.array(ids),
        ra_deg=np.array([ra91[i] for i in ids]),
        dec_deg=np.full(n, 20.0),
        parallax_mas=np.full(n, 10.0),
        pmra_mas_yr=np.array([pm[i][0] for i in ids]),
        pmdec_mas_yr=np.array([pm[i][1] for i in ids]),
        sigma_ra_mas=np.full(n, 0.5),
        sigma_dec_mas=np.full(n, 0.5),
        sigma_pmra_mas_yr=np.full(n, 0.6),
        sigma_pmdec_mas_yr=np.full(n, 0.8),
        hp_mag=np.array([hp[i] for i in ids]),
        v_minus_i_mag=np.array([v_i[i] for i in ids]),
    )
    at16 = {i: _offset(ra91[i], 20.0, pm[i][0] * DT_HIP_GAIA_YR / 1e3, pm[i][1] * DT_HIP_GAIA_YR / 1e3) for i in ids}
    gaia_stars = [  # (source_id, (ra, dec), G, what should happen)
        (101, at16[1], 6.0),  # exact: matched, motion from hip
        (102, _offset(*at16[2], 0.3, 0.4), 7.1),  # 0.5" off: matched, error inflated to 20 mas/yr
        (103, _offset(*at16[3], 1.5, 0.0), 7.0),  # 1.5" off: not matched
        (104, _offset(*at16[4], 0.3, 0.0), 7.0),  # two candidates: ambiguous
        (114, _offset(*at16[4], -0.6, 0.0), 7.3),
        (105, _offset(*at16[5], 0.1, 0.0), 9.5),  # Hp - G = -2.5: another star
        (106, _offset(*at16[6], 0.0, 0.05), 7.0),  # red giant, Hp - G = 1.6 at V-I = 3.5: matched
        (-8, (ra91[8], 20.0), 1.9),  # Hipparcos entry left at J1991.25
        (109, (150.0, -40.0), 5.0),  # no Hipparcos star
    ]
    order = np.argsort([g[2] for g in gaia_stars], kind="stable")
    gaia_stars = [gaia_stars[k] for k in order]
    zeros = np.zeros(len(gaia_stars))
    gaia = StarCatalog(
        source_id=np.array([g[0] for g in gaia_stars]),
        ra_deg=np.array([g[1][0] for g in gaia_stars]),
        dec_deg=np.array([g[1][1] for g in gaia_stars]),
        mag_g=np.array([g[2] for g in gaia_stars]),
        pmra_mas_yr=zeros,
        pmdec_mas_yr=zeros,
    )
    assert not gaia.pm_known.any() and not gaia.precise.any()
    cat = merge_hipparcos2(gaia, hip)
    row = {int(s): k for k, s in enumerate(cat.source_id)}

    expected_hip = {101: 1, 102: 2, 103: 0, 104: 0, 114: 0, 105: 0, 106: 6, -8: 8, 109: 0}
    assert {s: int(cat.hip_id[row[s]]) for s in expected_hip} == expected_hip
    for s, h in expected_hip.items():
        k = row[s]
        assert cat.pm_known[k] == (h != 0)
        if h:
            assert (cat.pmra_mas_yr[k], cat.pmdec_mas_yr[k]) == pm[h]
            assert cat.parallax_mas[k] == 10.0
        else:
            assert cat.pmra_mas_yr[k] == 0.0 and math.isnan(cat.pm_sigma_mas_yr[k]) and math.isnan(cat.parallax_mas[k])
    # Error model: formal 1.0 mas/yr (0.6, 0.8), plus separation / 24.75 yr.
    assert cat.pm_sigma_mas_yr[row[101]] == pytest.approx(1.0, abs=1e-3)
    assert cat.pm_sigma_mas_yr[row[102]] == pytest.approx(math.hypot(1.0, 500.0 / DT_HIP_GAIA_YR), rel=1e-3)
    assert cat.precise[row[101]] and cat.precise[row[106]]
    assert not cat.precise[row[102]]  # 20 mas/yr x 19 yr = 0.38" by 2035
    # The Hipparcos entry moves to J2016.0 (1.18" for this Polaris-like motion); never precise.
    k = row[-8]
    moved = sep_mas(radec_to_unit([cat.ra_deg[k]], [cat.dec_deg[k]]), radec_to_unit([ra91[8]], [20.0]))
    assert moved[0] == pytest.approx(math.hypot(*pm[8]) * DT_HIP_GAIA_YR, rel=1e-6)
    assert cat.pm_known[k] and not cat.precise[k]
    # Gaia positions are kept.
    gaia_k = [row[s] for s in (101, 102, 106, 109)]
    np.testing.assert_array_equal(cat.ra_deg[gaia_k], gaia.ra_deg[gaia_k])


def test_hipparcos_entry_with_a_wrong_number_is_left_alone():
    hip = Hipparcos2Catalog(*(np.array([x]) for x in (5, 10.0, 10.0, 1.0, 100.0, 100.0, 1, 1, 1, 1, 1.0, 0.5)))
    gaia = StarCatalog(np.array([-5]), np.array([10.1]), np.array([10.0]), np.array([1.0]), np.zeros(1), np.zeros(1))
    cat = merge_hipparcos2(gaia, hip)  # 6' away: not this star
    assert not cat.pm_known[0] and cat.ra_deg[0] == 10.1


# --- the bundled merge ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def cat() -> StarCatalog:
    return load_catalog()


def test_bundled_cross_match_counts(cat):
    gaia = cat.source_id >= 0
    matched = cat.pm_known & gaia
    assert 105_000 < matched.sum() < 112_000  # 109,290 when written
    assert 100_000 < cat.precise.sum() < matched.sum()  # 103,708
    ids = cat.hip_id[cat.hip_id > 0]
    assert len(np.unique(ids)) == len(ids)  # one entry per Hipparcos star
    assert np.all(cat.pm_known == (cat.hip_id > 0))
    # Nearly every Hipparcos star bright enough for the G < 10 file is in it.
    hip = load_hipparcos2()
    bright = hip.hip_id[hip.hp_mag < 7.0]
    assert np.isin(bright, ids).mean() > 0.97
    # Matched fraction falls with magnitude as Hipparcos thins out (complete to V ~ 7.3-9).
    frac = [matched[gaia & (cat.mag_g >= lo) & (cat.mag_g < lo + 1)].mean() for lo in (4, 6, 8, 9)]
    assert frac[0] > 0.95 and frac[1] > 0.85 and 0.2 < frac[2] < 0.6 and frac[3] < 0.15


def test_bundled_hipparcos_entries(cat):
    entry = cat.source_id < 0
    assert entry.sum() == 70
    np.testing.assert_array_equal(cat.hip_id[entry], -cat.source_id[entry])  # source_id = -HIP
    assert cat.pm_known[entry].all() and not cat.precise[entry].any()
    raw = parse_catalog(catalog_file().read_bytes())
    # Polaris (HIP 11767) was left at J1991.25: it moves by its 46 mas/yr x 24.75 yr.
    k = int(np.flatnonzero(cat.hip_id == 11767)[0])
    was = sep_mas(radec_to_unit(cat.ra_deg[[k]], cat.dec_deg[[k]]), radec_to_unit(raw.ra_deg[[k]], raw.dec_deg[[k]]))[0]
    assert was == pytest.approx(math.hypot(cat.pmra_mas_yr[k], cat.pmdec_mas_yr[k]) * DT_HIP_GAIA_YR, rel=1e-3)
    others = entry.copy()
    others[k] = False
    shift = sep_mas(radec_to_unit(cat.ra_deg[others], cat.dec_deg[others]), radec_to_unit(raw.ra_deg[others], raw.dec_deg[others]))
    # The others were at J2016.0 already: to 2.3 mas but alpha Cen A/B (38 mas),
    # whose file positions look moved with their radial velocity, unknown to hip2.
    assert np.median(shift) < 0.1 and shift.max() < 50.0


def test_precise_positions_agree_between_gaia_and_hipparcos(cat):
    hip = load_hipparcos2()
    p = np.flatnonzero(cat.precise)
    h = np.searchsorted(hip.hip_id, cat.hip_id[p])
    u_hip = propagate_unit_vectors(hip.ra_deg[h], hip.dec_deg[h], hip.pmra_mas_yr[h], hip.pmdec_mas_yr[h], DT_HIP_GAIA_YR)
    sep = sep_mas(u_hip, radec_to_unit(cat.ra_deg[p], cat.dec_deg[p]))
    assert np.median(sep) < 50.0  # 29 mas when written
    # precise means pm_sigma x 19 yr <= 0.1", so no precise star disagrees by more than 5.3 mas/yr x 24.75 yr.
    assert sep.max() <= 100.0 / 19.0 * DT_HIP_GAIA_YR + 1e-6
    assert np.median(cat.pm_sigma_mas_yr[p]) < 2.5  # 1.7 mas/yr: 17 mas in 2026


def test_barnards_star_is_matched_but_not_precise(cat):
    # Its Hipparcos-2 motion is that of 1991.25; the perspective acceleration
    # 2 mu v_r parallax (v_r = -110.5 km/s) bends the path by 1/2 a dt^2 ~ 0.39" by 2016.
    k = int(np.flatnonzero(cat.hip_id == 87937)[0])
    assert cat.source_id[k] == 4472832130942575872  # Gaia DR3 designation
    mu_rad_yr = math.hypot(-798.58, 10328.12) / RAD_TO_MAS
    accel = 2.0 * mu_rad_yr * (110.5 / 4.740470) * (548.31 / RAD_TO_MAS)  # rad/yr^2
    r_mas = 0.5 * accel * DT_HIP_GAIA_YR**2 * RAD_TO_MAS
    assert r_mas == pytest.approx(393.0, abs=5.0)
    r_seen = math.sqrt((cat.pm_sigma_mas_yr[k] ** 2 - 1.72**2 - 1.22**2)) * DT_HIP_GAIA_YR
    assert r_seen == pytest.approx(r_mas, abs=100.0)  # Hipparcos errors, 1.7 mas/yr x 24.75 yr
    assert cat.pm_known[k] and not cat.precise[k]


def test_brighter_than_keeps_every_field_aligned(cat):
    bright = cat.brighter_than(6.0)
    n = len(bright)
    assert 0 < n < len(cat) and np.all(bright.mag_g <= 6.0) and cat.mag_g[n] > 6.0
    for f in dataclasses.fields(StarCatalog):
        full, cut = getattr(cat, f.name), getattr(bright, f.name)
        if isinstance(full, np.ndarray):
            np.testing.assert_array_equal(cut, full[:n], err_msg=f.name)
        else:
            assert cut == full, f.name
    np.testing.assert_array_equal(bright.precise, cat.precise[:n])


def test_star_catalog_defaults_and_shape_check():
    base = dict(source_id=np.arange(3), ra_deg=np.zeros(3), dec_deg=np.zeros(3), mag_g=np.ones(3))
    c = StarCatalog(**base, pmra_mas_yr=np.array([0.0, 5.0, 0.0]), pmdec_mas_yr=np.array([0.0, 0.0, -2.0]))
    np.testing.assert_array_equal(c.pm_known, [False, True, True])
    np.testing.assert_array_equal(c.precise, [False, True, True])  # motions given without errors are taken as exact
    assert np.isnan(c.parallax_mas).all() and (c.hip_id == 0).all()
    with pytest.raises(InputError, match="pmdec_mas_yr"):
        StarCatalog(**base, pmra_mas_yr=np.zeros(3), pmdec_mas_yr=np.zeros(2))
