"""Dual phase-locked loop (``pll``): the closed-loop baseline of Alcazar Vargas et al. 2021, Fig. 8.

The paper gives the structure in words and the gains (section 3.1): "a first loop to
determine angular velocity and position and a second loop, with a similar structure,
to determine angular acceleration. This second loop includes a first-order low-pass
filter with time constant tau"; Kp1 = 60, Ki1 = 0.1, Kp2 = 400, Ki2 = 0.1, tau = 5 ms,
"the contribution of the integral part of the PI is almost negligible". Fig. 8 itself
is not in our copy, so the structure below is a reconstruction (the usual
resolver-to-digital tracking loop, refs. [38-41] of the paper), documented here.

Loop 1 (angle and speed), electrical angle theta, estimate th:

    eps   = y cos(th) - x sin(th)              phase detector = A sin(theta - th), in V
    w     = Kp1 eps + Ki1 integral(eps)        PI -> speed estimate (rad/s electrical)
    th'   = w                                  integrator -> angle estimate

Loop 2 (acceleration), same structure on the speed, with the low-pass *inside* the
loop between the PI and the integrator ("this second loop includes"):

    e2    = w - w2
    u     = Kp2 e2 + Ki2 integral(e2)          PI
    a     = u / (1 + tau s)                    first-order low-pass -> acceleration estimate
    w2'   = a                                  integrator

Interpretation choices (each changes the numbers, so each is a parameter):

* The phase detector is *not* normalised by the amplitude (``normalize=False``), as
  in an analogue tracking converter: the loop gain is Kp1 A = 270 1/s at the ICD's
  4.5 V, i.e. a 3.7 ms time constant, which matches the paper's remark that the PLL
  and the 5 ms S-G method have similar delays (normalised, Kp1 = 60 would mean a
  17 ms lag). Consequence, typical of PLL converters: bandwidth and delay scale with
  the signal amplitude. ``amplitude`` (V) is only used to *declare* the delay.
* Integrators are forward Euler at the sample rate (th_{k+1} = th_k + dt w_k; the
  PI's integral uses the samples before k); the low-pass is the exact
  zero-order-hold discretisation a_k = b a_{k-1} + (1 - b) u_k, b = exp(-dt/tau),
  and w2 integrates the new a_k (semi-implicit: one sample less loop latency).
* Outputs at sample k: speed w_k / P and acceleration a_k / P (mechanical). The
  angle estimate starts at atan2 of the first sample and the speeds at 0; the first
  ``warmup_samples`` (until the linearised loops' fast modes have decayed to 1 %)
  return None.

Chosen delays (``delay_parameters``): the speed's delay sets Kp1 (its bandwidth), the
acceleration's sets Kp2 (loop 2's bandwidth, tau kept), each found by root-finding on the
linearised delays below; the integral gains stay the paper's.

Delays: loop 1 makes w a low-pass-filtered derivative, lagging the true speed by
about 1/(Kp1 A) - dt/2 = 3.2 ms; loop 2 adds about 1/Kp2 minus a discretisation
sample, so the acceleration lags by about 5 ms. ``delay_s`` (speed, used for
``Estimate.t``) and ``accel_delay_s`` are computed from the linearised discrete loops
as the group delay at ``delay_freq`` (2 Hz, braking dynamics) relative to an ideal
differentiator; the benchmark measures both on the simulator's ramps.
"""
from __future__ import annotations

import cmath
import math

import numpy as np

from ..engine._jit import njit_noalloc as njit
from .kinds import EST_ACCEL, EST_RADIUS, EST_SPEED, EST_STALE, EST_T, K_PLL
from .base import ms
from .phase import remainder_2pi
from .sincos_wrapper import KernelSinCos, check_rate_and_periods


def _loop_matrices(kp1, ki1, kp2, ki2, tau, dt, g):
    beta = math.exp(-dt / tau)
    a1 = np.array([[1.0 - dt * kp1 * g, dt * ki1], [-dt * g, 1.0]])            # [th, I1]
    c = 1.0 - beta
    a2 = np.array([[1.0 - dt * c * kp2, dt * beta, dt * c * ki2],             # [w2, a, I2]
                   [-c * kp2, beta, c * ki2],
                   [-dt, 0.0, 1.0]])
    return a1, a2


def pll_delays(kp1, ki1, kp2, ki2, tau, dt, g, freq=2.0) -> tuple[float, float]:
    """(speed delay, acceleration delay) in s of the linearised discrete dual PLL at ``freq`` Hz."""
    w = 2.0 * math.pi * freq
    zi = cmath.exp(-1j * w * dt)
    integ = dt * zi / (1.0 - zi)                 # x_{k+1} = x_k + dt u_k
    c1 = kp1 + ki1 * integ
    h1 = c1 * g / (1.0 + c1 * g * integ)         # speed estimate / angle
    beta = math.exp(-dt / tau)
    f = (1.0 - beta) / (1.0 - beta * zi)         # a_k = b a_{k-1} + (1 - b) u_k
    c2 = kp2 + ki2 * integ
    h2 = f * c2 / (1.0 + f * c2 * integ)         # accel estimate / speed estimate
    d_speed = -cmath.phase(h1 / (1j * w)) / w
    d_accel = -cmath.phase(h1 * h2 / (1j * w) ** 2) / w
    return d_speed, d_accel


# f: parameters, then the loop state and the newest output
PLL_KP1, PLL_KI1, PLL_KP2, PLL_KI2 = 0, 1, 2, 3
PLL_DT = 4
PLL_BETA = 5           # exp(-dt / tau), the low-pass of loop 2
PLL_NORMALIZE = 6      # 1.0: phase detector divided by the radius
PLL_PERIODS = 7
PLL_DELAY_S = 8        # s, declared speed delay (Estimate.t = t - delay_s)
PLL_TH, PLL_I1, PLL_W2, PLL_A, PLL_I2 = 9, 10, 11, 12, 13     # loop state
PLL_OUT_T, PLL_OUT_W, PLL_OUT_R = 14, 15, 16                  # newest output (t - delay, w, radius)
PLL_F = 17
# i:
PLL_N = 0              # samples since reset
PLL_WARMUP = 1         # samples before the first estimate
PLL_I = 2


def build_pll(sample_rate: float = 1000.0, periods: int = 1, kp1: float = 60.0, ki1: float = 0.1,
              kp2: float = 400.0, ki2: float = 0.1, tau: float = 0.005, amplitude: float = 4.5,
              normalize: bool = False, delay_freq: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """State arrays of ``pll`` (parameters as ``DualPLL``), reset; raises ValueError for unstable gains."""
    sample_rate, periods = check_rate_and_periods(sample_rate, periods)
    if tau <= 0 or amplitude <= 0:
        raise ValueError(f"tau and amplitude must be > 0, got tau={tau!r}, amplitude={amplitude!r}")
    dt = 1.0 / float(sample_rate)
    kp1, ki1, kp2, ki2, tau = map(float, (kp1, ki1, kp2, ki2, tau))
    g = 1.0 if normalize else float(amplitude)
    a1, a2 = _loop_matrices(kp1, ki1, kp2, ki2, tau, dt, g)
    poles = np.concatenate([np.linalg.eigvals(a1), np.linalg.eigvals(a2)])
    if np.max(np.abs(poles)) >= 1.0:
        raise ValueError(f"the discretised loops are unstable with these gains at {sample_rate} Hz "
                         f"(largest pole modulus {np.max(np.abs(poles)):.3f})")
    # Warm-up: the fast modes down to 1 %; the integral modes (|pole| within 1e-3 of 1) carry the
    # "almost negligible" integral terms and would take seconds.
    fast = np.abs(poles)[np.abs(poles) < 0.999]
    warmup = int(math.ceil(math.log(0.01) / math.log(float(fast.max())))) if len(fast) else 1
    f = np.zeros(PLL_F)
    i = np.zeros(PLL_I, dtype=np.int64)
    f[PLL_KP1], f[PLL_KI1], f[PLL_KP2], f[PLL_KI2] = kp1, ki1, kp2, ki2
    f[PLL_DT] = dt
    f[PLL_BETA] = math.exp(-dt / tau)
    f[PLL_NORMALIZE] = 1.0 if normalize else 0.0
    f[PLL_PERIODS] = int(periods)
    f[PLL_DELAY_S] = pll_delays(kp1, ki1, kp2, ki2, tau, dt, g, delay_freq)[0]
    i[PLL_WARMUP] = warmup
    reset_pll(f, i)
    return f, i


@njit
def reset_pll(f, i):
    f[PLL_TH:PLL_F] = 0.0
    i[PLL_N] = 0


@njit
def push_pll(f, i, t, sin, cos):
    """One step of both loops (module docstring: forward-Euler integrators, ZOH low-pass)."""
    r = math.sqrt(cos * cos + sin * sin)
    if i[PLL_N] == 0:
        f[PLL_TH] = math.atan2(sin, cos) if r > 0 else 0.0
    th = f[PLL_TH]
    eps = sin * math.cos(th) - cos * math.sin(th)       # A sin(theta - th)
    if f[PLL_NORMALIZE] != 0.0:
        eps = eps / r if r > 0 else 0.0
    dt = f[PLL_DT]
    w = f[PLL_KP1] * eps + f[PLL_KI1] * f[PLL_I1]
    e2 = w - f[PLL_W2]
    u = f[PLL_KP2] * e2 + f[PLL_KI2] * f[PLL_I2]
    f[PLL_I1] += dt * eps
    f[PLL_TH] = remainder_2pi(th + dt * w)    # periodic state: keep it bounded
    f[PLL_I2] += dt * e2
    beta = f[PLL_BETA]
    f[PLL_A] = beta * f[PLL_A] + (1.0 - beta) * u
    f[PLL_W2] += dt * f[PLL_A]
    i[PLL_N] += 1
    f[PLL_OUT_T] = t - f[PLL_DELAY_S]
    f[PLL_OUT_W] = w
    f[PLL_OUT_R] = r


@njit
def estimate_pll(f, i, out):
    """Speed w / P and acceleration a / P of the newest step; False during the warm-up."""
    if i[PLL_N] < i[PLL_WARMUP]:
        return False
    p = f[PLL_PERIODS]
    out[EST_T] = f[PLL_OUT_T]
    out[EST_SPEED] = f[PLL_OUT_W] / p
    out[EST_ACCEL] = f[PLL_A] / p
    out[EST_RADIUS] = f[PLL_OUT_R]
    out[EST_STALE] = 0.0
    return True


class DualPLL(KernelSinCos):
    """Dual PLL of the paper's Fig. 8 with its published gains (``pll``): a wrapper of ``*_pll``."""

    name = "pll"
    kind = K_PLL
    _push_kernel = staticmethod(push_pll)
    _estimate_kernel = staticmethod(estimate_pll)
    _reset_kernel = staticmethod(reset_pll)

    def __init__(self, sample_rate: float = 1000.0, periods: int = 1, kp1: float = 60.0, ki1: float = 0.1,
                 kp2: float = 400.0, ki2: float = 0.1, tau: float = 0.005, amplitude: float = 4.5,
                 normalize: bool = False, delay_freq: float = 2.0):
        super().__init__(sample_rate, periods)
        self._adopt(*build_pll(sample_rate, periods, kp1, ki1, kp2, ki2, tau, amplitude, normalize, delay_freq))
        self.kp1, self.ki1, self.kp2, self.ki2, self.tau = map(float, (kp1, ki1, kp2, ki2, tau))
        self.amplitude = float(amplitude)
        self.normalize = bool(normalize)
        self.beta = float(self._f[PLL_BETA])
        self._warmup = int(self._i[PLL_WARMUP])
        g = 1.0 if self.normalize else self.amplitude
        self.delay_s, self.accel_delay_s = pll_delays(self.kp1, self.ki1, self.kp2, self.ki2, self.tau, self.dt,
                                                      g, delay_freq)

    @property
    def warmup_samples(self) -> int:
        return self._warmup

    #: gain ranges searched by ``delay_parameters`` (loop 1 is unstable above Kp1 A dt = 2)
    KP1_RANGE = (3.0, 400.0)
    KP2_RANGE = (20.0, 3000.0)

    @classmethod
    def delay_parameters(cls, delay, accel_delay, sample_rate: float = 1000.0, amplitude: float = 4.5) -> dict:
        """Kp1 for the speed's ``delay`` and Kp2 for ``accel_delay`` (module docstring), at the declared
        amplitude; ValueError with the range these gains give."""
        from scipy.optimize import brentq   # here: only a chosen PLL delay needs it
        dt = 1.0 / float(sample_rate)
        base = dict(kp1=60.0, ki1=0.1, kp2=400.0, ki2=0.1, tau=0.005)

        def delays(**kw):
            p = dict(base, **kw)
            return pll_delays(p["kp1"], p["ki1"], p["kp2"], p["ki2"], p["tau"], dt, float(amplitude))

        params = {}
        if delay is not None:
            lo, hi = (delays(kp1=k)[0] for k in cls.KP1_RANGE[::-1])
            if not lo <= delay <= hi:
                raise ValueError(f"estimator {cls.name}: delay = {ms(delay)} cannot be given; it gives "
                                 f"{ms(round(lo, 6))} to {ms(round(hi, 4))} (Kp1 {cls.KP1_RANGE[1]:g} to "
                                 f"{cls.KP1_RANGE[0]:g} at {amplitude:g} V)")
            params["kp1"] = base["kp1"] = brentq(lambda k: delays(kp1=k)[0] - delay, *cls.KP1_RANGE, xtol=1e-9)
        if accel_delay is not None:
            lo, hi = (delays(kp2=k)[1] for k in cls.KP2_RANGE[::-1])
            if not lo <= accel_delay <= hi:
                raise ValueError(f"estimator {cls.name}: accel-delay = {ms(accel_delay)} cannot be given with "
                                 f"a speed delay of {ms(round(delays()[0], 6))}; it gives {ms(round(lo, 5))} "
                                 f"to {ms(round(hi, 4))} (Kp2 {cls.KP2_RANGE[1]:g} to {cls.KP2_RANGE[0]:g})")
            params["kp2"] = brentq(lambda k: delays(kp2=k)[1] - accel_delay, *cls.KP2_RANGE, xtol=1e-9)
        return params
