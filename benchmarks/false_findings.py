"""False findings and detection rates of `can-gateway analyze` on simulated logs whose truth is known.

    .venv/bin/python benchmarks/false_findings.py --json PATH [--small] [--jobs N]

What it measures:

1. False findings. A corpus of CLEAN logs from the project's simulator (``gateway.sim``; sensors at the ICD's
   defaults, no imperfection at all), front-left wheel only, with the Sin-Cos sensor alone, the tone wheel
   alone and both, over varied motion: constant speed (10, 40, 120 rad/s), crawl, high speed, reversals
   (Sin-Cos only: a tone wheel has no direction), ABS slip cycling, stop-and-go, slow sweeps with a speed
   ripple at and near the wheel's rotation frequency, smooth band-limited random drives and a true
   torsional oscillation, each with several seeds. Every section of the result (wheel x sensor x model:
   ``res["wheels"]["FL"][KIND]``, and the pair's ``res["between_sensors"]["FL"]``) gets a verdict:

   ``clean``    no effect added and "Nothing left to explain";
   ``motion``   no effect added and "Structure remains, but it is wheel motion" (named as motion: correct
                for real motion the one-revolution reference cannot follow, NOT a false finding);
   ``finding``  an effect added or any other unexplained structure: a false finding, since the log is clean.

   The false-finding rate is sections with a finding / sections.

2. Detection. Every catalogued effect (``gateway.analysis.REGISTRY`` plus the pair's
   ``sensor_relative_delay``) is injected alone, at a size a test engineer would want found (``INJECTIONS``
   states each size), on the same motions and sensor sets wherever it is physically applicable (no Sin-Cos
   effect on a tone-wheel-only log, no latency between the sensors on a log without acceleration), and
   counted as detected when its catalogue name appears among the effects of the section it belongs to.

Output: a JSON file with every log's motion, sensors, seed, injected effect, every section's verdict, effect
names and the first 200 characters of its unexplained text, plus the summary; and on stdout Markdown tables
of the false-finding rate overall and per motion, the detection rate per effect and per effect x motion,
and the list of false findings (log, section, text).

``--small`` runs 12 clean logs (one per motion) and each effect once (for tests and quick checks);
``--jobs N`` analyses N logs at a time in separate processes. Seeds are fixed: a run is reproducible. Each
log and its report live in a temporary directory that is removed after the analysis.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
import traceback
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from gateway.analysis import analyze  # noqa: E402
from gateway.config import build_config  # noqa: E402
from gateway.sim import SinCosSensor, generate_frames, make_scenario, write_log  # noqa: E402
from gateway.sim.ecu import sensors_for  # noqa: E402
from gateway.sim.scenarios import WHEELS, Scenario, WheelMotion, _grid  # noqa: E402

WHEEL = "FL"
RADIUS = 0.30                       # m, the simulator's and the gateway's default rolling radius
NOTHING = "Nothing left to explain"
MOTION = "Structure remains, but it is wheel motion"
TEXT_CHARS = 200
SENSOR_SETS = ("sincos", "encoder", "sincos+encoder")
FULL_SEEDS = (1, 2)
INJECTION_SEED = 1


# ================================================================ motions
def _free_rolling(name: str, t: np.ndarray, omega: np.ndarray) -> Scenario:
    """A scenario whose every wheel follows ``omega`` and whose VEHICLE_REF is that wheel rolling freely."""
    wheels = {w: WheelMotion(t, omega, np.gradient(omega, t)) for w in WHEELS}
    return Scenario(name, float(t[-1]), wheels, np.abs(omega) * RADIUS, t, {})


def _smooth_step(t: np.ndarray, start: float, end: float) -> np.ndarray:
    """0 before ``start``, 1 after ``end``, a half cosine in between (finite acceleration, no jerk jump)."""
    s = np.clip((t - start) / (end - start), 0.0, 1.0)
    return 0.5 * (1.0 - np.cos(np.pi * s))


def stop_and_go(seed: int) -> Scenario:
    """Cruise at 30 rad/s, brake smoothly to standstill, stand still for 1 s, drive away to 40 rad/s."""
    t = _grid(8.0)
    omega = 30.0 * (1.0 - _smooth_step(t, 1.5, 3.0)) + 40.0 * _smooth_step(t, 4.0, 6.0)
    return _free_rolling("stop-and-go", t, omega)


def sweep_with_ripple(seed: int, duration: float = 20.0) -> Scenario:
    """The slow drive-away of ../shared/data/clean-sweep-30s on a shorter period:
    omega = 5 + 115 sin^2(pi t / T) + 2 sin(2 pi 0.7 t): the 0.7 Hz ripple crosses the wheel's rotation
    frequency (0.7 Hz at 4.4 rad/s) near the ends."""
    t = _grid(duration)
    omega = 5.0 + 115.0 * np.sin(np.pi * t / duration) ** 2 + 2.0 * np.sin(2 * np.pi * 0.7 * t)
    return _free_rolling("sweep-ripple", t, omega)


def sweep_with_ripple_at_rotation(seed: int, duration: float = 12.0) -> Scenario:
    """A low-speed sweep 3 .. 7 rad/s with a 1 rad/s ripple at 0.7 Hz, the wheel's own rotation rate at
    4.4 rad/s: omega = 4 + 2 sin^2(pi t / T) + sin(2 pi 0.7 t) - a speed ripple at once per revolution."""
    t = _grid(duration)
    omega = 4.0 + 2.0 * np.sin(np.pi * t / duration) ** 2 + 1.0 * np.sin(2 * np.pi * 0.7 * t)
    return _free_rolling("sweep-ripple-at-rotation", t, omega)


def random_drive(seed: int, duration: float = 10.0, mean: float = 60.0, spread: float = 25.0,
                 cutoff_hz: float = 0.3) -> Scenario:
    """Band-limited random speed: white noise low-passed at ``cutoff_hz`` (FFT brick wall), scaled to
    ``spread`` rad/s RMS around ``mean``, kept above 5 rad/s; seeded."""
    t = _grid(duration)
    rng = np.random.default_rng(1000 + seed)
    knots = np.arange(0.0, duration + 0.05, 0.05)           # 20 Hz knots, interpolated to the fine grid
    spec = np.fft.rfft(rng.normal(size=len(knots)))
    spec[np.fft.rfftfreq(len(knots), 0.05) > cutoff_hz] = 0.0
    wave = np.fft.irfft(spec, len(knots))
    wave = spread * wave / np.std(wave)
    omega = np.maximum(mean + np.interp(t, knots, wave), 5.0)
    # the linear interpolation has corners at the knots: smooth them with a 0.1 s Hann window
    kernel = np.hanning(1001)
    omega = np.convolve(np.pad(omega, 500, mode="edge"), kernel / kernel.sum(), mode="valid")
    return _free_rolling("random-drive", t, omega)


@dataclass(frozen=True)
class Motion:
    """A clean motion of the corpus: how to build it, which sensor sets may see it, whether it accelerates
    (a latency between the two sensors shows only while the wheel's speed changes)."""

    name: str
    build: Callable[[int], Scenario]
    sensor_sets: tuple[str, ...] = SENSOR_SETS
    accelerates: bool = True


def project_scenario(name, duration, speed=None):
    """A builder of the simulator's named scenario (``make_scenario``); the seed is the ECUs', not the motion's."""
    return lambda seed: make_scenario(name, duration, radius=RADIUS, speed=speed)


MOTIONS = {m.name: m for m in (
    Motion("constant-10", project_scenario("constant", 6.0, 10.0), accelerates=False),
    Motion("constant-40", project_scenario("constant", 6.0, 40.0), accelerates=False),
    Motion("constant-120", project_scenario("constant", 6.0, 120.0), accelerates=False),
    Motion("crawl", project_scenario("crawl", 10.0)),
    Motion("highspeed", project_scenario("highspeed", 4.0), accelerates=False),
    Motion("reverse", project_scenario("reverse", 8.0), sensor_sets=("sincos",)),
    Motion("abs", project_scenario("abs", 4.5)),
    Motion("stop-and-go", stop_and_go),
    Motion("sweep-ripple", sweep_with_ripple),
    Motion("sweep-ripple-at-rotation", sweep_with_ripple_at_rotation),
    Motion("random-drive", random_drive),
    Motion("torsional", project_scenario("torsional", 6.0)),
)}


# ================================================================ injected effects
@dataclass
class ConjugateHarmonicSinCos(SinCosSensor):
    """Sin-Cos sensor with a 3rd harmonic turning the other way, exp(-3j th) (catalogue sincos_harmonic_m3):
    the sine flattened, the cosine peaked, by ``harmonic_m3`` of the amplitude (added in ADC codes)."""

    harmonic_m3: float = 0.0

    def sample(self, motion, t, rng):
        rs, rc, over = super().sample(motion, t, rng)
        th = self.periods * motion.at(t)[0]
        lsb = 0.0025
        rs = rs - np.rint(self.amplitude * self.harmonic_m3 * np.sin(3 * th) / lsb).astype(np.int64)
        rc = rc + np.rint(self.amplitude * self.harmonic_m3 * np.cos(3 * th) / lsb).astype(np.int64)
        return rs, rc, over


@dataclass(frozen=True)
class Injection:
    """One catalogued effect at a realistic size: the simulator fields that make it, where it must be found.

    ``needs``: the sensor it belongs to (``sincos``, ``encoder``), ``pair`` (both on the wheel) or ``any``;
    ``section``: the result section its name must appear in; ``radius``: the rolling radius configured in
    the gateway when the effect is a radius error (the simulated wheel rolls on RADIUS)."""

    name: str
    size: str
    sim: dict = field(default_factory=dict)
    needs: str = "sincos"
    section: str = "sincos"
    needs_acceleration: bool = False
    radius: float | None = None
    harmonic_m3: float = 0.0


INJECTIONS = {i.name: i for i in (
    Injection("sincos_offset", "offset_sin 0.02 V", {"sincos.offset_sin": 0.02}),
    Injection("sincos_gain", "gain_sin 1.01 (1 %)", {"sincos.gain_sin": 1.01}),
    Injection("sincos_quadrature", "quadrature 1 deg", {"sincos.quadrature": math.radians(1.0)}),
    Injection("sincos_channel_delay", "channel delay 20 us", {"sincos.channel_delay": 20e-6}),
    Injection("sincos_harmonic_3", "3rd harmonic 0.5 %", {"sincos.harmonic3": 0.005}),
    Injection("sincos_harmonic_m3", "conjugate 3rd harmonic 0.5 %", harmonic_m3=0.005),
    Injection("sincos_amplitude_revolution", "amplitude once per revolution 1 %",
              {"sincos.amplitude_revolution": 0.01}),
    Injection("sincos_offset_drift", "offset_sin drifting 2 mV/s", {"sincos.offset_rate_sin": 0.002}),
    Injection("sincos_clock_rate", "Sin-Cos ECU clock 100 ppm", {"sincos_drift_ppm": 100.0}),
    Injection("encoder_clock_rate", "tone-wheel ECU clock 100 ppm", {"encoder_drift_ppm": 100.0},
              needs="encoder", section="encoder"),
    Injection("tonewheel_tooth_pitch", "tooth pitch error 0.5 % of a pitch RMS",
              {"encoder.pitch_error": 0.005, "encoder.seed": 7}, needs="encoder", section="encoder"),
    Injection("tonewheel_eccentricity", "eccentricity 0.5 mrad",
              {"encoder.eccentricity": 0.0005, "encoder.eccentricity_phase": 0.7},
              needs="encoder", section="encoder"),
    Injection("rolling_radius", "configured radius 1 % too large (0.303 m on a 0.300 m wheel)", needs="any",
              section="wheel_speed_vs_ref", radius=RADIUS * 1.01),
    Injection("sensor_relative_delay", "Sin-Cos ECU latency 2 ms (the tone wheel's none)",
              {"sincos_latency_s": 0.002}, needs="pair", section="between_sensors", needs_acceleration=True),
)}

#: catalogued effects not injected: they need more than one wheel or a yaw rate (the corpus is one wheel
#: rolling freely against its own VEHICLE_REF), or the reference delayed - which the simulator has not
NOT_INJECTED = ("cornering", "axle_path_radius", "lateral_load_transfer", "longitudinal_slip",
                "speed_signal_delay", "radius_growth")


def applicable(injection: Injection, motion: Motion, sensors: str) -> bool:
    """Whether the effect can physically show in a log of this motion seen by these sensors."""
    fitted = set(sensors.split("+"))
    if injection.needs == "pair" and fitted != {"sincos", "encoder"}:
        return False
    if injection.needs in ("sincos", "encoder") and injection.needs not in fitted:
        return False
    return motion.accelerates or not injection.needs_acceleration


# ================================================================ cases
@dataclass(frozen=True)
class Case:
    """One log to simulate and analyse: a motion, the sensors fitted, the seed, an injected effect or none."""

    motion: str
    sensors: str
    seed: int
    effect: str | None = None

    @property
    def label(self) -> str:
        return f"{self.motion}/{self.sensors}/seed{self.seed}" + (f"/{self.effect}" if self.effect else "")


def clean_corpus(small: bool = False) -> list[Case]:
    """Clean logs: every motion x its sensor sets x FULL_SEEDS; ``small``: one log per motion, the sensor
    sets taken in turn."""
    if small:
        return [Case(m.name, m.sensor_sets[i % len(m.sensor_sets)], 1) for i, m in enumerate(MOTIONS.values())]
    return [Case(m.name, s, seed) for m in MOTIONS.values() for s in m.sensor_sets for seed in FULL_SEEDS]


def quick_corpus() -> list[Case]:
    """Eight clean logs across motions and sensor sets, small enough for the test suite (each gives at least
    one section: the tone wheel alone at crawl speed gives none)."""
    return [Case("constant-40", "sincos+encoder", 1), Case("crawl", "sincos", 1), Case("reverse", "sincos", 1),
            Case("abs", "sincos+encoder", 1), Case("stop-and-go", "encoder", 1),
            Case("sweep-ripple", "sincos+encoder", 1), Case("sweep-ripple-at-rotation", "encoder", 1),
            Case("torsional", "sincos+encoder", 1)]


def injection_corpus(small: bool = False) -> list[Case]:
    """Each effect on every applicable motion x sensor set (seed INJECTION_SEED); ``small``: each effect
    once, on the random drive seen by both sensors."""
    cases = []
    for inj in INJECTIONS.values():
        options = [(m, s) for m in MOTIONS.values() for s in m.sensor_sets if applicable(inj, m, s)]
        if small:
            preferred = [o for o in options if o[0].name == "random-drive"]
            options = sorted(preferred or options, key=lambda o: (o[1] != "sincos+encoder",))[:1]
        cases += [Case(m.name, s, INJECTION_SEED, inj.name) for m, s in options]
    return cases


# ================================================================ one log
def wheel_spec(case: Case) -> str:
    """The ``--wheel`` spec the analysis is given: the sensors fitted (and a wrong radius when injected)."""
    inj = INJECTIONS.get(case.effect) if case.effect else None
    spec = f"{WHEEL}:sensors={case.sensors}"
    if inj is not None and inj.radius is not None:
        spec += f",radius={inj.radius:g}"
    return spec


def simulate_log(case: Case, path: Path) -> None:
    """Write the case's candump log: its motion, the sensors at ICD defaults plus the injected effect."""
    scenario = MOTIONS[case.motion].build(case.seed)
    inj = INJECTIONS.get(case.effect) if case.effect else None
    sensors = sensors_for(build_config(None, (f"{WHEEL}:sensors={case.sensors}",)), inj.sim if inj else {})
    if inj is not None and inj.harmonic_m3:
        sensors[WHEEL].sincos = ConjugateHarmonicSinCos(harmonic_m3=inj.harmonic_m3)
    write_log(path, generate_frames(scenario, sensors, seed=case.seed))


def section_verdict(entry: dict) -> str:
    """``clean``, ``motion`` (structure named as wheel motion) or ``finding`` for one result section."""
    if entry.get("effects"):
        return "finding"
    text = entry.get("unexplained")
    if text is None:                          # between_sensors: effects (and a configuration error) only
        return "finding" if entry.get("configuration") else "clean"
    if text.startswith(NOTHING):
        return "clean"
    return "motion" if text.startswith(MOTION) else "finding"


def result_sections(res: dict) -> dict[str, dict]:
    """Every section of an analysis result, keyed WHEEL/KIND (and WHEEL/between_sensors)."""
    out = {}
    for w, kinds in res["wheels"].items():
        for kind, entry in kinds.items():
            out[f"{w}/{kind}"] = entry
    for w, entry in res.get("between_sensors", {}).items():
        out[f"{w}/between_sensors"] = entry
    return out


def section_record(entry: dict) -> dict:
    text = entry.get("unexplained")
    if text is None and entry.get("configuration"):
        text = entry["configuration"]
    return {"verdict": section_verdict(entry),
            "effects": [e["name"] for e in entry.get("effects", [])],
            # rivals the report names beside a selected effect: this log cannot tell them apart
            "inseparable": [r["name"] for e in entry.get("effects", []) for r in e.get("inseparable_from", [])],
            "text": (text or "")[:TEXT_CHARS]}


def analyse_case(case: Case) -> dict:
    """Simulate, analyse (report in a removed temporary directory) and record every section's verdict; for an
    injected effect also whether it was found under its catalogue name in its section."""
    t0 = time.monotonic()
    error = None
    with tempfile.TemporaryDirectory(prefix="false-findings-") as tmp:
        path = Path(tmp) / "sim.log"
        simulate_log(case, path)
        try:
            res = analyze(path, Path(tmp) / "report", plots=False, wheel_specs=(wheel_spec(case),))
        except Exception as exc:          # a crash on a log is a result too: recorded, the run goes on
            where = traceback.extract_tb(exc.__traceback__)[-1]
            error = f"{type(exc).__name__}: {exc} ({Path(where.filename).name}:{where.lineno})"
            res = {"wheels": {}}
    sections = {k: section_record(e) for k, e in result_sections(res).items()}
    rec = {**asdict(case), "label": case.label, "sections": sections, "error": error,
           "elapsed_s": time.monotonic() - t0}
    if case.effect:
        inj = INJECTIONS[case.effect]
        target = sections.get(f"{WHEEL}/{inj.section}")
        rec["size"] = inj.size
        rec["section"] = f"{WHEEL}/{inj.section}"
        rec["section_present"] = target is not None
        rec["detected"] = bool(target and case.effect in target["effects"])
        # named as what this log cannot tell the selected effect from (``selection.INSEPARABLE``)
        rec["named_inseparable"] = bool(target and not rec["detected"] and
                                        case.effect in target.get("inseparable", []))
    return rec


def analyse_cases(cases: list[Case], jobs: int = 1, progress=None) -> list[dict]:
    """``analyse_case`` over all cases, ``jobs`` processes at a time; records in the order of ``cases``."""
    say = progress or (lambda *_: None)
    if jobs <= 1:
        out = []
        for i, c in enumerate(cases):
            out.append(analyse_case(c))
            say(f"[{i + 1}/{len(cases)}] {c.label}: {out[-1]['elapsed_s']:.1f} s")
        return out
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        out = []
        for i, rec in enumerate(pool.map(analyse_case, cases)):
            out.append(rec)
            say(f"[{i + 1}/{len(cases)}] {rec['label']}: {rec['elapsed_s']:.1f} s")
        return out


# ================================================================ summaries
def false_findings(clean: list[dict]) -> list[dict]:
    """(log, motion, section, effects, text) of every section of a clean log with a finding, and of every
    clean log the analysis failed on (section ``analyze``, the error as text)."""
    out = []
    for r in clean:
        if r.get("error"):
            out.append({"log": r["label"], "motion": r["motion"], "section": "analyze", "effects": [],
                        "text": "ERROR " + r["error"][:TEXT_CHARS]})
        out += [{"log": r["label"], "motion": r["motion"], "section": k, "effects": s["effects"], "text": s["text"]}
                for k, s in r["sections"].items() if s["verdict"] == "finding"]
    return out


def _rate(k, n):
    return k / n if n else math.nan


def false_finding_rates(clean: list[dict]) -> dict:
    """Sections, findings, named-as-motion, logs the analysis failed on (``errors``) or gave no section at all
    (``no_section``: every sensor skipped, too little data) and the false-finding rate overall, per motion,
    per sensor set and per section kind."""
    def tally(records, key):
        out = {}
        for r in records:
            if r.get("error") or not r["sections"]:
                t = out.setdefault(key(r, f"{WHEEL}/analyze"), {"sections": 0, "findings": 0, "motion": 0})
                which = "errors" if r.get("error") else "no_section"
                t[which] = t.get(which, 0) + 1
            for sec, s in r["sections"].items():
                k = key(r, sec)
                t = out.setdefault(k, {"sections": 0, "findings": 0, "motion": 0})
                t["sections"] += 1
                t["findings"] += s["verdict"] == "finding"
                t["motion"] += s["verdict"] == "motion"
        for t in out.values():
            t.setdefault("errors", 0)
            t.setdefault("no_section", 0)
            t["rate"] = _rate(t["findings"], t["sections"])
        return out

    empty = {"sections": 0, "findings": 0, "motion": 0, "errors": 0, "no_section": 0, "rate": math.nan}
    return {"overall": tally(clean, lambda r, s: "all").get("all", empty), "logs": len(clean),
            "per_motion": tally(clean, lambda r, s: r["motion"]),
            "per_sensors": tally(clean, lambda r, s: r["sensors"]),
            "per_section": tally(clean, lambda r, s: s.split("/", 1)[1])}


def detection_rates(injected: list[dict]) -> dict:
    """Detected / injected per effect, per motion and per effect x motion. A log the analysis failed on counts
    as injected and not detected (and in ``errors``), so does one where the effect's section is absent (the
    analysis skipped it: ``no_section``); ``also_named``: other effects named in the same section, per effect."""
    per_effect, per_motion, matrix = {}, {}, {}
    for r in injected:
        for table, key in ((per_effect, r["effect"]), (per_motion, r["motion"]),
                           (matrix.setdefault(r["effect"], {}), r["motion"])):
            t = table.setdefault(key, {"injected": 0, "detected": 0, "inseparable": 0, "errors": 0,
                                       "no_section": 0})
            t["injected"] += 1
            t["detected"] += r["detected"]
            t["inseparable"] += bool(r.get("named_inseparable"))
            t["errors"] += bool(r.get("error"))
            t["no_section"] += r["section"] not in r["sections"] and not r.get("error")
    for table in [per_effect, per_motion, *matrix.values()]:
        for t in table.values():
            t["rate"] = _rate(t["detected"], t["injected"])
            t["rate_named"] = _rate(t["detected"] + t["inseparable"], t["injected"])
    for name, t in per_effect.items():
        t["size"] = INJECTIONS[name].size
        t["section"] = INJECTIONS[name].section
        also = {}
        for r in injected:
            if r["effect"] == name and r["section"] in r["sections"]:
                for other in r["sections"][r["section"]]["effects"]:
                    if other != name:
                        also[other] = also.get(other, 0) + 1
        t["also_named"] = also
    n = len(injected)
    found = sum(bool(r["detected"]) for r in injected)
    named = found + sum(bool(r.get("named_inseparable")) for r in injected)
    overall = {"injected": n, "detected": found, "inseparable": named - found, "rate": _rate(found, n),
               "rate_named": _rate(named, n)}
    return {"overall": overall, "per_effect": per_effect, "per_motion": per_motion, "per_effect_motion": matrix}


def _pct(x):
    return "-" if not isinstance(x, (int, float)) or math.isnan(x) else f"{100 * x:.0f} %"


def markdown_report(summary: dict) -> str:
    """The summary as Markdown tables, then the false findings one per line."""
    ff, det = summary["false_findings"], summary["detection"]
    header = ("sections | findings | named as motion | analyze failed (logs) | no section (logs) | "
              "false-finding rate |")

    def row(k, t):
        return (f"| {k} | {t['sections']} | {t['findings']} | {t['motion']} | {t['errors']} | {t['no_section']} | "
                f"{_pct(t['rate'])} |")

    rule = "|---|---:|---:|---:|---:|---:|---:|"
    lines = [f"## False findings on {ff['logs']} clean logs", "", "| motion | " + header, rule]
    lines += [row(k, t) for k, t in [*ff["per_motion"].items(), ("**overall**", ff["overall"])]]
    for title, key in (("sensor set", "per_sensors"), ("section", "per_section")):
        lines += ["", f"| {title} | " + header, rule]
        lines += [row(k, t) for k, t in ff[key].items()]
    lines += ["", "## Detection of injected effects (found under the catalogue name in the right section)", "",
              "| effect | size | section | detected | named as inseparable | section absent | analyze failed | "
              "rate | rate with inseparable | also named (logs) |", "|---|---|---|---:|---:|---:|---:|---:|---:|---|"]
    for name, t in det["per_effect"].items():
        also = ", ".join(f"{k} ({v})" for k, v in sorted(t["also_named"].items(), key=lambda kv: -kv[1]))
        lines.append(f"| {name} | {t['size']} | {t['section']} | {t['detected']}/{t['injected']} | "
                     f"{t.get('inseparable', 0)} | {t['no_section']} | {t['errors']} | {_pct(t['rate'])} | "
                     f"{_pct(t.get('rate_named', t['rate']))} | {also or '-'} |")
    o = det.get("overall")
    if o:
        lines.append(f"| **all effects** | | | {o['detected']}/{o['injected']} | {o['inseparable']} | | | "
                     f"{_pct(o['rate'])} | {_pct(o['rate_named'])} | |")
    lines += ["", "(named as inseparable: not selected, but named in the report as what the log cannot tell the "
              "selected effect from - a channel delay at constant speed is a quadrature error.)"]
    motions = list(det["per_motion"])
    if motions:
        lines += ["", "| effect \\ motion | " + " | ".join(motions) + " |", "|---|" + "---:|" * len(motions)]
        for name, row in det["per_effect_motion"].items():
            cells = [f"{row[m]['detected']}/{row[m]['injected']}" +
                     (f" ({row[m]['no_section']} absent)" if row[m]["no_section"] else "") if m in row else "n/a"
                     for m in motions]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        lines.append("| **all effects** | " + " | ".join(
            f"{_pct(det['per_motion'][m]['rate'])}" for m in motions) + " |")
    lines += ["", "(k absent: the effect's section was not in the result of k of those logs.)", "",
              f"Not injected (need several wheels, a yaw rate or a delayed reference): "
                  f"{', '.join(NOT_INJECTED)}.", "",
              f"## False findings ({len(summary['false_finding_list'])})", ""]
    lines += [f"- {f['log']} {f['section']}: effects {f['effects'] or 'none'}; {f['text']}"
              for f in summary["false_finding_list"]] or ["none"]
    return "\n".join(lines)


def summarise(clean: list[dict], injected: list[dict]) -> dict:
    """The summary of a run's records (also to redo the tables from a saved JSON's "clean" and "injected")."""
    return {"false_findings": false_finding_rates(clean), "false_finding_list": false_findings(clean),
            "detection": detection_rates(injected)}


def run(small: bool = False, jobs: int = 1, progress=None) -> dict:
    """The whole benchmark: clean corpus, then injections; records and summary."""
    t0 = time.monotonic()
    clean = analyse_cases(clean_corpus(small), jobs, progress)
    injected = analyse_cases(injection_corpus(small), jobs, progress)
    summary = summarise(clean, injected)
    return {"settings": {"small": small, "jobs": jobs, "wheel": WHEEL, "seeds": list(FULL_SEEDS),
                         "injection_seed": INJECTION_SEED,
                         "injections": {k: {"size": v.size, "sim": v.sim, "section": v.section,
                                            "radius": v.radius, "harmonic_m3": v.harmonic_m3}
                                        for k, v in INJECTIONS.items()},
                         "not_injected": list(NOT_INJECTED)},
            "clean": clean, "injected": injected, "summary": summary, "elapsed_s": time.monotonic() - t0}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", required=True, help="write all records and the summary here")
    ap.add_argument("--small", action="store_true", help="12 clean logs and each effect once")
    ap.add_argument("--jobs", type=int, default=1, help="logs analysed in parallel processes")
    args = ap.parse_args(argv)
    out = run(small=args.small, jobs=args.jobs, progress=lambda s: print(s, file=sys.stderr, flush=True))
    Path(args.json).write_text(json.dumps(out, indent=1, default=float))
    print(markdown_report(out["summary"]))
    print(f"\n{len(out['clean'])} clean and {len(out['injected'])} injected logs in {out['elapsed_s']:.0f} s "
          f"(--jobs {args.jobs}); records in {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
