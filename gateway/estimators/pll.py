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

from .base import Estimate, SinCosEstimator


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


class DualPLL(SinCosEstimator):
    """Dual PLL of the paper's Fig. 8 with its published gains (``pll``)."""

    name = "pll"

    def __init__(self, sample_rate: float = 1000.0, periods: int = 1, kp1: float = 60.0, ki1: float = 0.1,
                 kp2: float = 400.0, ki2: float = 0.1, tau: float = 0.005, amplitude: float = 4.5,
                 normalize: bool = False, delay_freq: float = 2.0):
        super().__init__(sample_rate, periods)
        if tau <= 0 or amplitude <= 0:
            raise ValueError(f"tau and amplitude must be > 0, got tau={tau!r}, amplitude={amplitude!r}")
        self.kp1, self.ki1, self.kp2, self.ki2, self.tau = map(float, (kp1, ki1, kp2, ki2, tau))
        self.amplitude = float(amplitude)
        self.normalize = bool(normalize)
        self.beta = math.exp(-self.dt / self.tau)
        g = 1.0 if self.normalize else self.amplitude
        a1, a2 = _loop_matrices(self.kp1, self.ki1, self.kp2, self.ki2, self.tau, self.dt, g)
        poles = np.concatenate([np.linalg.eigvals(a1), np.linalg.eigvals(a2)])
        if np.max(np.abs(poles)) >= 1.0:
            raise ValueError(f"the discretised loops are unstable with these gains at {sample_rate} Hz "
                             f"(largest pole modulus {np.max(np.abs(poles)):.3f})")
        # Warm-up: the fast modes down to 1 %; the integral modes (|pole| within 1e-3 of 1) carry the
        # "almost negligible" integral terms and would take seconds.
        fast = np.abs(poles)[np.abs(poles) < 0.999]
        self._warmup = int(math.ceil(math.log(0.01) / math.log(float(fast.max())))) if len(fast) else 1
        self.delay_s, self.accel_delay_s = pll_delays(self.kp1, self.ki1, self.kp2, self.ki2, self.tau, self.dt,
                                                      g, delay_freq)
        self.reset()

    @property
    def warmup_samples(self) -> int:
        return self._warmup

    def reset(self) -> None:
        self._th = 0.0
        self._i1 = 0.0
        self._w2 = 0.0
        self._a = 0.0
        self._i2 = 0.0
        self._n = 0

    def update(self, t: float, sin: float, cos: float) -> Estimate | None:
        r = math.hypot(cos, sin)
        if self._n == 0:
            self._th = math.atan2(sin, cos) if r > 0 else 0.0
        th = self._th
        eps = sin * math.cos(th) - cos * math.sin(th)
        if self.normalize:
            eps = eps / r if r > 0 else 0.0
        w = self.kp1 * eps + self.ki1 * self._i1
        e2 = w - self._w2
        u = self.kp2 * e2 + self.ki2 * self._i2
        self._i1 += self.dt * eps
        self._th = math.remainder(th + self.dt * w, 2.0 * math.pi)   # periodic state: keep it bounded
        self._i2 += self.dt * e2
        self._a = self.beta * self._a + (1.0 - self.beta) * u
        self._w2 += self.dt * self._a
        self._n += 1
        if self._n < self._warmup:
            return None
        return Estimate(t - self.delay_s, w / self.periods, self._a / self.periods, r)

    @classmethod
    def batch(cls, t, sin, cos, **params) -> dict[str, np.ndarray]:
        """The loop is recursive and nonlinear (sin/cos of its own state), so the whole-record form
        runs the same recursion over the arrays; it exists so every method has one interface."""
        est = cls(**params)
        t = np.asarray(t, float)
        s = np.asarray(sin, float).tolist()
        c = np.asarray(cos, float).tolist()
        n = len(t)
        out = {k: np.full(n, np.nan) for k in ("t", "speed", "accel", "radius")}
        out["stale"] = np.zeros(n, dtype=bool)
        tl = t.tolist()
        for i in range(n):
            e = est.update(tl[i], s[i], c[i])
            if e is not None:
                out["t"][i], out["speed"][i], out["accel"][i], out["radius"][i] = e.t, e.speed, e.accel, e.radius
        return out
