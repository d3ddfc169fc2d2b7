"""Fixed-lag Kalman smoother of the unwrapped phase (``phase-kf``): the model-based alternative.

Model (electrical angle phi, speed w, acceleration a; white jerk of PSD q):

    x_{k+1} = F x_k + w_k,   F = [[1, dt, dt^2/2], [0, 1, dt], [0, 0, 1]],
    Q = q [[dt^5/20, dt^4/8, dt^3/6], [dt^4/8, dt^3/3, dt^2/2], [dt^3/6, dt^2/2, dt]]
    z_k = phi_k + v_k,       var(v) = sigma_phi^2  (bounds.phase_noise_sigma: 6 mV / 4.5 V + ADC step)

The measurement is ``atan2(sin, cos)``; the innovation is taken modulo 2 pi against
the filter's own one-step prediction, which *is* speed-aided unwrapping (the
prediction advances by w dt + a dt^2 / 2, so P > 1 electrical periods per
revolution at speed unwrap as long as the prediction is within pi).

Steady state (the gains are constant after the first samples, so the smoother is an
LTI system apart from the 2 pi wrap):

* filter gain K from the 3x3 discrete Riccati equation (a priori covariance P-);
* fixed-lag gains G_j = P^(j) H^T / S with P^(0) = P-, P^(j+1) = P^(j) (I - K H)^T F^T
  (the cross-covariance of the lag-j state and the current prediction error; the
  measurement-noise term cancels exactly), G_0 = K;
* x_(k-d | k) = x_(k-d | k-d) + sum_{j=1..d} G_j nu_(k-d+j),
  P_(lag d) = P+ - sum_{j=1..d} G_j S G_j^T.

``delay`` may be fractional: the state at the next whole lag is propagated forward
by the model (w + a delta), which keeps the estimate unbiased for constant
acceleration. ``P_(lag d)`` is the Bayesian Cramer-Rao bound for motions drawn from
the white-jerk prior (``bounds.kalman_bcrb``); it is *not* a bound for a particular
deterministic motion such as constant speed, where the smoother does better.

``q`` (mechanical jerk PSD, rad^2/s^5) sets the trade-off: large q follows the
steps of an ABS cycle quickly and lets more noise through; small q the reverse.
The default 1e7 was chosen on the paper's ABS manoeuvre at 5 ms (docs/accuracy.md).

Start: the first ``init_samples`` samples are unwrapped by ``phase.PhaseTracker``
and fitted by a quadratic to give the initial state (so the filter does not have to
pull in from zero speed); outputs start ``delay`` later. Loss of signal (radius <
``min_radius``): no measurement update and the acceleration state is zeroed, i.e.
the filter dead-reckons at constant speed, finite, until the signal returns.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..engine._jit import njit_noalloc as njit
from .base import ms, one_delay_for_both
from .bounds import phase_noise_sigma, polyfit_kernel
from .kinds import EST_ACCEL, EST_RADIUS, EST_SPEED, EST_STALE, EST_T, K_PHASE_KF
from .phase import TR_F, TR_GAIN, TR_I, TR_MIN_RADIUS, remainder_2pi, tracker_push, tracker_reset
from .sincos_wrapper import KernelSinCos, check_rate_and_periods, ring_put



@dataclass(frozen=True)
class LagGains:
    k: np.ndarray        # (3,) filter gain
    g: np.ndarray        # (lag + 1, 3) fixed-lag gains G_0 .. G_lag (G_0 = k)
    p_lag: np.ndarray    # (3, 3) smoothed covariance at the lag
    p_filt: np.ndarray   # (3, 3) filtered covariance


def _model(q: float, dt: float):
    f = np.array([[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
    qm = q * np.array([[dt ** 5 / 20, dt ** 4 / 8, dt ** 3 / 6],
                       [dt ** 4 / 8, dt ** 3 / 3, dt ** 2 / 2],
                       [dt ** 3 / 6, dt ** 2 / 2, dt]])
    return f, qm


def fixed_lag_gains(q: float, sigma_phi: float, dt: float, lag: int) -> LagGains:
    """Steady-state filter and fixed-lag smoother gains (electrical q, rad^2/s^5)."""
    if q <= 0 or sigma_phi <= 0:
        raise ValueError(f"q and sigma_phi must be > 0, got {q!r}, {sigma_phi!r}")
    f, qm = _model(q, dt)
    h = np.array([[1.0, 0.0, 0.0]])
    r = np.array([[sigma_phi ** 2]])
    import scipy.linalg  # lazily: only this estimator needs it
    p = scipy.linalg.solve_discrete_are(f.T, h.T, qm, r)       # a priori (predicted) covariance
    s = float(p[0, 0] + r[0, 0])
    k = p[:, 0] / s
    ikh = np.eye(3) - np.outer(k, h[0])
    p_filt = ikh @ p
    g = np.empty((lag + 1, 3))
    pj = p.copy()
    p_lag = p_filt.copy()
    g[0] = k
    m = ikh.T @ f.T
    for j in range(1, lag + 1):
        pj = pj @ m
        g[j] = pj[:, 0] / s
        p_lag = p_lag - s * np.outer(g[j], g[j])
    return LagGains(k, g, p_lag, p_filt)


# f: the start-up tracker (phase.tracker_*), these slots, then the buffers located by the offsets in i
KF_DT = TR_F + 0
KF_K0, KF_K1, KF_K2 = TR_F + 1, TR_F + 2, TR_F + 3      # steady-state filter gain
KF_FRAC = TR_F + 4       # s, propagation from the whole lag to the declared delay
KF_DELAY_S = TR_F + 5    # s, Estimate.t = t - delay_s
KF_PERIODS = TR_F + 6
KF_T = TR_F + 7          # s, time of the newest sample
KF_PHI, KF_W, KF_A = TR_F + 8, TR_F + 9, TR_F + 10     # filtered state [phi, w, a], electrical
KF_F = TR_F + 11
# i: the tracker, then
KF_N = TR_I + 0          # samples filtered since the start (the start sample counts)
KF_NINIT = TR_I + 1      # start-up phases collected
KF_LAG = TR_I + 2        # whole lag L (samples)
KF_N0 = TR_I + 3         # init_samples
KF_IK = TR_I + 4         # offset of the 3 x n0 start-up kernels (value, 1st, 2nd derivative)
KF_IB = TR_I + 5         # offset of the n0 start-up phases
KF_GW = TR_I + 6         # offset of the L speed gains of G_1..G_L
KF_GA = TR_I + 7         # offset of the L acceleration gains
KF_FW = TR_I + 8         # offsets of the doubled rings (2 (L + 1)) of filtered w, a and radius ...
KF_FA = TR_I + 9
KF_FR = TR_I + 10
KF_NU = TR_I + 11        # ... and of the doubled innovation ring (2 max(L, 1)), the last buffer
KF_I = TR_I + 12


def _design(sample_rate, periods, delay, q, phase_noise, min_radius, init_samples):
    """(f, i, LagGains, sigma_phi): the state arrays and what they were computed from."""
    sample_rate, periods = check_rate_and_periods(sample_rate, periods)
    if not delay >= 0:
        raise ValueError(f"delay must be >= 0 s, got {delay!r}")
    if int(init_samples) < 3:
        raise ValueError(f"init_samples must be >= 3, got {init_samples!r}")
    if not min_radius >= 0.0:
        raise ValueError(f"min_radius must be >= 0 V, got {min_radius!r}")
    dt = 1.0 / float(sample_rate)
    lag = float(delay) * float(sample_rate)
    L = int(math.ceil(lag - 1e-9))
    sigma_phi = phase_noise_sigma() if phase_noise is None else float(phase_noise)
    # q is the wheel's (mechanical) jerk PSD; the filter runs on the electrical angle.
    g = fixed_lag_gains(float(q) * int(periods) ** 2, sigma_phi, dt, L)
    n0 = int(init_samples)
    m = L + 1
    ik = KF_F
    ib = ik + 3 * n0
    gw = ib + n0
    ga = gw + L
    fw = ga + L
    fa = fw + 2 * m
    fr = fa + 2 * m
    nu = fr + 2 * m
    f = np.zeros(nu + 2 * max(L, 1))
    i = np.zeros(KF_I, dtype=np.int64)
    f[TR_MIN_RADIUS], f[TR_GAIN] = float(min_radius), 0.25     # the start-up tracker's default gain
    f[KF_DT] = dt
    f[KF_K0], f[KF_K1], f[KF_K2] = g.k
    f[KF_FRAC] = (L - lag) * dt
    f[KF_DELAY_S] = lag * dt
    f[KF_PERIODS] = int(periods)
    f[ik:ib] = np.vstack([polyfit_kernel(n0, 2, 0, d, dt) for d in (0, 1, 2)]).ravel()
    # FIR over the innovations after the lagged state, oldest first: nu_(k-d+j) gets G_j.
    f[gw:ga] = g.g[1:, 1]
    f[ga:fw] = g.g[1:, 2]
    i[KF_LAG], i[KF_N0] = L, n0
    i[KF_IK], i[KF_IB], i[KF_GW], i[KF_GA] = ik, ib, gw, ga
    i[KF_FW], i[KF_FA], i[KF_FR], i[KF_NU] = fw, fa, fr, nu
    reset_phase_kf(f, i)
    return f, i, g, sigma_phi


def build_phase_kf(sample_rate: float = 1000.0, periods: int = 1, delay: float = 0.005, q: float = 1e7,
                   phase_noise: float | None = None, min_radius: float = 0.2,
                   init_samples: int = 11) -> tuple[np.ndarray, np.ndarray]:
    """State arrays of ``phase-kf`` (parameters as ``FixedLagKalman``), reset. The steady-state gains
    (discrete Riccati equation, scipy) and the start-up kernels are computed here, at build time."""
    f, i, _, _ = _design(sample_rate, periods, delay, q, phase_noise, min_radius, init_samples)
    return f, i


@njit
def reset_phase_kf(f, i):
    tracker_reset(f, i, 0, 0)
    i[KF_N] = 0
    i[KF_NINIT] = 0
    f[KF_T] = 0.0
    f[KF_PHI] = 0.0
    f[KF_W] = 0.0
    f[KF_A] = 0.0
    f[i[KF_IB]:i[KF_IB] + i[KF_N0]] = 0.0
    f[i[KF_FW]:] = 0.0         # the rings are the last buffers


@njit
def _ring_push(f, i, nu, w, a, r):
    m = i[KF_LAG] + 1
    k = i[KF_N] % m
    ring_put(f, i[KF_FW], m, k, w)
    ring_put(f, i[KF_FA], m, k, a)
    ring_put(f, i[KF_FR], m, k, r)
    L = i[KF_LAG]
    if L:
        ring_put(f, i[KF_NU], L, i[KF_N] % L, nu)
    i[KF_N] += 1


@njit
def _start(f, i):
    """Initial state from a quadratic fit of the unwrapped start-up phases."""
    n0 = i[KF_N0]
    ib = i[KF_IB]
    last = f[ib + n0 - 1]
    for d, slot in ((0, KF_PHI), (1, KF_W), (2, KF_A)):    # no array: the per-frame path allocates nothing
        kd = i[KF_IK] + d * n0
        acc = 0.0
        for k in range(n0):
            acc += f[kd + k] * (f[ib + k] - last)
        f[slot] = acc
    f[KF_PHI] += last


@njit
def push_phase_kf(f, i, t, sin, cos):
    """Start-up (tracker + quadratic fit), then one predict/update of the white-jerk model per sample."""
    f[KF_T] = t
    n0 = i[KF_N0]
    if i[KF_NINIT] < n0:
        ph, r = tracker_push(f, i, 0, 0, sin, cos)
        f[i[KF_IB] + i[KF_NINIT]] = ph
        i[KF_NINIT] += 1
        if i[KF_NINIT] == n0:
            _start(f, i)
            _ring_push(f, i, 0.0, f[KF_W], f[KF_A], r)
        return
    dt = f[KF_DT]
    phi = f[KF_PHI]
    w = f[KF_W]
    a = f[KF_A]
    phi = phi + dt * w + 0.5 * dt * dt * a
    w = w + dt * a
    r = math.sqrt(cos * cos + sin * sin)
    if r >= f[TR_MIN_RADIUS] and r > 0.0:
        nu = remainder_2pi(math.atan2(sin, cos) - phi)    # the wrapped innovation unwraps
        phi += f[KF_K0] * nu
        w += f[KF_K1] * nu
        a += f[KF_K2] * nu
    else:
        nu = 0.0
        a = 0.0          # dead-reckon at constant speed while there is no phase
    f[KF_PHI] = remainder_2pi(phi)     # only phase differences matter: keep it bounded
    f[KF_W] = w
    f[KF_A] = a
    _ring_push(f, i, nu, w, a, r)


@njit
def estimate_phase_kf(f, i, out):
    """x_(k-d|k) = x_(k-d|k-d) + sum_j G_j nu_(k-d+j) (module docstring), then w + a frac."""
    L = i[KF_LAG]
    n = i[KF_N]
    if i[KF_NINIT] < i[KF_N0] or n <= L:
        return False
    m = L + 1
    oldest = n % m            # filtered state at the lag (oldest in its ring)
    w = f[i[KF_FW] + oldest]
    a = f[i[KF_FA] + oldest]
    r = f[i[KF_FR] + oldest]
    if L:
        s = i[KF_NU] + n % L    # the last L innovations, oldest first
        gw = i[KF_GW]
        ga = i[KF_GA]
        sw = 0.0
        sa = 0.0
        for k in range(L):
            sw += f[gw + k] * f[s + k]
            sa += f[ga + k] * f[s + k]
        w += sw
        a += sa
    w += a * f[KF_FRAC]
    p = f[KF_PERIODS]
    out[EST_T] = f[KF_T] - f[KF_DELAY_S]
    out[EST_SPEED] = w / p
    out[EST_ACCEL] = a / p
    out[EST_RADIUS] = r
    out[EST_STALE] = 0.0
    return True


class FixedLagKalman(KernelSinCos):
    """Fixed-lag Kalman smoother of the unwrapped phase, white-jerk model (``phase-kf``): a wrapper of
    the kernel ``*_phase_kf``."""

    name = "phase-kf"
    kind = K_PHASE_KF
    _push_kernel = staticmethod(push_phase_kf)
    _estimate_kernel = staticmethod(estimate_phase_kf)
    _reset_kernel = staticmethod(reset_phase_kf)

    def __init__(self, sample_rate: float = 1000.0, periods: int = 1, delay: float = 0.005, q: float = 1e7,
                 phase_noise: float | None = None, min_radius: float = 0.2, init_samples: int = 11):
        super().__init__(sample_rate, periods)
        f, i, self.gains, self.sigma_phi = _design(sample_rate, periods, delay, q, phase_noise, min_radius,
                                                   init_samples)
        self._adopt(f, i)
        self.delay = float(delay)
        self.lag_int = int(i[KF_LAG])
        self.frac = float(f[KF_FRAC])
        self.delay_s = float(f[KF_DELAY_S])
        # the acceleration is the state at the whole lag (constant in the model over the fraction)
        self.accel_delay_s = self.lag_int * self.dt
        self.q = float(q)
        self.min_radius = float(min_radius)
        self.init_samples = int(init_samples)

    @property
    def warmup_samples(self) -> int:
        return self.init_samples + self.lag_int

    @classmethod
    def delay_parameters(cls, delay, accel_delay, sample_rate: float = 1000.0) -> dict:
        """The fixed lag, 0 to 500 ms (speed at the fractional lag, acceleration at the whole lag: one state)."""
        d = one_delay_for_both(cls.name, delay, accel_delay, "smoothed state")
        if d is None:
            return {}
        if not 0.0 <= d <= 0.5:
            raise ValueError(f"estimator {cls.name}: delay = {ms(d)} cannot be given; it gives 0 to 500 ms")
        if accel_delay is not None and abs(accel_delay * sample_rate - round(accel_delay * sample_rate)) > 1e-6:
            # a fractional lag propagates the speed only: the acceleration is the state at the next whole lag
            raise ValueError(f"estimator {cls.name}: accel-delay = {ms(accel_delay)} cannot be given; it gives the "
                             f"acceleration at whole samples ({ms(1.0 / sample_rate)} steps)")
        return {"delay": float(d)}
