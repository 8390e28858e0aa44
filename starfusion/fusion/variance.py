"""One variance component from a measurement group's own residuals (Helmert-style).

The zenith fixes' horizontal variance is ``c_i x + o_i``: ``x`` the variance of the vehicle
acceleration the fix's correction does not model (its sigma squared, (m/s^2)^2), ``c_i`` its
coefficient ((R/g)^2) and ``o_i`` the modelled rest (accelerometer and rate noise, plate
noise). Smooth air and turbulence differ in ``x`` by orders of magnitude, and nothing but the
flight itself says which it is. Given each fix's squared residual ``r2_i`` against an
estimate from many fixes (each fix's redundancy close to 1: it is one of hundreds that share
the states it is tied to), ``x`` is the root of

    mean_i  r2_i / (c_i x + o_i)  =  dof

and 0 where even ``x = 0`` leaves the residuals smaller than modelled. Residuals beyond
``clip_chi2`` (with the current x) are left out and the root found again, so a few wild fixes
(which the Huber loss down-weights anyway) cannot set the noise of the rest.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq


@dataclass(frozen=True)
class VarianceComponent:
    variance: float  # x, in the coefficient's units (here (m/s^2)^2)
    used: int  # residuals in the final estimate
    left_out: int  # beyond clip_chi2
    mean_chi2: float  # mean r2 / (c x + o) of those used (dof when x > 0)

    @property
    def sigma(self) -> float:
        return math.sqrt(self.variance)


def estimate_variance_component(r2: np.ndarray, coef: np.ndarray, other: np.ndarray, *, dof: int = 2,
                                clip_chi2: float = 25.0, min_count: int = 30) -> VarianceComponent | None:
    """x >= 0 with mean(r2 / (coef x + other)) = dof over the residuals within clip_chi2; None if too few.

    r2: squared residual norms (dof components each); coef > 0, other >= 0 per residual,
    ``other`` > 0 wherever x could reach 0. clip_chi2 = 25 leaves out 4e-6 of a 2-DOF chi^2.
    """
    r2, coef, other = (np.asarray(a, dtype=np.float64) for a in (r2, coef, other))
    ok = np.isfinite(r2) & np.isfinite(coef) & np.isfinite(other) & (coef > 0) & (other >= 0) & (r2 >= 0)
    r2, coef, other = r2[ok], coef[ok], other[ok]
    if len(r2) < min_count:
        return None
    # start from the x that fits the median fix, so a flight's outliers do not start it high
    x = max(float(np.median((r2 / dof - other) / coef)), 1e-300)
    keep = np.zeros(len(r2), dtype=bool)
    for _ in range(10):
        new_keep = r2 <= clip_chi2 * (coef * x + other)
        if new_keep.sum() < min_count:
            return None
        if np.array_equal(new_keep, keep):
            break
        keep = new_keep
        rk, ck, ok_ = r2[keep], coef[keep], other[keep]

        def excess(xx: float) -> float:
            return float(np.mean(rk / (ck * xx + ok_))) - dof

        hi = 2.0 * max(float(np.max(rk / ck)), 1e-300)  # there every term is < 1/2 < dof
        lo = 0.0 if np.all(ok_ > 0) else hi * 1e-15
        x = brentq(excess, lo, hi, xtol=hi * 1e-12, rtol=1e-10) if excess(lo) > 0 else lo
    chi2 = r2[keep] / (coef[keep] * x + other[keep])
    return VarianceComponent(float(x), int(keep.sum()), int((~keep).sum()), float(np.mean(chi2)))
