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
from scipy import sparse
from scipy.interpolate import BSpline, make_lsq_spline
from scipy.linalg import cho_solve_banded, cholesky_banded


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
        cand = np.interp(targets, travel, t).tolist()    # Python floats: the loop runs 10x faster on them
    knots = []
    t_first, t_last = float(t[0]), float(t[-1])
    last = t_first
    for k in cand + [t_last]:
        while k - last > max_dt:          # fill long stretches (slow wheel)
            last = last + max_dt
            knots.append(last)
        if k - last >= min_dt and t_last - k >= min_dt:
            knots.append(k)
            last = k
    knots = np.array([k for k in knots if t_first < k < t_last])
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
    if w is None and k == 3 and np.ndim(y) == 1:
        try:    # the same banded normal equations, assembled with numpy (a third of make_lsq_spline's time)
            return _cubic_lsq(np.asarray(t, float), np.asarray(y, float), tt)
        except np.linalg.LinAlgError:
            pass
    try:   # banded normal equations: an order of magnitude faster than QR on long records
        return make_lsq_spline(t, y, tt, k=k, w=w, method="norm-eq")
    except (TypeError, np.linalg.LinAlgError, ValueError):
        return make_lsq_spline(t, y, tt, k=k, w=w)


def _cubic_basis(t, tt):
    """Per sample: the index of the first of its four non-zero cubic B-splines on the knot vector ``tt`` and
    their values (de Boor's triangular scheme, vectorised over the samples)."""
    k = 3
    m = len(tt) - k - 1
    i = np.clip(np.searchsorted(tt, t, side="right") - 1, k, m - 1)
    N = [np.ones(len(t))]
    left = [None] + [t - tt[i + 1 - j] for j in range(1, k + 1)]
    right = [None] + [tt[i + j] - t for j in range(1, k + 1)]
    for d in range(1, k + 1):
        saved = np.zeros(len(t))
        new = []
        for r in range(d):
            den = right[r + 1] + left[d - r]
            temp = N[r] / np.where(den != 0, den, 1.0)
            new.append(saved + right[r + 1] * temp)
            saved = left[d - r] * temp
        new.append(saved)
        N = new
    return i - k, N


def _cubic_lsq(t, y, tt):
    """``make_lsq_spline(t, y, tt, k=3, method="norm-eq")``: the banded normal equations of the design matrix
    (four B-splines per sample) by bincount, their Cholesky factor, the coefficients. LinAlgError where they
    are singular (the caller falls back to scipy's QR)."""
    k = 3
    m = len(tt) - k - 1
    i0, N = _cubic_basis(t, tt)
    ab = np.zeros((k + 1, m))
    rhs = np.zeros(m)
    for a in range(k + 1):
        rhs += np.bincount(i0 + a, N[a] * y, minlength=m)
        for b in range(a, k + 1):
            ab[k - (b - a)] += np.bincount(i0 + b, N[a] * N[b], minlength=m)
    c = cho_solve_banded((cholesky_banded(ab), False), rhs)
    return BSpline.construct_fast(tt, c, k)


class SplineLS:
    """The least-squares cubic spline on ``interior`` knots at the sample times ``t``, as a projection: the
    design matrix (4 B-splines per sample, sparse) and the banded Cholesky factor of its normal equations -
    what ``fit_spline`` (norm-eq) solves, for any number of right-hand sides without evaluating a spline per
    column. Raises ``np.linalg.LinAlgError`` where the normal equations are singular (the caller falls back
    to ``fit_spline``)."""

    def __init__(self, t, interior, k: int = 3):
        t = np.asarray(t, float)
        tt = np.concatenate(([t[0]] * (k + 1), interior, [t[-1]] * (k + 1)))
        if k != 3:
            raise ValueError("cubic splines only")
        i0, N = _cubic_basis(t, tt)
        n, m = len(t), len(tt) - k - 1
        S = sparse.csr_array((np.column_stack(N).ravel(), (i0[:, None] + np.arange(k + 1)).ravel(),
                              np.arange(0, (k + 1) * n + 1, k + 1)), shape=(n, m))
        self.S, self.ST = S, S.T.tocsr()
        G = self.ST @ S
        m = G.shape[0]
        ab = np.zeros((k + 1, m))
        for d in range(k + 1):
            ab[k - d, d:] = G.diagonal(d)
        self.factor = cholesky_banded(ab)      # LinAlgError when not positive definite

    def solve(self, rhs):
        """(S'S)^-1 rhs."""
        return cho_solve_banded((self.factor, False), rhs)

    def residual(self, Y):
        """Y minus its least-squares spline, column by column."""
        return Y - self.S @ self.solve(self.ST @ Y)


def spline_residual(t, Y, interior):
    """Y (columns) minus its least-squares cubic spline on ``interior`` knots at ``t`` (``SplineLS``; the
    QR path of ``fit_spline`` where the banded normal equations are singular)."""
    try:
        return SplineLS(t, interior).residual(Y)
    except np.linalg.LinAlgError:
        return Y - fit_spline(t, Y, interior)(t)


MOTION_MAX_DT = 0.25     # s: the longest knot interval of a reference (slow wheels, stops)
# A wheel whose speed changes within a revolution (a drive-away with a 0.7 Hz ripple at 5 rad/s, stop-and-go)
# is not followed by knots a revolution (or MOTION_MAX_DT) apart: the misfit reached the residual as lines,
# outliers and a speed dependence (issue 19). Such a piece gets knots at most FOLLOW_DT apart, each interval
# with FOLLOW_MIN_POINTS samples, when they explain significantly more than every angle-locked error could.
FOLLOW_DT = 0.05
FOLLOW_MIN_POINTS = 3
FOLLOW_P = 1e-6          # F-test level: a clean constant-speed log keeps its one-period knots


def _drifting(t, B):
    """B and B x t (from the piece's middle): an angle-locked error whose size drifts along the piece (a
    thermal offset drift) must not be taken for motion either."""
    tc = (np.asarray(t, float) - 0.5 * (t[0] + t[-1]))[:, None]
    return np.hstack([B, B * tc])


def locked_orders(orders: int, drifting: bool = True):
    """Angle-locked error basis of the orders 1..``orders`` of the angle (cos, sin columns, each also
    drifting linearly in time unless ``drifting`` is False): what any sensor error locked to the angle can
    look like (Sin-Cos: offsets order 1, gains/quadrature 2, harmonics 2-4)."""
    def basis(t, angle):
        a = np.asarray(angle, float)[:, None] * np.arange(1, orders + 1)
        B = np.hstack([np.cos(a), np.sin(a)])
        return _drifting(t, B) if drifting else B
    basis.key = ("orders", orders, drifting)
    return basis


def locked_teeth(ppr: int):
    """Angle-locked error basis of a tone wheel: one column per tooth but the first (a per-tooth table
    holds every order up to ppr / 2, eccentricity included; the constant belongs to the spline), each also
    drifting linearly in time."""
    def basis(t, angle):
        tooth = np.mod(np.rint(np.asarray(angle, float) * ppr / (2 * np.pi)).astype(np.int64), ppr)
        B = np.zeros((len(tooth), ppr - 1))
        rows = np.flatnonzero(tooth > 0)
        B[rows, tooth[rows] - 1] = 1.0
        return _drifting(t, B)
    basis.key = ("teeth", ppr)
    return basis


LOW_ORDERS = locked_orders(4, drifting=False)
LOCKED_MIN_REVS = 4.0    # periods of angle a piece must travel for a drifting error to be told from motion


def _joint_rss(ts, y, knots, B):
    """Residual power and parameter count of the joint LS of a spline on ``knots`` and the columns B: the
    spline's residual of y and of B, then the LS of one on the other. A sparse B (a tooth table: two
    non-zeros per row of 94 columns) is projected through its normal equations instead (``SplineLS``),
    ``R_B'R_B = B'B - (S'B)' (S'S)^-1 (S'B)``, without a dense residual per column: teeth are never smooth,
    so nothing cancels there (a smooth column, an order of the angle at a crawl, keeps the dense path)."""
    p = len(knots) + 4
    if B is not None and B.shape[1] and np.count_nonzero(B) < 0.1 * B.size:
        try:
            proj = SplineLS(ts, knots)
        except np.linalg.LinAlgError:      # singular banded normal equations: the dense path below
            proj = None
        if proj is not None:
            r = proj.residual(y)
            Bs = sparse.csr_array(B)
            SB = (proj.ST @ Bs).toarray()
            X = proj.solve(SB)
            M = (Bs.T @ Bs).toarray() - SB.T @ X
            g = Bs.T @ r - X.T @ (proj.ST @ r)
            coef = _solve_normal(M, g)
            return float(r @ r - 2 * g @ coef + coef @ M @ coef), p + B.shape[1]
    Y = y[:, None] if B is None else np.column_stack([y, B])
    R = Y - fit_spline(ts, Y, knots)(ts)
    r = R[:, 0]
    if B is not None and B.shape[1]:
        r = r - R[:, 1:] @ lstsq(R[:, 1:], r)
        p += B.shape[1]
    return float(r @ r), p


FOLLOW_MAX_SAMPLES = 20_000   # samples of a piece the F-test is decided on: every k-th beyond (as MAX_LS)


def _follow_test(t, angle, period, min_dt, locked) -> bool:
    """The F-test of ``reference_knots`` on one piece (``t`` from 0): do knots FOLLOW_DT apart explain
    significantly more than one-period knots, both fitted jointly with every angle-locked error
    (``locked``)? Decided on at most FOLLOW_MAX_SAMPLES samples (every k-th of a longer piece: the noise of a
    sample is unchanged, the test keeps its level; knots FOLLOW_DT apart still hold >= 3 samples each at the
    strides this leaves, 1 kHz / 75 s pieces -> every 4th)."""
    k = -(-len(t) // FOLLOW_MAX_SAMPLES)
    if k > 1:
        t, angle = t[::k], angle[::k]
    slow = angle_knots(t, angle, period, min_dt, MOTION_MAX_DT)
    n = len(t)
    coarse = np.diff(np.concatenate(([0.0], slow, [t[-1]]))).max() > 2 * FOLLOW_DT
    fast = angle_knots(t, angle, period, min_dt, FOLLOW_DT, FOLLOW_MIN_POINTS) if coarse else slow
    if not (len(fast) > len(slow) + 2 and n > len(fast) + 30):
        return False
    from scipy.stats import f as f_dist
    B = None
    if locked is not None:
        revolutions = float(np.abs(np.diff(angle)).sum()) / (2 * np.pi)
        B = locked(t, angle)
        if revolutions < LOCKED_MIN_REVS or n < len(fast) + 4 + B.shape[1] + 30:
            # a short piece (a wheel braking to a stop, a slow wheel's block): over a few revolutions
            # a drifting error or a whole tooth table is one more smooth function of time, as free as
            # the motion; a constant error of the low orders is what finer knots could still take
            B = LOW_ORDERS(t, angle)
    rss_s, p_s = _joint_rss(t, angle, slow, B)
    rss_f, p_f = _joint_rss(t, angle, fast, B)
    if rss_f > 0 and p_f > p_s and n > p_f:
        F = (rss_s - rss_f) / (p_f - p_s) / (rss_f / (n - p_f))
        # no minimum share of the power: on a noisy Sin-Cos a misfit of 0.4 mrad is 4 % of it, and it
        # was reported as a 2.44 Hz line
        return bool(f_dist.sf(F, p_f - p_s, n - p_f) < FOLLOW_P)
    return False


def _decision(cache, span):
    """The F-test's verdict for a piece already decided: the same samples, every k-th of them (the selection's
    stride) or its central part (``sensor.metric_pieces``) - a span within a decided one, to a few samples."""
    t0, t1, rest = span[0], span[1], span[2:]
    for (d0, d1, *drest), (verdict, slack) in (cache or {}).get("decided", {}).items():
        if tuple(drest) == rest and d0 - slack <= t0 and t1 <= d1 + slack:
            return verdict
    return None


def reference_knots(t, angle, period, min_dt, locked=None, cache=None, follow=True):
    """Interior knots (from ``t[0]``) of the motion reference of one piece: one ``period`` of angle apart
    (at most MOTION_MAX_DT), so that errors locked to the angle stay in the residual; or, where the wheel
    demonstrably moves faster than those follow, at most FOLLOW_DT apart. "Demonstrably" is judged with
    every angle-locked error the sensor could have fitted alongside (``locked(angle)`` -> columns), so that
    such an error is never taken for motion: an F-test of the finer against the coarser knots
    (``_follow_test``). Where the finer knots are chosen, errors at the low orders are left to the faster
    parts of the log (the joint fits see there is nothing to tell them from motion here). With ``cache`` (a
    dict of the sensor's analysis) the choice is kept per piece, so that every model compared on a piece is
    measured against a reference on the same knots, and the test is made once per piece whatever the
    sampling it is asked at (every k-th sample in the selection, all of them for the metrics) or the part of
    it (the metrics' central part of a long held-out piece). ``follow=False``: the one-period knots only."""
    t = np.asarray(t, float)
    if not follow:
        return angle_knots(t - t[0], angle, period, min_dt, MOTION_MAX_DT)
    key = (len(t), float(t[0]), float(t[-1]), float(period), float(min_dt), getattr(locked, "key", None))
    if cache is not None and key in cache:
        return cache[key]
    t = t - t[0]
    slow = angle_knots(t, angle, period, min_dt, MOTION_MAX_DT)
    chosen = slow
    n = len(t)
    # only where one period takes longer than two fine intervals: faster wheels are followed by their
    # period knots already, and finer knots there would take what an angle-locked error does over time
    coarse = np.diff(np.concatenate(([0.0], slow, [t[-1]]))).max() > 2 * FOLLOW_DT
    fast = angle_knots(t, angle, period, min_dt, FOLLOW_DT, FOLLOW_MIN_POINTS) if coarse else slow
    if len(fast) > len(slow) + 2 and n > len(fast) + 30:
        span = key[1:3] + key[3:]
        verdict = _decision(cache, span)
        if verdict is None:
            verdict = _follow_test(t, angle, period, min_dt, locked)
            if cache is not None:   # a strided sampling of the piece ends up to k samples earlier
                cache.setdefault("decided", {})[span] = (verdict, 2.0 * float(t[-1]) / max(n - 1, 1) *
                                                         max(1, -(-n // FOLLOW_MAX_SAMPLES)))
        if verdict:
            chosen = fast
    if cache is not None:
        cache[key] = chosen
        if chosen is not slow:     # what the report says the data cannot separate (``followed_motion``)
            # the speeds it spans, from the angle travelled over 0.1 s windows (robust to sample noise)
            idx = np.unique(np.searchsorted(t, np.arange(0.0, t[-1], 0.1)))
            w = np.abs(np.diff(angle[idx])) / np.maximum(np.diff(t[idx]), 1e-9) if len(idx) > 1 else \
                np.array([abs(angle[-1] - angle[0]) / max(t[-1], 1e-9)])
            cache.setdefault("followed", {})[key[1:3]] = (float(t[-1]), float(w.min()), float(w.max()))
    return chosen


def followed_motion(cache, periods: int = 1) -> dict | None:
    """Where ``reference_knots`` chose knots that follow the motion: total seconds, the speeds they span
    (mechanical rad/s), and the highest angle order the reference follows at the slowest of them (an error
    locked to the angle at or below that order is not told from motion there)."""
    got = (cache or {}).get("followed")
    if not got:
        return None
    secs = sum(v[0] for v in got.values())
    lo, hi = min(v[1] for v in got.values()) / periods, max(v[2] for v in got.values()) / periods
    # a cubic spline on knots FOLLOW_DT apart follows up to about 1 / (2 FOLLOW_DT) Hz
    order = math.pi / (FOLLOW_DT * max(lo, 0.5)) / periods
    return {"seconds": secs, "speed_min": lo, "speed_max": hi, "pieces": len(got),
            "max_order": order, "knot_interval_s": FOLLOW_DT}


def motion_reference(t, angle, period, min_dt=0.01, max_dt=None, locked=None, cache=None, follow=True):
    """Spline of angle vs time (see module doc) -> (spline, knots). ``max_dt`` fixes the knots' longest
    interval; without it they are chosen by ``reference_knots`` (``locked``: the sensor's angle-locked
    basis, ``cache``: where the choice per piece is kept)."""
    t = np.asarray(t, float)
    ts = t - t[0]
    if max_dt is None:
        knots = reference_knots(t, angle, period, min_dt, locked, cache, follow)
    else:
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
        groups = np.asarray(groups, np.int64)
        ng = int(groups.max()) + 1
        Jr = J * r[:, None]          # per group and parameter the score sum (np.add.at is 20x slower)
        G = np.column_stack([np.bincount(groups, Jr[:, j], minlength=ng) for j in range(p)]) if p else \
            np.zeros((ng, 0))
        G = G[np.any(G != 0, axis=1)]
        if len(G) > p + 2:
            meat = G.T @ G * len(G) / (len(G) - 1)
            rob = inv @ meat @ inv
            d = np.maximum(np.diag(cov), 1e-300)
            # a parameter the design barely determines has a classical variance near 0 (or below, from
            # pinv): its ratio overflows to inf - its variance unbounded, as meant - without a RuntimeWarning
            with np.errstate(over="ignore", invalid="ignore"):
                scale = np.sqrt(np.maximum(np.diag(rob), 0) / d)
                f = np.maximum(1.0, np.nan_to_num(scale, nan=np.inf))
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


def _solve_normal(A, b):
    """``lstsq`` from its normal equations A = B'B, b = B'y: scaled to a unit diagonal, solved, and by the
    pseudo-inverse when singular or worse conditioned than 1e10."""
    if len(b) == 0:
        return np.zeros(0)
    sc = np.sqrt(np.maximum(np.diag(A), 0.0))
    sc[sc == 0] = 1.0
    As = A / np.outer(sc, sc)
    bs = b / sc
    try:
        x = np.linalg.solve(As, bs)
        if np.linalg.cond(As) > 1e10:
            raise np.linalg.LinAlgError
    except np.linalg.LinAlgError:
        x = np.linalg.pinv(As) @ bs
    return x / sc


def rms(x) -> float:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x * x))) if len(x) else math.nan


def wrap_pi(x):
    return (np.asarray(x) + np.pi) % (2 * np.pi) - np.pi
