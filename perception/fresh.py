"""Start of a track first seen already moving (a ball in flight, a walker mid-stride).

A new track's filters start at rest (zero velocity with ``init_vel_std_m_s``), which suits
static objects but makes the velocity of a fast newcomer lag over its first samples:
the lag then looks like a motion onset, restarts the classification window and delays
the class by many samples. While a track is fresh (all its samples still in the
window, no onset, no re-initialisation) its raw samples are fitted by least squares,
once as a constant-velocity line and once as a gravity parabola (drag is negligible over
a window of tens of milliseconds). When the fitted velocity is significant (squared
speed over its variance above ``maneuver_d2``) the track starts moving from the fit;
when even the speed minus ``inflight_speed_sigma`` standard deviations exceeds
``release_speed_m_s`` it is taken as a throw in flight (the in-flight twin of the release
prior of an onset from rest), unless its fitted position is under the bounce plane by more
than as many standard deviations (a ball sampled as it reaches the floor sits on the plane
within its noise).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class FreshFit:
    """Least-squares start of a fresh track at its newest sample (per axis, isotropic).

    ``pos_cv``/``vel_cv``: constant-velocity line; ``pos_proj``/``vel_proj``: the same
    samples with gravity as a known acceleration. Variances are those of either fit
    (the known input does not change them): ``var_pos_m2``, ``cov_pv`` and
    ``var_vel_m2_s2``.
    """

    pos_cv: tuple[float, float, float]
    vel_cv: tuple[float, float, float]
    pos_proj: tuple[float, float, float]
    vel_proj: tuple[float, float, float]
    var_pos_m2: float
    cov_pv: float
    var_vel_m2_s2: float
    gravity_m_s2: float
    # the residual standard deviation of the better of the two fits (nan below 3 samples):
    # the tracking noise these samples show, before the track has measured its own
    resid_noise_m: float = math.nan

    @property
    def speed_m_s(self) -> float:
        return math.sqrt(sum(v * v for v in self.vel_cv))

    @property
    def speed_std_m_s(self) -> float:
        return math.sqrt(self.var_vel_m2_s2)

    def speed_d2(self) -> float:
        """Squared fitted speed over its variance (chi-square with 3 dof at rest)."""
        return self.speed_m_s**2 / self.var_vel_m2_s2

    def projectile_velocity_at(self, tau_s: float) -> tuple[float, float, float]:
        """Velocity of the parabola fit at offset ``tau_s`` from the newest sample."""
        return self.vel_proj[0], self.vel_proj[1], self.vel_proj[2] - self.gravity_m_s2 * tau_s


def fit_fresh(times_s: list[float], pos_m: list[tuple[float, float, float]],
              meas_noise_m: float, gravity_m_s2: float) -> FreshFit | None:
    """Fit the samples of a fresh track (at least 2, oldest first); None if degenerate."""
    n = len(times_s)
    if n < 2:
        return None
    t_now = times_s[-1]
    taus = [t - t_now for t in times_s]
    s1 = sum(taus)
    s2 = sum(t * t for t in taus)
    det = n * s2 - s1 * s1
    if not det > 0.0:
        return None
    half_g = 0.5 * gravity_m_s2
    pc, vc, pp, vp = [], [], [], []
    for a in range(3):
        sy = sty = sg = stg = 0.0
        for tau, z in zip(taus, pos_m, strict=True):
            y = z[a]
            sy += y
            sty += tau * y
            if a == 2:  # z = p + v tau - g tau^2 / 2: the parabola is a line in z + g tau^2 / 2
                yg = y + half_g * tau * tau
                sg += yg
                stg += tau * yg
        v = (n * sty - s1 * sy) / det
        p = (s2 * sy - s1 * sty) / det
        pc.append(p)
        vc.append(v)
        if a == 2:
            pp.append((s2 * sg - s1 * stg) / det)
            vp.append((n * stg - s1 * sg) / det)
        else:
            pp.append(p)
            vp.append(v)
    rss_cv = rss_proj = 0.0
    for tau, z in zip(taus, pos_m, strict=True):
        for a in range(3):
            e_cv = z[a] - pc[a] - vc[a] * tau
            e_pr = z[a] - pp[a] - vp[a] * tau + (half_g * tau * tau if a == 2 else 0.0)
            rss_cv += e_cv * e_cv
            rss_proj += e_pr * e_pr
    dof = 3 * (n - 2)  # two parameters per axis
    resid = math.sqrt(min(rss_cv, rss_proj) / dof) if dof > 0 else math.nan
    r = meas_noise_m**2
    return FreshFit(pos_cv=tuple(pc), vel_cv=tuple(vc), pos_proj=tuple(pp),
                    vel_proj=tuple(vp), var_pos_m2=r * s2 / det, cov_pv=-r * s1 / det,
                    var_vel_m2_s2=r * n / det,
                    gravity_m_s2=gravity_m_s2, resid_noise_m=resid)
