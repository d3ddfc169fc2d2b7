# TEMPORARY local shim until the calibration/ellipse kernels land (not to be committed)
import math
import numpy as np
from ._jit import njit

@njit
def correct_sincos(f, i, s, c):
    return s, c

@njit
def correct_encoder(f, i, edge_count, last_edge_time, frame_time, omega):
    return last_edge_time, frame_time

@njit
def ellipse_fit_kernel(sin, cos, model):
    model[:] = np.nan
    n = sin.shape[0]
    if n < 8:
        return
    r = np.sqrt(sin * sin + cos * cos)
    model[0] = r.mean()
