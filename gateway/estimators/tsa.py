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

Estimators (njit kernels over two state arrays, docs/engine.md; ``batch`` is the
driver loop ``dispatch_encoder.encoder_batch`` over the same kernels)
--------------------------------------------------------------------------------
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

from .base import no_choosable_delay
from .kinds import K_NOTCH, K_TSA, K_TSA_NRLS
from .tonewheel import KernelEncoder, _check_ppr, _fresh, _held, njit

TWO_PI = 2.0 * math.pi
#: tsa-nrls's default TSA window, in revolutions (see ``TSANRLS``)
NRLS_SPAN_REVS = 1.25


def _resolve_span(span_edges, ppr):
    return max(1, round(NRLS_SPAN_REVS * ppr)) if span_edges == "auto" else span_edges


def _window_params(n, order, span_edges, max_events):
    if isinstance(order, bool) or int(order) != order or order < 1:
        raise ValueError(f"order must be an integer >= 1, got {order!r}")
    if isinstance(n, bool) or int(n) != n or n <= order:
        raise ValueError(f"n must be an integer > order ({order}), got {n!r}")
    if span_edges is None:
        return int(n), int(order), None, int(n)
    if isinstance(span_edges, bool) or int(span_edges) != span_edges or span_edges < 1:
        raise ValueError(f"span_edges must be an integer >= 1, got {span_edges!r}")
    cap = 2 * int(n) if max_events is None else int(max_events)
    if cap < order + 2:
        raise ValueError(f"max_events must be >= order + 2, got {max_events!r}")
    return int(n), int(order), int(span_edges), cap


# ----------------------------------------------------------------------------- state layout
# One layout for tsa, tsa-nrls and notch: fixed i and f slots, then buffers located by offsets in i.
(I_PPR, I_ORDER, I_SPAN, I_CAP, I_HAVE_PREV, I_PREV_COUNT, I_EVENTS, I_HAVE_LAST, I_HARM,
 I_NR_STARTED, I_HPW_ON, I_HPA_ON, I_NO_HAVE_TPREV, I_NO_HAVE_DT, I_NW_ON, I_NA_ON,
 I_TBUF, I_SCRATCH, I_THW, I_GAW, I_THA, I_GAA, I_G0W, I_G0A, I_REG) = range(25)
I_HEADER = 25           # i[I_HEADER : I_HEADER + cap]: edge counts of the buffered events, oldest first
(F_LAST_T, F_LAST_SPEED, F_LAST_ACCEL, F_WC, F_KAPPA, F_BETA, F_BOUND_W, F_BOUND_A,
 F_HPW_X, F_HPW_Y, F_HPA_X, F_HPA_Y, F_NR_TPREV,
 F_DAMPING, F_NO_TPREV, F_NO_DT, F_DELAY,
 F_NW_X1, F_NW_X2, F_NW_D1, F_NW_D2, F_NA_X1, F_NA_X2, F_NA_D1, F_NA_D2) = range(25)
F_HEADER = 25
# regressor scratch of tsa-nrls (each 2M long, from i[I_REG]): phi, psi, D, Phi_w, Phi_a, Gamma Phi
R_PHI, R_PSI, R_D, R_REGW, R_REGA, R_GPHI = range(6)


def _layout(ppr, order, span, cap, harmonics=0):
    """Allocate f and i for a window of ``cap`` events (and 2 ``harmonics`` NRLS parameters per model)."""
    q = 2 * harmonics
    m1 = order + 1
    sizes = [(I_TBUF, cap), (I_SCRATCH, m1 * m1 + 2 * m1), (I_THW, q), (I_GAW, q * q), (I_THA, q),
             (I_GAA, q * q), (I_G0W, q), (I_G0A, q), (I_REG, 6 * q)]
    i = np.zeros(I_HEADER + cap, dtype=np.int64)
    n_f = F_HEADER
    for slot, size in sizes:
        i[slot] = n_f
        n_f += size
    f = np.zeros(n_f)
    i[I_PPR], i[I_ORDER], i[I_SPAN], i[I_CAP], i[I_HARM] = ppr, order, -1 if span is None else span, cap, harmonics
    return f, i


# ----------------------------------------------------------------------------- events and TSA (eqs. 1-4)
@njit
def _reset_window(f, i):
    i[I_HAVE_PREV] = 0
    i[I_PREV_COUNT] = 0
    i[I_EVENTS] = 0
    i[I_HAVE_LAST] = 0
    cap = i[I_CAP]
    for j in range(cap):
        f[i[I_TBUF] + j] = 0.0
        i[I_HEADER + j] = 0
    f[F_LAST_T] = math.nan
    f[F_LAST_SPEED] = math.nan
    f[F_LAST_ACCEL] = math.nan


@njit
def _push(f, i, edge_count, last_edge_time):
    """Record the frame; True when it is a new event (its count increased; the first frame after a reset
    only gives the reference count)."""
    if not i[I_HAVE_PREV]:
        i[I_HAVE_PREV] = 1
        i[I_PREV_COUNT] = edge_count
        return False
    prev = i[I_PREV_COUNT]
    i[I_PREV_COUNT] = edge_count
    if edge_count <= prev:
        return False
    cap, tb = i[I_CAP], i[I_TBUF]
    for j in range(cap - 1):
        f[tb + j] = f[tb + j + 1]
        i[I_HEADER + j] = i[I_HEADER + j + 1]
    f[tb + cap - 1] = last_edge_time
    i[I_HEADER + cap - 1] = edge_count
    i[I_EVENTS] += 1
    return True


@njit
def _window_start(i):
    """Buffer index of the oldest event in the current window, -1 while it is not yet full."""
    cap, k = i[I_CAP], i[I_EVENTS]
    if i[I_SPAN] < 0:
        return 0 if k >= cap else -1
    have = min(k, cap)
    base = cap - have
    target = i[I_HEADER + cap - 1] - i[I_SPAN]
    lo, hi = 0, have                           # first event inside the span: searchsorted(..., "left")
    while lo < hi:
        mid = (lo + hi) >> 1
        if i[I_HEADER + base + mid] < target:
            lo = mid + 1
        else:
            hi = mid
    start = lo
    if start == 0 and k < cap:
        return -1                              # the span reaches back before the first event
    start = min(start, have - i[I_ORDER] - 2)
    if start < 0:
        return -1
    return base + start


@njit
def _solve(f, a0, b0, m):
    """Solve A x = b in place (A row-major at f[a0:], b at f[b0:], x overwrites b) by Gaussian elimination
    with partial pivoting: m <= 5 here, no allocation per frame (np.linalg.solve copies and calls LAPACK,
    6x slower at 3x3). False when A is singular (fewer distinct event times than coefficients)."""
    for col in range(m):
        piv = col
        big = abs(f[a0 + col * m + col])
        for r in range(col + 1, m):
            v = abs(f[a0 + r * m + col])
            if v > big:
                big, piv = v, r
        if not big > 0.0:
            return False
        if piv != col:
            for c in range(m):
                f[a0 + col * m + c], f[a0 + piv * m + c] = f[a0 + piv * m + c], f[a0 + col * m + c]
            f[b0 + col], f[b0 + piv] = f[b0 + piv], f[b0 + col]
        for r in range(col + 1, m):
            fac = f[a0 + r * m + col] / f[a0 + col * m + col]
            for c in range(col, m):
                f[a0 + r * m + c] -= fac * f[a0 + col * m + c]
            f[b0 + r] -= fac * f[b0 + col]
    for r in range(m - 1, -1, -1):
        acc = f[b0 + r]
        for c in range(r + 1, m):
            acc -= f[a0 + r * m + c] * f[b0 + c]
        f[b0 + r] = acc / f[a0 + r * m + r]
    return True


@njit
def _tsa_fit(f, i, start):
    """Eqs. 1-4 over the buffered events start..cap-1: (ok, omega, alpha) of the least-squares polynomial
    at the newest event. Times relative to the newest event and scaled by the window span (u in [-1, 0]),
    angles relative to the newest event, so that the normal equations A^T A p = A^T y stay well
    conditioned whatever the clock value; the derivatives (3)-(4) at u = 0 are p_1 / s and 2 p_2 / s^2."""
    cap, tb, order = i[I_CAP], i[I_TBUF], i[I_ORDER]
    m = order + 1
    a0 = i[I_SCRATCH]
    b0 = a0 + m * m
    pw = b0 + m                                # powers of u of one event
    tk = f[tb + cap - 1]
    ck = i[I_HEADER + cap - 1]
    s = tk - f[tb + start]
    if not s > 0.0:
        return False, math.nan, math.nan
    for k in range(m * m + m):
        f[a0 + k] = 0.0
    rad_per_edge = TWO_PI / i[I_PPR]
    for j in range(start, cap):
        u = (f[tb + j] - tk) / s
        y = float(i[I_HEADER + j] - ck) * rad_per_edge
        v = 1.0
        for p in range(m):
            f[pw + p] = v
            v *= u
        for r in range(m):
            for c in range(m):
                f[a0 + r * m + c] += f[pw + r] * f[pw + c]
            f[b0 + r] += f[pw + r] * y
    if not _solve(f, a0, b0, m):
        return False, math.nan, math.nan
    omega = f[b0 + 1] / s
    alpha = 2.0 * f[b0 + 2] / (s * s) if order >= 2 else math.nan
    return True, omega, alpha


@njit
def _measure(f, i, edge_count, last_edge_time):
    """(ok, omega, alpha): the TSA at a new event with a full window; not ok when there is none."""
    if not _push(f, i, edge_count, last_edge_time):
        return False, math.nan, math.nan
    start = _window_start(i)
    if start < 0:
        return False, math.nan, math.nan
    return _tsa_fit(f, i, start)


def build_tsa(ppr: int = 48, n: int = 15, order: int = 2, span_edges: int | None = None,
              max_events: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """State of ``tsa``, as after ``reset_tsa``."""
    _, order, span, cap = _window_params(n, order, span_edges, max_events)
    f, i = _layout(_check_ppr(ppr), order, span, cap)
    reset_tsa(f, i)
    return f, i


@njit
def reset_tsa(f, i):
    _reset_window(f, i)


@njit
def update_tsa(f, i, edge_count, last_edge_time, frame_time, out):
    """One ENC frame into tsa; a fresh value at each new event, the last one held (stale) otherwise."""
    ok, omega, alpha = _measure(f, i, edge_count, last_edge_time)
    if not ok:
        return _held(f, i, out, I_HAVE_LAST, F_LAST_T)   # no new event: stale
    return _fresh(f, i, out, I_HAVE_LAST, F_LAST_T, f[i[I_TBUF] + i[I_CAP] - 1], omega, alpha)


class TSA(KernelEncoder):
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
    kind = K_TSA
    _update_kernel = staticmethod(update_tsa)
    _reset_kernel = staticmethod(reset_tsa)

    def __init__(self, ppr: int = 48, n: int = 15, order: int = 2, span_edges: int | None = None,
                 max_events: int | None = None):
        super().__init__(ppr)
        self.n, self.order, self.span_edges, self._cap = _window_params(n, order, span_edges, max_events)
        self.max_events = self._cap if span_edges is not None else None
        self._adopt(*self._build())

    def _build(self):
        return build_tsa(self.ppr, self.n, self.order, self.span_edges, self.max_events)

    @property
    def nominal_delay_s(self) -> float:
        # The value describes the newest event itself (no filter delay); its age at
        # the frame is the time since the newest edge, speed-dependent.
        return 0.0

    @classmethod
    def delay_parameters(cls, delay, accel_delay, sample_rate: float = 1000.0) -> dict:
        return no_choosable_delay(cls.name, "its fit over the last edge times describes the newest edge (no "
                                  "filter delay; the age of that edge depends on the speed)", delay, accel_delay)


# ----------------------------------------------------------------------------- tsa-nrls, Fig. 4
@njit
def _high_pass(f, i, on, x_slot, y_slot, x, dt):
    """First-order high-pass s / (s + w_c), Fig. 4 stage 1, discretised per event (state: flag ``on``,
    f[x_slot], f[y_slot]).

    Events are not equally spaced (edge times jitter within the frame, frames without
    edges drop out), so each step uses its own dt in the Tustin (bilinear) form
    y_k = g y_{k-1} + h (x_k - x_{k-1}), g = (2 - w_c dt) / (2 + w_c dt), h = 2 / (2 + w_c dt):
    stable for any dt and with the analogue filter's small phase lead (3.4 deg at
    17 Hz for 1 Hz) at the revolution frequency. The state starts at the first input
    (output 0), so the DC level of the speed does not enter the identifier as a step.
    """
    if not i[on]:
        i[on] = 1
        f[x_slot], f[y_slot] = x, 0.0
        return 0.0
    d = 2.0 + f[F_WC] * dt
    f[y_slot] = (2.0 - f[F_WC] * dt) / d * f[y_slot] + 2.0 / d * (x - f[x_slot])
    f[x_slot] = x
    return f[y_slot]


@njit
def _trace(f, ga, q):
    """trace of the q x q matrix at f[ga:]; the bound is summed by this same function, so that
    trace(Gamma_0) == bound exactly and the first step forgets as intended."""
    acc = 0.0
    for a in range(q):
        acc += f[ga + a * q + a]
    return acc


@njit
def _nrls(f, i, th, ga, bound, reg, zeta, dt):
    """Normalised least squares with forgetting factor, eqs. 12-14 ([24] Ioannou & Sun, ch. 4), one event
    (theta at f[th:], Gamma at f[ga:], regressor Phi at f[reg:]); returns the a-priori prediction Phi^T theta.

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
    q = 2 * i[I_HARM]
    gphi = i[I_REG] + R_GPHI * q
    pred = 0.0
    pp = 0.0
    for a in range(q):
        pred += f[reg + a] * f[th + a]
        pp += f[reg + a] * f[reg + a]
    c = dt / (1.0 + f[F_KAPPA] * pp)
    if not _trace(f, ga, q) > bound:
        # forgetting only while trace(Gamma) is within its initial value (bounded gain)
        scale = math.exp(f[F_BETA] * dt)
        for a in range(q * q):
            f[ga + a] *= scale
    phig = 0.0
    for a in range(q):
        acc = 0.0
        for b in range(q):
            acc += f[ga + a * q + b] * f[reg + b]
        f[gphi + a] = acc
        phig += f[reg + a] * acc
    den = 1.0 + c * phig
    step = c * (pred - zeta) / den
    gain = c / den
    for a in range(q):
        f[th + a] -= step * f[gphi + a]
        for b in range(q):
            f[ga + a * q + b] -= gain * (f[gphi + a] * f[gphi + b])
    return pred


@njit
def _nrls_step(f, i, count, t, omega_m, alpha_m):
    """Stages 1-3 of Fig. 4 for both signals at one event: (omega_r, alpha_r), eqs. 15-16."""
    harm = i[I_HARM]
    q = 2 * harm
    r0 = i[I_REG]
    phi, psi, d, regw, rega = r0 + R_PHI * q, r0 + R_PSI * q, r0 + R_D * q, r0 + R_REGW * q, r0 + R_REGA * q
    ppr = i[I_PPR]
    theta_m = TWO_PI * (count % ppr) / ppr                   # tooth angle, exact from the count
    for j in range(harm):                                    # phi, psi and D of eqs. 9-10
        k = j + 1
        ck, sk = math.cos(k * theta_m), math.sin(k * theta_m)
        f[phi + 2 * j], f[phi + 2 * j + 1] = ck, -sk
        f[psi + 2 * j], f[psi + 2 * j + 1] = sk, ck
        f[d + 2 * j] = f[d + 2 * j + 1] = float(k)
    w2 = omega_m * omega_m
    for a in range(q):
        f[regw + a] = f[d + a] * f[phi + a] * omega_m                             # Phi for model (9)
        f[rega + a] = f[d + a] * f[phi + a] * alpha_m - f[d + a] * f[d + a] * f[psi + a] * w2   # model (10)
    finite_alpha = math.isfinite(alpha_m)
    if not i[I_NR_STARTED]:
        i[I_NR_STARTED] = 1
        f[F_NR_TPREV] = t
        _high_pass(f, i, I_HPW_ON, F_HPW_X, F_HPW_Y, omega_m, 0.0)
        if finite_alpha:
            _high_pass(f, i, I_HPA_ON, F_HPA_X, F_HPA_Y, alpha_m, 0.0)
        return omega_m, alpha_m                              # theta_0 = 0: no correction yet
    dt = t - f[F_NR_TPREV]
    f[F_NR_TPREV] = t
    zw = _high_pass(f, i, I_HPW_ON, F_HPW_X, F_HPW_Y, omega_m, dt)
    w = omega_m - _nrls(f, i, i[I_THW], i[I_GAW], f[F_BOUND_W], regw, zw, dt)        # eq. 15
    a = alpha_m
    if finite_alpha:
        za = _high_pass(f, i, I_HPA_ON, F_HPA_X, F_HPA_Y, alpha_m, dt)
        a = alpha_m - _nrls(f, i, i[I_THA], i[I_GAA], f[F_BOUND_A], rega, za, dt)     # eq. 16
    return w, a


def build_tsa_nrls(ppr: int = 48, n: int = 15, order: int = 2, harmonics: int | None = None,
                   hp_cutoff_hz: float = 1.0, kappa: float = 1.0, beta: float = 0.1, gamma_rate: float = 5.0,
                   gamma0=None, span_edges: int | str | None = "auto",
                   max_events: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """State of ``tsa-nrls``, as after ``reset_tsa_nrls`` (parameters: ``TSANRLS``)."""
    ppr = _check_ppr(ppr)
    harmonics = int(harmonics) if harmonics is not None else math.ceil(ppr / n) + 1
    if harmonics < 1:
        raise ValueError(f"harmonics must be >= 1, got {harmonics!r}")
    if not (hp_cutoff_hz > 0 and kappa > 0 and beta >= 0 and gamma_rate > 0):
        raise ValueError("need hp_cutoff_hz > 0, kappa > 0, beta >= 0, gamma_rate > 0")
    k = np.arange(1, harmonics + 1, dtype=float)
    if gamma0 is not None:
        g = np.asarray([float(x) for x in gamma0])
        if len(g) != harmonics or not np.all(g > 0):
            raise ValueError(f"gamma0 must be {harmonics} positive values, got {tuple(gamma0)!r}")
        gw = ga = np.repeat(g, 2)
    else:
        # every harmonic the same initial convergence rate in both models (see TSANRLS)
        gw = np.repeat(2.0 * np.sum(k ** 2) * gamma_rate / k ** 2, 2)
        ga = np.repeat(2.0 * np.sum(k ** 4) * gamma_rate / k ** 4, 2)
    _, order, span, cap = _window_params(n, order, _resolve_span(span_edges, ppr), max_events)
    f, i = _layout(ppr, order, span, cap, harmonics)
    q = 2 * harmonics
    f[i[I_G0W]:i[I_G0W] + q], f[i[I_G0A]:i[I_G0A] + q] = gw, ga
    f[F_WC], f[F_KAPPA], f[F_BETA] = TWO_PI * float(hp_cutoff_hz), float(kappa), float(beta)
    reset_tsa_nrls(f, i)
    # bounded gain: forgetting only while trace(Gamma) <= trace(Gamma_0)
    f[F_BOUND_W], f[F_BOUND_A] = _trace(f, i[I_GAW], q), _trace(f, i[I_GAA], q)
    return f, i


@njit
def reset_tsa_nrls(f, i):
    _reset_window(f, i)
    q = 2 * i[I_HARM]
    for th, ga, g0 in ((i[I_THW], i[I_GAW], i[I_G0W]), (i[I_THA], i[I_GAA], i[I_G0A])):
        for a in range(q):
            f[th + a] = 0.0                                  # theta_0 = 0 (paper sec. VI)
            for b in range(q):
                f[ga + a * q + b] = f[g0 + a] if a == b else 0.0
    i[I_NR_STARTED] = 0
    i[I_HPW_ON] = 0
    i[I_HPA_ON] = 0
    f[F_HPW_X] = f[F_HPW_Y] = f[F_HPA_X] = f[F_HPA_Y] = f[F_NR_TPREV] = 0.0


@njit
def update_tsa_nrls(f, i, edge_count, last_edge_time, frame_time, out):
    """One ENC frame into tsa-nrls: the TSA, then the identified disturbance removed (eqs. 15-16)."""
    ok, omega_m, alpha_m = _measure(f, i, edge_count, last_edge_time)
    if not ok:
        return _held(f, i, out, I_HAVE_LAST, F_LAST_T)   # no new event: stale
    newest = i[I_CAP] - 1
    t = f[i[I_TBUF] + newest]
    w, a = _nrls_step(f, i, i[I_HEADER + newest], t, omega_m, alpha_m)
    return _fresh(f, i, out, I_HAVE_LAST, F_LAST_T, t, w, a)


class TSANRLS(TSA):
    """Three-stage estimator (``tsa-nrls``) of Aguado-Rojas et al. 2020, Fig. 4, eqs. 9-16.

    Per event, from the TSA's omega_m, alpha_m and the tooth angle theta_m:

    1. zeta_w = HP(omega_m), zeta_a = HP(alpha_m): first-order high-pass, ``hp_cutoff_hz``
       (1 Hz, far below the revolution frequency: 17 Hz at 1020 rpm), which leaves the
       disturbance term of models (9)-(10) and removes the true speed / acceleration.
    2. NRLS (eqs. 12-14, discretisation in ``_nrls``) on zeta = Phi^T theta (eq. 11) with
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
    kind = K_TSA_NRLS
    _update_kernel = staticmethod(update_tsa_nrls)
    _reset_kernel = staticmethod(reset_tsa_nrls)

    def __init__(self, ppr: int = 48, n: int = 15, order: int = 2, harmonics: int | None = None,
                 hp_cutoff_hz: float = 1.0, kappa: float = 1.0, beta: float = 0.1, gamma_rate: float = 5.0,
                 gamma0=None, span_edges: int | str | None = "auto", max_events: int | None = None):
        self.harmonics = int(harmonics) if harmonics is not None else math.ceil(ppr / n) + 1
        self.hp_cutoff_hz, self.kappa, self.beta = float(hp_cutoff_hz), float(kappa), float(beta)
        self.gamma_rate = float(gamma_rate)
        self.gamma0 = tuple(float(g) for g in gamma0) if gamma0 is not None else None
        self._nrls_params = dict(harmonics=harmonics, hp_cutoff_hz=hp_cutoff_hz, kappa=kappa, beta=beta,
                                 gamma_rate=gamma_rate, gamma0=gamma0, span_edges=span_edges)
        super().__init__(ppr, n, order, _resolve_span(span_edges, ppr), max_events)

    def _build(self):
        return build_tsa_nrls(self.ppr, self.n, self.order, max_events=self.max_events, **self._nrls_params)

    @property
    def parameters(self) -> tuple[np.ndarray, np.ndarray]:
        """Current estimates of theta' (speed model 9) and theta'' (acceleration model 10)."""
        q = 2 * self.harmonics
        f, i = self._f, self._i
        return f[i[I_THW]:i[I_THW] + q].copy(), f[i[I_THA]:i[I_THA] + q].copy()


# ----------------------------------------------------------------------------- notch baseline
@njit
def notch_coefficients(w0, damping):
    """Second-order digital notch at ``w0`` rad/sample, the design of ``scipy.signal.iirnotch``.

    Analogue prototype (s^2 + W0^2) / (s^2 + 2 xi W0 s + W0^2), i.e. Q = 1 / (2 xi), mapped
    by the bilinear transform with the notch frequency and -3 dB bandwidth prewarped
    (iirnotch's formula: beta = tan(bw / 2), bw = w0 / Q). Written out so that it can be
    re-designed at every event inside the kernel; equal to ``iirnotch(w0 / pi, Q)`` (tested).
    """
    bw = w0 * 2.0 * damping
    g = 1.0 / (1.0 + math.tan(0.5 * bw))
    c = math.cos(w0)
    return (g, -2.0 * g * c, g), (1.0, -2.0 * g * c, 2.0 * g - 1.0)


@njit
def notch_dc_delay(b, a):
    """Group delay at DC of b(z)/a(z), in samples: sum k b_k / sum b_k - sum k a_k / sum a_k."""
    return (b[1] + 2 * b[2]) / (b[0] + b[1] + b[2]) - (a[1] + 2 * a[2]) / (a[0] + a[1] + a[2])


@njit
def _tracking_notch(f, i, on, s0, x, g, c):
    """The notch as y = x - d, d = BP(x) = (1 - g)(1 - z^-2) / (1 - 2 g c z^-1 + (2 g - 1) z^-2) x.

    Algebraically the same transfer function as ``notch_coefficients`` (b(z) / a(z) = 1 - BP),
    but the state (f[s0:s0+4] = x1, x2, d1, d2) is the removed band-pass component d and input
    differences, neither of which contains the DC level of the signal. In a direct form the state is
    ~ the DC level (107 rad/s), and re-designing the coefficients at every event then injects
    (coefficient change) x (DC level) into the output; here it only scales the ripple."""
    if not i[on]:
        i[on] = 1
        f[s0], f[s0 + 1] = x, x              # as if constant so far: nothing to remove
        f[s0 + 2], f[s0 + 3] = 0.0, 0.0
    d = (1.0 - g) * (x - f[s0 + 1]) + 2.0 * g * c * f[s0 + 2] - (2.0 * g - 1.0) * f[s0 + 3]
    f[s0 + 1], f[s0] = f[s0], x
    f[s0 + 3], f[s0 + 2] = f[s0 + 2], d
    return x - d


@njit
def _notch_step(f, i, t, omega_m, alpha_m):
    """The notch at W0 = omega_m on both signals at one event: (omega, alpha, declared delay s)."""
    if i[I_NO_HAVE_TPREV]:
        f[F_NO_DT] = t - f[F_NO_TPREV]
        i[I_NO_HAVE_DT] = 1
    f[F_NO_TPREV] = t
    i[I_NO_HAVE_TPREV] = 1
    if not i[I_NO_HAVE_DT]:
        return omega_m, alpha_m, 0.0                     # no step yet: nothing to design with
    dt = f[F_NO_DT]
    w0 = abs(omega_m) * dt
    if not 0.0 < w0 < 0.9 * math.pi:
        i[I_NW_ON] = 0                                   # bypass; restart without transient later
        i[I_NA_ON] = 0
        f[F_DELAY] = 0.0
        return omega_m, alpha_m, 0.0
    b, a = notch_coefficients(w0, f[F_DAMPING])
    f[F_DELAY] = notch_dc_delay(b, a) * dt
    g, c = b[0], math.cos(w0)
    w = _tracking_notch(f, i, I_NW_ON, F_NW_X1, omega_m, g, c)
    acc = _tracking_notch(f, i, I_NA_ON, F_NA_X1, alpha_m, g, c) if math.isfinite(alpha_m) else alpha_m
    return w, acc, f[F_DELAY]


def build_notch(ppr: int = 48, n: int = 15, order: int = 2, damping: float = 0.5, span_edges: int | None = None,
                max_events: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """State of ``notch``, as after ``reset_notch``."""
    if not 0 < damping < 1:
        raise ValueError(f"damping must be in (0, 1), got {damping!r}")
    _, order, span, cap = _window_params(n, order, span_edges, max_events)
    f, i = _layout(_check_ppr(ppr), order, span, cap)
    f[F_DAMPING] = float(damping)
    reset_notch(f, i)
    return f, i


@njit
def reset_notch(f, i):
    _reset_window(f, i)
    i[I_NO_HAVE_TPREV] = 0
    i[I_NO_HAVE_DT] = 0
    i[I_NW_ON] = 0
    i[I_NA_ON] = 0
    f[F_NO_TPREV] = f[F_NO_DT] = f[F_DELAY] = 0.0


@njit
def update_notch(f, i, edge_count, last_edge_time, frame_time, out):
    """One ENC frame into notch: the TSA through the tracking notch; ``t`` is the event minus the delay."""
    ok, omega_m, alpha_m = _measure(f, i, edge_count, last_edge_time)
    if not ok:
        return _held(f, i, out, I_HAVE_LAST, F_LAST_T)   # no new event: stale
    t = f[i[I_TBUF] + i[I_CAP] - 1]
    w, a, delay = _notch_step(f, i, t, omega_m, alpha_m)
    return _fresh(f, i, out, I_HAVE_LAST, F_LAST_T, t - delay, w, a)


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
    kind = K_NOTCH
    _update_kernel = staticmethod(update_notch)
    _reset_kernel = staticmethod(reset_notch)

    def __init__(self, ppr: int = 48, n: int = 15, order: int = 2, damping: float = 0.5,
                 span_edges: int | None = None, max_events: int | None = None):
        if not 0 < damping < 1:
            raise ValueError(f"damping must be in (0, 1), got {damping!r}")
        self.damping = float(damping)
        super().__init__(ppr, n, order, span_edges, max_events)

    def _build(self):
        return build_notch(self.ppr, self.n, self.order, self.damping, self.span_edges, self.max_events)

    @property
    def nominal_delay_s(self) -> float:
        return float(self._f[F_DELAY])

    @classmethod
    def delay_parameters(cls, delay, accel_delay, sample_rate: float = 1000.0) -> dict:
        return no_choosable_delay(cls.name, "the notch's delay is 2 damping / (revolution frequency), set by the "
                                  "wheel's speed (10-15 ms)", delay, accel_delay)
