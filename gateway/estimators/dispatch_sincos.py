"""The njit dispatchers of the Sin-Cos estimator kernels, on the kind codes of ``kinds.py``
(docs/engine.md): the wheel step of the engine calls only these, and ``batch`` of every Sin-Cos class
is the driver loop ``sincos_batch`` over them."""
from __future__ import annotations

import math

import numpy as np

from ..engine._jit import njit, njit_noalloc
from .kalman import estimate_phase_kf, push_phase_kf, reset_phase_kf
from .kinds import EST_SIZE, K_PHASE_FIT, K_PHASE_KF, K_PLL, K_SG, K_SG_OFFLINE
from .phase import estimate_phase_fit, push_phase_fit, reset_phase_fit
from .pll import estimate_pll, push_pll, reset_pll
from .savgol import estimate_sg, push_sg, reset_sg


@njit_noalloc
def sincos_push(kind, f, i, t, s, c):
    """Take one sample (sensor time ``t`` s, sine, cosine V) into the estimator of kind ``kind``."""
    if kind == K_PHASE_FIT:
        push_phase_fit(f, i, t, s, c)
    elif kind == K_PHASE_KF:
        push_phase_kf(f, i, t, s, c)
    elif kind == K_SG or kind == K_SG_OFFLINE:     # one kernel, two default configurations
        push_sg(f, i, t, s, c)
    elif kind == K_PLL:
        push_pll(f, i, t, s, c)
    else:
        raise ValueError("sincos_push: unknown Sin-Cos kernel kind")


@njit_noalloc
def sincos_estimate(kind, f, i, out):
    """Write the estimate for the newest pushed sample into ``out`` (EST_* slots); False while warming up."""
    if kind == K_PHASE_FIT:
        return estimate_phase_fit(f, i, out)
    if kind == K_PHASE_KF:
        return estimate_phase_kf(f, i, out)
    if kind == K_SG or kind == K_SG_OFFLINE:
        return estimate_sg(f, i, out)
    if kind == K_PLL:
        return estimate_pll(f, i, out)
    raise ValueError("sincos_estimate: unknown Sin-Cos kernel kind")


@njit_noalloc
def sincos_reset(kind, f, i):
    """Forget all history."""
    if kind == K_PHASE_FIT:
        reset_phase_fit(f, i)
    elif kind == K_PHASE_KF:
        reset_phase_kf(f, i)
    elif kind == K_SG or kind == K_SG_OFFLINE:
        reset_sg(f, i)
    elif kind == K_PLL:
        reset_pll(f, i)
    else:
        raise ValueError("sincos_reset: unknown Sin-Cos kernel kind")


@njit    # allocates its estimate row: reference counting on
def sincos_batch(kind, f, i, t, s, c, rows):
    """Driver loop of ``batch``: push every sample and estimate after each; a row is NaN while warming up."""
    out = np.empty(EST_SIZE)
    for k in range(len(t)):
        sincos_push(kind, f, i, t[k], s[k], c[k])
        if sincos_estimate(kind, f, i, out):
            rows[k, :] = out
        else:
            rows[k, :] = math.nan


def sincos_kernel_state(estimator) -> tuple[int, np.ndarray, np.ndarray]:
    """(kind, f, i) of a configured Sin-Cos estimator instance: the engine steps these arrays in place.

    A calibration's clock wrapper (``calibration._ScaledSinCos``) forwards to the estimator it wraps; its
    scaling comes with the correction (``calibration.build_sincos_correction``), not from here."""
    inner = getattr(estimator, "_inner", estimator)
    kind = getattr(inner, "kind", None)
    if not isinstance(kind, int) or not hasattr(inner, "_f"):
        raise TypeError(f"{type(inner).__name__} is not a Sin-Cos kernel estimator")
    return kind, inner._f, inner._i
