"""Least-squares derivative kernels of the phase and the Cramer-Rao bounds they attain.

Model (what the bound is a bound *for*): over a window of ``L`` equally spaced
samples the unwrapped electrical phase is a polynomial of order ``p`` in time,

    phi_k = sum_j c_j u_k^j + n_k,      u_k = k - (L - 1 - lag),   k = 0 .. L-1 (oldest first)

observed in white Gaussian phase noise ``n_k`` of standard deviation
``sigma_phi``. ``u = 0`` is the instant ``lag`` samples before the newest one.
The quantity of interest is the ``q``-th time derivative at that instant,
``q! c_q / dt^q``.

For this linear Gaussian model the Fisher information is ``V^T V / sigma_phi^2``
(``V`` the Vandermonde matrix of ``u``), so the Cramer-Rao bound of any
*unbiased* estimator that uses only those ``L`` samples is

    var >= sigma_phi^2 (q!)^2 [(V^T V)^-1]_qq / dt^(2q)

and the least-squares polynomial fit attains it with equality: its kernel is
row ``q`` of the pseudo-inverse of ``V`` and ``||kernel||^2 = [(V^T V)^-1]_qq``.
That is what ``polyfit_crb`` returns: a bound for the class "unbiased for
order-p polynomial phase, window L, lag d", not for every conceivable estimator
(with a prior on the motion - see ``kalman_bcrb`` - longer memories do better
on smooth motion and worse on abrupt changes).

Phase noise from the Sin-Cos channels: with independent noise ``sigma`` on each
channel of amplitude ``A``, the error of ``atan2(y, x)`` is the component of the
noise perpendicular to the signal vector, ``sigma / A`` rad RMS (first order in
sigma/A). The ADC's uniform quantisation error (LSB^2 / 12 per channel) is added
as if white, which holds when the noise dithers the quantiser (6 mV RMS against a
2.5 mV step: it does).
"""
from __future__ import annotations

import math

import numpy as np

NOMINAL_AMPLITUDE = 4.5   # V (ICD)
NOMINAL_NOISE = 0.006     # V RMS per channel (ICD)
ADC_LSB = 0.0025          # V per bit (ICD)


def phase_noise_sigma(noise: float = NOMINAL_NOISE, amplitude: float = NOMINAL_AMPLITUDE,
                      lsb: float = ADC_LSB) -> float:
    """RMS electrical-phase error of one atan2 sample, rad: sqrt(sigma^2 + LSB^2/12) / A."""
    return math.sqrt(noise * noise + lsb * lsb / 12.0) / amplitude


def polyfit_kernel(window: int, order: int, lag: float, deriv: int, dt: float = 1.0) -> np.ndarray:
    """Dot-product kernel (oldest sample first) giving the ``deriv``-th derivative, in units per
    second^deriv, of the order-``order`` least-squares polynomial through ``window`` samples,
    evaluated ``lag`` samples (may be fractional) before the newest one.

    For integer ``lag`` this is ``scipy.signal.savgol_coeffs(window, order, deriv, delta=dt,
    pos=window - 1 - lag, use="dot")`` (tested); the paper's eqs. 9-11 are the centred case.
    """
    window, order, deriv = int(window), int(order), int(deriv)
    if window < order + 1:
        raise ValueError(f"a window of {window} samples cannot fit a polynomial of order {order}")
    if not 0 <= deriv <= order:
        raise ValueError(f"derivative {deriv} needs a polynomial order >= {deriv}, got {order}")
    if not 0.0 <= lag <= window - 1:
        raise ValueError(f"lag {lag} samples must lie inside the window of {window} samples")
    u = np.arange(window, dtype=float) - (window - 1 - lag)
    # Scale u to O(1) before the pseudo-inverse so that long windows and high orders stay well
    # conditioned; the scale comes back as s^deriv.
    s = max(1.0, float(np.max(np.abs(u))))
    v = np.vander(u / s, order + 1, increasing=True)
    row = np.linalg.pinv(v)[deriv]
    return row * (math.factorial(deriv) / (s ** deriv) / dt ** deriv)


def polyfit_crb(window: int, order: int, lag: float, deriv: int, dt: float, sigma_phi: float,
                periods: int = 1) -> float:
    """Cramer-Rao bound (standard deviation) of the ``deriv``-th derivative of the *mechanical*
    angle at ``lag`` samples, for unbiased estimators using ``window`` samples under the
    order-``order`` polynomial phase model (see the module docstring). rad/s or rad/s^2."""
    k = polyfit_kernel(window, order, lag, deriv, dt)
    return float(sigma_phi * np.linalg.norm(k)) / periods


def kalman_bcrb(q: float, lag: int, dt: float, sigma_phi: float, periods: int = 1) -> tuple[float, float]:
    """Bayesian (posterior) Cramer-Rao bound of speed and acceleration at ``lag`` samples for the
    white-jerk motion prior of ``FixedLagKalman`` (jerk PSD ``q`` in rad^2/s^5, electrical):
    the steady-state fixed-lag smoother covariance, which is the MMSE of *any* estimator of the
    lagged state for motions drawn from that prior (linear Gaussian model: the bound is attained).
    Returns (speed_std, accel_std), mechanical."""
    from .kalman import fixed_lag_gains
    g = fixed_lag_gains(q, sigma_phi, dt, lag)
    return math.sqrt(g.p_lag[1, 1]) / periods, math.sqrt(g.p_lag[2, 2]) / periods
