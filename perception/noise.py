"""The tracking system's measurement noise, measured from the tracks themselves.

A tracking system noisier than the configured ``meas_noise_m`` makes every gate, every
manoeuvre test and the static-versus-linear allowance fire on noise: a ball at rest is
classified as thrown, predicted into the vehicle, and the vehicle dodges phantoms. The
noise is measured without a motion model: each accepted sample of a track, three samples
later, is compared with the quadratic through its neighbours (exact for any constant
acceleration, gravity included), and the median of the squared residuals over the last
``window`` of them gives the standard deviation. A bounce or a manoeuvre inside the four
samples is one outlier the median ignores. Each track measures its own: noise that grows
with distance (a camera) is measured where it is, and a flood of jittery tracks cannot
loosen the gates of the real one. The configured noise stays the floor, left only for a
measured noise clearly above it (``RAISE``: the factor falls as the median's scatter does,
from 1.8 after 8 samples to 1.3 after 50) and taken again only under the settled 1.3 (the
first medians scatter: a 2.5 cm tracker's can read under 1.8 cm): a tracker as clean as
configured, or cleaner, keeps the configured gates. Until its first verdict a track may
assume a larger, unverified noise (``unverified_m``).
"""

from __future__ import annotations

import bisect
import logging
import math
from collections import deque

import numpy as np

logger = logging.getLogger(__name__)

GAUSS_MEDIAN_SQ = 0.4549364  # median of the square of a standard normal variable
MAX_SPAN_S = 0.25  # four samples further apart than this tell nothing about the noise
# (residuals, factor): the floor is left for a measured noise this many times larger once
# this many residuals (three per sample) are in; the median of n squared residuals scatters
# by about 1.1 / sqrt(n) in standard deviation, so each factor is 3-4 such scatters
RAISE = ((24, 1.8), (60, 1.5), (150, 1.3))
RAISE_FACTOR = RAISE[-1][1]


def quadratic_weights(t0: float, t1: float, t2: float, t3: float
                      ) -> tuple[float, float, float, float]:
    """Lagrange weights of samples at t0, t1 and t3 for the value at t2 of the quadratic
    through them, and the variance factor 1 + sum w^2 of the residual x2 - sum w x of
    white samples (the residual is exact, zero, for any quadratic)."""
    w0 = (t2 - t1) * (t2 - t3) / ((t0 - t1) * (t0 - t3))
    w1 = (t2 - t0) * (t2 - t3) / ((t1 - t0) * (t1 - t3))
    w3 = (t2 - t0) * (t2 - t1) / ((t3 - t0) * (t3 - t1))
    return w0, w1, w3, 1.0 + w0 * w0 + w1 * w1 + w3 * w3


class TrackingNoise:
    """Measurement noise of one track (m), never below ``floor_m``."""

    def __init__(self, floor_m: float, window: int = 300, every: int = 3,
                 every_full: int = 20, unverified_m: float = 0.0) -> None:
        self.floor_m = floor_m
        # until the first verdict (RAISE[0] residuals) the track assumes the larger noise
        self.noise_m = max(floor_m, unverified_m)
        self._verified = self.noise_m == floor_m
        # samples between two verdicts: often while the window fills, seldom once it is full
        # (a settled noise changes slowly; each verdict may retune the track's gates)
        self._every = every
        self._every_full = every_full
        # squared residuals over their variance factor: in arrival order (a ring, the
        # window holding whole samples) and sorted, so a median costs no sort (np.median
        # of 300 took 25 us a call, up to 90 us at p99, on a fifth of a track's samples)
        self._res = [0.0] * (3 * (window // 3))
        self._sorted: list[float] = []
        self._n = 0
        self._since = 0
        self._recent: deque[tuple[float, float, float, float]] = deque(maxlen=4)

    @property
    def verified(self) -> bool:
        """Whether ``noise_m`` is the measured one (or the floor), not the assumption."""
        return self._verified

    @property
    def measured_m(self) -> float | None:
        """The noise the residuals give (may be under the floor); None before enough."""
        if self._n < RAISE[0][0]:
            return None
        s, k = self._sorted, len(self._sorted)
        med = s[k // 2] if k % 2 else (s[k // 2 - 1] + s[k // 2]) / 2.0  # as np.median
        return math.sqrt(med / GAUSS_MEDIAN_SQ)

    def observe(self, t_s: float, pos_m: np.ndarray) -> bool:
        """One accepted sample; True when ``noise_m`` changed."""
        q = self._recent
        if q and t_s <= q[-1][0]:
            q.clear()  # a restarted track or a clock step: start over
        x, y, z = pos_m.tolist()[:3] if isinstance(pos_m, np.ndarray) else pos_m[:3]
        q.append((t_s, float(x), float(y), float(z)))
        if len(q) < 4 or q[-1][0] - q[0][0] > MAX_SPAN_S:
            return False
        (t0, *a), (t1, *b), (t2, *c), (t3, *d) = q
        w0, w1, w3, factor = quadratic_weights(t0, t1, t2, t3)
        r = [c[i] - w0 * a[i] - w1 * b[i] - w3 * d[i] for i in range(3)]
        new_res = [r[0] * r[0] / factor, r[1] * r[1] / factor, r[2] * r[2] / factor]
        if not all(map(math.isfinite, new_res)):
            return False  # samples too close in time for the quadratic: nothing measured
        k = self._n % len(self._res)  # the window holds whole samples (a multiple of 3)
        srt = self._sorted
        if self._n >= len(self._res):
            for old in self._res[k:k + 3]:
                del srt[bisect.bisect_left(srt, old)]
        for v in new_res:
            bisect.insort(srt, v)
        self._res[k:k + 3] = new_res
        self._n += 3
        self._since += 1
        if self._since < (self._every if self._n < len(self._res) else self._every_full):
            return False
        self._since = 0
        measured = self.measured_m
        if measured is None:
            return False
        # hysteresis: the floor is left for a measured noise clearly above it (the factor
        # falling as the median settles), and taken again only under the settled factor
        factor = RAISE_FACTOR if self.noise_m > self.floor_m else next(
            f for n, f in reversed(RAISE) if self._n >= n)
        new = measured if measured > factor * self.floor_m else self.floor_m
        first, self._verified = not self._verified, True
        if not first and abs(new - self.noise_m) <= 0.05 * self.noise_m:
            return False  # within 5 %: not worth retuning the track's gates
        logger.debug("tracking noise %.1f mm (measured %.1f mm, floor %.1f mm)",
                    1e3 * new, 1e3 * measured, 1e3 * self.floor_m)
        self.noise_m = new
        return True
