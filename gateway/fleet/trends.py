"""Which sensors' parameters moved beyond their uncertainty over the fleet's days: a drift or a sudden change.

Per vehicle, wheel, sensor, effect and parameter, the logs' values are averaged per day (weighted by their
fitted sigma). A log in which the effect was not selected counts as 0 at the resolution of the logs that
selected it (the held-out selection found nothing larger). Three models of the day means are compared by
chi-square: constant, linear in time (a drift), and one step between two days (a sudden change, e.g. a
tooth that broke). A series is flagged when the better of drift and step lowers chi-square by more than
``DELTA_CHI2`` against the constant; it is called a step when the step fits clearly better than the line.
"""
from __future__ import annotations

import datetime as dt
import math
from collections import defaultdict

import numpy as np

DELTA_CHI2 = 30.0      # about 5.5 sigma for one parameter: hundreds of series x a few step positions stay clear
STEP_OVER_DRIFT = 9.0  # the step must beat the line by 3 sigma to be called sudden
MIN_DAYS = 3
RATIO_FLOOR = 1e-5     # relative: a scatter-derived sigma never below what two ECU clocks' ppm make


def _day_number(day: str) -> float:
    return float(dt.date.fromisoformat(day[:10]).toordinal())


def _scatter_sigma(values_by_day: dict[str, list[float]]) -> float:
    """Log-to-log scatter for parameters without a fitted sigma: within-day differences when a day has
    several logs, else consecutive days; robust (median) so that one step does not inflate it."""
    diffs = [v[i + 1] - v[i] for v in values_by_day.values() for i in range(len(v) - 1)]
    if len(diffs) < 2:
        means = [float(np.mean(v)) for _, v in sorted(values_by_day.items())]
        diffs = list(np.diff(means))
    if not diffs:
        return math.nan
    d = np.abs(np.asarray(diffs, float))
    return float(1.4826 * np.median(d) / math.sqrt(2))


def _fits(x, m, s):
    w = 1.0 / s ** 2
    mean = np.sum(w * m) / np.sum(w)
    chi_c = float(np.sum(w * (m - mean) ** 2))
    A = np.vstack([np.ones_like(x), x - x[0]]).T
    cov = np.linalg.inv(A.T @ (A * w[:, None]))
    coef = cov @ (A.T @ (w * m))
    chi_l = float(np.sum(w * (m - A @ coef) ** 2))
    best = (math.inf, 0, 0.0, 0.0, 0.0)
    for k in range(1, len(m)):
        a = np.sum(w[:k] * m[:k]) / np.sum(w[:k])
        b = np.sum(w[k:] * m[k:]) / np.sum(w[k:])
        chi = float(np.sum(w[:k] * (m[:k] - a) ** 2) + np.sum(w[k:] * (m[k:] - b) ** 2))
        sig = math.sqrt(1 / np.sum(w[:k]) + 1 / np.sum(w[k:]))
        if chi < best[0]:
            best = (chi, k, float(a), float(b), sig)
    return chi_c, chi_l, float(coef[1]), float(math.sqrt(cov[1, 1])), best


def series(logs: list[dict], rows: list[dict]) -> dict[tuple, dict]:
    """Series per (vehicle, wheel, sensor, effect, param): per log (day, value or None, sigma).

    ``logs``: the fleet's finished logs (``key``, ``vehicle``, ``recorded_at``, ``status``); ``rows``: effect
    rows with ``key``."""
    ok = [r for r in logs if r.get("status") == "ok"]
    by_vehicle = defaultdict(list)
    for r in ok:
        by_vehicle[r["vehicle"]].append(r)
    present = defaultdict(dict)
    for row in rows:
        if not row.get("trend"):
            continue
        k = (row["vehicle"], row["wheel"], row["sensor"], row["effect"], row["param"])
        present[k][row["key"]] = (row["value"], row["sigma"])
    out = {}
    for k, vals in present.items():
        pts = []
        for r in sorted(by_vehicle[k[0]], key=lambda r: r["recorded_at"]):
            v = vals.get(r["key"])
            pts.append((r["recorded_at"], None if v is None else v[0], None if v is None else v[1]))
        out[k] = {"points": pts}
    return out


def detect(series_map: dict[tuple, dict]) -> list[dict]:
    flags = []
    for k, ser in sorted(series_map.items()):
        pts = ser["points"]
        have = [(d, v, s) for d, v, s in pts if v is not None]
        if not have:
            continue
        sig_fit = [s for _, _, s in have if s is not None and math.isfinite(s) and s > 0]
        by_day = defaultdict(list)
        for d, v, _ in pts:
            by_day[d[:10]].append(0.0 if v is None else v)
        if sig_fit:
            resolution = float(np.median(sig_fit))
            logs = [(d[:10], 0.0 if v is None else v,
                     resolution if v is None or s is None or not math.isfinite(s) or s <= 0 else s)
                    for d, v, s in pts]
        else:
            sc = _scatter_sigma(by_day)
            med = float(np.median([v for _, v, _ in have]))
            sc = max(sc if math.isfinite(sc) else 0.0, RATIO_FLOOR * abs(med), 1e-12)
            logs = [(d[:10], 0.0 if v is None else v, sc) for d, v, _ in pts]
        days = sorted({d for d, _, _ in logs})
        if len(days) < MIN_DAYS:
            continue
        m, s, chi_in, dof_in = [], [], 0.0, 0
        for day in days:
            y = np.array([v for d, v, _ in logs if d == day])
            e = np.array([q for d, _, q in logs if d == day])
            w = 1 / e ** 2
            mu = float(np.sum(w * y) / np.sum(w))
            m.append(mu)
            s.append(math.sqrt(1 / np.sum(w)))
            chi_in += float(np.sum(w * (y - mu) ** 2))
            dof_in += len(y) - 1
        # sigmas that understate the log-to-log scatter are scaled up by what the logs of one day show
        inflate = math.sqrt(max(1.0, chi_in / dof_in)) if dof_in else 1.0
        x = np.array([_day_number(d) for d in days])
        m, s = np.array(m), np.array(s) * inflate
        chi_c, chi_l, slope, slope_sig, (chi_s, kstep, a, b, step_sig) = _fits(x, m, s)
        gain = chi_c - min(chi_l, chi_s)
        ser.update(days=days, day_mean=list(m), day_sigma=list(s), inflate=inflate)
        if gain <= DELTA_CHI2:
            continue
        base = dict(zip(("vehicle", "wheel", "sensor", "effect", "param"), k))
        if chi_s < chi_l - STEP_OVER_DRIFT:
            flags.append({**base, "kind": "step", "day": days[kstep], "before": a, "after": b,
                          "change": b - a, "sigma": step_sig, "z": abs(b - a) / step_sig,
                          "significance": math.sqrt(gain)})
        else:
            span = x[-1] - x[0]
            flags.append({**base, "kind": "drift", "day": f"{days[0]}..{days[-1]}", "before": float(m[0]),
                          "after": float(m[-1]), "change": slope * span, "sigma": slope_sig * span,
                          "slope_per_day": slope, "z": abs(slope) / slope_sig, "significance": math.sqrt(gain)})
        ser["flag"] = flags[-1]
    return flags
