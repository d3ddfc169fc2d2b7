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

from .base import Estimate, SinCosEstimator
from .bounds import phase_noise_sigma, polyfit_kernel
from .phase import PhaseTracker

TWO_PI = 2.0 * math.pi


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


class FixedLagKalman(SinCosEstimator):
    """Fixed-lag Kalman smoother of the unwrapped phase, white-jerk model (``phase-kf``)."""

    name = "phase-kf"

    def __init__(self, sample_rate: float = 1000.0, periods: int = 1, delay: float = 0.005, q: float = 1e7,
                 phase_noise: float | None = None, min_radius: float = 0.2, init_samples: int = 11):
        super().__init__(sample_rate, periods)
        if not delay >= 0:
            raise ValueError(f"delay must be >= 0 s, got {delay!r}")
        if int(init_samples) < 3:
            raise ValueError(f"init_samples must be >= 3, got {init_samples!r}")
        self.delay = float(delay)
        lag = self.delay * self.sample_rate
        self.lag_int = int(math.ceil(lag - 1e-9))
        self.frac = (self.lag_int - lag) * self.dt        # s to propagate forward from the whole lag
        self.delay_s = lag * self.dt
        # the acceleration is the state at the whole lag (constant in the model over the fraction)
        self.accel_delay_s = self.lag_int * self.dt
        self.q = float(q)
        self.sigma_phi = phase_noise_sigma() if phase_noise is None else float(phase_noise)
        # q is the wheel's (mechanical) jerk PSD; the filter runs on the electrical angle.
        self.gains = fixed_lag_gains(self.q * self.periods ** 2, self.sigma_phi, self.dt, self.lag_int)
        self.min_radius = float(min_radius)
        self.init_samples = int(init_samples)
        g = self.gains
        self._k = tuple(float(v) for v in g.k)
        # FIR over the innovations after the lagged state, oldest first: nu_(k-d+j) gets G_j.
        self._gw = g.g[1:, 1].copy()
        self._ga = g.g[1:, 2].copy()
        self._init_kernels = np.vstack([polyfit_kernel(self.init_samples, 2, 0, d, self.dt) for d in (0, 1, 2)])
        self._tracker = PhaseTracker(self.min_radius)
        self.reset()

    @property
    def warmup_samples(self) -> int:
        return self.init_samples + self.lag_int

    def reset(self) -> None:
        self._tracker.reset()
        self._init = []
        self._x = None                      # [phi, w, a] electrical, filtered
        m = self.lag_int + 1
        # doubled rings: filtered w, a and radius (lag_int + 1 deep) and innovations (lag_int deep)
        self._fw = np.zeros(2 * m)
        self._fa = np.zeros(2 * m)
        self._fr = np.zeros(2 * m)
        self._nu = np.zeros(2 * max(self.lag_int, 1))
        self._n = 0        # samples filtered since initialisation

    def _start(self) -> None:
        ph = np.asarray(self._init)
        c = self._init_kernels @ (ph - ph[-1])
        self._x = [float(ph[-1] + c[0]), float(c[1]), float(c[2])]

    def _filter(self, sin: float, cos: float) -> tuple[float, float, float, float]:
        """One predict/update; returns (innovation, w, a, radius) after the update."""
        phi, w, a = self._x
        dt = self.dt
        phi = phi + dt * w + 0.5 * dt * dt * a
        w = w + dt * a
        r = math.hypot(cos, sin)
        if r >= self.min_radius and r > 0.0:
            nu = math.remainder(math.atan2(sin, cos) - phi, TWO_PI)
            k0, k1, k2 = self._k
            phi += k0 * nu
            w += k1 * nu
            a += k2 * nu
        else:
            nu = 0.0
            a = 0.0          # dead-reckon at constant speed while there is no phase
        phi = math.remainder(phi, TWO_PI)   # only phase differences matter: keep it bounded
        self._x = [phi, w, a]
        return nu, w, a, r

    def update(self, t: float, sin: float, cos: float) -> Estimate | None:
        if self._x is None:
            ph, _ = self._tracker.push(sin, cos)
            self._init.append(ph)
            if len(self._init) == self.init_samples:
                self._start()
                r = math.hypot(cos, sin)
                self._push(0.0, self._x[1], self._x[2], r)
                if self.lag_int == 0:
                    return self._output(t)
            return None
        nu, w, a, r = self._filter(sin, cos)
        self._push(nu, w, a, r)
        if self._n <= self.lag_int:
            return None
        return self._output(t)

    def _push(self, nu, w, a, r) -> None:
        m = self.lag_int + 1
        i = self._n % m
        self._fw[i] = self._fw[i + m] = w
        self._fa[i] = self._fa[i + m] = a
        self._fr[i] = self._fr[i + m] = r
        if self.lag_int:
            L = self.lag_int
            j = self._n % L
            self._nu[j] = self._nu[j + L] = nu
        self._n += 1

    def _output(self, t) -> Estimate:
        m = self.lag_int + 1
        oldest = self._n % m            # filtered state at the lag (oldest in its ring)
        w = float(self._fw[oldest])
        a = float(self._fa[oldest])
        r = float(self._fr[oldest])
        if self.lag_int:
            L = self.lag_int
            s = self._n % L
            nus = self._nu[s:s + L]       # the last L innovations, oldest first
            w += float(np.dot(self._gw, nus))
            a += float(np.dot(self._ga, nus))
        w += a * self.frac
        return Estimate(t - self.delay_s, w / self.periods, a / self.periods, r)

    @classmethod
    def batch(cls, t, sin, cos, **params) -> dict[str, np.ndarray]:
        """Whole-record form: the filter recursion (nonlinear only through the 2 pi wrap) runs over the
        arrays; the fixed-lag smoothing is one vectorised FIR over the innovations."""
        est = cls(**params)
        t = np.asarray(t, float)
        s = np.asarray(sin, float).tolist()
        c = np.asarray(cos, float).tolist()
        n = len(t)
        out = {k: np.full(n, np.nan) for k in ("t", "speed", "accel", "radius")}
        out["stale"] = np.zeros(n, dtype=bool)
        n0 = est.init_samples
        if n < n0:
            return out
        fw = np.empty(n - n0 + 1)
        fa = np.empty(n - n0 + 1)
        fr = np.empty(n - n0 + 1)
        nu = np.zeros(n - n0 + 1)
        for i in range(n0):
            ph, _ = est._tracker.push(s[i], c[i])
            est._init.append(ph)
        est._start()
        fw[0], fa[0], fr[0] = est._x[1], est._x[2], math.hypot(c[n0 - 1], s[n0 - 1])
        filt = est._filter
        for j, i in enumerate(range(n0, n), start=1):
            nu[j], fw[j], fa[j], fr[j] = filt(s[i], c[i])
        L = est.lag_int
        m = len(fw) - L                 # outputs
        if m <= 0:
            return out
        w = fw[:m].copy()
        a = fa[:m].copy()
        if L:
            win = np.lib.stride_tricks.sliding_window_view(nu[1:], L)   # innovations after each state
            w += win @ est._gw
            a += win @ est._ga
        w += a * est.frac
        first = n0 - 1 + L
        out["speed"][first:] = w / est.periods
        out["accel"][first:] = a / est.periods
        out["radius"][first:] = fr[:m]
        out["t"][first:] = t[first:] - est.delay_s
        return out
