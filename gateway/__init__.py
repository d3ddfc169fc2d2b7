"""can-gateway: wheel speed, acceleration and lock from Sin-Cos and tone-wheel sensor frames, on CAN."""
from .engine import _jit as _jit  # noqa: F401  numba's cache directory, set before any kernel is decorated
