"""The online calibration's switches, report and state files (the kernels: ``gateway.engine.learn`` for the
Sin-Cos sensors, ``gateway.engine.learn_pitch`` for the tone wheels' tooth tables).

Learning is on by default, with its safety rules (README, "Online calibration"). ``LearningStore`` attaches to
an engine right after it is built (before any frame):

- ``enabled=False`` (``run --no-learning``) switches the kernels off: the samples pass unchanged;
- ``load()`` puts back each wheel's learned state from ``learning-<POS>.json`` in the state directory when the
  file matches the configuration (wheel, sensors, periods, ppr, and the ``--calibration`` corrections the samples
  and edge times get before learning: the learned parameters are relative to them); a file that does not match, or that cannot
  be read, is left alone and named in the log - learning starts from nothing;
- ``reset()`` (``run --reset-learning``) deletes the files and forgets;
- ``save()`` writes every wheel's file atomically (``gateway.statefile``: a temporary file in the same directory,
  fsync, rename, the directory fsynced): a crash or a power cut at any instant leaves the old file or the new one,
  never half of one (tested with SIGKILL at 200+ instants). Each save has a ``generation`` (one more than the
  newest loaded or saved) and ``saved_at``; ``load()`` says which generation it found, and removes a save's
  temporary left behind. The daemon saves on stop and every minute; a save that fails (full or read-only
  directory) is logged once, retried every ``SAVE_RETRY_S``, and its recovery logged; the old files stay.

The directory: ``$STATE_DIRECTORY`` (systemd's ``StateDirectory=``, /var/lib/can-gateway/<interface> for the
unit) else ``$XDG_STATE_HOME/can-gateway/<channel>`` (``~/.local/state/...``).
"""
from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import time
from pathlib import Path

import numpy as np

from . import statefile
from .codec import WHEELS
from .engine import learn as L
from .engine import learn_pitch as P
from .engine.learn_pitch import pitch_arrays, pitch_report
from .engine import wheel as W

log = logging.getLogger("gateway")
FORMAT = 2   # 2: with the tone wheel's tooth table
SAVE_PERIOD_S = 60.0
SAVE_RETRY_S = 5.0     # s between attempts while saving fails


def default_directory(channel: str) -> Path:
    state = os.environ.get("STATE_DIRECTORY")
    if state:
        return Path(state.split(":")[0])
    base = os.environ.get("XDG_STATE_HOME") or os.path.join(os.path.expanduser("~"), ".local", "state")
    return Path(base) / "can-gateway" / channel


def wheel_arrays(engine, pos: str):
    """(lf, li): views of the wheel's learning slots in the engine's state arrays."""
    w = WHEELS.index(pos)
    return engine.wf[w, W.WF_LEARN:W.WF_LEARN + L.LF_SIZE], engine.wi[w, W.WI_LEARN:W.WI_LEARN + L.LI_SIZE]


def _finite(x: float):
    """None for a value not learned yet (NaN): the report goes into JSON (``--stats``), which has no NaN."""
    return x if math.isfinite(x) else None


def wheel_report(engine, pos: str) -> dict:
    """State, learned parameters (V, %, deg; the 3rd harmonic in % of the amplitude, the channel delay in us and
    the quadrature at standstill it implies, in deg) with their sigmas, the candidate correction's parameters
    and those applied (the candidate once the verdict has proven it), and the counters of one wheel."""
    lf, li = wheel_arrays(engine, pos)
    p, s = lf[L.LF_P:L.LF_P + 6].tolist(), lf[L.LF_PS:L.LF_PS + 5].tolist()
    p += lf[L.LF_HP:L.LF_HP + 2].tolist() + lf[L.LF_DP:L.LF_DP + 2].tolist()
    s += lf[L.LF_HPS:L.LF_HPS + 2].tolist() + lf[L.LF_DPS:L.LF_DPS + 2].tolist()
    names = (*L.PARAM_NAMES, "harmonic3_re", "harmonic3_im", "quadrature_at_standstill", "channel_delay")
    unit = (1.0, 1.0, 100.0, 100.0, math.degrees(1.0), 100.0, 100.0, math.degrees(1.0), 1e6)
    tgt = lf[L.LF_TARGET:L.LF_TARGET + L.NCORR]
    candidate = [n for j, n in enumerate(L.PARAM_NAMES) if tgt[j] != L.IDENTITY[j]]
    candidate += ["channel_delay"] if tgt[L.CR_TAU] != 0.0 else []
    candidate += ["harmonic3"] if tgt[L.CR_HRE] != 0.0 or tgt[L.CR_HIM] != 0.0 else []
    idx = (0, 1, 2, 3, 4, 6, 7, 8, 9)      # p[5] is the amplitude
    return {
        "enabled": bool(li[L.LI_ENABLED]), "state": L.STATE_NAMES[int(li[L.LI_STATE])],
        "revolutions": int(li[L.LI_REVS]),
        "learned": {n: _finite(p[k] * unit[j]) for j, (n, k) in enumerate(zip(names, idx))},
        "sigma": {n: _finite(s[j] * unit[j]) for j, n in enumerate(names)},
        "candidate": candidate, "applied": candidate if li[L.LI_PROVEN] else [],
        "counters": {n: int(li[L.LI_CNT + j]) for j, n in enumerate(L.COUNTER_NAMES)},
    }


class LearningStore:
    """Switches and state files of one engine's online calibration (module docstring)."""

    def __init__(self, engine, directory, enabled: bool = True):
        self.engine = engine
        self.directory = Path(directory)
        self.enabled = enabled
        self.positions = [pos for pos, spec in engine.specs.items() if spec.has_sincos or spec.has_encoder]
        self._last_save = None
        self.generation = 0          # of the newest state loaded or saved
        self.save_failures = 0       # failed saves in a row (0: the last one went through)
        self._withdrawn = {pos: 0 for pos in self.positions}
        self._withdrawn_tables = {pos: 0 for pos in self.positions}
        self.fingerprints = {pos: self._fingerprint(pos) for pos in self.positions}
        for pos in self.positions:
            lf, li = wheel_arrays(engine, pos)
            lf[L.LF_PERIODS] = float(engine.specs[pos].periods)
        engine.set_learning(enabled)

    def _fingerprint(self, pos: str) -> dict:
        """What the learned state is valid for: the wheel's configuration and its starting correction."""
        e, w, spec = self.engine, WHEELS.index(pos), self.engine.specs[pos]
        off = e.est_off[w]
        h = hashlib.sha1(e.est_f[off[8]:off[9]].tobytes() + e.est_i[off[10]:off[11]].tobytes()).hexdigest()[:16]
        he = hashlib.sha1(e.est_f[off[12]:off[13]].tobytes() + e.est_i[off[14]:off[15]].tobytes()).hexdigest()[:16]
        return {"wheel": pos, "sensors": spec.sensors, "periods": int(spec.periods), "calibration": h,
                "ppr": int(spec.ppr), "encoder_calibration": he,
                "slots": [L.LF_SAVED_END, L.LI_SAVED_END, P.PF_SAVED_END, P.PI_SAVED_END]}

    def path(self, pos: str) -> Path:
        return self.directory / f"learning-{pos}.json"

    # ------------------------------------------------------------ start
    def load(self) -> list[str]:
        """Put back the matching state files; returns the wheels loaded."""
        if not self.enabled:
            return []
        loaded = []
        for gone in statefile.discard_unfinished(self.directory, ".learning-*.tmp") if self.directory.is_dir() else []:
            log.warning("%s: an unfinished save (the process died while writing it) discarded; the state file "
                        "beside it is the last whole one", gone)
        for pos in self.positions:
            p = self.path(pos)
            if not p.exists():
                continue
            try:
                doc = statefile.read_json(p)
                lf_saved = np.asarray(doc["lf"], float)
                li_saved = np.asarray(doc["li"], np.int64)
                pf_saved, pi_saved = np.asarray(doc["pf"], float), np.asarray(doc["pi"], np.int64)
                fp = doc["fingerprint"]
                if doc.get("format") != FORMAT or len(lf_saved) != L.LF_SAVED_END or len(li_saved) != L.LI_SAVED_END \
                        or len(pf_saved) != P.PF_SAVED_END or len(pi_saved) != P.PI_SAVED_END:
                    raise ValueError("format or size differs")
            except (OSError, ValueError, KeyError, TypeError) as exc:
                log.warning("%s: learned calibration not loaded (%s); learning from nothing", p, exc)
                continue
            if fp != self.fingerprints[pos]:
                diff = ", ".join(k for k in self.fingerprints[pos] if fp.get(k) != self.fingerprints[pos][k])
                log.warning("%s: learned calibration not loaded: made for another configuration (%s differs); "
                            "learning from nothing", p, diff)
                continue
            lf, li = wheel_arrays(self.engine, pos)
            lf[:L.LF_SAVED_END] = lf_saved
            li[:L.LI_SAVED_END] = li_saved
            li[L.LI_ENABLED] = 1
            if li[L.LI_PROVEN]:
                lf[L.LF_APPLIED:L.LF_APPLIED + L.NCORR] = lf[L.LF_TARGET:L.LF_TARGET + L.NCORR]   # in use at once
                li[L.LI_APPLYING] = 1
            pf, pi = pitch_arrays(self.engine, pos)
            pf[:P.PF_SAVED_END], pi[:P.PI_SAVED_END] = pf_saved, pi_saved
            loaded.append(pos)
            gen = doc.get("generation")
            if isinstance(gen, int):
                self.generation = max(self.generation, gen)
            log.info("%s learned state loaded from %s: generation %s, saved at %s", pos, p, gen,
                     doc.get("saved_at", "?"))
            if self.engine.specs[pos].has_encoder:
                tw = pitch_report(self.engine, pos)
                log.info("%s learned tooth table loaded from %s: %s after %d revolutions, %s", pos, p, tw["state"],
                         tw["revolutions"], "applied" if tw["applied"] else "not applied")
            if not self.engine.specs[pos].has_sincos:
                continue
            r = wheel_report(self.engine, pos)
            log.info("%s learned calibration loaded from %s: %s after %d revolutions, applied: %s", pos, p,
                     r["state"], r["revolutions"], ", ".join(r["applied"]) or "nothing")
        return loaded

    def reset(self) -> None:
        """Forget everything learned, files included (``--reset-learning``)."""
        for pos in self.positions:
            lf, li = wheel_arrays(self.engine, pos)
            periods, enabled = lf[L.LF_PERIODS], li[L.LI_ENABLED]
            L.learn_init(lf, li)
            lf[L.LF_PERIODS], li[L.LI_ENABLED] = periods, enabled
            P.pitch_init(*pitch_arrays(self.engine, pos))
            try:
                self.path(pos).unlink()
                log.info("%s learned calibration reset (%s deleted)", pos, self.path(pos))
            except FileNotFoundError:
                pass

    # ------------------------------------------------------------ running
    def save(self) -> bool:
        """Every wheel's state file, atomically; True when all went through. A failure is logged (once per
        episode; the gateway keeps running, the old files stay whole) and retried by ``maybe_save``."""
        if not self.enabled:
            return True
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            return self._failed(f"cannot create {self.directory} ({exc.strerror or exc})")
        generation = self.generation + 1
        saved_at = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        errors = []
        for pos in self.positions:
            lf, li = wheel_arrays(self.engine, pos)
            pf, pi = pitch_arrays(self.engine, pos)
            doc = {"format": FORMAT, "generation": generation, "saved_at": saved_at,
                   "fingerprint": self.fingerprints[pos],
                   "lf": lf[:L.LF_SAVED_END].tolist(), "li": li[:L.LI_SAVED_END].tolist(),
                   "pf": pf[:P.PF_SAVED_END].tolist(), "pi": pi[:P.PI_SAVED_END].tolist(),
                   "report": wheel_report(self.engine, pos) if self.engine.specs[pos].has_sincos else None,
                   "tone_wheel": pitch_report(self.engine, pos) if self.engine.specs[pos].has_encoder else None}
            text = json.dumps(doc, allow_nan=True)
            try:
                statefile.write_atomic(self.path(pos), text)
            except OSError as exc:
                errors.append(f"{pos}: {self.path(pos)} ({exc.strerror or exc})")
        statefile.fsync_dir(self.directory)      # the renames themselves survive a power cut
        if errors:
            return self._failed("; ".join(errors))
        self.generation = generation
        if self.save_failures:
            log.warning("learned calibration saved again (generation %d) after %d failed attempts", generation,
                        self.save_failures)
        self.save_failures = 0
        return True

    def _failed(self, why: str) -> bool:
        self.save_failures += 1
        if self.save_failures == 1 or self.save_failures % 100 == 0:
            log.warning("learned calibration not saved: %s; the files keep the last whole save, retrying every "
                        "%.0f s (%d failed attempts)", why, SAVE_RETRY_S, self.save_failures)
        return False

    def maybe_save(self, now: float) -> bool:
        """Save when SAVE_PERIOD_S has passed since the last save (``now``: any monotonic clock, s)."""
        if self._last_save is None:
            self._last_save = now
        if now - self._last_save < (SAVE_RETRY_S if self.save_failures else SAVE_PERIOD_S):
            return False
        self._last_save = now
        self.save()
        return True

    def log_withdrawals(self) -> int:
        """Log each wheel's corrections withdrawn since the last call (a correction that made it worse)."""
        n = 0
        for pos in self.positions:
            lf, li = wheel_arrays(self.engine, pos)
            k = int(li[L.LI_CNT + L.C_WITHDRAWN])
            if k > self._withdrawn[pos]:
                log.warning("%s learned Sin-Cos correction withdrawn (worse than none against the %s); %d so far",
                            pos, "tone wheel" if self.engine.specs[pos].has_encoder else "speed's smoothness", k)
                n += k - self._withdrawn[pos]
                self._withdrawn[pos] = k
            k = int(pitch_arrays(self.engine, pos)[1][P.PI_CNT + P.C_WITHDRAWN])
            if k > self._withdrawn_tables[pos]:
                log.warning("%s learned tooth table withdrawn (worse than none against the %s); %d so far", pos,
                            "Sin-Cos speed" if self.engine.specs[pos].has_sincos else "speed's smoothness", k)
                n += k - self._withdrawn_tables[pos]
                self._withdrawn_tables[pos] = k
        return n


async def keep_saved(store: LearningStore, period: float = 1.0) -> None:
    """The daemon's companion task: logs withdrawals each second, saves every SAVE_PERIOD_S (it runs in the
    engine's event loop, so a save never sees an engine call half done)."""
    import asyncio
    import time
    while True:
        await asyncio.sleep(period)
        store.log_withdrawals()
        store.maybe_save(time.monotonic())
