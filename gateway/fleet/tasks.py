"""What one worker does for one log: hash it, run the single-log function, return a JSON-able result.

Each task catches every error of its log and returns it as the result (a corrupt log is a row with its error,
never the end of a run); only the loss of the worker itself reaches the scheduler, which reruns the task.
"""
from __future__ import annotations

import contextlib
import hashlib
import math
import os
import shutil
import socket
import tempfile
import time
import traceback
from pathlib import Path

import numpy as np

from .inventory import is_url

HASH_CHUNK = 1 << 20


def gateway_version() -> str:
    from importlib.metadata import PackageNotFoundError, version
    try:
        return version("can-gateway")
    except PackageNotFoundError:
        return "0+unknown"


def _open(path: str):
    if is_url(path):
        import fsspec
        return fsspec.open(path, "rb").open()
    return open(path, "rb")


def content_hash(path: str) -> str:
    h = hashlib.sha256()
    with _open(path) as fh:
        while chunk := fh.read(HASH_CHUNK):
            h.update(chunk)
    return h.hexdigest()


def identity(path: str) -> tuple[int, int]:
    """(size, mtime in ns) without reading the file: a rerun skips unchanged files without hashing them."""
    if is_url(path):
        import fsspec
        fs, p = fsspec.core.url_to_fs(path)
        info = fs.info(p)
        mtime = info.get("mtime") or info.get("LastModified") or 0
        return int(info["size"]), int(getattr(mtime, "timestamp", lambda: mtime)() * 1e9)
    st = os.stat(path)
    return st.st_size, st.st_mtime_ns


@contextlib.contextmanager
def local_copy(path: str, tmp: str):
    """A local file the single-log functions can read (python-can chooses the reader by suffix)."""
    if not is_url(path):
        yield path
        return
    suffixes = Path(path.split("?")[0]).suffixes
    # the format's suffix, and .gz after it: python-can chooses the reader by both
    local = os.path.join(tmp, "input" + "".join(suffixes[-2:] if suffixes[-1:] == [".gz"] else suffixes[-1:]))
    with _open(path) as src, open(local, "wb") as dst:
        shutil.copyfileobj(src, dst, HASH_CHUNK)
    yield local


def _worker_name() -> str:
    try:
        from distributed import get_worker
        return get_worker().address
    except (ImportError, ValueError):
        return f"{socket.gethostname()}:{os.getpid()}"


def _error(exc: BaseException) -> str:
    where = traceback.extract_tb(exc.__traceback__)[-1] if exc.__traceback__ else None
    loc = f" (at {Path(where.filename).name}:{where.lineno})" if where else ""
    return f"{type(exc).__name__}: {exc}".strip()[:500] + loc


def _vector_norm(params: dict, sigma: dict, names) -> tuple[float, float]:
    """|c| and its 1-sigma from independent component sigmas (first order)."""
    c = np.array([params[n] for n in names], float)
    s = np.array([sigma.get(n, np.nan) for n in names], float)
    norm = float(np.sqrt(np.sum(c * c)))
    return norm, float(np.sqrt(np.sum((c * s) ** 2)) / norm) if norm > 0 else float(np.sqrt(np.mean(s * s)))


# units of the rows the analysis' effect catalogue does not define
PAIR_UNITS = {("edges_per_revolution", "teeth_seen"): "teeth/rev", ("speed_ratio", "sincos_over_tonewheel"): "1",
              ("sensor_relative_delay", "sincos_lag_s"): "s", ("sensor_relative_delay", "bias_rad_s"): "rad/s"}


def param_unit(effect: str, param: str) -> str:
    """The unit of one row's value: the effect catalogue's (``gateway.analysis.effects``), rad for every
    tone-wheel parameter and magnitude (edge-angle errors), ``PAIR_UNITS`` for the two sensors' rows; "" for an
    effect the catalogue does not know."""
    if (effect, param) in PAIR_UNITS:
        return PAIR_UNITS[(effect, param)]
    if effect.startswith("tonewheel_"):
        return "rad"
    from ..analysis import REGISTRY
    e = REGISTRY.get(effect)
    return e.units.get(param, "") if e is not None else ""


def table_order1_sigma(tooth_params: dict) -> float:
    """Per-component sigma of the order-1 (once-per-revolution) part of a tooth table, from its fitted orders.

    ``tooth_params``: a ``tonewheel_tooth_pitch`` fit (``tp_c{m}``, ``tp_s{m}`` for m = 2 .. N/2), whose basis
    leaves order 1 out (eccentricity fits it). Independent tooth-edge errors have a flat spectrum: each order's
    cosine and sine carry the same variance, 2 sigma_tooth^2 / N, so order 1's is the mean square of the fitted
    components; the Nyquist cosine (``tp_c{N/2}`` without a sine) carries half of that and is left out."""
    components = {k: v for k, v in tooth_params.items() if k.startswith(("tp_c", "tp_s"))}
    if not components:
        return math.nan
    top = max(int(k[4:]) for k in components)
    if f"tp_s{top}" not in components:
        components.pop(f"tp_c{top}")
    return math.sqrt(float(np.mean(np.square(list(components.values()))))) if components else math.nan


def effect_rows(report: dict, ppr: dict | None = None) -> list[dict]:
    """One row per fitted parameter of every wheel and sensor (report.json of ``gateway.analysis.analyze``).

    The tone wheel's components are referred to the tooth counted first in the log, which is arbitrary, so
    each tone-wheel effect also gets its magnitude (``amplitude``, phase-free, ``trend`` True) and only that is
    followed over time; every other parameter is an absolute property of the sensor and is followed as is.
    The two sensors' speed ratio becomes the tone wheel's ``teeth_seen`` per revolution (``ppr`` / ratio, the
    configured ``ppr`` per wheel, default 48): the Sin-Cos sensor cannot gain periods, a tone wheel can lose a
    tooth."""
    rows = []
    for wheel, sensors in report.get("wheels", {}).items():
        for sensor, entry in sensors.items():
            for e in entry.get("effects", []):
                p, s = e.get("params") or {}, e.get("uncertainty") or {}
                tone = e["name"].startswith("tonewheel_")
                # the wheels against each other and VEHICLE_REF (rolling radius, tyre growth, slip) are the
                # vehicle's kinematics, which load and tyres change by the day: in the table, not followed
                own = sensor in ("sincos", "encoder")
                base = {"wheel": wheel, "sensor": sensor, "effect": e["name"],
                        "heldout_gain": float(e.get("heldout_gain", np.nan)),
                        "heldout_z": float(e.get("heldout_z", np.nan))}
                for name, value in p.items():
                    rows.append({**base, "param": name, "value": float(value), "sigma": float(s.get(name, np.nan)),
                                 "unit": param_unit(e["name"], name), "trend": own and not tone})
                if tone and p:
                    amp, sig = _vector_norm(p, s, list(p))
                    if e["name"] == "tonewheel_tooth_pitch":   # per-tooth pattern rms = |c| / sqrt(2)
                        amp, sig = amp / np.sqrt(2), sig / np.sqrt(2)
                    rows.append({**base, "param": "amplitude", "value": amp, "sigma": sig,
                                 "unit": param_unit(e["name"], "amplitude"), "trend": True})
    for wheel, bs in report.get("between_sensors", {}).items():
        base = {"wheel": wheel, "sensor": "pair", "heldout_gain": np.nan, "heldout_z": np.nan}
        if "speed_ratio" in bs:
            # no formal sigma: the fleet uses the log-to-log scatter (see trends.py)
            r = float(bs["speed_ratio"])
            rows.append({**base, "effect": "speed_ratio", "param": "sincos_over_tonewheel",
                         "value": r, "sigma": np.nan, "unit": param_unit("speed_ratio", "sincos_over_tonewheel"),
                         "trend": False})
            rows.append({**base, "sensor": "encoder", "effect": "edges_per_revolution", "param": "teeth_seen",
                         "value": (ppr or {}).get(wheel, 48) / r, "sigma": np.nan,
                         "unit": param_unit("edges_per_revolution", "teeth_seen"), "trend": True})
        for e in bs.get("effects", []):
            effect_name = e.get("name", "relative_delay")
            for name, value in (e.get("params") or {}).items():
                rows.append({**base, "effect": effect_name, "param": name,
                             "value": float(value), "sigma": float((e.get("uncertainty") or {}).get(name, np.nan)),
                             "unit": param_unit(effect_name, name),
                             "heldout_gain": float(e.get("heldout_gain", np.nan)), "trend": True})
    return rows


def _pprs(wheel_specs) -> dict:
    from ..config import WheelSpec, parse_wheel_spec
    specs = [parse_wheel_spec(t) for t in wheel_specs]
    return {s.position: s.ppr for s in specs} or {w: WheelSpec(w).ppr for w in ("FL", "FR", "RL", "RR")}


def _counters(c: dict) -> dict:
    faults: dict[str, int] = {}
    for w, wc in c.get("wheels", {}).items():
        for name, n in wc.get("faults_raised", {}).items():
            faults[f"{w}.{name}"] = int(n)
    return {"frames": int(c.get("received", 0)), "accepted": int(c.get("accepted", 0)),
            "rejected": {k: int(v) for k, v in c.get("rejected", {}).items()},
            "lost": int(c.get("lost_input_frames", 0)), "faults": faults,
            "sent": int(sum(c.get("sent", {}).values()))}


EMPTY_SHA256 = hashlib.sha256(b"").hexdigest()


def empty_reason(path: str, sha: str) -> str | None:
    """Why a log has nothing in it, said as such (the single-log functions would say it has no gateway frames,
    as of another vehicle's log): a file of 0 bytes, or a ``.gz`` that holds 0 bytes."""
    if sha == EMPTY_SHA256:
        return "empty file (0 bytes): nothing to analyse"
    if path.split("?")[0].lower().endswith(".gz"):
        import gzip
        try:
            with _open(path) as fh, gzip.GzipFile(fileobj=fh) as gz:
                if gz.read(1) == b"":
                    return "empty file: the gzip file holds 0 bytes, nothing to analyse"
        except (OSError, EOFError):
            return None            # not gzip after all: the reader says what it is
    return None


def _identify(kind: str, path: str, version: str, skip_shas) -> tuple[dict, bool]:
    """The log's identity and content hash, and whether there is work to do (not unreadable, not empty, not
    done). An empty log is a failed result saying so (stored like any other: a rerun does not retry it)."""
    out = {"kind": kind, "path": path, "gateway_version": version, "worker": _worker_name(), "status": "failed"}
    try:
        size, mtime = identity(path)
        out.update(size=size, mtime_ns=mtime, sha256=content_hash(path))
    except Exception as exc:       # unreadable: reported with its error
        out.update(error=_error(exc), sha256=None, elapsed_s=0.0)
        return out, False
    if out["sha256"] in skip_shas:
        out["status"] = "already_done"
        return out, False
    why = empty_reason(path, out["sha256"])
    if why is not None:
        out.update(error=why, elapsed_s=0.0)
        return out, False
    return out, True


def analyze_task(path: str, skip_shas, version: str, wheel_specs=(), dbc=None, map_file=None) -> dict:
    """``gateway.analysis.analyze`` of one log (effects) and a ``replay_log`` of it (the gateway's counters)."""
    t0 = time.monotonic()
    out, todo = _identify("analyze", path, version, skip_shas)
    if not todo:
        return out
    from ..analysis import analyze
    from ..config import build_config
    from ..replay import replay_log
    with tempfile.TemporaryDirectory(prefix="fleet-") as tmp:
        try:
            with local_copy(path, tmp) as local:
                report = analyze(local, os.path.join(tmp, "report"), dbc=dbc, wheel_specs=tuple(wheel_specs),
                                 map_file=map_file, plots=False)
                out["report"] = report
                out["effects"] = effect_rows(report, _pprs(wheel_specs))
                cal = Path(tmp, "report", "calibration.toml")
                out["calibration_toml"] = cal.read_text() if cal.exists() else None
                out["status"] = "ok"
                if not map_file:       # a foreign vehicle's log has no gateway inputs to count
                    try:
                        cfg = build_config(None, tuple(wheel_specs), dbc=dbc)
                        out["counters"] = _counters(replay_log(local, os.path.join(tmp, "out.log"), cfg))
                    except Exception as exc:
                        out["counters_error"] = _error(exc)
        except Exception as exc:       # this log's fault, whatever it is: a row with the error
            out["error"] = _error(exc)
    out["elapsed_s"] = time.monotonic() - t0
    return out


# ---- replay -----------------------------------------------------------------------------------------------

def output_summary(frames) -> dict[str, np.ndarray]:
    """The gateway's outputs in a log, decoded (``gateway.outputs``), as flat arrays ``WHEEL/field``."""
    from ..outputs import decode_outputs
    flat = {}
    for w, cols in decode_outputs(frames).items():
        for k in ("t", "speed", "quality", "lock_t", "locked", "diag_t", "fault"):
            if k in cols:
                flat[f"{w}/{k}"] = np.asarray(cols[k], float)
    return flat


def _read_messages(path: str):
    import can
    reader = can.LogReader(path)
    try:
        yield from reader
    finally:
        stop = getattr(reader, "stop", None)
        if stop:
            stop()


def replay_task(path: str, skip_shas, version: str, config, calibration_text: str | None,
                baseline_in_log: bool) -> dict:
    """``replay_log`` of one log; its outputs decoded; with ``baseline_in_log`` also the outputs recorded in
    the log itself (a daemon's ``--record``), decoded the same way."""
    t0 = time.monotonic()
    out, todo = _identify("replay", path, version, skip_shas)
    if not todo:
        return out
    from ..replay import replay_log
    with tempfile.TemporaryDirectory(prefix="fleet-") as tmp:
        try:
            with local_copy(path, tmp) as local:
                cal = None
                if calibration_text is not None:
                    from ..calibration import calibration_from_dict
                    import tomllib
                    cal = calibration_from_dict(tomllib.loads(calibration_text))
                out_log = os.path.join(tmp, "out.log")
                info: dict = {}
                out["counters"] = _counters(replay_log(local, out_log, config, calibration=cal, info=info))
                out["replay_path"] = info.get("path")
                out["outputs"] = output_summary(_read_messages(out_log))
                if baseline_in_log:
                    out["recorded"] = output_summary(_read_messages(local))
                out["status"] = "ok"
        except Exception as exc:
            out["error"] = _error(exc)
    out["elapsed_s"] = time.monotonic() - t0
    return out
