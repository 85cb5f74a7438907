"""Seeded synthetic obstacle tracks for tests and the benchmark.

The truth is deliberately not the tracker's model: balls fly with quadratic air drag
(a = g - k |v| v) and bounce with their own restitution; samples come at irregular
30-100 Hz with Gaussian noise and dropouts.
"""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass

import numpy as np

from perception.records import MotionClass

logger = logging.getLogger(__name__)

G = 9.81


@dataclass(frozen=True)
class SyntheticTrack:
    """Noisy samples of one obstacle plus the dense truth and the true class per sample."""

    name: str
    obstacle_id: int
    t_s: np.ndarray  # (n,)
    pos_m: np.ndarray  # (n, 3) measured (noise, outliers, jumps)
    labels: tuple[MotionClass, ...]  # true class per sample
    truth_t_s: np.ndarray  # dense truth times
    truth_pos_m: np.ndarray  # dense truth positions (without measurement jumps)
    release_s: float | None = None
    bounce_s: tuple[float, ...] = ()
    t_end_s: float = 0.0

    def truth_at(self, t_s: float | np.ndarray) -> np.ndarray:
        return np.stack([np.interp(t_s, self.truth_t_s, self.truth_pos_m[:, i])
                         for i in range(3)], axis=-1)


def sample_times(rng: np.random.Generator, t0: float, t1: float, *, rate_lo_hz: float = 30.0,
                 rate_hi_hz: float = 100.0, dropout_prob: float = 0.02,
                 dropout_s: tuple[float, float] = (0.05, 0.15)) -> np.ndarray:
    """Irregular timestamps in [t0, t1] with random dropouts."""
    out = []
    t = t0 + rng.uniform(0.0, 1.0 / rate_hi_hz)
    while t <= t1:
        out.append(t)
        t += rng.uniform(1.0 / rate_hi_hz, 1.0 / rate_lo_hz)
        if rng.random() < dropout_prob:
            t += rng.uniform(*dropout_s)
    return np.asarray(out)


def ball_truth(p0: np.ndarray, v0: np.ndarray, t_release: float, t_end: float, *,
               drag_k_per_m: float = 0.04, plane_z_m: float = 0.1, restitution: float = 0.75,
               restitution_tangential: float = 0.95, t_start: float = 0.0,
               dt: float = 5e-4) -> tuple[np.ndarray, np.ndarray, list[float]]:
    """Held still at p0 until t_release, then quadratic-drag flight with floor bounces."""
    ts = np.arange(t_start, t_end + dt, dt)
    pos = np.empty((ts.shape[0], 3))
    p = np.array(p0, dtype=float)
    v = np.array(v0, dtype=float)
    bounces: list[float] = []

    def acc(vel: np.ndarray) -> np.ndarray:
        return np.array([0.0, 0.0, -G]) - drag_k_per_m * np.linalg.norm(vel) * vel

    for i, t in enumerate(ts):
        pos[i] = p
        if t + dt <= t_release:
            continue
        # RK4 on (p, v)
        k1v = acc(v)
        k1p = v
        k2v = acc(v + 0.5 * dt * k1v)
        k2p = v + 0.5 * dt * k1v
        k3v = acc(v + 0.5 * dt * k2v)
        k3p = v + 0.5 * dt * k2v
        k4v = acc(v + dt * k3v)
        k4p = v + dt * k3v
        p = p + dt / 6 * (k1p + 2 * k2p + 2 * k3p + k4p)
        v = v + dt / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
        if p[2] < plane_z_m and v[2] < 0:
            p[2] = 2 * plane_z_m - p[2]
            v[2] = -restitution * v[2]
            v[:2] *= restitution_tangential
            bounces.append(float(t + dt))
    return ts, pos, bounces


def _finish(name: str, oid: int, rng: np.random.Generator, ts_truth: np.ndarray,
            pos_truth: np.ndarray, t_samples: np.ndarray, noise_m: float,
            label_fn, **kw) -> SyntheticTrack:
    truth = np.stack([np.interp(t_samples, ts_truth, pos_truth[:, i]) for i in range(3)], -1)
    meas = truth + rng.normal(0.0, noise_m, truth.shape)
    labels = tuple(label_fn(t) for t in t_samples)
    return SyntheticTrack(name, oid, t_samples, meas, labels, ts_truth, pos_truth,
                          t_end_s=float(ts_truth[-1]), **kw)


def static_object(seed: int = 0, oid: int = 100, duration_s: float = 4.0,
                  noise_m: float = 0.01) -> SyntheticTrack:
    rng = np.random.default_rng(seed)
    ts = np.array([0.0, duration_s])
    pos = np.array([[2.0, 1.0, 1.0]] * 2)
    t = sample_times(rng, 0.0, duration_s)
    return _finish("static", oid, rng, ts, pos, t, noise_m, lambda _t: MotionClass.STATIC)


def pedestrian(seed: int = 0, oid: int = 101, duration_s: float = 5.0, speed_m_s: float = 1.2,
               noise_m: float = 0.01) -> SyntheticTrack:
    """Walking at constant speed, marker at 1 m bobbing 2 cm at the 2 Hz step rate."""
    rng = np.random.default_rng(seed)
    ts = np.arange(0.0, duration_s + 1e-3, 1e-3)
    head = np.deg2rad(30.0)
    pos = np.empty((ts.shape[0], 3))
    pos[:, 0] = speed_m_s * np.cos(head) * ts
    pos[:, 1] = -2.0 + speed_m_s * np.sin(head) * ts
    pos[:, 2] = 1.0 + 0.02 * np.sin(2 * np.pi * 2.0 * ts)
    t = sample_times(rng, 0.0, duration_s)
    return _finish("pedestrian", oid, rng, ts, pos, t, noise_m, lambda _t: MotionClass.LINEAR)


def thrown_ball(seed: int = 0, oid: int = 102, noise_m: float = 0.005,
                v0: tuple[float, float, float] = (4.0, 0.5, 4.5),
                hold_s: float = 1.0, bounce_once: bool = False) -> SyntheticTrack:
    """Held at 1.2 m, released (at a random instant) and flown to the floor.

    With ``bounce_once`` the track continues after the first bounce until just before
    the second floor contact.
    """
    rng = np.random.default_rng(seed)
    t_rel = hold_s + rng.uniform(0.0, 0.03)
    p0 = np.array([0.0, 0.0, 1.2])
    ts, pos, bounces = ball_truth(p0, np.asarray(v0, float), t_rel, t_rel + 4.0)
    # samples stop just before the first floor contact (thrown) or the second (bounce);
    # the truth runs on (with its bounces) so predictions made in flight can be scored
    if bounce_once:
        t_stop = bounces[1] - 0.02 if len(bounces) >= 2 else float(ts[-1])
    else:
        t_stop = bounces[0] - 0.02 if bounces else float(ts[-1])
    t = sample_times(rng, 0.0, t_stop)

    def label(tt: float) -> MotionClass:
        return MotionClass.STATIC if tt < t_rel else MotionClass.PROJECTILE

    name = "bounce" if bounce_once else "thrown"
    return _finish(name, oid, rng, ts, pos, t, noise_m, label, release_s=t_rel,
                   bounce_s=tuple(b for b in bounces if b <= t_stop))


def jump_track(seed: int = 0, oid: int = 104, duration_s: float = 4.0, noise_m: float = 0.01,
               outlier_s: float = 1.5, jump_s: float = 2.5) -> SyntheticTrack:
    """Static object: one 1 m outlier at ``outlier_s``, a persistent 1 m shift from ``jump_s``."""
    rng = np.random.default_rng(seed)
    t = sample_times(rng, 0.0, duration_s)
    ts = np.array([0.0, jump_s - 1e-6, jump_s, duration_s])
    pos = np.array([[1.0, 2.0, 0.8], [1.0, 2.0, 0.8], [2.0, 2.0, 0.8], [2.0, 2.0, 0.8]])
    tr = _finish("jump", oid, rng, ts, pos, t, noise_m, lambda _t: MotionClass.STATIC)
    meas = tr.pos_m.copy()
    k = int(np.searchsorted(t, outlier_s))
    meas[k, 0] += 1.0
    return SyntheticTrack(tr.name, oid, t, meas, tr.labels, ts, pos, t_end_s=duration_s)


def all_tracks(seed: int = 0, noise_m: float | None = None) -> list[SyntheticTrack]:
    """The benchmark set: static, pedestrian, thrown ball, bouncing ball, 1 m jump
    (``noise_m``: every track's measurement noise; None: each generator's default)."""
    kw = {} if noise_m is None else {"noise_m": noise_m}
    return [static_object(seed, **kw), pedestrian(seed + 1, **kw), thrown_ball(seed + 2, **kw),
            thrown_ball(seed + 3, oid=103, v0=(3.0, 0.3, 2.0), hold_s=0.5, bounce_once=True,
                        **kw),
            jump_track(seed + 4, **kw)]


# phases of a throw at which a ball is first detected (in-flight-first tracks)
INFLIGHT_PHASES = ("ascending", "apex", "descending", "pre_bounce", "post_bounce")
# the two throws of the benchmark set (fast and high; slow and flat)
THROWS_V0 = ((4.0, 0.5, 4.5), (3.0, 0.3, 2.0))


@functools.lru_cache(maxsize=64)
def _inflight_truth(v0: tuple[float, float, float]
                    ) -> tuple[np.ndarray, np.ndarray, tuple[float, ...]]:
    """The truth of a throw from 1.2 m released at 0 (shared by every seed and phase)."""
    ts, pos, bounces = ball_truth(np.array([0.0, 0.0, 1.2]), np.asarray(v0), 0.0, 4.0)
    ts.setflags(write=False)
    pos.setflags(write=False)
    return ts, pos, tuple(bounces)


def inflight_ball(seed: int = 0, oid: int = 105, phase: str = "ascending",
                  v0: tuple[float, float, float] = THROWS_V0[0], noise_m: float = 0.005,
                  rate_hz: float = 100.0, duration_s: float = 0.5) -> SyntheticTrack:
    """A ball first detected in flight (no samples at rest) at one ``phase`` of the throw.

    Phases: ``ascending`` (0.05-0.1 s after release), ``apex`` (+-10 ms around the top),
    ``descending`` (half way from the top to the floor), ``pre_bounce`` (15-35 ms before
    the first floor contact) and ``post_bounce`` (5-25 ms after it). Samples at a steady
    ``rate_hz`` for ``duration_s`` (or until just before the second contact).
    ``release_s`` is the first detection, so samples-to-projectile count from there.
    """
    if phase not in INFLIGHT_PHASES:
        raise ValueError(f"phase must be one of {INFLIGHT_PHASES}, got {phase!r}")
    rng = np.random.default_rng(seed)
    ts, pos, bounces = _inflight_truth(tuple(float(v) for v in v0))
    t_apex = float(ts[np.argmax(pos[: np.searchsorted(ts, bounces[0]), 2])])
    u = rng.uniform
    t_first = {
        "ascending": u(0.05, 0.1),
        "apex": t_apex + u(-0.01, 0.01),
        "descending": 0.5 * (t_apex + bounces[0]) + u(-0.01, 0.01),
        "pre_bounce": bounces[0] - u(0.015, 0.035),
        "post_bounce": bounces[0] + u(0.005, 0.025),
    }[phase]
    t_stop = min(t_first + duration_s, bounces[1] - 0.02 if len(bounces) > 1 else 4.0)
    t = sample_times(rng, t_first, t_stop, rate_lo_hz=rate_hz, rate_hi_hz=rate_hz,
                     dropout_prob=0.0)
    t = t - t[0] + t_first
    return _finish(f"inflight_{phase}", oid, rng, ts, pos, t, noise_m,
                   lambda _t: MotionClass.PROJECTILE, release_s=float(t[0]),
                   bounce_s=tuple(b for b in bounces if t[0] <= b <= t_stop))


def pedestrian_midwalk(seed: int = 0, oid: int = 106, noise_m: float = 0.01,
                       rate_hz: float = 100.0, duration_s: float = 3.0) -> SyntheticTrack:
    """A walker (0.8-1.8 m/s, any heading, 2 cm step bob) first detected mid-walk."""
    rng = np.random.default_rng(seed)
    speed = rng.uniform(0.8, 1.8)
    head = rng.uniform(0.0, 2.0 * np.pi)
    t_first = rng.uniform(1.0, 3.0)
    ts = np.arange(0.0, t_first + duration_s + 1e-3, 1e-3)
    pos = np.empty((ts.shape[0], 3))
    pos[:, 0] = speed * np.cos(head) * ts
    pos[:, 1] = speed * np.sin(head) * ts
    pos[:, 2] = 1.0 + 0.02 * np.sin(2 * np.pi * 2.0 * ts + rng.uniform(0.0, 2 * np.pi))
    t = sample_times(rng, t_first, t_first + duration_s, rate_lo_hz=rate_hz,
                     rate_hi_hz=rate_hz, dropout_prob=0.0)
    return _finish("pedestrian_midwalk", oid, rng, ts, pos, t, noise_m,
                   lambda _t: MotionClass.LINEAR)
