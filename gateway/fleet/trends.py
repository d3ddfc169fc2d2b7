"""Which sensors' parameters moved beyond their uncertainty over the fleet's days: a drift or a sudden change.

Per vehicle, wheel, sensor, effect and parameter, the logs' values are averaged per day (weighted by their
fitted sigma). A log in which the effect was not selected counts as 0 at the resolution of the logs that
selected it (the held-out selection found nothing larger). Three models of the day means are compared by
chi-square: constant, linear in time (a drift), and one step between two days (a sudden change, e.g. a
tooth that broke). A series is flagged when the better of drift and step lowers chi-square by more than
``DELTA_CHI2`` against the constant; it is called a step when the step fits clearly better than the line.
Every flag carries that chi-square drop of its own model (``delta_chi2``, one extra parameter against the
constant) and the parameter's unit.

One change is one finding: a new tone wheel (a step of its tooth table) also moves the fitted eccentricity,
because the table's once-per-revolution part is fitted as eccentricity (see ``absorb_table_order1``).
"""
from __future__ import annotations

import datetime as dt
import math
from collections import defaultdict

import numpy as np

from .tasks import param_unit, table_order1_sigma

TOOTH_TABLE = ("tonewheel_tooth_pitch", "amplitude")
ONCE_PER_REV = ("tonewheel_eccentricity", "amplitude")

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


def _step_at(m, s, k):
    """The step between days k-1 and k, levels fitted: (chi-square, mean before, mean after, sigma of the step)."""
    w = 1.0 / s ** 2
    a = float(np.sum(w[:k] * m[:k]) / np.sum(w[:k]))
    b = float(np.sum(w[k:] * m[k:]) / np.sum(w[k:]))
    chi = float(np.sum(w[:k] * (m[:k] - a) ** 2) + np.sum(w[k:] * (m[k:] - b) ** 2))
    return chi, a, b, math.sqrt(1 / np.sum(w[:k]) + 1 / np.sum(w[k:]))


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
        chi, a, b, sig = _step_at(m, s, k)
        if chi < best[0]:
            best = (chi, k, a, b, sig)
    return chi_c, chi_l, float(coef[1]), float(math.sqrt(cov[1, 1])), best


def series(logs: list[dict], rows: list[dict]) -> dict[tuple, dict]:
    """Series per (vehicle, wheel, sensor, effect, param): per log (day, value or None, sigma), the unit, and
    for a tooth table per log its order-1 sigma (``order1_sigma``, see ``absorb_table_order1``).

    ``logs``: the fleet's finished logs (``key``, ``vehicle``, ``recorded_at``, ``status``); ``rows``: effect
    rows with ``key``."""
    ok = [r for r in logs if r.get("status") == "ok"]
    by_vehicle = defaultdict(list)
    for r in ok:
        by_vehicle[r["vehicle"]].append(r)
    present = defaultdict(dict)
    tables = defaultdict(dict)
    units = {}
    for row in rows:
        if row["effect"] == TOOTH_TABLE[0] and row["param"].startswith("tp_"):
            tables[(row["vehicle"], row["wheel"], row["sensor"], *TOOTH_TABLE)].setdefault(
                row["key"], {})[row["param"]] = row["value"]
        if not row.get("trend"):
            continue
        k = (row["vehicle"], row["wheel"], row["sensor"], row["effect"], row["param"])
        present[k][row["key"]] = (row["value"], row["sigma"])
        if row.get("unit") is not None:
            units[k] = row["unit"]
    out = {}
    for k, vals in present.items():
        ordered = sorted(by_vehicle[k[0]], key=lambda r: r["recorded_at"])
        pts = []
        for r in ordered:
            v = vals.get(r["key"])
            pts.append((r["recorded_at"], None if v is None else v[0], None if v is None else v[1]))
        out[k] = {"points": pts, "unit": units.get(k)}
        if k in tables:
            # per log: the sigma of the once-per-revolution part its table carries (None: no table fitted)
            out[k]["order1_sigma"] = [table_order1_sigma(tables[k][r["key"]]) if r["key"] in tables[k] else None
                                      for r in ordered]
    return out


def _day_means(pts):
    """(days, day numbers, day means, day sigmas, inflation) of one series' logs, None below ``MIN_DAYS``."""
    have = [(d, v, s) for d, v, s in pts if v is not None]
    if not have:
        return None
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
        return None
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
    return days, x, np.array(m), np.array(s) * inflate, inflate


def detect(series_map: dict[tuple, dict]) -> list[dict]:
    """The flags of every series (see the module's docstring), one finding per change of a tone wheel."""
    flags, fits = [], {}
    for k, ser in sorted(series_map.items()):
        dm = _day_means(ser["points"])
        if dm is None:
            continue
        days, x, m, s, inflate = dm
        chi_c, chi_l, slope, slope_sig, (chi_s, kstep, a, b, step_sig) = _fits(x, m, s)
        gain = chi_c - min(chi_l, chi_s)
        ser.update(days=days, day_mean=list(m), day_sigma=list(s), inflate=inflate)
        fits[k] = (days, m, s, min(chi_l, chi_s))
        if gain <= DELTA_CHI2:
            continue
        base = {**dict(zip(("vehicle", "wheel", "sensor", "effect", "param"), k)),
                "unit": ser.get("unit") or param_unit(k[3], k[4])}     # results of earlier runs have no unit
        if chi_s < chi_l - STEP_OVER_DRIFT:
            flags.append({**base, "kind": "step", "day": days[kstep], "before": a, "after": b,
                          "change": b - a, "sigma": step_sig, "z": abs(b - a) / step_sig,
                          "delta_chi2": chi_c - chi_s, "significance": math.sqrt(chi_c - chi_s)})
        else:
            span = x[-1] - x[0]
            flags.append({**base, "kind": "drift", "day": f"{days[0]}..{days[-1]}", "before": float(m[0]),
                          "after": float(m[-1]), "change": slope * span, "sigma": slope_sig * span,
                          "slope_per_day": slope, "z": abs(slope) / slope_sig, "delta_chi2": chi_c - chi_l,
                          "significance": math.sqrt(max(chi_c - chi_l, 0.0))})
        ser["flag"] = flags[-1]
    return absorb_table_order1(flags, series_map, fits)


def _flag_key(f: dict) -> tuple:
    return f["vehicle"], f["wheel"], f["sensor"], f["effect"], f["param"]


def _order1_by_side(ser: dict, day: str) -> tuple[float, float]:
    """RMS over the logs before ``day`` and from it of their tables' order-1 sigma (0 where no table was
    fitted: its order-1 part is below the resolution too)."""
    sides = ([], [])
    for (d, _, _), o in zip(ser["points"], ser.get("order1_sigma") or []):
        if o is not None and math.isfinite(o):
            sides[d[:10] >= day].append(o)
    return tuple(math.sqrt(float(np.mean(np.square(v)))) if v else 0.0 for v in sides)


def absorb_table_order1(flags: list[dict], series_map: dict[tuple, dict], fits: dict) -> list[dict]:
    """A tone wheel's tooth table that changed on day D also explains a change of its eccentricity on D.

    The rule, and why:
    - the once-per-revolution edge-angle error is the mounting's eccentricity plus the order-1 part of the
      teeth's own errors; one log cannot separate them (the same sinusoid of the edge angle), and
      ``tonewheel_tooth_pitch`` fits orders 2 .. N/2 only, so ``tonewheel_eccentricity`` carries both;
    - a new table is a new set of independent tooth errors, whose flat spectrum puts at order 1 what it puts
      at every other order: per component the mean square of its fitted coefficients (``table_order1_sigma``);
    - so on D the eccentricity's magnitude may step by the change of that order-1 part, whose projection has
      the variance ``sigma_before^2 + sigma_after^2`` (old and new table independent) - the magnitude moves by
      at most the vector's change;
    - the eccentricity is judged against that explanation: a step on D whose size has this variance as a
      prior (chi-square ``chi_step(D) + step^2 / (sigma_step^2 + sigma_table^2)``) against its best drift or
      step; only a drop beyond ``DELTA_CHI2`` (the same bar as any flag) is a change of the mounting too;
    - otherwise the eccentricity's flag is removed and listed in the tooth table's flag (``absorbed``): one
      change, one finding. A re-mount without a new table (no tooth-table step) is flagged as before.
    """
    by_key = {_flag_key(f): f for f in flags}
    absorbed = set()
    for key, table_flag in by_key.items():
        ecc_key = key[:3] + ONCE_PER_REV
        if key[3:] != TOOTH_TABLE or table_flag["kind"] != "step" or ecc_key not in by_key:
            continue
        days, m, s, chi_best = fits[ecc_key]
        k = next((i for i, d in enumerate(days) if d >= table_flag["day"]), len(days))
        if not 0 < k < len(days):
            continue
        chi_k, a, b, step_sig = _step_at(m, s, k)
        sigma_table = math.hypot(*_order1_by_side(series_map[key], table_flag["day"]))
        chi_table = chi_k + (b - a) ** 2 / (step_sig ** 2 + sigma_table ** 2)
        beyond = max(0.0, chi_table - chi_best)
        ecc_flag = by_key[ecc_key]
        ecc_flag.update(table_order1_sigma=sigma_table, delta_chi2_beyond_table=beyond)
        if beyond <= DELTA_CHI2:
            absorbed.add(ecc_key)
            series_map[ecc_key].pop("flag", None)
            table_flag.setdefault("absorbed", []).append(
                {field: ecc_flag[field] for field in ("effect", "param", "unit", "kind", "day", "before", "after",
                                                      "change", "delta_chi2", "table_order1_sigma",
                                                      "delta_chi2_beyond_table")})
    return [f for f in flags if _flag_key(f) not in absorbed]
