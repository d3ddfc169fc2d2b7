"""Between-wheel analysis: the wheels' speed signals against the vehicle model.

Nominal model (the one the gateway's slip and lock logic assume): every wheel
moves at the vehicle's speed, ``v_w = V``, V being the reference speed
(``VEHICLE_REF`` or a mapped signal) or, without one, the mean of the wheels.
The residual ``v_w - V`` is explained by a linear model whose columns come from
the effects of the catalogue (``effects.VehicleEffect``): rolling radius per
wheel, cornering with a fitted track width per axle, longitudinal slip per axle
against acceleration, a signal delay, tyre growth with speed. Fitted by linear
least squares on train blocks, judged on held-out blocks.

Bandwidth. Vehicle effects live below a few hertz, while foreign wheel-speed signals come at 50-100 Hz with
coarse quantisation (0.0155 m/s, a yaw rate in 0.244 deg/s steps): judged per raw sample, the quantisation
noise swamps them. Every signal (wheels, reference, yaw rate, accelerations) is therefore low-passed zero-phase
(Butterworth, ``BAND_HZ``) and decimated to ``RATE_HZ`` before the fit and the held-out test - both sides of
the model alike.

Reference from the wheels. A vehicle SPEED signal is often a speedometer computed from the wheel speeds, not
an independent measurement: a common scale of all wheels against it is then the reference's, not the tyres'.
``reference_from_wheels`` finds that from the data (the reference follows a fixed multiple of an axle's or all
wheels' mean, sharing even their measurement noise); the reference is then rescaled to the wheels and the
factor reported as the reference's.

What a fit can tell. A kinematic effect's regressor (yaw rate, longitudinal acceleration) that barely leaves
its quantisation - a yaw rate in 0.244 deg/s steps on a straight road - gives a least-squares slope shrunk
toward zero (errors in variables), which is no scale error of the signal. ``VehicleAnalysis.excitation`` says
per input how it moves over the fitted time against its own steps (found from the levels it holds,
``quantisation_step``) and its noise floor; the effects blame an input only from a regressor excited
``MIN_EXCITATION_LSB`` steps or more, with the scale undone of that shrinkage, and the input checks judge
nothing below it either.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.signal import butter, savgol_filter, sosfiltfilt

from .common import ls_covariance, lstsq, make_pieces, rms
from .effects import VehicleEffect
from .sensor import FitResult

AXLE = {"FL": "front", "FR": "front", "RL": "rear", "RR": "rear"}
SIDE = {"FL": -1.0, "RL": -1.0, "FR": 1.0, "RR": 1.0}


#: m/s: the moving time of the gateway's own wheel speeds (``analyze`` of the gateway's inputs). Its sensors
#: resolve 0.1 rad/s, where a production wheel-speed signal (a mapped log) means nothing below ~2 m/s
GATEWAY_MIN_SPEED = 0.5


@dataclass
class VehicleData:
    t: np.ndarray                         # common grid, s
    speed: dict[str, np.ndarray]          # wheel -> m/s on the grid (NaN = none)
    radius: dict[str, float]              # m, to express errors in rad/s
    ref: np.ndarray | None = None         # reference vehicle speed, m/s
    yaw: np.ndarray | None = None         # rad/s
    ax: np.ndarray | None = None          # m/s^2 (None: derived from the reference)
    source: str = ""
    ref_name: str = "VEHICLE_REF"
    min_speed: float = 2.0                # m/s: below, wheel-speed signals (and slip) are not meaningful
    direction: np.ndarray | None = None   # +1 forward, -1 reversing (wheel speeds are magnitudes)
    accel_lat: np.ndarray | None = None   # m/s^2, positive to the left (a check of the yaw rate's sign)
    steer: np.ndarray | None = None       # rad at the steering wheel, positive to the left (sign check)
    ref_from_wheels: bool | None = None   # declared in the map: True speedometer, False independent, None: find out
    inputs: dict = field(default_factory=dict)   # role -> mapped "MESSAGE.SIGNAL" (for the report's hints)
    buses: dict = field(default_factory=dict)    # bus -> what was used and ignored
    notes: list = field(default_factory=list)


BAND_HZ = 2.0        # vehicle effects (speed, acceleration, turns) live below this
RATE_HZ = 10.0       # decimated rate of the vehicle analysis
MIN_SAMPLES = 400    # a short log is decimated less


GROSS_SLIP = 0.25   # |wheel speed / V - 1| beyond any rolling tyre (radius +-8 %, linear slip): not rolling


def _lowpass_runs(x, fs, fc):
    """Zero-phase low-pass of the finite runs of ``x`` (NaN gaps kept; runs too short to filter -> NaN)."""
    out = np.full(len(x), np.nan)
    ok = np.isfinite(x)
    if not ok.any():
        return out
    sos = butter(4, fc / (fs / 2), output="sos")
    edges = np.flatnonzero(np.diff(np.concatenate(([0], ok.astype(np.int8), [0]))))
    pad = 3 * (2 * len(sos) + 1)
    for a, b in zip(edges[0::2], edges[1::2]):
        if b - a > pad + 1:
            out[a:b] = sosfiltfilt(sos, x[a:b], padlen=min(pad * 4, b - a - 1))
    return out


def band_limited(data: "VehicleData", band_hz=BAND_HZ, rate_hz=RATE_HZ) -> tuple["VehicleData", dict]:
    """``data`` low-passed (zero phase, every signal alike) and decimated to about ``rate_hz``."""
    t = np.asarray(data.t, float)
    if len(t) < 20:
        return data, {"applied": False}
    dt = float(np.median(np.diff(t)))
    fs = 1.0 / dt if dt > 0 else 0.0
    if fs < 2.5 * band_hz:
        return data, {"applied": False, "rate_hz": fs}
    # a regular grid (log time stamps jitter) that the filter can treat as uniformly sampled
    grid = np.arange(t[0], t[-1], dt)

    def lp(x):
        if x is None:
            return None
        x = np.asarray(x, float)
        xi = np.interp(grid, t, np.where(np.isfinite(x), x, 0.0))
        bad = np.interp(grid, t, (~np.isfinite(x)).astype(float)) > 0
        xi[bad] = np.nan
        return _lowpass_runs(xi, fs, band_hz)

    # decimate to rate_hz, but keep at least MIN_SAMPLES for the split of a short log
    q = max(1, min(int(round(fs / rate_hz)), len(grid) // MIN_SAMPLES))
    pick = slice(0, None, q)
    speeds = {w: lp(v)[pick] for w, v in data.speed.items()}
    direction = None
    if data.direction is not None:
        i = np.clip(np.searchsorted(t, grid, side="right") - 1, 0, len(t) - 1)
        direction = np.asarray(data.direction, float)[i][pick]
    out = VehicleData(grid[pick], speeds, data.radius, None if data.ref is None else lp(data.ref)[pick],
                      None if data.yaw is None else lp(data.yaw)[pick],
                      None if data.ax is None else lp(data.ax)[pick], data.source, data.ref_name, data.min_speed,
                      direction, None if data.accel_lat is None else lp(data.accel_lat)[pick],
                      None if data.steer is None else lp(data.steer)[pick], data.ref_from_wheels, data.inputs,
                      data.buses, data.notes)
    return out, {"applied": True, "from_hz": fs, "band_hz": band_hz, "rate_hz": fs / q}


REF_LAGS = 0.3        # s: the speedometer's own filter delay searched over +- this
REF_SHARED_NOISE = 0.6   # correlation of the high-passed signals above which the reference shares the wheels' noise
                         # (a speedometer: 0.88; an exact reference quantised like the wheels: up to 0.44)
REF_MAX_RESIDUAL = 0.01  # relative RMS of reference - k x wheel mean for a fixed function of the wheels


REF_NOISE_HZ = 5.0     # above this a vehicle's speed has no content of its own: what is there is noise


def _highpass(x, dt):
    """The part of ``x`` above ``REF_NOISE_HZ`` (zero phase): measurement noise and quantisation only."""
    fs = 1.0 / dt
    if fs < 2.5 * REF_NOISE_HZ or len(x) < 60:
        return np.zeros_like(x)
    return sosfiltfilt(butter(4, REF_NOISE_HZ / (fs / 2), btype="highpass", output="sos"), x)


def reference_from_wheels(data: "VehicleData") -> dict | None:
    """Is the reference a fixed multiple of the wheels' mean (a speedometer)? On the raw samples: the best
    axle (or all wheels), scale and lag; the relative residual; and the correlation of the two signals'
    high-passed parts (measurement noise: an independent reference does not share the wheels')."""
    if data.ref is None or len(data.speed) < 2 or len(data.t) < 50:
        return None
    if data.source != "map" and data.ref_from_wheels is None:
        # a gateway log's wheel speeds are zero-phase references of its sensors, smooth by construction:
        # their high-frequency part is no measurement noise a speedometer could share
        return None
    t = np.asarray(data.t, float)
    dt = float(np.median(np.diff(t)))
    ref = np.asarray(data.ref, float)
    sets = {"front axle": ("FL", "FR"), "rear axle": ("RL", "RR"), "all wheels": ("FL", "FR", "RL", "RR")}
    cands = []
    for label, ws in sets.items():
        ws = [w for w in ws if w in data.speed]
        if len(ws) < 2:      # one wheel against a reference is always "a ratio": nothing to tell
            continue
        with np.errstate(all="ignore"):
            import warnings
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                m = np.nanmean(np.column_stack([data.speed[w] for w in ws]), axis=1)
        good = np.isfinite(m) & np.isfinite(ref)
        if good.sum() < 50:
            continue
        tg, mg, rg = t[good], m[good], ref[good]
        hp_r = _highpass(rg, dt)
        hp_m = _highpass(mg, dt)
        moving = rg > data.min_speed
        if moving.sum() < 50:
            continue
        for lag in np.arange(-REF_LAGS, REF_LAGS + dt / 2, dt):
            ms = np.interp(tg - lag, tg, mg)
            hs = np.interp(tg - lag, tg, hp_m)
            sel = moving & (tg - lag >= tg[0]) & (tg - lag <= tg[-1])
            k = float(np.sum(rg[sel] * ms[sel]) / max(np.sum(ms[sel] ** 2), 1e-12))
            res = rms(rg[sel] - k * ms[sel]) / max(rms(rg[sel]), 1e-9)
            sa, sb = hp_r[sel], hs[sel]
            den = math.sqrt(float(np.sum(sa * sa) * np.sum(sb * sb)))
            corr = float(np.sum(sa * sb) / den) if den > 0 else 0.0
            cands.append({"wheels": label, "scale": k, "lag_s": float(lag), "relative_residual": float(res),
                          "noise_correlation": corr})
    if not cands:
        return None
    shared = [c for c in cands if c["noise_correlation"] >= REF_SHARED_NOISE
              and c["relative_residual"] <= REF_MAX_RESIDUAL]
    # a speedometer: the match that shares most noise; otherwise the closest match (for a declared one)
    best = max(shared, key=lambda c: c["noise_correlation"]) if shared else \
        min(cands, key=lambda c: c["relative_residual"])
    found = bool(shared)
    declared = data.ref_from_wheels
    best["from_wheels"] = bool(found) if declared is None else bool(declared)
    best["declared"] = declared
    best["found"] = bool(found)
    return best


MIN_EXCITATION_LSB = 4.0   # a regressor's RMS below this many LSB is mostly its quantisation: no scale from it
MIN_SIGNAL_TO_NOISE = 3.0  # ... and below this many times its error (LSB^2/12 + noise floor) mostly its noise

# how a role is said in texts: the quantity, its unit, SI -> that unit
ROLE_UNITS = {"yaw_rate": ("yaw", "deg/s", 180 / math.pi), "accel_long": ("longitudinal acceleration", "m/s^2", 1.0),
              "accel_lat": ("lateral acceleration", "m/s^2", 1.0), "steer_angle": ("steering angle", "deg",
                                                                                  180 / math.pi)}


def quantisation_step(x) -> float | None:
    """A signal's resolution (LSB) from its own values: the common step between the distinct levels it rests on
    (values repeated on consecutive samples: an interpolation between two frames is no level); None when the
    levels show no common step (an unquantised signal) or there are fewer than two."""
    x = np.asarray(x, float)
    if len(x) < 3:
        return None
    held = x[1:][(x[1:] == x[:-1]) & np.isfinite(x[1:])]
    levels = np.unique(held)
    if len(levels) < 2:
        return None
    steps = np.diff(levels)
    # the smallest step may span two LSB when a level in between was never held
    for k in (1, 2, 3, 4):
        q = float(steps.min()) / k
        r = steps / q
        if np.all(np.abs(r - np.round(r)) < 0.05):
            return q
    return None


@dataclass
class Excitation:
    """How much a regressor signal moves in the fitted time against its resolution - what a fit can tell from it."""
    role: str
    signal: str
    rms: float            # SI, about its mean, after the model's band-limiting
    lsb: float | None     # SI, from the signal's own levels (None: no common step found)
    noise: float          # SI, in-band RMS of its noise floor (its content above REF_NOISE_HZ, scaled to the band)

    @property
    def error_var(self) -> float:
        """Variance of the regressor's error in band: quantisation LSB^2/12 plus the noise floor."""
        return (self.lsb or 0.0) ** 2 / 12 + self.noise ** 2

    @property
    def reliability(self) -> float:
        """Share of the regressor's variance that is signal: least squares shrinks its slope by this
        (errors in variables); 0 when the error is all there is."""
        v = self.rms ** 2
        return max(0.0, (v - self.error_var) / v) if v > 0 else 0.0

    def why_not(self) -> str | None:
        """Why a fit on this regressor cannot judge the signal's scale (None: it can), in its own units."""
        what, unit, k = ROLE_UNITS.get(self.role, (self.role, "SI", 1.0))
        if self.rms == 0:
            return f"{what} constant over the fitted time"
        if self.lsb and self.rms < MIN_EXCITATION_LSB * self.lsb:
            return (f"{what} RMS {self.rms * k:.2f} {unit} = {self.rms / self.lsb:.1f} LSB (steps of "
                    f"{self.lsb * k:.3g} {unit}; a scale needs {MIN_EXCITATION_LSB:g} LSB or more)")
        if self.rms < MIN_SIGNAL_TO_NOISE * math.sqrt(self.error_var):
            return (f"{what} RMS {self.rms * k:.2f} {unit} against its noise of {math.sqrt(self.error_var) * k:.2f} "
                    f"{unit} (a scale needs {MIN_SIGNAL_TO_NOISE:g} x)")
        return None


def _noise_in_band(x, band) -> float:
    """In-band RMS of the white noise floor of a raw signal: its power above REF_NOISE_HZ (where a vehicle's motion
    has none) scaled to the analysis band; 0 when the log is already at the band (nothing above it to measure)."""
    if not band.get("applied"):
        return 0.0
    fs, fc = band["from_hz"], band["band_hz"]
    x = np.asarray(x, float)
    ok = np.isfinite(x)
    if ok.sum() < 60 or fs / 2 <= REF_NOISE_HZ:
        return 0.0
    # the longest finite run: a gap would add a step to the high-passed part that is no noise
    edges = np.flatnonzero(np.diff(np.concatenate(([0], ok.astype(np.int8), [0]))))
    a, b = max(zip(edges[0::2], edges[1::2]), key=lambda ab: ab[1] - ab[0])
    hp = _highpass(x[a:b] - np.mean(x[a:b]), 1.0 / fs)
    return float(math.sqrt(np.mean(hp ** 2) * fc / (fs / 2 - REF_NOISE_HZ)))


def _derivative(t, v):
    if len(t) < 9:
        return np.gradient(v, t)
    dt = float(np.median(np.diff(t)))
    win = max(5, int(round(0.5 / dt)) | 1)
    win = min(win, (len(v) - 1) | 1 if len(v) % 2 == 0 else len(v))
    if win < 5:
        return np.gradient(v, t)
    return savgol_filter(v, win, 2, deriv=1, delta=dt, mode="interp")


class VehicleAnalysis:
    kind = "wheel_speed"
    channels = ("wheels",)
    # m/s: a resolution below which no vehicle effect can gain; without it a residual of a clean log
    # (0.5 mm/s RMS) made a 0.1 ms speed-signal delay "significant" (relative gain 28 %, issue 19)
    floors = {"wheels": 0.005}
    pair_search = True       # linear fits are cheap: try effects that only pay together

    def __init__(self, data: VehicleData, edges, against_reference: bool = False, band: bool = True,
                 ref_scale: float = 1.0):
        """``against_reference``: V = the reference speed; otherwise V = the mean of the wheels at each
        instant, so that the residual is purely *between* the wheels. ``band``: low-pass and decimate every
        signal to the vehicle's bandwidth first. ``ref_scale``: the reference is divided by it (a
        speedometer's own scale, found by ``reference_from_wheels``)."""
        self.raw_data = data
        data, self.band = band_limited(data) if band else (data, {"applied": False})
        if data.ref is not None and ref_scale != 1.0:
            data = replace(data, ref=np.asarray(data.ref, float) / ref_scale)
        self.ref_scale = ref_scale
        self.data = data
        self.wheels = [w for w in ("FL", "FR", "RL", "RR") if w in data.speed]
        t = data.t
        W = np.column_stack([data.speed[w] for w in self.wheels])
        self.has_reference = bool(against_reference and data.ref is not None)
        self.kind = "wheel_speed_vs_ref" if self.has_reference else "wheel_speed"
        self.ref_name = data.ref_name if self.has_reference else "the mean of the wheels"
        import warnings
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)     # instants where no wheel has a value
            mean_w = np.nanmean(W, axis=1) if W.shape[1] else np.full(len(t), np.nan)
        V = data.ref if self.has_reference else mean_w
        V = np.asarray(V, float)
        good_v = np.isfinite(V)
        Vf = np.interp(t, t[good_v], V[good_v]) if good_v.any() else np.zeros_like(t)
        dV = _derivative(t, Vf)
        ax = data.ax if data.ax is not None else dV
        vmin = data.ref if data.ref is not None else V      # moving time: by the reference when there is one
        valid = np.isfinite(V) & (np.nan_to_num(vmin) > data.min_speed) & np.all(np.isfinite(W), axis=1)
        if data.yaw is not None:
            valid &= np.isfinite(data.yaw)
        if data.ax is not None:
            valid &= np.isfinite(data.ax)
        # a locked, sliding or spinning wheel is not rolling: its span would be fitted as a radius or slip
        # coefficient (a locked FL read as radius -49 %), so instants where any wheel is that far off are left out
        # judged against the other wheels (their median) where there are three or more: a wheel speed in the
        # wrong unit moves every wheel alike and must reach the plausibility check, not vanish from the fit
        with np.errstate(invalid="ignore", divide="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)     # instants with no wheel at all: NaN, not valid
            base = np.nanmedian(W, axis=1) if W.shape[1] >= 3 else Vf
            off = (np.abs(W / base[:, None] - 1.0) > GROSS_SLIP) & valid[:, None]
        # a wheel off by a steady ratio for most of the moving time is not slipping but scaled (a unit, a wrong
        # radius): keep it, so that the plausibility check names the cause instead of the fit losing its data;
        # a locked wheel's ratio is not steady (it falls to 0)
        n_valid = max(1, int(valid.sum()))
        for j in range(W.shape[1]):
            if off[:, j].sum() > 0.5 * n_valid:
                with np.errstate(invalid="ignore", divide="ignore"):
                    ratio = (W[:, j] / base)[off[:, j]]
                ratio = ratio[np.isfinite(ratio)]
                if len(ratio) and abs(np.mean(ratio)) > 0.1 and np.std(ratio) < 0.05 * abs(np.mean(ratio)):
                    off[:, j] = False
        gross = off.any(axis=1)
        dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
        self.gross_slip = {"excluded_s": float(gross.sum() * dt), "threshold": GROSS_SLIP,
                           "wheels": [w for j, w in enumerate(self.wheels) if off[:, j].any()]}
        valid &= ~gross
        self._excitations = {}
        self.input_checks = self._input_checks(t, Vf, dV, valid)
        self.ax_source = "accel_long" if data.ax is not None else "d(speed)/dt"
        if any(c["input"] == "accel_long" and not c["ok"] for c in self.input_checks):
            # a mapped acceleration that does not follow the speed would put its own error into the slip
            ax = dV
            self.ax_source = "d(speed)/dt (the mapped accel_long fails its check)"
        elif any(c["input"] == "accel_long" and not c["judged"] for c in self.input_checks):
            # ... and one that barely leaves its quantisation its steps: the speed's derivative resolves finer
            ax = dV
            self.ax_source = "d(speed)/dt (the mapped accel_long is too coarse for this log's accelerations)"
        self.time_idx = np.flatnonzero(valid)
        nt = len(self.time_idx)
        nw = len(self.wheels)
        rows_t = np.tile(self.time_idx, nw)
        self.row_wheel = np.repeat(np.arange(nw), nt)
        self.t = t[rows_t]
        self.V = Vf[rows_t]
        self.dV = dV[rows_t]
        self.ax = np.asarray(ax, float)[rows_t]
        self.yaw = None if data.yaw is None else np.asarray(data.yaw, float)[rows_t]
        direction = np.ones(len(t)) if data.direction is None else np.asarray(data.direction, float)
        self.direction = direction[rows_t]
        self.y = W[self.time_idx].T.reshape(-1) - self.V
        self.side_sign = np.array([SIDE[w] for w in self.wheels])[self.row_wheel]
        self.axles = [a for a in ("front", "rear") if any(AXLE[w] == a for w in self.wheels)]
        self.row_axle = np.array([self.axles.index(AXLE[w]) for w in self.wheels])[self.row_wheel]
        # pieces over time (shared by all wheels); each piece lists the rows of all wheels at those times
        tp = make_pieces(t[self.time_idx], None, edges, min_len=5)
        self._pieces = []
        for p in tp:
            rows = np.concatenate([p.sel + j * nt for j in range(nw)])
            p.sel = np.sort(rows)
            self._pieces.append(p)

    _ROLE_DATA = {"yaw_rate": "yaw", "accel_long": "ax", "accel_lat": "accel_lat", "steer_angle": "steer"}

    def _excitation(self, role, mask) -> Excitation | None:
        """The mapped input ``role`` over the instants ``mask`` of the band-limited grid (None: not mapped)."""
        attr = self._ROLE_DATA.get(role)
        x = getattr(self.data, attr, None) if attr else None
        raw = getattr(self.raw_data, attr, None) if attr else None
        if x is None or raw is None:
            return None
        x = np.asarray(x, float)[mask]
        x = x[np.isfinite(x)]
        rms_x = float(np.std(x)) if len(x) else 0.0
        return Excitation(role, self.data.inputs.get(role, role), rms_x, quantisation_step(raw),
                          _noise_in_band(raw, self.band))

    def excitation(self, role) -> Excitation | None:
        """How the mapped input ``role`` is excited over the fitted time (``Excitation``; None: not mapped)."""
        if role not in self._excitations:
            self._excitations[role] = self._excitation(role, self.time_idx)
        return self._excitations[role]

    def _input_checks(self, t, V, dV, valid):
        """Signs and scales of the mapped vehicle signals against what the wheels show (point 4 of issue 11):
        a longitudinal acceleration must follow d(speed)/dt, a yaw rate the lateral acceleration / V and the
        steering angle. Each check: the input, what it was compared with, correlation, slope, verdict."""
        d = self.data
        out = []
        m = valid & (np.abs(V) > d.min_speed)
        if m.sum() < 20:
            return out

        def check(role, x, ref, what, unit_ok=(0.7, 1.4), slope_check=True, other=None):
            """``other``: the mapped role ``ref`` comes from - then either may be the wrong one."""
            x, ref = np.asarray(x, float)[m], np.asarray(ref, float)[m]
            ok = np.isfinite(x) & np.isfinite(ref)
            x, ref = x[ok], ref[ok]
            if len(x) < 20 or np.std(ref) == 0 or np.std(x) == 0:
                return
            c = float(np.corrcoef(x, ref)[0, 1])
            slope = float(np.sum((x - x.mean()) * (ref - ref.mean())) / np.sum((ref - ref.mean()) ** 2))
            name = d.inputs.get(role, role)
            # a signal that barely leaves its quantisation (or noise) says nothing about its sign or scale
            unknown = []
            for r in (role, other):
                ex = self._excitation(r, m) if r else None
                why = ex.why_not() if ex is not None else None
                if why:
                    unknown.append(why)
            if unknown:
                verdict = f"{role} ({name}): not identifiable in this log: " + "; ".join(unknown)
            elif c < -0.3 and other is not None:
                verdict = (f"{role} ({name}) runs against {what} ({d.inputs.get(other, other)}): one of the two has "
                           f"the opposite sign convention (scale = -1 on it; the cornering fit tells whether it is "
                           f"{role}: a negative track)")
            elif c < -0.3:
                verdict = f"{role} ({name}) runs against {what}: its sign looks wrong (scale = -1)"
            elif c < 0.3:
                verdict = f"{role} ({name}) barely follows {what}: another signal, or a wrong mapping"
            elif slope_check and not unit_ok[0] <= slope <= unit_ok[1]:
                from .effects import _unit_hint
                verdict = (f"{role} ({name}) is {slope:.2f} x {what}: " +
                           (_unit_hint(slope) or ("the scale of one of the two looks wrong" if other else
                                                  "its scale looks wrong")))
            else:
                verdict = "consistent"
            out.append({"input": role, "signal": name, "against": what, "correlation": c, "slope": slope,
                        "ok": verdict == "consistent" or bool(unknown), "judged": not unknown, "verdict": verdict})

        if d.ax is not None:
            check("accel_long", d.ax, dV, "d(speed)/dt", unit_ok=(0.8, 1.25))
        if d.yaw is not None and d.accel_lat is not None:
            check("yaw_rate", np.asarray(d.yaw) * V * (d.direction if d.direction is not None else 1.0),
                  d.accel_lat, "lateral acceleration / speed", unit_ok=(0.8, 1.25), other="accel_lat")
        if d.yaw is not None and d.steer is not None:
            check("yaw_rate", np.asarray(d.yaw) * (d.direction if d.direction is not None else 1.0), d.steer,
                  "the steering angle", slope_check=False, other="steer_angle")
        return out

    # -------------------------------------------------------- the context effects build columns from
    def has_side(self, s):
        return any((SIDE[w] < 0) == (s == "L") for w in self.wheels)

    def per_wheel(self, x):
        return np.column_stack([np.where(self.row_wheel == j, x, 0.0) for j in range(len(self.wheels))])

    def per_axle(self, x):
        return np.column_stack([np.where(self.row_axle == j, x, 0.0) for j in range(len(self.axles))])

    def pieces(self, part):
        if part == "all":
            return self._pieces
        return [p for p in self._pieces if p.train == (part == "train")]

    def rows(self, part):
        ps = self.pieces(part)
        return np.concatenate([p.sel for p in ps]) if ps else np.zeros(0, int)

    def design(self, effects):
        cols, names = [], []
        for e in effects:
            if isinstance(e, VehicleEffect):
                X = e.columns(self)
                cols.append(X)
                names += list(e.param_names(self))
        return (np.column_stack(cols) if cols else np.zeros((len(self.y), 0))), names

    def fit(self, effects, part="train") -> FitResult:
        X, names = self.design(effects)
        r = self.rows(part)
        if not names:
            return FitResult([], np.zeros(0), np.zeros((0, 0)), {"rms": rms(self.y[r])})
        coef = lstsq(X[r], self.y[r])
        res = self.y[r] - X[r] @ coef
        # groups: 1 s of time (all wheels together) - residuals are correlated in time and across wheels
        groups = np.floor((self.t[r] - self.t.min()) / 1.0).astype(int)
        cov = ls_covariance(X[r], res, groups)
        return FitResult(names, coef, cov, {"rms": rms(res)})

    def residual(self, effects, fit, channel="wheels", part="test"):
        X, names = self.design(effects)
        r = self.rows(part)
        res = self.y[r].copy()
        if names and fit is not None:
            res -= X[r] @ np.array([fit.params[n] for n in names])
        return res

    def metrics_by_wheel(self, effects, fit, part="test"):
        X, names = self.design(effects)
        r = self.rows(part)
        res = self.y[r].copy()
        if names and fit is not None:
            res -= X[r] @ np.array([fit.params[n] for n in names])
        out = {}
        for j, w in enumerate(self.wheels):
            m = self.row_wheel[r] == j
            e = res[m]
            rad = self.data.radius.get(w, 0.3)
            out[w] = {"speed_rms": rms(e) / rad, "speed_rms_mps": rms(e), "bias_mps": float(np.mean(e)) if len(e)
                      else math.nan}
        # between wheels: each wheel minus the mean of the wheels at the same instant
        if len(self.wheels) > 1:
            nt = len(self.time_idx)
            full = np.full(len(self.y), np.nan)
            full[r] = res
            M = full.reshape(len(self.wheels), nt)
            with np.errstate(all="ignore"):
                import warnings
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", RuntimeWarning)
                    dev = M - np.nanmean(M, axis=0)
            for j, w in enumerate(self.wheels):
                out[w]["between_wheels_rms_mps"] = rms(dev[j])
        return out

    def series(self, effects, fit, part="test"):
        X, names = self.design(effects)
        r = self.rows(part)
        res = self.y[r].copy()
        if names and fit is not None:
            res -= X[r] @ np.array([fit.params[n] for n in names])
        return {"t": self.t[r], "wheel": self.row_wheel[r], "res": res, "V": self.V[r], "ax": self.ax[r],
                "dV": self.dV[r], "yaw": None if self.yaw is None else self.yaw[r]}
