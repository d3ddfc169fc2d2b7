"""Shared numerical pieces: the zero-phase motion reference, train/held-out split, LS covariance, tests.

Motion reference. True wheel motion is estimated as a least-squares cubic
spline of the measured angle against time, with knots spaced by whole
revolutions of the angle the sensor's errors are locked to (one electrical
period for Sin-Cos, one wheel revolution for the tone wheel). A cubic B-spline
on knots spaced by one period has (nearly) no response at that period and its
integer multiples, so a sensor error locked to the angle stays in the residual
instead of being absorbed into "motion", whatever the speed. Knots are thinned
to at least ``min_dt`` apart and added so that none is more than ``max_dt``
apart (slow wheels, stops). The fit is two-sided (non-causal): zero phase.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import make_lsq_spline


@dataclass
class Piece:
    """A contiguous run of samples of one sensor inside one train or held-out block."""

    sel: np.ndarray      # indices into the sensor's sample arrays
    block: int
    train: bool


def block_edges(t0: float, t1: float, n_blocks: int) -> np.ndarray:
    return np.linspace(t0, t1 + 1e-9, n_blocks + 1)


def choose_blocks(duration: float, requested: int | None = None) -> int:
    """Alternating train / held-out blocks: 4 for short logs, up to 8 for long ones."""
    if requested:
        return max(2, int(requested))
    return int(min(8, max(4, 2 * round(duration / 20.0))))


def make_pieces(t: np.ndarray, segment: np.ndarray | None, edges: np.ndarray, min_len: int) -> list[Piece]:
    """Split sample times into pieces by block (train = even block) and by gap-free segment."""
    blk = np.clip(np.searchsorted(edges, t, side="right") - 1, 0, len(edges) - 2)
    key = blk if segment is None else blk * 1_000_000 + segment
    cuts = np.flatnonzero(np.diff(key)) + 1
    out = []
    for part in np.split(np.arange(len(t)), cuts):
        if len(part) >= min_len:
            b = int(blk[part[0]])
            out.append(Piece(part, b, b % 2 == 0))
    return out


def angle_knots(t: np.ndarray, angle: np.ndarray, period: float, min_dt: float, max_dt: float,
                min_points: int = 6) -> np.ndarray:
    """Interior knot times at every ``period`` of angle travelled (either direction), thinned/filled in time."""
    travel = np.concatenate(([0.0], np.cumsum(np.abs(np.diff(angle)))))
    n_per = int(travel[-1] // period) if np.isfinite(travel[-1]) else 0
    if n_per > len(t):
        # more periods than samples is no motion but a jump of the angle (a glitch, a counter resync): knots
        # every max_dt instead of one per period (a 602 M-element target array once hung a fleet run)
        n_per = 0
    cand = []
    if n_per >= 1:
        targets = period * np.arange(1, n_per + 1)
        cand = list(np.interp(targets, travel, t))
    knots = []
    last = t[0]
    for k in cand + [t[-1]]:
        while k - last > max_dt:          # fill long stretches (slow wheel)
            last = last + max_dt
            knots.append(last)
        if k - last >= min_dt and t[-1] - k >= min_dt:
            knots.append(k)
            last = k
    knots = np.array([k for k in knots if t[0] < k < t[-1]])
    if len(knots) == 0:
        return knots
    # every knot interval must hold enough data points for the LSQ spline (Schoenberg-Whitney)
    counts = np.diff(np.searchsorted(t, np.concatenate(([t[0]], knots, [t[-1] + 1e-12]))))
    while len(knots) and counts.min() < min_points:
        i = int(np.argmin(counts))
        knots = np.delete(knots, min(i, len(knots) - 1))
        counts = np.diff(np.searchsorted(t, np.concatenate(([t[0]], knots, [t[-1] + 1e-12]))))
    return knots


def fit_spline(t: np.ndarray, y: np.ndarray, interior: np.ndarray, w: np.ndarray | None = None, k: int = 3):
    tt = np.concatenate(([t[0]] * (k + 1), interior, [t[-1]] * (k + 1)))
    try:   # banded normal equations: an order of magnitude faster than QR on long records
        return make_lsq_spline(t, y, tt, k=k, w=w, method="norm-eq")
    except (TypeError, np.linalg.LinAlgError, ValueError):
        return make_lsq_spline(t, y, tt, k=k, w=w)


def motion_reference(t, angle, period, min_dt=0.01, max_dt=0.25):
    """Spline of angle vs time (see module doc) -> (spline, knots)."""
    t = np.asarray(t, float)
    ts = t - t[0]
    knots = angle_knots(ts, angle, period, min_dt, max_dt)
    spl = fit_spline(ts, angle, knots)
    return _Shifted(spl, t[0]), knots + t[0]


class _Shifted:
    def __init__(self, spl, t0):
        self.spl, self.t0 = spl, t0

    def __call__(self, t, nu=0):
        return self.spl(np.asarray(t, float) - self.t0, nu)


# ---------------------------------------------------------------- statistics
def batch_ids(n: int, n_batches: int = 40) -> np.ndarray:
    return (np.arange(n) * n_batches) // max(n, 1)


def ls_covariance(J: np.ndarray, r: np.ndarray, groups: np.ndarray | None = None) -> np.ndarray:
    """Parameter covariance of an LS fit: the classical s^2 (J^T J)^-1, widened where a block-robust
    (cluster sandwich) estimate is larger - residuals of real records are not white."""
    n, p = J.shape
    JTJ = J.T @ J
    try:
        inv = np.linalg.inv(JTJ)
    except np.linalg.LinAlgError:
        inv = np.linalg.pinv(JTJ)
    dof = max(n - p, 1)
    s2 = float(r @ r) / dof
    cov = inv * s2
    if groups is not None and n > 4 * p:
        G = np.zeros((int(groups.max()) + 1, p))
        np.add.at(G, groups, J * r[:, None])
        G = G[np.any(G != 0, axis=1)]
        if len(G) > p + 2:
            meat = G.T @ G * len(G) / (len(G) - 1)
            rob = inv @ meat @ inv
            scale = np.sqrt(np.maximum(np.diag(rob), 0) / np.maximum(np.diag(cov), 1e-300))
            f = np.maximum(1.0, scale)
            cov = cov * np.outer(f, f)
    return cov


def heldout_test(r_old: np.ndarray, r_new: np.ndarray, n_batches: int = 30, floor: float = 0.0) -> tuple[float, float]:
    """(relative SSE reduction, z score) of new vs old residuals on the same held-out samples.

    The held-out samples are cut into contiguous batches; z is the mean over batches of
    ``log(SSE_old / SSE_new)`` divided by its standard error, so correlated residuals and an
    effect whose size varies along the log (with speed, with acceleration) are judged by how
    consistently it helps, not by how evenly. ``floor`` is the measurement resolution of the
    channel (e.g. the log's 1 us timestamps): no effect can gain below it."""
    n = len(r_old)
    f2 = floor * floor
    sse_old = float(np.sum(r_old * r_old)) + n * f2
    if sse_old <= 0 or n < 10:
        return 0.0, 0.0
    gain = float(np.sum(r_old * r_old - r_new * r_new)) / sse_old
    nb = min(n_batches, max(5, n // 20))
    ids = batch_ids(n, nb)
    cnt = np.bincount(ids, minlength=nb)
    so = np.bincount(ids, r_old * r_old, minlength=nb) + cnt * f2
    sn = np.bincount(ids, r_new * r_new, minlength=nb) + cnt * f2
    ok = (so > 0) & (sn > 0)
    if ok.sum() < 3:
        return gain, 0.0
    lr = np.log(so[ok] / sn[ok])
    se = float(np.std(lr, ddof=1)) / math.sqrt(ok.sum())
    m = float(np.mean(lr))
    z = m / se if se > 0 else (math.inf if m > 0 else (0.0 if m == 0 else -math.inf))
    return gain, float(np.clip(z, -1e6, 1e6))


def lstsq(B: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Linear LS by column-scaled normal equations (fast for tall, well-conditioned designs; pinv fallback)."""
    if B.shape[1] == 0:
        return np.zeros(0)
    sc = np.sqrt(np.sum(B * B, axis=0))
    sc[sc == 0] = 1.0
    Bs = B / sc
    A = Bs.T @ Bs
    try:
        x = np.linalg.solve(A, Bs.T @ y)
        if np.linalg.cond(A) > 1e10:
            raise np.linalg.LinAlgError
    except np.linalg.LinAlgError:
        x = np.linalg.pinv(A) @ (Bs.T @ y)
    return x / sc


def rms(x) -> float:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x * x))) if len(x) else math.nan


def wrap_pi(x):
    return (np.asarray(x) + np.pi) % (2 * np.pi) - np.pi
