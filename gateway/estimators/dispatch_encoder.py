"""The njit dispatchers of the tone-wheel estimator kernels, on the kind codes of ``kinds.py``
(docs/engine.md): the wheel step of the engine calls only these, and ``batch`` of every encoder class
is the driver loop ``encoder_batch`` over them.

``encoder_update`` returns False when the frame brings nothing new (between two calculations of
m/t/mt/dlmt, before the first estimate); True with ``out[EST_STALE] == 1.0`` when a calculation found
no new edge and the last value is held. The caller keeps its previous estimate on False."""
from __future__ import annotations

import math

import numpy as np

from .kinds import EST_SIZE, K_DLMT, K_M, K_MT, K_NOTCH, K_T, K_TSA, K_TSA_NRLS
from .tonewheel import njit, reset_m, reset_mt, reset_t, update_m, update_mt, update_t
from .tsa import reset_notch, reset_tsa, reset_tsa_nrls, update_notch, update_tsa, update_tsa_nrls


@njit
def encoder_update(kind, f, i, edge_count, last_edge_time, frame_time, out):
    """One ENC frame (unwrapped edge count, ECU times of its last edge and of the frame, s) into the
    estimator of kind ``kind``; True when ``out`` holds an estimate (EST_* slots)."""
    if kind == K_MT or kind == K_DLMT:
        return update_mt(f, i, edge_count, last_edge_time, frame_time, out)
    if kind == K_M:
        return update_m(f, i, edge_count, last_edge_time, frame_time, out)
    if kind == K_T:
        return update_t(f, i, edge_count, last_edge_time, frame_time, out)
    if kind == K_TSA:
        return update_tsa(f, i, edge_count, last_edge_time, frame_time, out)
    if kind == K_TSA_NRLS:
        return update_tsa_nrls(f, i, edge_count, last_edge_time, frame_time, out)
    if kind == K_NOTCH:
        return update_notch(f, i, edge_count, last_edge_time, frame_time, out)
    raise ValueError("encoder_update: unknown encoder kernel kind")


@njit
def encoder_reset(kind, f, i):
    """Forget all history."""
    if kind == K_MT or kind == K_DLMT:
        reset_mt(f, i)
    elif kind == K_M:
        reset_m(f, i)
    elif kind == K_T:
        reset_t(f, i)
    elif kind == K_TSA:
        reset_tsa(f, i)
    elif kind == K_TSA_NRLS:
        reset_tsa_nrls(f, i)
    elif kind == K_NOTCH:
        reset_notch(f, i)
    else:
        raise ValueError("encoder_reset: unknown encoder kernel kind")


@njit
def encoder_batch(kind, f, i, edge_count, last_edge_time, frame_time, rows):
    """Driver loop of ``batch``: one ``encoder_update`` per frame; a row is NaN where it returned False."""
    out = np.empty(EST_SIZE)
    for k in range(len(edge_count)):
        if encoder_update(kind, f, i, edge_count[k], last_edge_time[k], frame_time[k], out):
            rows[k, :] = out
        else:
            rows[k, :] = math.nan


def encoder_kernel_state(estimator) -> tuple[int, np.ndarray, np.ndarray]:
    """(kind, f, i) of a configured encoder estimator instance: the engine steps these arrays in place.

    A calibration's wrapper (``calibration._CalibratedEncoder``) forwards to the estimator it wraps; its
    corrections come with ``calibration.build_encoder_correction``, not from here."""
    inner = getattr(estimator, "_inner", estimator)
    kind = getattr(inner, "kind", None)
    if not isinstance(kind, int) or not hasattr(inner, "_f") or getattr(inner, "sensor", None) != "encoder":
        raise TypeError(f"{type(inner).__name__} is not an encoder kernel estimator")
    return kind, inner._f, inner._i
