"""What the gateway had learned online (its WHEEL_DIAG frames in the log) against what ``analyze`` finds offline.

A log recorded with the gateway's outputs (``run --record``, or a replay's ``--out`` merged with its input)
carries each wheel's WHEEL_DIAG: with ``LearnState`` 2 (applied) its OffsetSin .. QuadratureError are the
online calibration's learned model of the Sin-Cos sensor (gateway/engine/run.py, ``learned_sensor_model``).
The offline side is the analysis' own fit of the same effects (its calibration: offsets, gain ratio,
quadrature; an effect it did not select counts as absent, 0), converted to WHEEL_DIAG's parameters (gains
relative to the mean amplitude, in %; quadrature in degrees). Both describe the raw sensor: the gateway
composes what it learned with a ``--calibration`` the recorded run applied (its offsets, gains and
quadrature; not its harmonics or expected radius, which WHEEL_DIAG does not carry).
"""
from __future__ import annotations

import math

import numpy as np

from ..codec import WHEELS
from ..engine.run import LEARN_APPLIED, LEARN_LEARNING, LEARN_OFF, LEARN_WITHDRAWN
from .io import decode_message

PARAMS = ("OffsetSin", "OffsetCos", "GainSin", "GainCos", "QuadratureError")
UNITS = {"OffsetSin": "V", "OffsetCos": "V", "GainSin": "%", "GainCos": "%", "QuadratureError": "deg"}
# agreement: two DIAG resolutions (2 mV, 0.1 %, 0.1 deg) plus what about 10 revolutions of online memory and
# the offline fit's scatter leave on a well-driven log (measured: within half of these on the simulator)
TOLERANCE = {"OffsetSin": 0.005, "OffsetCos": 0.005, "GainSin": 0.3, "GainCos": 0.3, "QuadratureError": 0.3}
STATE_NAMES = {LEARN_OFF: "off", LEARN_LEARNING: "learning", LEARN_APPLIED: "applied", LEARN_WITHDRAWN: "withdrawn"}


def gateway_learned(frames, db, t0: float) -> dict:
    """{wheel: the last WHEEL_DIAG with LearnState 2 and when that run of 2s began (s after ``t0``)}, for the
    wheels whose DIAG frames carry a learned state; LearnState counts for every wheel with DIAG frames."""
    out = {}
    for w in WHEELS:
        try:
            m = db.get_message_by_name(f"WHEEL_DIAG_{w}")
            m.get_signal_by_name("LearnState")
        except KeyError:
            continue
        fr = frames.get(m.frame_id)
        if fr is None or not len(fr):
            continue
        d = decode_message(m, fr)
        state = d["LearnState"].astype(int)
        counts = {name: int(np.sum(state == k)) for k, name in STATE_NAMES.items() if np.any(state == k)}
        entry = {"diag_frames": int(len(state)), "learn_states": counts}
        applied = np.flatnonzero(state == LEARN_APPLIED)
        if len(applied):
            last = int(applied[-1])
            first = last
            while first > 0 and state[first - 1] == LEARN_APPLIED:
                first -= 1
            first_ever = int(applied[0])
            entry.update({
                "learned": {p: float(d[p][last]) for p in PARAMS},
                "last_t": float(fr.t[last] - t0),
                "converged_t": float(fr.t[first] - t0),          # this run of "applied" began
                "first_applied_t": float(fr.t[first_ever] - t0),
                "withdrawn_after_applied": bool(np.any(state[first_ever:] == LEARN_WITHDRAWN)),
            })
        out[w] = entry
    return out


def offline_model(sec: dict | None, at_s: float | None = None) -> dict:
    """The analysis' calibration section of one wheel's Sin-Cos (``calibration.toml`` keys) as WHEEL_DIAG's
    parameters; an offset drift evaluated ``at_s`` s after the first sample."""
    sec = sec or {}
    o_s, o_c = float(sec.get("offset_sin", 0.0)), float(sec.get("offset_cos", 0.0))
    drift = sec.get("offset_drift")
    if drift:
        t = (at_s if at_s is not None else drift.get("t_ref_s", 0.0)) - drift.get("t_ref_s", 0.0)
        o_s = drift.get("offset_sin_v", 0.0) + drift.get("rate_sin_v_per_s", 0.0) * t
        o_c = drift.get("offset_cos_v", 0.0) + drift.get("rate_cos_v_per_s", 0.0) * t
    r = float(sec.get("gain_ratio", 1.0))               # sin / cos amplitude (calibration.SinCosCorrection)
    a_s, a_c = math.sqrt(r), 1.0 / math.sqrt(r)
    mean = 0.5 * (a_s + a_c)
    return {"OffsetSin": o_s, "OffsetCos": o_c, "GainSin": 100.0 * (a_s / mean - 1.0),
            "GainCos": 100.0 * (a_c / mean - 1.0), "QuadratureError": math.degrees(float(sec.get("quadrature", 0.0)))}


NO_LEARNED_STATE = "no learned state in this log"


def compare(learned: dict, calibration: dict, analysed=None) -> dict:
    """report.json's ``learned_vs_offline``: per wheel, learned (gateway) vs offline (analysis), the difference per
    parameter and a verdict; ``summary`` says whether the log had a learned state at all. ``analysed``: the
    wheels whose Sin-Cos the analysis fitted (None: all)."""
    out = {}
    for w, g in learned.items():
        if "learned" in g and analysed is not None and w not in analysed:
            out[w] = {**g, "verdict": "no offline Sin-Cos fit of this wheel to compare with"}
            continue
        if "learned" not in g:
            out[w] = {**g, "verdict": "no learned state in this log (LearnState never 2: "
                                      + ", ".join(f"{k} {v}" for k, v in g["learn_states"].items()) + ")"}
            continue
        sec = calibration.get("wheels", {}).get(w, {}).get("sincos")
        off = offline_model(sec, g["last_t"])           # both times from the log's first gateway input
        diff = {p: g["learned"][p] - off[p] for p in PARAMS}
        beyond = [p for p in PARAMS if abs(diff[p]) > TOLERANCE[p]]
        note = " (the learned quadrature includes the channel delay x the electrical speed)" \
            if sec and sec.get("channel_delay") else ""
        verdict = ("agree: every parameter within its tolerance" if not beyond else
                   "differ: " + ", ".join(f"{p} by {diff[p]:+.4g} {UNITS[p]} (tolerance {TOLERANCE[p]:g})"
                                          for p in beyond)) + note
        out[w] = {**g, "offline": off, "difference": diff, "tolerance": dict(TOLERANCE), "verdict": verdict}
    n = sum("offline" in e for e in out.values())
    any_learned = any("learned" in e for e in out.values())
    return {"summary": f"{n} wheel(s) with a learned state compared" if any_learned else NO_LEARNED_STATE,
            "wheels": out}


def markdown(section: dict) -> list[str]:
    """report.md's section: one table per wheel and its verdict line."""
    L = ["## Online calibration: learned by the gateway vs found offline", ""]
    if section["summary"] == NO_LEARNED_STATE:
        L += ["No learned state in this log (no WHEEL_DIAG frame with LearnState 2 'applied': record the "
              "gateway's outputs with learning on, `run --record`).", ""]
    for w, e in section["wheels"].items():
        if "offline" not in e:
            L += [f"{w}: {e['verdict']}.", ""]
            continue
        L.append(f"{w}: the gateway applied its learned correction from {e['first_applied_t']:.2f} s; the last "
                 f"run of LearnState 'applied' began at {e['converged_t']:.2f} s; values of its last such "
                 f"WHEEL_DIAG ({e['last_t']:.2f} s)"
                 + (" (withdrawn since its first application at least once)" if e["withdrawn_after_applied"] else "")
                 + ".")
        L.append("")
        L.append("| parameter | learned (gateway) | found offline | difference | tolerance |")
        L.append("|---|---|---|---|---|")
        for p in PARAMS:
            L.append(f"| {p} ({UNITS[p]}) | {e['learned'][p]:.4g} | {e['offline'][p]:.4g} | "
                     f"{e['difference'][p]:+.4g} | {e['tolerance'][p]:g} |")
        L += ["", f"Verdict: {e['verdict']}.", ""]
    return L
