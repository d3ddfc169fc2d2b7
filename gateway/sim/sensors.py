"""Sensor models: what a real Sin-Cos encoder and a tone wheel produce for a given true motion.

Nominal models are the ICD's (``Sin = A sin(theta)``, ``Cos = A cos(theta)``,
A = 4.5 V, 6 mV noise, 12-bit ADC at 2.5 mV/bit; tone wheel with N equal teeth
and a 1 MHz ECU counter). Every imperfection the papers name can be switched
on, so that the analysis can be tested on data with effects it was not told of:
Sin-Cos offset, unequal gains, quadrature (phase) error, acquisition delay
between the channels, a harmonic of the electrical angle, offsets drifting in time, a step of the offsets at an
instant, offsets and gains drifting linearly from an instant on, an amplitude varying
once per mechanical revolution (eccentric magnet); tone-wheel tooth-pitch
errors and once-per-revolution eccentricity (Aguado-Rojas et al. 2020, sec. III).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

ADC_LSB = 0.0025
ADC_MIN, ADC_MAX = -2048, 2047


#: effects whose value has a bounded meaning: (minimum, maximum, unit); ``sensors_for`` refuses others
FIELD_LIMITS = {
    "step_at": (0.0, float("inf"), "s"),
    "drift_from": (0.0, 3600.0, "s"),
    "drift_offset_sin": (-0.5, 0.5, "V/s"), "drift_offset_cos": (-0.5, 0.5, "V/s"),
    "drift_gain_sin": (-0.1, 0.1, "1/s"), "drift_gain_cos": (-0.1, 0.1, "1/s"),
}


@dataclass
class SinCosSensor:
    amplitude: float = 4.5
    noise: float = 0.006
    periods: int = 1
    offset_sin: float = 0.0
    offset_cos: float = 0.0
    gain_sin: float = 1.0          # relative to amplitude
    gain_cos: float = 1.0
    quadrature: float = 0.0        # rad, phase error of the cosine channel
    channel_delay: float = 0.0     # s, cosine sampled this long after the sine
    harmonic3: float = 0.0         # relative amplitude of a 3rd electrical harmonic in both channels
    offset_rate_sin: float = 0.0   # V/s, offsets growing linearly from the run's start (a thermal drift)
    offset_rate_cos: float = 0.0
    amplitude_revolution: float = 0.0  # relative depth of an amplitude varying once per mechanical revolution
                                       # (an eccentric magnet), peak at mechanical angle 0; the angle is exact
    step_at: float = float("inf")  # s from the run's start: the step_* changes apply from then on (a sensor
    step_offset_sin: float = 0.0   # replaced, a magnet moved): V added to the offsets
    step_offset_cos: float = 0.0
    drift_from: float = 0.0        # s from the run's start: the drift_* rates apply from then on (a slow
    drift_offset_sin: float = 0.0  # thermal or ageing drift the online calibration must follow): V/s added
    drift_offset_cos: float = 0.0  # to the offsets,
    drift_gain_sin: float = 0.0    # 1/s added to the relative gains (0.001 = +0.1 % per second)
    drift_gain_cos: float = 0.0

    def sample(self, motion, t: np.ndarray, rng: np.random.Generator):
        """ADC raw codes (int) of sine and cosine at true times ``t``, and the over-range flag per sample."""
        th_m = motion.at(t)[0]
        th_s = self.periods * th_m
        th_c = self.periods * motion.at(t + self.channel_delay)[0] if self.channel_delay else th_s
        a = self.amplitude * (1.0 + self.amplitude_revolution * np.cos(th_m)) if self.amplitude_revolution else \
            self.amplitude
        gain_s, gain_c, off_s, off_c = self.gain_sin, self.gain_cos, self.offset_sin, self.offset_cos
        if self.drift_offset_sin or self.drift_offset_cos or self.drift_gain_sin or self.drift_gain_cos:
            since = np.maximum(np.asarray(t, float) - self.drift_from, 0.0)
            gain_s, gain_c = gain_s + self.drift_gain_sin * since, gain_c + self.drift_gain_cos * since
            off_s, off_c = off_s + self.drift_offset_sin * since, off_c + self.drift_offset_cos * since
        s = a * gain_s * (np.sin(th_s) + self.harmonic3 * np.sin(3 * th_s)) + off_s
        c = a * gain_c * (np.cos(th_c + self.quadrature) + self.harmonic3 * np.cos(3 * th_c)) + off_c
        if self.offset_rate_sin or self.offset_rate_cos:
            s = s + self.offset_rate_sin * t
            c = c + self.offset_rate_cos * t
        if self.step_offset_sin or self.step_offset_cos:
            after = np.asarray(t) >= self.step_at
            s = s + self.step_offset_sin * after
            c = c + self.step_offset_cos * after
        if self.noise:
            s = s + rng.normal(0.0, self.noise, s.shape)
            c = c + rng.normal(0.0, self.noise, c.shape)
        rs, rc = np.rint(s / ADC_LSB), np.rint(c / ADC_LSB)
        over = (rs < ADC_MIN) | (rs > ADC_MAX) | (rc < ADC_MIN) | (rc > ADC_MAX)
        return (np.clip(rs, ADC_MIN, ADC_MAX).astype(np.int64),
                np.clip(rc, ADC_MIN, ADC_MAX).astype(np.int64), over)


@dataclass
class ToneWheel:
    ppr: int = 48
    pitch_error: float = 0.0       # RMS of random tooth-edge position errors, in tooth pitches (cycles)
    eccentricity: float = 0.0      # amplitude of the once-per-revolution angle error, rad
    eccentricity_phase: float = 0.0
    seed: int = 0

    def edge_angles(self, theta_min: float, theta_max: float) -> np.ndarray:
        """Wheel angles of the rising edges (tooth boundaries) covering [theta_min, theta_max]."""
        pitch = 2 * np.pi / self.ppr
        k = np.arange(int(np.floor(theta_min / pitch)) - 2, int(np.ceil(theta_max / pitch)) + 3)
        tooth = np.mod(k, self.ppr)
        err = np.random.default_rng(self.seed).normal(0.0, self.pitch_error, self.ppr) if self.pitch_error else \
            np.zeros(self.ppr)
        nominal = k * pitch
        return nominal + err[tooth] * pitch + self.eccentricity * np.sin(nominal + self.eccentricity_phase)

    def edge_times(self, motion) -> np.ndarray:
        """True times of every rising edge seen by the pick-up, in either direction of rotation."""
        t, th = motion.t, motion.theta
        b = self.edge_angles(th.min(), th.max())
        k = np.searchsorted(b, th, side="right")  # boundaries at or below the angle
        dk = np.diff(k)
        steps = np.nonzero(dk)[0]
        if len(steps) == 0:
            return np.empty(0)
        counts = np.abs(dk[steps])
        i = np.repeat(steps, counts)
        # boundary index crossed: k0, k0+1, ... going up; k0-1, k0-2, ... going down
        offs = np.concatenate([np.arange(c) for c in counts]) if counts.max() > 1 else np.zeros(len(i), int)
        up = dk[i] > 0
        j = np.where(up, k[i] + offs, k[i] - 1 - offs)
        frac = (b[j] - th[i]) / (th[i + 1] - th[i])
        return t[i] + frac * (t[i + 1] - t[i])
