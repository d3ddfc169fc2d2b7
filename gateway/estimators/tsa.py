"""Time-stamping algorithm and removal of the once-per-revolution encoder disturbance.

Aguado-Rojas, Pasillas-Lepine, Loria, De Bernardinis, "Acceleration estimation
using imperfect incremental encoders in automotive applications", IEEE TCST 28(3)
(2020) 1058-1065 (``../shared/papers/imperfect-encoder-acceleration.md``).

Encoder events from ENC frames
------------------------------
The paper time-stamps *every* edge. The gateway receives one (edge count, time of
the most recent edge) pair per 5 ms frame, so here an *event* is

    theta_i = 2 pi count_i / N,   t_i = last_edge_time_i

taken from each frame whose count increased (the first frame after a reset only
gives the reference count: its LastEdgeTime may predate every counted edge). At
speed every frame is an event and consecutive events are several edges apart (5.1
edges at 1020 rpm on 60 ppr), so "the last n events" span n frames = 5n ms and
many more edges than the paper's n edges: n = 15 covers ~76 edges (1.3 rev) at
1020 rpm instead of 15. Below one edge per frame (N = 48: < 26 rad/s) events are
single edges as in the paper. The 1 MHz ECU clock quantises t_i to 1 us.

The tooth angle theta_m (eq. 5) is known exactly: the unwrapped edge count taken
modulo N is the tooth index, up to a constant offset (the counter's power-up
value), which only rotates the identified Fourier coefficients. This is what
makes the periodic disturbance identifiable. The count increases in either
direction, so after a reversal the index walks the teeth backwards: the learned
correction is then misplaced until relearned (its size scales with speed, so it
is small near the reversal).

Estimators (all streaming, with an equivalent ``batch``)
--------------------------------------------------------
``tsa``       eqs. 1-4: least-squares polynomial of order m (default 2) through
              the last n events (default 15, the paper's Fig. 6), differentiated
              analytically and evaluated at the newest event: ``Estimate.t = t_k``,
              no filter delay (exact for polynomial motion of order <= m); the
              output is as old as the newest edge, 0.5 edge period behind the frame
              on average at speed.
``tsa-nrls``  Fig. 4 / eqs. 9-16: TSA, then per signal a first-order high-pass
              filter (1 Hz), a normalised RLS with forgetting factor identifying
              the Fourier coefficients of the disturbance on the regressor Phi,
              and the corrections (15) and (16). No filtering of the output path:
              same instant as ``tsa``. Its TSA window is fixed in angle (1.25 rev
              by default, ``span_edges``) rather than in events: see ``TSANRLS``.
``notch``     the baseline of the paper's Sec. VI (refs. [13], [15]): a
              second-order notch at the revolution frequency, damping 0.5, on the
              TSA speed and acceleration; delay declared per output (below).
"""
from __future__ import annotations

import math

import numpy as np

from .base import EncoderEstimator, Estimate

TWO_PI = 2.0 * math.pi
#: tsa-nrls's default TSA window, in revolutions (see ``TSANRLS``)
NRLS_SPAN_REVS = 1.25


def _resolve_span(span_edges, ppr):
    return max(1, round(NRLS_SPAN_REVS * ppr)) if span_edges == "auto" else span_edges


# ----------------------------------------------------------------------------- events and TSA
def frame_events(edge_count, last_edge_time) -> np.ndarray:
    """Indices of the frames that are encoder events (count increased since the previous frame)."""
    count = np.asarray(edge_count, dtype=np.int64)
    ev = np.zeros(len(count), dtype=bool)
    ev[1:] = np.diff(count) > 0
    return np.nonzero(ev)[0]


def tsa_fit(tw: np.ndarray, cw: np.ndarray, mask: np.ndarray, ppr: int, order: int
            ) -> tuple[np.ndarray, np.ndarray]:
    """Eqs. 1-4 for a stack of windows: ``tw`` (J, L) event times, ``cw`` (J, L) edge counts,
    oldest first, ``mask`` (J, L) True for the events of each window (a suffix of the row).

    Returns omega and alpha (J,) of the least-squares polynomial at the newest event.
    Times are taken relative to the newest event and scaled by the window span
    (u in [-1, 0]) and angles relative to the newest event, so that the normal
    equations A^T A x = A^T b stay well conditioned whatever the clock value; the
    derivatives (3)-(4) at u = 0 are then p_1 / s and 2 p_2 / s^2.
    """
    J, L = tw.shape
    first = L - np.count_nonzero(mask, axis=1)
    tk = tw[:, -1:]
    s = tk[:, 0] - tw[np.arange(J), first]
    u = np.where(mask, (tw - tk) / s[:, None], 0.0)
    y = np.where(mask, (cw - cw[:, -1:]).astype(float) * (TWO_PI / ppr), 0.0)
    V = u[..., None] ** np.arange(order + 1) * mask[..., None]     # rows of A (ascending powers)
    ata = np.einsum("jni,jnk->jik", V, V)
    aty = np.einsum("jni,jn->ji", V, y)
    p = np.linalg.solve(ata, aty[..., None])[..., 0]
    omega = p[:, 1] / s
    alpha = 2.0 * p[:, 2] / (s * s) if order >= 2 else np.full(J, np.nan)
    return omega, alpha


def _frames_output(n: int, idx: np.ndarray, t, speed, accel) -> dict[str, np.ndarray]:
    """Per-frame arrays: fresh values at frames ``idx``, held (stale) until the next one."""
    out = {k: np.full(n, np.nan) for k in ("t", "speed", "accel", "radius")}
    out["stale"] = np.zeros(n, dtype=bool)
    last = np.full(n, -1)
    last[idx] = np.arange(len(idx))
    last = np.maximum.accumulate(last)
    have = last >= 0
    j = last[have]
    out["t"][have] = np.asarray(t, float)[j]
    out["speed"][have] = np.asarray(speed, float)[j]
    out["accel"][have] = np.asarray(accel, float)[j]
    out["stale"][have] = True
    out["stale"][idx] = False
    return out


def _window_params(n, order, span_edges, max_events):
    if int(order) != order or order < 1:
        raise ValueError(f"order must be an integer >= 1, got {order!r}")
    if int(n) != n or n <= order:
        raise ValueError(f"n must be an integer > order ({order}), got {n!r}")
    if span_edges is None:
        return int(n), int(order), None, int(n)
    if int(span_edges) != span_edges or span_edges < 1:
        raise ValueError(f"span_edges must be an integer >= 1, got {span_edges!r}")
    cap = 2 * int(n) if max_events is None else int(max_events)
    if cap < order + 2:
        raise ValueError(f"max_events must be >= order + 2, got {max_events!r}")
    return int(n), int(order), int(span_edges), cap


class TSA(EncoderEstimator):
    """Time-stamping algorithm (``tsa``), Aguado-Rojas et al. 2020 sec. II, eqs. 1-4.

    Polynomial of order ``order`` (m, default 2) fitted by least squares to the last
    ``n`` events (default 15), evaluated at the newest event. Between events (no
    new edge in a frame) the last value is held and marked stale. At low speed the
    n events span a long time (n edge periods): the fit then lags and smooths --
    the TSA's known trade-off (paper Fig. 2), visible on purpose.

    ``span_edges`` (optional) fixes the window in *angle* instead: the events within
    the last ``span_edges`` edges (at least order + 2 events, at most ``max_events``,
    default 2n). In the paper every edge is an event, so its n-event window always
    covers the same n teeth; from ENC frames an n-event window covers n frames, i.e.
    an angle proportional to speed. The angular window restores the paper's property
    that the TSA's response to a 2 pi-periodic angle error is the same at every speed
    (the premise of the constant coefficients of models (7)-(8)); see ``TSANRLS``.
    """

    name = "tsa"

    def __init__(self, ppr: int = 48, n: int = 15, order: int = 2, span_edges: int | None = None,
                 max_events: int | None = None):
        super().__init__(ppr)
        self.n, self.order, self.span_edges, self._cap = _window_params(n, order, span_edges, max_events)
        self.max_events = self._cap if span_edges is not None else None
        self.reset()

    @property
    def nominal_delay_s(self) -> float:
        # The value describes the newest event itself (no filter delay); its age at
        # the frame is the time since the newest edge, speed-dependent.
        return 0.0

    def reset(self) -> None:
        self._prev_count = None
        self._t = np.zeros(self._cap)
        self._c = np.zeros(self._cap, dtype=np.int64)
        self._events = 0
        self._last: Estimate | None = None

    def _push(self, edge_count: int, last_edge_time: float) -> bool:
        """Record the frame; True when it is a new event."""
        prev, self._prev_count = self._prev_count, edge_count
        if prev is None or edge_count <= prev:
            return False
        self._t[:-1] = self._t[1:]
        self._c[:-1] = self._c[1:]
        self._t[-1], self._c[-1] = last_edge_time, edge_count
        self._events += 1
        return True

    def _window(self) -> np.ndarray | None:
        """Mask of the buffered events in the current window, None while it is not yet full."""
        cap, k = self._cap, self._events
        if self.span_edges is None:
            return np.ones(cap, dtype=bool) if k >= cap else None
        have = min(k, cap)
        c = self._c[cap - have:]
        start = int(np.searchsorted(c, c[-1] - self.span_edges, side="left"))   # first event inside the span
        if start == 0 and k < cap:
            return None                          # the span reaches back before the first event
        start = min(start, have - self.order - 2)
        if start < 0:
            return None
        mask = np.zeros(cap, dtype=bool)
        mask[cap - have + start:] = True
        return mask

    def _fit(self, mask) -> tuple[float, float]:
        w, a = tsa_fit(self._t[None, :], self._c[None, :], mask[None, :], self.ppr, self.order)
        return float(w[0]), float(a[0])

    def _hold(self) -> Estimate | None:
        e = self._last
        return None if e is None else Estimate(e.t, e.speed, e.accel, source="encoder", stale=True)

    def _measure(self, edge_count: int, last_edge_time: float) -> tuple[float, float] | None:
        """TSA speed and acceleration at a new event, None when there is none (or no full window)."""
        if not self._push(edge_count, last_edge_time):
            return None
        mask = self._window()
        return None if mask is None else self._fit(mask)

    def update(self, edge_count: int, last_edge_time: float, frame_time: float) -> Estimate | None:
        m = self._measure(edge_count, last_edge_time)
        if m is None:
            return self._hold()
        self._last = Estimate(float(self._t[-1]), m[0], m[1], source="encoder")
        return self._last

    @classmethod
    def _batch_tsa(cls, edge_count, last_edge_time, ppr, n, order, span_edges=None, max_events=None):
        """The TSA at every event with a full window, vectorised.

        Returns frame indices, times and counts of those events and omega, alpha there.
        """
        n, order, span, cap = _window_params(n, order, span_edges, max_events)
        idx = frame_events(edge_count, last_edge_time)
        te = np.asarray(last_edge_time, dtype=float)[idx]
        ce = np.asarray(edge_count, dtype=np.int64)[idx]
        J = len(idx)
        j = np.arange(J)
        if span is None:
            start = j - n + 1
            valid = start >= 0
        else:
            s_span = np.searchsorted(ce, ce - span, side="left")
            valid = (s_span >= 1) | (j + 1 >= cap)
            start = np.minimum(np.maximum(s_span, j - cap + 1), j - order - 1)
            valid &= start >= 0
        if not valid.any():
            return idx[:0], te[:0], ce[:0], np.zeros(0), np.zeros(0)
        pad = cap - 1                                     # left padding so every row has cap entries
        tp = np.concatenate((np.full(pad, te[0] if J else 0.0), te))
        cp = np.concatenate((np.full(pad, ce[0] if J else 0), ce))
        tw = np.lib.stride_tricks.sliding_window_view(tp, cap)[valid]
        cw = np.lib.stride_tricks.sliding_window_view(cp, cap)[valid]
        pos = (j[valid] - cap + 1)[:, None] + np.arange(cap)          # event index of each column
        mask = pos >= start[valid][:, None]
        omega, alpha = tsa_fit(tw, cw, mask, ppr, order)
        return idx[valid], te[valid], ce[valid], omega, alpha

    @classmethod
    def batch(cls, edge_count, last_edge_time, frame_time, ppr: int = 48, n: int = 15, order: int = 2,
              span_edges: int | None = None, max_events: int | None = None):
        idx, te, _, omega, alpha = cls._batch_tsa(edge_count, last_edge_time, ppr, n, order, span_edges,
                                                  max_events)
        return _frames_output(len(edge_count), idx, te, omega, alpha)


# ----------------------------------------------------------------------------- stage 1: high-pass
class _HighPass:
    """First-order high-pass s / (s + w_c), Fig. 4 stage 1, discretised per event.

    Events are not equally spaced (edge times jitter within the frame, frames without
    edges drop out), so each step uses its own dt in the Tustin (bilinear) form
    y_k = g y_{k-1} + h (x_k - x_{k-1}), g = (2 - w_c dt) / (2 + w_c dt), h = 2 / (2 + w_c dt):
    stable for any dt and with the analogue filter's small phase lead (3.4 deg at
    17 Hz for 1 Hz) at the revolution frequency. The state starts at the first input
    (output 0), so the DC level of the speed does not enter the identifier as a step.
    """

    __slots__ = ("wc", "x", "y")

    def __init__(self, cutoff_hz: float):
        self.wc = TWO_PI * cutoff_hz
        self.x = None
        self.y = 0.0

    def step(self, x: float, dt: float) -> float:
        if self.x is None:
            self.x, self.y = x, 0.0
            return 0.0
        d = 2.0 + self.wc * dt
        self.y = (2.0 - self.wc * dt) / d * self.y + 2.0 / d * (x - self.x)
        self.x = x
        return self.y


# ----------------------------------------------------------------------------- stage 2: NRLS
def fourier_regressors(theta: float, harmonics: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """phi(theta), psi(theta) and the diagonal of D of eqs. 9-10 (length 2M)."""
    k = np.arange(1, harmonics + 1)
    c, s = np.cos(k * theta), np.sin(k * theta)
    phi = np.empty(2 * harmonics)
    psi = np.empty(2 * harmonics)
    phi[0::2], phi[1::2] = c, -s
    psi[0::2], psi[1::2] = s, c
    return phi, psi, np.repeat(k, 2).astype(float)


class _NRLS:
    """Normalised least squares with forgetting factor, eqs. 12-14 ([24] Ioannou & Sun, ch. 4).

    Continuous-time law:  d theta/dt = -Gamma Phi eps,
    d Gamma/dt = beta Gamma - Gamma Phi Phi^T Gamma / (1 + kappa Phi^T Phi),
    eps = (Phi^T theta - zeta) / (1 + kappa Phi^T Phi).

    Discretisation per event over the event's step dt (Phi, zeta held over the step):
    eq. 13 is linear in Gamma^-1, d Gamma^-1/dt = -beta Gamma^-1 + Phi Phi^T / m^2
    (m^2 = 1 + kappa Phi^T Phi), integrated as Gamma^-1 <- e^{-beta dt} Gamma^-1 + c Phi Phi^T
    with c = dt / m^2; eq. 12 is stepped with the end-of-step Gamma (backward Euler).
    By the matrix-inversion lemma this is exactly discrete RLS with forgetting factor
    e^{-beta dt} and sample weight c,

        G = Gamma e^{beta dt},   Gamma <- G - c G Phi Phi^T G / (1 + c Phi^T G Phi),
        theta <- theta - c G Phi (Phi^T theta - zeta) / (1 + c Phi^T G Phi),

    which keeps Gamma symmetric positive definite and is stable for any dt (an explicit
    Euler step of eq. 13 is not: with Gamma_0 large it can make Gamma indefinite).
    Forgetting is switched off while trace(Gamma) exceeds its initial value (the
    bounded-gain modification of [24] sec. 4.3.6), so that Gamma cannot wind up in
    directions the regressor does not excite (e.g. a speed at which events hit only
    a few teeth).
    """

    __slots__ = ("kappa", "beta", "gamma", "theta", "bound")

    def __init__(self, gamma0_diag: np.ndarray, kappa: float, beta: float):
        self.kappa, self.beta = kappa, beta
        self.gamma = np.diag(gamma0_diag).astype(float)
        self.theta = np.zeros(len(gamma0_diag))           # theta_0 = 0 (paper sec. VI)
        self.bound = float(np.sum(gamma0_diag))

    def step(self, phi: np.ndarray, zeta: float, dt: float) -> float:
        """Update with one sample; returns the a-priori prediction Phi^T theta (before the update)."""
        pred = float(phi @ self.theta)
        m2 = 1.0 + self.kappa * float(phi @ phi)
        c = dt / m2
        g = self.gamma if np.trace(self.gamma) > self.bound else self.gamma * math.exp(self.beta * dt)
        gphi = g @ phi
        den = 1.0 + c * float(phi @ gphi)
        self.theta = self.theta - (c * (pred - zeta) / den) * gphi
        self.gamma = g - (c / den) * np.outer(gphi, gphi)
        return pred


class TSANRLS(TSA):
    """Three-stage estimator (``tsa-nrls``) of Aguado-Rojas et al. 2020, Fig. 4, eqs. 9-16.

    Per event, from the TSA's omega_m, alpha_m and the tooth angle theta_m:

    1. zeta_w = HP(omega_m), zeta_a = HP(alpha_m): first-order high-pass, ``hp_cutoff_hz``
       (1 Hz, far below the revolution frequency: 17 Hz at 1020 rpm), which leaves the
       disturbance term of models (9)-(10) and removes the true speed / acceleration.
    2. NRLS (eqs. 12-14, discretisation in ``_NRLS``) on zeta = Phi^T theta (eq. 11) with
       Phi_w = D phi(theta_m) omega_m                              (model 9)
       Phi_a = D phi(theta_m) alpha_m - D^2 psi(theta_m) omega_m^2  (model 10)
       kappa = 1, beta = 0.1, theta_0 = 0, Gamma_0 = diag[g1, g1, g2, g2, ...] decreasing
       as the paper requires (it gives no values). Default: harmonic k enters the
       normalised regressor Phi / sqrt(Phi^T Phi) with mean square k^p / (2 sigma_p)
       (p = 2 for speed, p = 4 for acceleration, sigma_p = sum k^p: the paper's
       simplification of Phi^T Phi), so g_k = 2 sigma_p r / k^p gives every harmonic
       the same initial convergence rate r = ``gamma_rate`` (1/s) in both models. A
       Gamma_0 that is the same for both models (e.g. g_k = g1 / k^2) leaves the first
       acceleration harmonic, 1/979 of Phi_a's energy for M = 5, converging at ~0.05/s.
       ``gamma0`` = (g1, ..., gM) sets the paper's form directly for both models.
    3. omega_r = omega_m - omega_m phi^T D theta'                       (eq. 15)
       alpha_r = alpha_m - [alpha_m phi^T D - omega_m^2 psi^T D^2] theta''  (eq. 16)
       using the parameters identified from the *previous* events (a-priori), as in
       the continuous-time scheme where the output uses theta(t), not the update it
       is about to cause.

    ``harmonics`` M defaults to ceil(N / n) + 1 (paper sec. IV: 5 for N = 60, n = 15).
    The correction adds no filter to the output path: ``Estimate.t`` is the newest
    event, as for ``tsa``. Convergence takes a few seconds (the paper's Fig. 6).

    TSA window (``span_edges``, default "auto" = round(1.25 N) edges). Models (7)-(10)
    have *constant* coefficients only if the TSA responds to the 2 pi-periodic angle
    error f(theta) the same way at every speed, which holds in the paper because its
    n-event window is n teeth. An n-event window over ENC frames is n frames: its
    angle grows with speed (76 edges at 107 rad/s, 48 at 67 rad/s on 60 ppr) and so do
    the coefficients, which the RLS (memory 1/beta = 10 s) cannot follow. Measured on
    the time-varying benchmark: with n = 15 events tsa-nrls improves tsa only 1.7x in
    speed, with the angular window 4.1x. 1.25 rev is about what 15 events cover at the
    paper's 1020 rpm, so at that speed tsa-nrls fits the same data as ``tsa``; windows
    much shorter (1 rev: 3.5x) or capped in events (20: 3.0x) lose the property and
    much longer ones smooth the speed changes. ``span_edges=None`` gives the literal
    n-event window. Below ~50 rad/s (60 ppr) the ``max_events`` cap (2n) shortens the
    window again, so the correction degrades at low speed (it is small there anyway:
    the disturbance scales with omega).

    Known limitations. (a) Stage 1 assumes the true motion is slow next to the wheel
    harmonics: a first-order high-pass turns a speed ramp into an offset alpha / w_c
    (16 rad/s at -100 rad/s^2 and 1 Hz) in zeta, and a little of it leaks into the
    identified coefficients: +0.13 rad/s RMS on an ideal wheel braking at -100 rad/s^2
    after convergence, ~0.6 rad/s during an unconverged start. (b) The tooth angle comes
    from the edge count, which also increases when the wheel turns backwards: after a
    reversal the learned correction is misplaced until relearned.
    """

    name = "tsa-nrls"

    def __init__(self, ppr: int = 48, n: int = 15, order: int = 2, harmonics: int | None = None,
                 hp_cutoff_hz: float = 1.0, kappa: float = 1.0, beta: float = 0.1, gamma_rate: float = 5.0,
                 gamma0=None, span_edges: int | str | None = "auto", max_events: int | None = None):
        self.harmonics = int(harmonics) if harmonics is not None else math.ceil(ppr / n) + 1
        if self.harmonics < 1:
            raise ValueError(f"harmonics must be >= 1, got {harmonics!r}")
        if not (hp_cutoff_hz > 0 and kappa > 0 and beta >= 0 and gamma_rate > 0):
            raise ValueError("need hp_cutoff_hz > 0, kappa > 0, beta >= 0, gamma_rate > 0")
        if gamma0 is not None:
            gamma0 = tuple(float(g) for g in gamma0)
            if len(gamma0) != self.harmonics or min(gamma0) <= 0:
                raise ValueError(f"gamma0 must be {self.harmonics} positive values, got {gamma0!r}")
        self.hp_cutoff_hz, self.kappa, self.beta = float(hp_cutoff_hz), float(kappa), float(beta)
        self.gamma_rate, self.gamma0 = float(gamma_rate), gamma0
        super().__init__(ppr, n, order, _resolve_span(span_edges, ppr), max_events)

    def reset(self) -> None:
        super().reset()
        self._core = _NRLSCore(self.ppr, self.harmonics, self.hp_cutoff_hz, self.kappa, self.beta,
                               self.gamma_rate, self.gamma0)

    @property
    def parameters(self) -> tuple[np.ndarray, np.ndarray]:
        """Current estimates of theta' (speed model 9) and theta'' (acceleration model 10)."""
        return self._core.rls_w.theta.copy(), self._core.rls_a.theta.copy()

    def update(self, edge_count: int, last_edge_time: float, frame_time: float) -> Estimate | None:
        m = self._measure(edge_count, last_edge_time)
        if m is None:
            return self._hold()
        t = float(self._t[-1])
        w, a = self._core.step(int(self._c[-1]), t, m[0], m[1])
        self._last = Estimate(t, w, a, source="encoder")
        return self._last

    @classmethod
    def batch(cls, edge_count, last_edge_time, frame_time, ppr: int = 48, n: int = 15, order: int = 2,
              harmonics: int | None = None, hp_cutoff_hz: float = 1.0, kappa: float = 1.0, beta: float = 0.1,
              gamma_rate: float = 5.0, gamma0=None, span_edges: int | str | None = "auto",
              max_events: int | None = None):
        # TSA vectorised; the RLS is recursive by nature, so stages 1-3 run as a loop
        # over events (the same code as the streaming path).
        est = cls(ppr, n, order, harmonics, hp_cutoff_hz, kappa, beta, gamma_rate, gamma0, span_edges, max_events)
        idx, te, ce, omega, alpha = cls._batch_tsa(edge_count, last_edge_time, ppr, n, order,
                                                   _resolve_span(span_edges, ppr), max_events)
        core = est._core
        w = np.empty(len(omega))
        a = np.empty(len(omega))
        for j, (c, t, wm, am) in enumerate(zip(ce.tolist(), te.tolist(), omega.tolist(), alpha.tolist())):
            w[j], a[j] = core.step(c, t, wm, am)
        return _frames_output(len(edge_count), idx, te, w, a)


class _NRLSCore:
    """Stages 1-3 of Fig. 4 for both signals, one call per event."""

    def __init__(self, ppr, harmonics, hp_cutoff_hz, kappa, beta, gamma_rate, gamma0=None):
        self.ppr, self.harmonics = ppr, harmonics
        k = np.arange(1, harmonics + 1, dtype=float)
        if gamma0 is not None:
            gw = ga = np.repeat(np.asarray(gamma0, float), 2)
        else:
            gw = np.repeat(2.0 * np.sum(k ** 2) * gamma_rate / k ** 2, 2)
            ga = np.repeat(2.0 * np.sum(k ** 4) * gamma_rate / k ** 4, 2)
        self.rls_w = _NRLS(gw, kappa, beta)
        self.rls_a = _NRLS(ga.copy(), kappa, beta)
        self.hp_w, self.hp_a = _HighPass(hp_cutoff_hz), _HighPass(hp_cutoff_hz)
        self.t_prev = None

    def step(self, count: int, t: float, omega_m: float, alpha_m: float) -> tuple[float, float]:
        theta_m = TWO_PI * (count % self.ppr) / self.ppr          # tooth angle, exact from the count
        phi, psi, d = fourier_regressors(theta_m, self.harmonics)
        reg_w = d * phi * omega_m                                 # Phi for model (9)
        reg_a = d * phi * alpha_m - d * d * psi * (omega_m * omega_m)   # Phi for model (10)
        if self.t_prev is None:
            self.t_prev = t
            self.hp_w.step(omega_m, 0.0)
            if math.isfinite(alpha_m):
                self.hp_a.step(alpha_m, 0.0)
            return omega_m, alpha_m                              # theta_0 = 0: no correction yet
        dt = t - self.t_prev
        self.t_prev = t
        zw = self.hp_w.step(omega_m, dt)
        w = omega_m - self.rls_w.step(reg_w, zw, dt)              # eq. 15
        if math.isfinite(alpha_m):
            za = self.hp_a.step(alpha_m, dt)
            a = alpha_m - self.rls_a.step(reg_a, za, dt)          # eq. 16
        else:
            a = alpha_m
        return w, a


# ----------------------------------------------------------------------------- notch baseline
def notch_coefficients(w0: float, damping: float) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """Second-order digital notch at ``w0`` rad/sample, the design of ``scipy.signal.iirnotch``.

    Analogue prototype (s^2 + W0^2) / (s^2 + 2 xi W0 s + W0^2), i.e. Q = 1 / (2 xi), mapped
    by the bilinear transform with the notch frequency and -3 dB bandwidth prewarped
    (iirnotch's formula: beta = tan(bw / 2), bw = w0 / Q). Written out so that it can be
    re-designed at every event without scipy's per-call overhead; equal to
    ``iirnotch(w0 / pi, Q)`` (tested).
    """
    bw = w0 * 2.0 * damping
    g = 1.0 / (1.0 + math.tan(0.5 * bw))
    c = math.cos(w0)
    return (g, -2.0 * g * c, g), (1.0, -2.0 * g * c, 2.0 * g - 1.0)


def notch_dc_delay(b, a) -> float:
    """Group delay at DC of b(z)/a(z), in samples: sum k b_k / sum b_k - sum k a_k / sum a_k."""
    return (b[1] + 2 * b[2]) / (b[0] + b[1] + b[2]) - (a[1] + 2 * a[2]) / (a[0] + a[1] + a[2])


class _TrackingNotch:
    """The notch as y = x - d, d = BP(x) = (1 - g)(1 - z^-2) / (1 - 2 g c z^-1 + (2 g - 1) z^-2) x.

    Algebraically the same transfer function as ``notch_coefficients`` (b(z) / a(z) = 1 - BP),
    but the state is the removed band-pass component d and input differences, neither of
    which contains the DC level of the signal. In a direct form the state is ~ the DC level
    (107 rad/s), and re-designing the coefficients at every event then injects
    (coefficient change) x (DC level) into the output; here it only scales the ripple.
    """

    __slots__ = ("x1", "x2", "d1", "d2")

    def __init__(self):
        self.x1 = None

    def step(self, x: float, g: float, c: float) -> float:
        if self.x1 is None:
            self.x1 = self.x2 = x            # as if constant so far: nothing to remove
            self.d1 = self.d2 = 0.0
        d = (1.0 - g) * (x - self.x2) + 2.0 * g * c * self.d1 - (2.0 * g - 1.0) * self.d2
        self.x2, self.x1 = self.x1, x
        self.d2, self.d1 = self.d1, d
        return x - d


class TSANotch(TSA):
    """Notch-filter baseline (``notch``): TSA speed and acceleration through a notch at the wheel frequency.

    The baseline Aguado-Rojas et al. 2020 compare against (sec. VI, refs. [13], [15]):
    notch at the once-per-revolution frequency, damping xi = 0.5. The revolution
    angular frequency in rad/s *is* the wheel speed, so the notch tracks W0 = omega_m
    (the TSA speed of the event; its 1/rev ripple of < 1 % barely moves the notch).
    Design: ``scipy.signal.iirnotch`` with Q = 1 / (2 xi) at w0 = W0 dt rad/sample, re-
    designed at every event with that event's step dt (events are not equally spaced;
    a fixed-rate ``iirnotch`` would sit at the wrong frequency when they are not), in a
    transposed direct form II whose state carries over between designs. Above 0.9
    Nyquist (W0 dt > 0.9 pi, > 565 rad/s at 5 ms) the notch is bypassed.

    Delay: a notch has unit gain and a group delay of 2 xi / W0 at low frequency
    (9.4 ms at 1020 rpm, 15 ms at 66 rad/s), so everything slower than the wheel
    frequency -- ramps in speed, acceleration steps -- comes out that much late. Each
    output declares it: ``Estimate.t = t_k - tau_g(0)`` with tau_g(0) the exact DC group
    delay of the digital filter in use, and ``nominal_delay_s`` reports the latest one.
    """

    name = "notch"

    def __init__(self, ppr: int = 48, n: int = 15, order: int = 2, damping: float = 0.5,
                 span_edges: int | None = None, max_events: int | None = None):
        if not 0 < damping < 1:
            raise ValueError(f"damping must be in (0, 1), got {damping!r}")
        self.damping = float(damping)
        super().__init__(ppr, n, order, span_edges, max_events)

    @property
    def nominal_delay_s(self) -> float:
        return self._core.delay

    def reset(self) -> None:
        super().reset()
        self._core = _NotchCore(self.damping)

    def update(self, edge_count: int, last_edge_time: float, frame_time: float) -> Estimate | None:
        m = self._measure(edge_count, last_edge_time)
        if m is None:
            return self._hold()
        t = float(self._t[-1])
        w, a, delay = self._core.step(t, m[0], m[1])
        self._last = Estimate(t - delay, w, a, source="encoder")
        return self._last

    @classmethod
    def batch(cls, edge_count, last_edge_time, frame_time, ppr: int = 48, n: int = 15, order: int = 2,
              damping: float = 0.5, span_edges: int | None = None, max_events: int | None = None):
        # TSA vectorised; the time-varying IIR is a loop over events (the streaming code).
        core = cls(ppr, n, order, damping, span_edges, max_events)._core
        idx, te, _, omega, alpha = cls._batch_tsa(edge_count, last_edge_time, ppr, n, order, span_edges,
                                                  max_events)
        w = np.empty(len(omega))
        a = np.empty(len(omega))
        t = np.empty(len(omega))
        for j, (tk, wm, am) in enumerate(zip(te.tolist(), omega.tolist(), alpha.tolist())):
            w[j], a[j], d = core.step(tk, wm, am)
            t[j] = tk - d
        return _frames_output(len(edge_count), idx, t, w, a)


class _NotchCore:
    def __init__(self, damping):
        self.damping = damping
        self.nw, self.na = _TrackingNotch(), _TrackingNotch()
        self.t_prev = None
        self.dt = None
        self.delay = 0.0

    def step(self, t: float, omega_m: float, alpha_m: float) -> tuple[float, float, float]:
        if self.t_prev is not None:
            self.dt = t - self.t_prev
        self.t_prev = t
        if self.dt is None:
            return omega_m, alpha_m, 0.0            # no step yet: nothing to design with
        w0 = abs(omega_m) * self.dt
        if not 0.0 < w0 < 0.9 * math.pi:
            self.nw.x1 = self.na.x1 = None          # bypass; restart without transient later
            self.delay = 0.0
            return omega_m, alpha_m, 0.0
        b, a = notch_coefficients(w0, self.damping)
        self.delay = notch_dc_delay(b, a) * self.dt
        g, c = b[0], math.cos(w0)
        w = self.nw.step(omega_m, g, c)
        acc = self.na.step(alpha_m, g, c) if math.isfinite(alpha_m) else alpha_m
        return w, acc, self.delay
