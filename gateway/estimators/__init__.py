"""Speed/acceleration estimators, chosen per wheel by name from one registry.

``ESTIMATORS[name]`` is the class; ``make_estimator(name, **params)`` builds
one with the wheel's parameters, passing only those the class accepts.
"""
from __future__ import annotations

import inspect

from .base import EncoderEstimator, Estimate, SinCosEstimator, run_streaming
from .savgol import SavitzkyGolaySinCos
from .tonewheel import DLMTMethod, MMethod, MTMethod, TMethod
from .tsa import TSA, TSANotch, TSANRLS
from .fused import FusedSinCosEncoder
from .kalman import FixedLagKalman
from .phase import UnwrappedPhaseFit
from .pll import DualPLL
from .savgol_offline import SavitzkyGolayOffline

ESTIMATORS: dict[str, type] = {
    "sg": SavitzkyGolaySinCos,
    "sg-offline": SavitzkyGolayOffline,
    "pll": DualPLL,
    "phase-fit": UnwrappedPhaseFit,
    "phase-kf": FixedLagKalman,
    "fused": FusedSinCosEncoder,
    "mt": MTMethod,
    "m": MMethod,
    "t": TMethod,
    "dlmt": DLMTMethod,
    "tsa": TSA,
    "tsa-nrls": TSANRLS,
    "notch": TSANotch,
}

#: default per sensor
DEFAULT_SINCOS = "phase-fit"   # beats "sg" on every scenario at equal delay: docs/accuracy.md
DEFAULT_ENCODER = "mt"


def register(cls: type) -> type:
    """Class decorator: add an estimator to the registry under ``cls.name``."""
    ESTIMATORS[cls.name] = cls
    return cls


def sensor_of(name: str) -> str:
    """'sincos', 'encoder' or 'both' (fused) for a registered estimator name."""
    try:
        return ESTIMATORS[name].sensor
    except KeyError:
        raise ValueError(f"unknown estimator {name!r}; known: {', '.join(sorted(ESTIMATORS))}") from None


def make_estimator(name: str, delay: float | None = None, accel_delay: float | None = None, **params):
    """The estimator ``name`` with the parameters it accepts; ``delay`` / ``accel_delay`` (s, the wheel's
    ``delay`` and ``accel-delay`` keys) are mapped onto its own parameters by its ``delay_parameters``
    (ValueError naming the estimator, the value and the range it can give)."""
    cls = ESTIMATORS.get(name)
    if cls is None:
        raise ValueError(f"unknown estimator {name!r}; known: {', '.join(sorted(ESTIMATORS))}")
    if delay is not None or accel_delay is not None:
        params.update(cls.delay_parameters(delay, accel_delay, params.get("sample_rate", 1000.0)))
    accepted = inspect.signature(cls.__init__).parameters
    return cls(**{k: v for k, v in params.items() if k in accepted})


def declared_delays(est) -> tuple[float, float]:
    """(speed delay, acceleration delay) in s that an estimator instance declares: what a user gets."""
    if getattr(est, "sensor", "") == "encoder":
        return float(est.nominal_delay_s), float(est.nominal_accel_delay_s)
    return float(est.delay_s), float(getattr(est, "accel_delay_s", est.delay_s))


__all__ = ["ESTIMATORS", "DEFAULT_SINCOS", "DEFAULT_ENCODER", "Estimate", "SinCosEstimator",
           "EncoderEstimator", "make_estimator", "declared_delays", "register", "sensor_of", "run_streaming",
           "SavitzkyGolaySinCos", "MTMethod",
           "MMethod", "TMethod", "DLMTMethod", "TSA", "TSANRLS", "TSANotch",
           "SavitzkyGolayOffline", "DualPLL", "UnwrappedPhaseFit", "FixedLagKalman", "FusedSinCosEncoder"]
