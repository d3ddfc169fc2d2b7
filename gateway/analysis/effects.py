"""The catalogue of physical effects the analysis can trace residual structure to.

Every effect is a class with

``name``, ``sensor``       which sensor (or ``vehicle``) it belongs to
``channel``                which residual it shows in and is judged on: ``signal`` (Sin-Cos channel samples,
                           tone-wheel edge angles), ``timebase`` (ECU time vs bus arrival), ``wheels``
                           (wheel speed vs the vehicle model)
``tied_to``                what it is locked to: the physical justification that it is a property of the
                           sensor (its channels, its angle, its clock) or of the vehicle, never "whatever
                           the data does"
``signature``              where an engineer sees it: residual, order, dependence
``params``/``units``       its parametric model's parameters
``corrects``               True: a sensor error, written to calibration.toml and undone in the gateway;
                           False: true wheel motion (cornering, slip) - explained, reported, never corrected
model hooks                per sensor model (``sincos.py``, ``encoder.py``, ``vehicle.py``, ``timebase``):
                           how the parameters enter the forward model (apply/inject), and
``calibration(params)``    how it is undone (entries of calibration.toml)

The least-squares fit is done by the sensor model for the set of active effects
jointly (``SensorAnalysis.fit``), returning parameters and their covariance
(LS covariance, widened by a block-robust estimate); ``Effect.fit`` is that call
for the active set plus this effect.

Add an effect: subclass ``Effect`` (or one of the sensor-specific bases), set
the fields, implement the hook of its sensor model, and ``register`` an instance.
"""
from __future__ import annotations

import math

import numpy as np

REGISTRY: dict[str, "Effect"] = {}


def register(effect: "Effect") -> "Effect":
    if effect.name in REGISTRY:
        raise ValueError(f"effect {effect.name!r} registered twice")
    REGISTRY[effect.name] = effect
    return effect


def effects_for(sensor: str) -> list["Effect"]:
    return [e for e in REGISTRY.values() if e.sensor == sensor]


class Effect:
    name = ""
    #: further residual channels on which the effect must ALSO earn held-out gain (its other signature)
    also_on: tuple[str, ...] = ()
    #: residual channels the effect must NOT make clearly worse on held-out time (its correction would then
    #: be wrong however much it gains elsewhere)
    not_worse_on: tuple[str, ...] = ()
    #: what happens with it when found (report column)
    action = "corrected in calibration.toml"
    sensor = ""
    channel = "signal"
    tied_to = ""
    signature = ""
    params: tuple[str, ...] = ()
    units: dict[str, str] = {}
    defaults: dict[str, float] = {}
    corrects = True

    def applicable(self, analysis) -> bool:
        return True

    def param_names(self, analysis) -> tuple[str, ...]:
        return self.params

    def fit(self, analysis, active: list["Effect"], part: str = "train"):
        """Joint LS fit of ``active + [self]`` on one part of the log: FitResult (params, covariance)."""
        return analysis.fit(list(active) + [self], part)

    def calibration(self, params: dict[str, float], analysis) -> dict:
        return {}

    def implausible(self, params: dict[str, float], analysis) -> list[str]:
        """Why fitted parameters lie outside what the physical tie allows (empty: plausible). Such a fit is
        not selected and never calibrated; the text says which input looks wrong (sign, unit, scale)."""
        return []

    def implausible_after(self, params: dict[str, float], analysis, test: dict) -> list[str]:
        """``implausible`` of a trial fit whose own significance test is ``test`` (``passed``, ``wald``,
        ``wald_limit``, ``gain``, ``min_gain``, ``z``, ``min_z``); effects whose texts blame an input override it."""
        return self.implausible(params, analysis)

    def summary(self, params: dict[str, float], sigma: dict[str, float]) -> str:
        return ", ".join(f"{k} = {_pm(params[k], sigma.get(k, math.nan))} {self.units.get(k, '')}".rstrip()
                         for k in self.param_names(None) if k in params)

    def __repr__(self):
        return f"<Effect {self.name}>"


def _pm(v, s):
    if not math.isfinite(s):
        return f"{v:.4g}"
    return f"{v:.4g} ± {s:.2g}"


# ================================================================ Sin-Cos channels
class SinCosEffect(Effect):
    """Sin-Cos effects set keys of the sensor model (see ``sincos.SinCosModel.forward``):

    ``z = exp(j th) + sum h_m exp(j m th)``; ``q = quadrature + channel_delay * omega_e``;
    ``c = Re z cos q - Im z sin q``, ``s = Im z``; ``s *= A sqrt(gain_ratio)``, ``c *= A / sqrt(gain_ratio)``;
    ``s += offset_sin``, ``c += offset_cos``. Undone by ``gateway.calibration.SinCosCorrection``."""

    sensor = "sincos"
    # every channel imperfection distorts the circle the samples lie on: it must also reduce the radius
    # residual, which true wheel motion (an angle-only ripple) never shows
    also_on = ("radius",)
    # ... and must not make the angle worse: an amplitude that varies with the angle distorts the radius like
    # an offset does, but "correcting" it as one puts a once-per-period error into the angle (the speed)
    not_worse_on = ("angle",)

    def calibration(self, params, analysis):
        return {k: float(params[k]) for k in self.params}


class SinCosOffset(SinCosEffect):
    name = "sincos_offset"
    tied_to = "the two ADC channels (DC offset of the sensor's bridge or of the ADC front end)"
    signature = ("radius residual at electrical order 1 (the circle's centre is shifted), angle residual at "
                 "order 1; independent of speed")
    params = ("offset_sin", "offset_cos")
    units = {"offset_sin": "V", "offset_cos": "V"}
    defaults = {"offset_sin": 0.0, "offset_cos": 0.0}


class SinCosGain(SinCosEffect):
    name = "sincos_gain"
    tied_to = "the two channels (unequal amplitudes: bridge or amplifier gains)"
    signature = ("radius residual at electrical order 2 in phase with cos 2th (ellipse along the axes), "
                 "angle residual at order 2 in phase with sin 2th; independent of speed")
    params = ("gain_ratio",)
    units = {"gain_ratio": "(sin/cos)"}
    defaults = {"gain_ratio": 1.0}


class SinCosQuadrature(SinCosEffect):
    name = "sincos_quadrature"
    tied_to = "the sensor's channel geometry (the two tracks are not exactly 90 electrical degrees apart)"
    signature = ("radius residual at electrical order 2 in phase with sin 2th (tilted ellipse); the same at "
                 "every speed")
    params = ("quadrature",)
    units = {"quadrature": "rad"}
    defaults = {"quadrature": 0.0}


class ChannelDelay(SinCosEffect):
    name = "sincos_channel_delay"
    tied_to = ("the ECU's acquisition (the cosine sampled after the sine by a multiplexed ADC): a quadrature "
               "error proportional to the electrical speed")
    signature = ("tilted-ellipse radius residual at electrical order 2 whose size grows linearly with speed "
                 "(zero at standstill); the first paper's acquisition delay (Fig. 13)")
    params = ("channel_delay",)
    units = {"channel_delay": "s"}
    defaults = {"channel_delay": 0.0}


class ElectricalHarmonic(SinCosEffect):
    tied_to = "the electrical angle (non-sinusoidal track magnetisation / pole shape)"

    def __init__(self, order: int):
        self.order = int(order)
        tag = f"m{-self.order}" if self.order < 0 else str(self.order)
        self.name = f"sincos_harmonic_{tag}"
        self.params = (f"h{tag}_re", f"h{tag}_im")
        self.units = {p: "(rel. to A)" for p in self.params}
        self.defaults = {p: 0.0 for p in self.params}
        self.signature = (f"a component exp(j {self.order} th) in z = cos + j sin: radius and angle residual at "
                          f"electrical order {abs(self.order - 1)}, with the phase relation between the two "
                          f"that separates it from unequal gains/quadrature; independent of speed")

    def applicable(self, analysis) -> bool:
        # on the radius alone (a motion-limited log) exp(j m th) shows at order |m - 1|: orders 1 and 2 are
        # those of an offset and of gains/quadrature, which the radius cannot tell it from
        # (unless a tone wheel on the same wheel lets the angle tell them apart: sincos.SinCosAnalysis.confirms)
        if not getattr(analysis, "motion_limited", False) or abs(self.order - 1) not in (1, 2):
            return True
        return analysis.has_tonewheel

    def calibration(self, params, analysis):
        return {"harmonic": [{"order": self.order, "re": float(params[self.params[0]]),
                              "im": float(params[self.params[1]])}]}


# ================================================================ tone wheel
class ToneWheelEffect(Effect):
    """Edge angle error as a function of the tooth index k = edge count mod N: ``e(k) = B(k) @ params``.

    Model: the edge counted as number n (tooth k = n mod N) sits at wheel angle
    ``n 2pi/N + e(k)``. Undone by ``gateway.calibration.EncoderCorrection`` (edge time moved by -e/omega)."""

    sensor = "encoder"

    def basis(self, tooth: np.ndarray, ppr: int) -> np.ndarray:
        raise NotImplementedError

    def calibration(self, params, analysis):
        ppr = analysis.ppr
        B = self.basis(np.arange(ppr), ppr)
        coef = np.array([params[k] for k in self.param_names(analysis)])
        return {"tooth_error": list(B @ coef)}


class Eccentricity(ToneWheelEffect):
    name = "tonewheel_eccentricity"
    tied_to = "the tone wheel's mounting (code track off-centre): locked to the wheel's angle, once per revolution"
    signature = ("edge-angle residual at mechanical order 1 with constant amplitude in angle (speed ripple at "
                 "once per revolution growing with speed); Aguado-Rojas et al. sec. III")
    params = ("ecc_cos", "ecc_sin")
    units = {"ecc_cos": "rad", "ecc_sin": "rad"}
    defaults = {"ecc_cos": 0.0, "ecc_sin": 0.0}

    def basis(self, tooth, ppr):
        a = 2 * np.pi * np.asarray(tooth) / ppr
        return np.column_stack([np.cos(a), np.sin(a)])

    def summary(self, params, sigma):
        a, b = params["ecc_cos"], params["ecc_sin"]
        amp = math.hypot(a, b)
        sa = math.hypot(a * sigma.get("ecc_cos", 0), b * sigma.get("ecc_sin", 0)) / amp if amp else math.nan
        ph = math.atan2(a, b)
        return (f"amplitude {_pm(amp, sa)} rad, phase {ph:.3f} rad (e = amp sin(2pi k/N + phase), k = edge count "
                f"mod N)")


class ToothPitch(ToneWheelEffect):
    name = "tonewheel_tooth_pitch"
    tied_to = "the individual teeth of the tone wheel (manufacturing spacing errors): a fixed per-tooth pattern"
    signature = ("edge-angle residual repeating every revolution with content at mechanical orders 2 .. N/2 "
                 "(a fixed pattern over the N teeth); speed error alternating tooth to tooth")

    def param_names(self, analysis):
        ppr = 48 if analysis is None else analysis.ppr
        names = []
        for m in range(2, ppr // 2 + 1):
            names.append(f"tp_c{m}")
            if not (ppr % 2 == 0 and m == ppr // 2):
                names.append(f"tp_s{m}")
        return tuple(names)

    def applicable(self, analysis):
        return analysis.ppr >= 4

    def basis(self, tooth, ppr):
        tooth = np.asarray(tooth)
        if tooth.dtype.kind in "iu" and len(tooth) > ppr and tooth.min() >= 0 and tooth.max() < ppr:
            return self.basis(np.arange(ppr), ppr)[tooth]     # one row per tooth, gathered (same values)
        a = 2 * np.pi * tooth / ppr
        cols = []
        for m in range(2, ppr // 2 + 1):
            cols.append(np.cos(m * a))
            if not (ppr % 2 == 0 and m == ppr // 2):
                cols.append(np.sin(m * a))
        return np.column_stack(cols)

    def summary(self, params, sigma):
        names = [k for k in params if k.startswith("tp_")]
        c = np.array([params[k] for k in names])
        s = np.array([sigma.get(k, np.nan) for k in names])
        # Parseval over the teeth: rms of the pattern = sqrt(sum c^2 / 2) (cos-only Nyquist term counts fully)
        return (f"{len(names)} coefficients, per-tooth pattern rms {np.sqrt(np.sum(c * c) / 2):.3g} rad "
                f"(coefficient sigma ~{np.nanmedian(s):.2g} rad)")


# ================================================================ ECU clocks
class ClockRate(Effect):
    channel = "timebase"
    tied_to = "the sensor ECU's oscillator (its time base runs fast or slow against the bus/logger clock)"
    signature = ("ECU time minus arrival time drifts linearly (a ramp, not jitter); speed scaled by "
                 "1/(1 + ppm 1e-6) against VEHICLE_REF and the other sensor of the wheel")
    params = ("clock_ppm",)
    units = {"clock_ppm": "ppm"}
    defaults = {"clock_ppm": 0.0}

    def __init__(self, sensor):
        self.sensor = sensor
        self.name = f"{sensor}_clock_rate"

    def calibration(self, params, analysis):
        return {"clock_ppm": float(params["clock_ppm"])}


# ================================================================ vehicle
class VehicleEffect(Effect):
    """Columns of the linear vehicle model ``v_w - V = X @ params`` (see ``vehicle.py``)."""

    sensor = "vehicle"
    channel = "wheels"
    corrects = False
    action = "explained, not corrected: true wheel motion"

    def columns(self, ctx) -> np.ndarray:
        raise NotImplementedError

    def regressors(self, ctx) -> tuple[str, ...]:
        """The mapped inputs the columns are built from: how they are excited decides what a fit can tell."""
        return ()

    def out_of_range(self, params: dict[str, float], ctx) -> list[str]:
        """Which fitted parameters lie outside their physical range, and which input that points to."""
        return []

    def implausible_after(self, params, ctx, test):
        return self.implausible(params, ctx, test)

    def implausible(self, params, ctx, test=None):
        """``out_of_range`` - blaming an input - only from a fit that passes its own test (``test``; None: an
        effect the selection added) on regressors excited well above their resolution. A regressor that barely
        leaves its quantisation makes the effect not identifiable whatever the fit says (least squares on it
        shrinks toward zero, and that shrinkage is no scale error of the input); an out-of-range value from a
        fit that fails its test blames nothing either. Then one text says why this log cannot tell."""
        weak = [why for ex in _excitations(ctx, self.regressors(ctx)) for why in [ex.why_not()] if why]
        problems = self.out_of_range(params, ctx)
        failed = _failed(test) if problems else []
        if weak or failed:
            return [NotIdentifiable(f"{self.name}: not identifiable in this log: " + "; ".join(weak + failed)
                                    + " - not added, no input judged from it")]
        return problems


class NotIdentifiable(str):
    """A trial's problem that says what this log cannot tell (the regressor barely excited, or the fit failed
    its own test), as opposed to a parameter out of its physical range that blames an input."""


def _excitations(ctx, roles):
    """The ``Excitation`` of each mapped role (``VehicleAnalysis.excitation``) that the context knows."""
    get = getattr(ctx, "excitation", None)
    found = [get(r) for r in roles] if get is not None else []
    return [ex for ex in found if ex is not None]


def _reliability(ctx, role) -> float:
    """The share of a regressor's variance that is signal (errors in variables: least squares shrinks the slope
    by it); 1 when unknown or when nothing of it is signal (then ``why_not`` has said so already)."""
    ex = _excitations(ctx, (role,))
    r = ex[0].reliability if ex else 1.0
    return r if r > 0 else 1.0


def _failed(test) -> list[str]:
    """What of the selection's own test a trial fit did not pass (empty: passed, or a selected effect)."""
    if test is None or test["passed"]:
        return []
    parts = []
    if test["wald"] < test["wald_limit"]:
        d = 1 if round(test["wald"], 1) != round(test["wald_limit"], 1) else 3    # never "18.4 < 18.4"
        parts.append(f"Wald {test['wald']:.{d}f} < {test['wald_limit']:.{d}f}")
    if test["gain"] < test["min_gain"]:
        parts.append(f"held-out gain {test['gain']:+.1%} < {test['min_gain']:.0%}")
    if test["z"] < test["min_z"]:
        parts.append(f"held-out z {test['z']:.1f} < {test['min_z']:g}")
    return ["its fit does not pass its own test" + (f" ({', '.join(parts)})" if parts else "")]


def _input(ctx, role, fallback):
    """The mapped signal behind a role, for messages that say which input looks wrong."""
    name = getattr(getattr(ctx, "data", None), "inputs", {}).get(role)
    return f"{role} ({name})" if name else fallback


# plausible ranges of the vehicle effects' physical parameters (issue 11 point 4)
MAX_RADIUS_CHANGE = 0.08            # rolling radius against the configured one, relative
TRACK_RANGE = (0.8, 2.5)            # m, passenger cars to trucks
TYPICAL_TRACK = 1.6                 # m, a passenger car: what a yaw rate's scale is judged against
WHEELBASE_RANGE = (1.5, 4.5)        # m
SLIP_RANGE = (-0.002, 0.02)         # 1/(m/s^2): slip grows with the force; a driven tyre 0.1-1 % per m/s^2
LOAD_RANGE = (-0.001, 0.005)        # 1/(m/s^2): the loaded outer tyre turns faster, ~0.1 % per m/s^2
MAX_DELAY = 0.5                     # s, signal latencies
MAX_GROWTH = 2e-5                   # 1/(m/s)^2: tyres grow 1-3 % at 55 m/s


def _unit_hint(ratio):
    for name, f in (("km/h vs m/s", 3.6), ("mph vs m/s", 2.237), ("mph vs km/h", 1.609), ("deg vs rad", 57.3),
                    ("rpm vs rad/s", 9.549)):
        for r, how in ((f, "too large"), (1 / f, "too small")):
            if abs(ratio / r - 1) < 0.06:
                return f"{how} by about {f:g} ({name}): a unit looks wrong"
    return None


class RollingRadius(VehicleEffect):
    name = "rolling_radius"
    tied_to = ("each wheel's effective rolling radius (tyre size, pressure, wear, load) against the radius "
               "configured in the gateway: a per-wheel scale of its speed signal")
    signature = "wheel-minus-vehicle speed proportional to speed, constant ratio per wheel"
    corrects = True
    action = "radius_scale in calibration.toml (against an absolute reference only)"

    def param_names(self, ctx):
        return tuple(f"scale_{w}" for w in (ctx.wheels if ctx is not None else ("FL", "FR", "RL", "RR")))

    def columns(self, ctx):
        return ctx.per_wheel(ctx.V)

    def summary(self, params, sigma):
        return ", ".join(f"{k[6:]} {1e2 * params[k]:+.3f} ± {1e2 * sigma.get(k, math.nan):.3f} %"
                         for k in params if k.startswith("scale_"))

    def out_of_range(self, params, ctx):
        out = []
        for k, v in params.items():
            if k.startswith("scale_") and abs(v) > MAX_RADIUS_CHANGE:
                w = k[6:]
                hint = _unit_hint(1 + v) or "its scale looks wrong (or it is not this wheel's speed)"
                out.append(f"{w} speed {1 + v:.3f} x the reference: beyond a tyre's +-{MAX_RADIUS_CHANGE:.0%} "
                           f"rolling-radius change; {_input(ctx, 'wheel speed ' + w, 'the wheel speed ' + w)} is "
                           f"{hint}")
        return out


class Cornering(VehicleEffect):
    name = "cornering"
    tied_to = ("vehicle kinematics: in a turn the outer wheels travel a longer path, v = V ± yaw rate x "
               "half track (true wheel motion: explained, not corrected)")
    signature = "left/right difference proportional to yaw rate, opposite sign on the two sides"

    def applicable(self, ctx):
        return ctx.yaw is not None and (ctx.has_side("L") and ctx.has_side("R"))

    def param_names(self, ctx):
        return tuple(f"track_{a}" for a in (ctx.axles if ctx is not None else ("front", "rear")))

    units = {"track_front": "m", "track_rear": "m"}

    def summary(self, params, sigma):
        return ", ".join(f"{k.replace('_', ' ')} {_pm(params[k], sigma.get(k, math.nan))} m" for k in params)

    def columns(self, ctx):
        # |V - yaw y_w| with y_w = +-half track (left +): magnitudes, so the sign follows the travel direction
        return ctx.per_axle(0.5 * ctx.side_sign * ctx.yaw * ctx.direction)

    def regressors(self, ctx):
        return ("yaw_rate",)

    def out_of_range(self, params, ctx):
        out = []
        yaw = _input(ctx, "yaw_rate", "the yaw rate")
        shrink = _reliability(ctx, "yaw_rate")
        for k, v in params.items():
            if TRACK_RANGE[0] <= v <= TRACK_RANGE[1]:
                continue
            if v < 0:
                why = (f"{yaw}: its sign looks wrong (positive must be turning left, counter-clockwise seen "
                       "from above; scale = -1), or the left and right wheel speeds are swapped")
                if -TRACK_RANGE[1] <= v <= -TRACK_RANGE[0]:
                    why += f" - with the sign flipped the track would be a plausible {-v:.2f} m"
            else:
                # the yaw signal's scale: the track the wheels need with it, undone of the shrinkage its own
                # quantisation and noise cause (errors in variables), against a typical track
                track = v / shrink
                scale = TYPICAL_TRACK / track
                why = f"{yaw} is " + (_unit_hint(scale) or f"off in scale: it reads about {scale:.2f} x the yaw "
                                      f"rate the wheels show with a {TYPICAL_TRACK:g} m track")
                if shrink < 0.999:
                    why += f" (track {track:.3f} m corrected for the yaw signal's resolution and noise)"
            out.append(f"{k.replace('_', ' ')} {v:.3f} m outside {TRACK_RANGE[0]}-{TRACK_RANGE[1]} m: {why}")
        return out


class SteeredAxlePath(VehicleEffect):
    name = "axle_path_radius"
    tied_to = ("vehicle kinematics: in a turn an axle ahead of the non-steered one runs on a larger radius, "
               "v = sqrt(V^2 + (yaw x distance)^2) ~ V + (yaw d)^2 / (2 V) (true wheel motion: explained, not "
               "corrected)")
    signature = "front-minus-rear speed growing with yaw rate squared over speed, largest in slow tight turns"

    def applicable(self, ctx):
        return ctx.yaw is not None and len(ctx.axles) == 2

    def param_names(self, ctx):
        return tuple(f"path_{a}" for a in (ctx.axles if ctx is not None else ("front", "rear")))

    units = {"path_front": "m^2", "path_rear": "m^2"}

    def columns(self, ctx):
        return ctx.per_axle(ctx.yaw ** 2 / (2 * np.maximum(np.abs(ctx.V), 0.5)))

    def regressors(self, ctx):
        return ("yaw_rate",)

    def out_of_range(self, params, ctx):
        d = params.get("path_front", 0.0) - params.get("path_rear", 0.0)
        lo, hi = WHEELBASE_RANGE
        if lo * lo <= d <= hi * hi:
            return []
        if d < 0:
            return [f"front - rear = {d:.2f} m^2 < 0: the rear axle on the larger radius - front and rear wheel "
                    "speeds look swapped"]
        return [f"wheelbase {math.sqrt(d):.2f} m outside {lo}-{hi} m: "
                f"{_input(ctx, 'yaw_rate', 'the yaw rate')} looks off in scale or unit"]

    def summary(self, params, sigma):
        d = params.get("path_front", 0.0) - params.get("path_rear", 0.0)
        s = math.hypot(sigma.get("path_front", 0.0), sigma.get("path_rear", 0.0))
        L = math.sqrt(d) if d > 0 else math.nan
        sL = s / (2 * L) if d > 0 else math.nan
        return (f"front - rear = {_pm(d, s)} m^2, i.e. a distance between the axles of {_pm(L, sL)} m "
                f"(wheelbase)")


class LateralLoadTransfer(VehicleEffect):
    name = "lateral_load_transfer"
    tied_to = ("the tyres' loaded radius: in a turn the outer wheels carry more load, their rolling radius "
               "shrinks and they turn faster for the same path (relative change ~ lateral acceleration)")
    signature = ("left/right difference proportional to lateral acceleration x speed (yaw rate x speed^2), "
                 "beyond the track-width kinematics")
    action = "reported: a tyre property"

    def applicable(self, ctx):
        return ctx.yaw is not None and (ctx.has_side("L") and ctx.has_side("R"))

    def param_names(self, ctx):
        return tuple(f"load_{a}" for a in (ctx.axles if ctx is not None else ("front", "rear")))

    units = {"load_front": "1/(m/s^2)", "load_rear": "1/(m/s^2)"}

    def columns(self, ctx):
        # outer side (right in a left turn, yaw > 0 forward) faster: + side x a_lat x V, a_lat = yaw V
        return ctx.per_axle(ctx.side_sign * ctx.yaw * ctx.direction * ctx.V * np.abs(ctx.V))

    def regressors(self, ctx):
        return ("yaw_rate",)

    def out_of_range(self, params, ctx):
        lo, hi = LOAD_RANGE
        return [f"{k.replace('_', ' ')} {v:.2e} per m/s^2 outside {lo:g} to {hi:g}: "
                + ("the inner tyre turning faster: " + _input(ctx, "yaw_rate", "the yaw rate") + " sign looks wrong"
                   if v < lo else "more than a tyre's loaded radius changes")
                for k, v in params.items() if not lo <= v <= hi]


class SlipVsAccel(VehicleEffect):
    name = "longitudinal_slip"
    tied_to = ("the tyres' longitudinal slip under drive/brake force, proportional to longitudinal "
               "acceleration, per axle (true wheel motion: explained, not corrected)")
    signature = "wheel-minus-vehicle speed proportional to speed x longitudinal acceleration, per axle"

    def param_names(self, ctx):
        return tuple(f"slip_{a}" for a in (ctx.axles if ctx is not None else ("front", "rear")))

    units = {"slip_front": "1/(m/s^2)", "slip_rear": "1/(m/s^2)"}

    def columns(self, ctx):
        return ctx.per_axle(ctx.V * ctx.ax)

    def regressors(self, ctx):
        return ("accel_long",) if getattr(ctx, "ax_source", "") == "accel_long" else ()

    def out_of_range(self, params, ctx):
        lo, hi = SLIP_RANGE
        mapped = getattr(ctx, "ax_source", "") == "accel_long"
        out = []
        if not getattr(ctx, "has_reference", True):
            # against the mean of the wheels only the front/rear difference is identified
            d = params.get("slip_front", 0.0) - params.get("slip_rear", 0.0)
            if abs(d) > hi:
                out.append(f"front - rear slip {d:.2e} per m/s^2 beyond {hi:g}: more than tyres slip; "
                           f"{_input(ctx, 'accel_long', 'the longitudinal acceleration')} looks off in scale")
            return out
        for k, v in params.items():
            if lo <= v <= hi:
                continue
            if v < lo:
                why = (f"{_input(ctx, 'accel_long', 'the longitudinal acceleration')}: its sign looks wrong (it "
                       "must be positive when the speed rises; scale = -1)" if mapped else
                       "the wheels are slower than the reference while accelerating: the reference or the "
                       "wheel speeds lag (a delay), or front and rear are swapped")
            else:
                # the slip undone of the shrinkage the acceleration's own quantisation and noise cause
                why = ((_input(ctx, "accel_long", "the longitudinal acceleration") + " is " +
                        (_unit_hint(v / _reliability(ctx, "accel_long") / 0.005) or "off in scale"))
                       if mapped else "more than tyres slip")
            out.append(f"{k.replace('_', ' ')} {v:.2e} per m/s^2 outside {lo:g} to {hi:g}: {why}")
        return out


class SignalDelay(VehicleEffect):
    name = "speed_signal_delay"
    tied_to = ("the wheel-speed signal chain (filtering/transport latency of the wheel speeds against the "
               "reference): v_w(t) = V(t - tau)")
    signature = "wheel-minus-vehicle speed proportional to -dV/dt, the same on all wheels, independent of speed"
    params = ("delay",)
    units = {"delay": "s"}
    action = "reported: latency between the wheel speeds and the reference (negative: the reference lags)"

    def applicable(self, ctx):
        return ctx.has_reference

    def columns(self, ctx):
        return -ctx.dV[:, None]

    def out_of_range(self, params, ctx):
        v = params.get("delay", 0.0)
        if abs(v) <= MAX_DELAY:
            return []
        return [f"delay {v * 1e3:.0f} ms beyond {MAX_DELAY * 1e3:.0f} ms: the reference and the wheel speeds are "
                "not the same motion (a scale or unit of the reference looks wrong, or it is another signal)"]


class RadiusGrowth(VehicleEffect):
    name = "radius_growth"
    tied_to = "the tyres' centrifugal growth of rolling radius with speed (per axle)"
    signature = "wheel-minus-vehicle speed growing with the cube of speed (relative error ~ V^2)"
    action = "reported: a tyre property (the gateway's radius is one constant per wheel)"

    def param_names(self, ctx):
        return tuple(f"growth_{a}" for a in (ctx.axles if ctx is not None else ("front", "rear")))

    units = {"growth_front": "1/(m/s)^2", "growth_rear": "1/(m/s)^2"}

    def columns(self, ctx):
        return ctx.per_axle(ctx.V ** 3)

    def out_of_range(self, params, ctx):
        lim = MAX_GROWTH if getattr(ctx, "has_reference", True) else 2 * MAX_GROWTH   # relative: front - rear
        return [f"{k.replace('_', ' ')} {v:.2e} per (m/s)^2 beyond {lim:g} (2 % at 30 m/s): more than a "
                "tyre grows; a speed signal's scale looks speed-dependent (another signal?)"
                for k, v in params.items() if abs(v) > lim]


for _e in (SinCosOffset(), SinCosGain(), SinCosQuadrature(), ChannelDelay(), ElectricalHarmonic(3),
           ElectricalHarmonic(-3), Eccentricity(), ToothPitch(), ClockRate("sincos"), ClockRate("encoder"),
           RollingRadius(), Cornering(), SteeredAxlePath(), LateralLoadTransfer(), SlipVsAccel(), SignalDelay(), RadiusGrowth()):
    register(_e)
