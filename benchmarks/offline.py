"""Offline benchmark: ``can-gateway replay`` (the engine on the whole log, and in daemon-sized chunks) and ``analyze``.

    .venv/bin/python benchmarks/offline.py --json PATH [--quick] [--no-analyze] [--no-baseline]

Logs: the ``drive`` scenario of ``benchlogs.py`` (four wheels, both sensors, VEHICLE_REF,
about 2,900 frames/s, a healthy recording), generated once with the simulator into
``$GATEWAY_BENCH_CACHE`` (default ``~/.cache/can-gateway-bench``): 10 minutes = about
1.74 million frames; linearity at 1, 10 and 30 minutes (``--quick``: 0.5, 1, 2 minutes,
main log 1 minute).

Measured in the same run (ratios hold on a noisy machine):

replay            ``gateway.replay.replay_log`` (what ``can-gateway replay`` runs: the one engine, the
                  log in chunks of 65,536 frames) on the main log, candump in, candump out; best of
                  ``REPEAT`` runs, wall clock end to end (read, engine, write) and CPU
                  (``time.process_time``), plus the stages; ``engine_us_per_frame`` = engine stage / frames.
baseline          the same engine fed as the daemon feeds it, one 10 ms drain (29 frames) per call
                  (``replay_log(..., chunk=29)``), on the same log; its output file must be
                  byte-identical (chunk invariance).
linearity         fast replay at each length: seconds per million frames; a least-squares
                  fit time = fixed + per_frame * frames.
analyze           ``can-gateway analyze LOG --report DIR`` as a subprocess (default options, plots
                  included), wall clock and CPU (user + sys of the subprocess, ``os.wait4``); a failure is
                  recorded as such (exit code, last lines).
analyze_vs_baseline  ``--analyze-baseline DIR``: the same command run with the code of DIR (a checkout of
                  an earlier commit, e.g. ``git worktree add /tmp/base HEAD``, first on PYTHONPATH) and with
                  this tree's, alternately in the same run, with plots and with ``--no-plots`` (what ``fleet
                  analyze`` runs); CPU seconds of each and the ratio, and whether the two reports found the same
                  (effects per section). ``--analyze-only`` skips the replay measurements.
"""
from __future__ import annotations

import argparse
import filecmp
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

import benchlogs  # noqa: E402
from realtime import machine  # noqa: E402

REPEAT = 3
GOALS = {"replay_frames_per_s": 800_000, "engine_us_per_frame": 3.0, "analyze_s": 60.0}
DRAIN_FRAMES = 29   # frames of one 10 ms drain at full load (2,900 frames/s)


def timed_replay(log, out, chunk=None):
    from gateway.config import GatewayConfig
    from gateway.replay import replay_log
    info: dict = {}
    t0, c0 = time.perf_counter(), time.process_time()
    counters = replay_log(log, out, GatewayConfig(), info=info, **({"chunk": chunk} if chunk else {}))
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"wall_s": wall, "cpu_s": cpu, "frames": counters["received"], "outputs": sum(counters["sent"].values()),
            "path": info.get("path"), "chunk": info.get("chunk"), "stages_s": info.get("stages"),
            "engine_us_per_frame": 1e6 * info["stages"]["engine"] / max(1, counters["received"])}, counters


def best_of(log, out, n):
    runs = [timed_replay(log, out)[0] for _ in range(n)]
    best = min(runs, key=lambda r: r["wall_s"])
    return best, runs


def fps(r):
    return r["frames"] / r["wall_s"]


def run_analyze(log: Path, timeout: float, log_fn=print, code: Path | None = None, plots: bool = True,
                keep: Path | None = None) -> dict:
    """``can-gateway analyze LOG`` in a subprocess with the code of ``code`` (a checkout; default this tree) first
    on PYTHONPATH: wall clock, CPU (user + sys of the subprocess and its children, from ``os.wait4``), peak RSS.
    ``keep``: copy report.json there."""
    code = Path(code or HERE.parent).resolve()
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(code)] + [x for x in
                                                                      os.environ.get("PYTHONPATH", "").split(os.pathsep) if x])}
    with tempfile.TemporaryDirectory() as tmp:
        report = Path(tmp) / "report"
        out, err = Path(tmp) / "out.txt", Path(tmp) / "err.txt"
        cmd = [sys.executable, "-c", "from gateway.cli import main; main()", "analyze", str(log), "--report",
               str(report), "-q"] + ([] if plots else ["--no-plots"])
        t0 = time.perf_counter()
        with open(out, "w") as fo, open(err, "w") as fe:
            p = subprocess.Popen(cmd, stdout=fo, stderr=fe, env=env, cwd=str(code))
            deadline = time.monotonic() + timeout
            while True:
                pid, status, ru = os.wait4(p.pid, os.WNOHANG)
                if pid:
                    break
                if time.monotonic() > deadline:
                    p.kill()
                    os.wait4(p.pid, 0)
                    return {"ok": False, "error": f"timed out after {timeout:.0f} s", "analyze_s": None}
                time.sleep(0.05)
        wall = time.perf_counter() - t0
        p.returncode = os.waitstatus_to_exitcode(status)
        cpu = ru.ru_utime + ru.ru_stime
        base = {"code": str(code), "plots": plots, "wall_s": wall, "cpu_s": cpu, "user_s": ru.ru_utime,
                "sys_s": ru.ru_stime, "max_rss_mb": ru.ru_maxrss / 1024, "command": " ".join(cmd[3:])}
        if p.returncode:
            text = (err.read_text() or out.read_text()).strip().splitlines()
            return {**base, "ok": False, "exit_code": p.returncode, "analyze_s": None, "error": text[-5:]}
        if keep is not None and (report / "report.json").exists():
            keep.parent.mkdir(parents=True, exist_ok=True)
            keep.write_bytes((report / "report.json").read_bytes())
        return {**base, "ok": True, "analyze_s": wall, "files": sorted(x.name for x in report.iterdir()),
                "summary": out.read_text().strip().splitlines()[-1:],
                "effects": _effects_found(report / "report.json")}


def _effects_found(path: Path) -> dict | None:
    """Per section of report.json: the effects selected and the kinds of what remains (the 'same findings' check)."""
    if not path.exists():
        return None
    rep = json.loads(path.read_text())
    out = {}
    for w, secs in (rep.get("wheels") or {}).items():
        for kind, e in secs.items():
            out[f"{w} {kind}"] = {"effects": sorted(x["name"] for x in e.get("effects", [])),
                                  "findings": sorted({f.get("kind", "") + ":" + str(f.get("channel", ""))
                                                      for f in e.get("findings", [])}),
                                  "verdict": " ".join(str(e.get("unexplained", "")).split()[:3])}
    for w, bs in (rep.get("between_sensors") or {}).items():
        out[f"{w} between_sensors"] = {"effects": sorted(x["name"] for x in bs.get("effects", []) or [])}
    for kind, v in (rep.get("vehicle") or {}).items():
        out[f"vehicle {kind}"] = {"effects": sorted(x["name"] for x in v.get("effects", []))}
    return out


def analyze_vs_baseline(log: Path, baseline: Path, repeat: int = 1, say=print, timeout: float = 3600,
                        new: Path | None = None, keep: Path | None = None) -> dict:
    """``analyze`` of ``log`` with the baseline checkout's code and with this tree's, alternately, with and without
    plots: CPU seconds and the ratio per variant; the same findings in both (``_effects_found``)."""
    # the baseline checkout compiles its engine once into numba's cache (not timed)
    say(f"compiling the baseline's engine into numba's cache ({baseline}) ...")
    env = {**os.environ, "PYTHONPATH": str(Path(baseline).resolve())}
    subprocess.run([sys.executable, "-c", "from gateway.cli import main; main()", "compile"], env=env,
                   cwd=str(baseline), capture_output=True, text=True, timeout=timeout)
    res = {"baseline_code": str(Path(baseline).resolve()), "new_code": str(Path(new or HERE.parent).resolve()),
           "log": str(log), "repeat": repeat, "variants": {}}
    for plots in (True, False):
        label = "plots" if plots else "no_plots"
        runs = {"baseline": [], "new": []}
        for i in range(repeat):
            for side, code in (("baseline", baseline), ("new", new)):
                say(f"analyze ({label}) with the {side} code, run {i + 1}/{repeat} ...")
                r = run_analyze(log, timeout, code=code, plots=plots,
                                keep=None if keep is None else Path(keep) / f"{side}_{label}_{i + 1}.json")
                say(f"  {'%.1f s CPU, %.1f s wall, %.0f MB' % (r['cpu_s'], r['wall_s'], r['max_rss_mb']) if r.get('ok') else 'FAILED: ' + str(r.get('error'))}")
                runs[side].append(r)
        ok = all(r.get("ok") for rs in runs.values() for r in rs)
        entry = {"runs": runs, "ok": ok}
        if ok:
            b = min(r["cpu_s"] for r in runs["baseline"])
            n = min(r["cpu_s"] for r in runs["new"])
            entry.update(baseline_cpu_s=b, new_cpu_s=n, ratio=b / n,
                         same_effects=runs["baseline"][0]["effects"] == runs["new"][0]["effects"])
            if not entry["same_effects"]:
                be, ne = runs["baseline"][0]["effects"], runs["new"][0]["effects"]
                entry["differences"] = {k: {"baseline": be.get(k), "new": ne.get(k)}
                                        for k in sorted(set(be) | set(ne)) if be.get(k) != ne.get(k)}
            say(f"  {label}: baseline {b:.1f} s CPU, new {n:.1f} s CPU: {b / n:.1f}x; same effects and findings: "
                f"{entry['same_effects']}")
        res["variants"][label] = entry
    return res


def run(quick=False, analyze=True, baseline=True, log=print) -> dict:
    lengths = (0.5, 1.0, 2.0) if quick else (1.0, 10.0, 30.0)
    main_minutes = 1.0 if quick else 10.0
    m = machine()
    m["loadavg_start"] = os.getloadavg()
    logs = {mins: benchlogs.cached_log(mins, log=log) for mins in sorted(set(lengths) | {main_minutes})}
    res: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        # ---------------------------------------------------------------- fast replay, main log
        main_log = logs[main_minutes]
        log(f"fast replay of the {main_minutes:g}-minute log ({main_log.stat().st_size / 1e6:.0f} MB) x{REPEAT} ...")
        best, runs = best_of(main_log, tmp / "fast.log", REPEAT)
        log(f"  {fps(best):,.0f} frames/s end to end (wall), {best['frames'] / best['cpu_s']:,.0f} per CPU s; "
            f"engine {best['engine_us_per_frame']:.2f} us per frame")
        res["replay"] = {**best, "frames_per_s": fps(best), "frames_per_cpu_s": best["frames"] / best["cpu_s"],
                         "runs_wall_s": [r["wall_s"] for r in runs]}
        st = best["stages_s"] or {}
        res["stages"] = {k: {"wall_s": st[k], "frames_per_s": best["frames"] / st[k] if st[k] else None} for k in st}
        # ---------------------------------------------------------------- baseline: daemon-sized chunks
        if baseline:
            log(f"replay in daemon-sized chunks ({DRAIN_FRAMES} frames per engine call) of the same log ...")
            b, _ = timed_replay(main_log, tmp / "stream.log", chunk=DRAIN_FRAMES)
            b["frames_per_s"] = fps(b)
            b["frames_per_cpu_s"] = b["frames"] / b["cpu_s"]
            b["outputs_identical_to_fast"] = filecmp.cmp(tmp / "fast.log", tmp / "stream.log", shallow=False)
            log(f"  {b['frames_per_s']:,.0f} frames/s; outputs identical: {b['outputs_identical_to_fast']}")
            res["baseline"] = b
        # ---------------------------------------------------------------- linearity
        lin = {}
        for mins in lengths:
            if mins == main_minutes:
                r = best
            else:
                log(f"fast replay of the {mins:g}-minute log ...")
                r, _ = best_of(logs[mins], tmp / "lin.log", 2)
            lin[f"{mins:g}"] = {"frames": r["frames"], "wall_s": r["wall_s"], "cpu_s": r["cpu_s"], "path": r["path"],
                                "wall_s_per_million_frames": r["wall_s"] / r["frames"] * 1e6,
                                "cpu_s_per_million_frames": r["cpu_s"] / r["frames"] * 1e6}
        import numpy as np
        points = list(lin.values())
        n = np.array([v["frames"] for v in points], float)
        for key in ("wall_s", "cpu_s"):
            y = np.array([v[key] for v in points])
            A = np.vstack([np.ones_like(n), n]).T
            (fixed, per), *_ = np.linalg.lstsq(A, y, rcond=None)
            lin[f"fit_{key}"] = {"fixed_s": float(fixed), "per_million_frames_s": float(per * 1e6)}
        mid, last = lin[f"{lengths[1]:g}"], lin[f"{lengths[-1]:g}"]
        # per-frame cost of the longest log against the middle one (the shortest carries the fixed costs:
        # set-up, run-time spot checks and the 0.5 s self-check), and how well fixed + per-frame fits all three
        lin["cpu_per_frame_ratio_longest_to_middle"] = last["cpu_s_per_million_frames"] / mid["cpu_s_per_million_frames"]
        fit = lin["fit_cpu_s"]
        lin["fit_cpu_max_relative_residual"] = max(
            abs(v["cpu_s"] - (fit["fixed_s"] + fit["per_million_frames_s"] * v["frames"] / 1e6)) / v["cpu_s"]
            for v in points)
        res["linearity"] = lin
    # -------------------------------------------------------------------- analyze
    if analyze:
        log(f"can-gateway analyze of the {main_minutes:g}-minute log ...")
        res["analyze"] = run_analyze(main_log, timeout=1800)
        a = res["analyze"]
        log(f"  {'%.1f s wall, %.1f s CPU' % (a['analyze_s'], a['cpu_s']) if a.get('ok') else 'FAILED: ' + str(a.get('error'))}")
    m["loadavg_end"] = os.getloadavg()
    out = {
        "replay_frames_per_s": res["replay"]["frames_per_s"],
        "replay_frames_per_cpu_s": res["replay"]["frames_per_cpu_s"],
        "replay_path": res["replay"]["path"],
        "engine_us_per_frame": res["replay"]["engine_us_per_frame"],
        "analyze_s": res.get("analyze", {}).get("analyze_s"),
        "log_minutes": main_minutes,
        "frames": res["replay"]["frames"],
        "stages": res["stages"],
        "baseline": res.get("baseline"),
        "ratio_vs_baseline": {
            "wall": res["replay"]["frames_per_s"] / res["baseline"]["frames_per_s"],
            "cpu": res["replay"]["frames_per_cpu_s"] / res["baseline"]["frames_per_cpu_s"]} if baseline else None,
        "linearity": res["linearity"],
        "replay": res["replay"],
        "analyze": res.get("analyze"),
        "goals": {
            "replay_ge_800k_frames_per_s": res["replay"]["frames_per_s"] >= GOALS["replay_frames_per_s"],
            "engine_le_3us_per_frame": res["replay"]["engine_us_per_frame"] <= GOALS["engine_us_per_frame"],
            "analyze_10min_under_60s": (res.get("analyze") or {}).get("analyze_s") is not None and
            res["analyze"]["analyze_s"] < GOALS["analyze_s"] if analyze else None,
            "linear_within_25pct": abs(res["linearity"]["cpu_per_frame_ratio_longest_to_middle"] - 1) <= 0.25,
        },
        "settings": {"quick": quick, "lengths_min": list(lengths), "repeat": REPEAT, "scenario": "drive",
                     "cache": str(benchlogs.cache_dir())},
        "machine": m,
    }
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", type=Path, required=True)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--no-analyze", action="store_true")
    ap.add_argument("--no-baseline", action="store_true")
    ap.add_argument("--analyze-baseline", type=Path, metavar="DIR",
                    help="a checkout of the code to compare analyze with (e.g. git worktree add /tmp/base HEAD)")
    ap.add_argument("--analyze-new", type=Path, metavar="DIR",
                    help="with --analyze-baseline: the checkout of the new side (default: this tree)")
    ap.add_argument("--analyze-only", action="store_true", help="with --analyze-baseline: only the analyze runs")
    ap.add_argument("--analyze-repeat", type=int, default=1, help="runs per side and variant (the least CPU counts)")
    ap.add_argument("--analyze-keep", type=Path, metavar="DIR", help="keep each run's report.json there")
    a = ap.parse_args(argv)
    if a.analyze_only:
        if not a.analyze_baseline:
            ap.error("--analyze-only needs --analyze-baseline")
        main_log = benchlogs.cached_log(1.0 if a.quick else 10.0)
        m = machine()
        m["loadavg_start"] = os.getloadavg()
        out = {"analyze_vs_baseline": analyze_vs_baseline(main_log, a.analyze_baseline, a.analyze_repeat,
                                                      new=a.analyze_new, keep=a.analyze_keep),
               "machine": m}
        m["loadavg_end"] = os.getloadavg()
    else:
        out = run(quick=a.quick, analyze=not a.no_analyze, baseline=not a.no_baseline)
        if a.analyze_baseline:
            out["analyze_vs_baseline"] = analyze_vs_baseline(benchlogs.cached_log(1.0 if a.quick else 10.0),
                                                             a.analyze_baseline, a.analyze_repeat, new=a.analyze_new,
                                                             keep=a.analyze_keep)
    a.json.parent.mkdir(parents=True, exist_ok=True)
    a.json.write_text(json.dumps(out, indent=2, default=float))
    print(f"-> {a.json}")


if __name__ == "__main__":
    main()
