"""The engine's Python API: ``Engine`` builds the state arrays and drives the compiled stages."""
from __future__ import annotations

import logging
import math
from collections import Counter
from types import SimpleNamespace

import can
import numpy as np

from ..codec import WHEELS, load_dbc
from ..estimators import DEFAULT_ENCODER, DEFAULT_SINCOS, Estimate, make_estimator, sensor_of
from ..estimators.dispatch_encoder import encoder_kernel_state
from ..estimators.dispatch_sincos import sincos_kernel_state
from ..estimators.kinds import EST_ACCEL, EST_RADIUS, EST_SIZE, EST_SPEED, EST_STALE, EST_T
from ..faults import Fault
from . import decode as D
from . import encode as E
from . import run as R
from . import wheel as W

log = logging.getLogger("gateway")

OUT_CAPACITY = 1 << 17   # rows of the reusable output buffer (>= R.ROOM_PER_FRAME + a drain's outputs)
N_WHEELS = R.N_WHEELS
SOURCE_NAMES = {W.SRC_NONE: "none", W.SRC_SINCOS: "sincos", W.SRC_ENCODER: "encoder"}


def _calibration_arrays(calibration, spec):
    """The wheel's Sin-Cos and tone-wheel correction kernels' state (identity where none is given)."""
    from ..calibration import EncoderCorrection, build_encoder_correction, build_sincos_correction
    sc = getattr(calibration, "sincos", None)
    en = getattr(calibration, "encoder", None) or EncoderCorrection(ppr=spec.ppr)
    return build_sincos_correction(sc), build_encoder_correction(en)


class OutputFrames:
    """A batch of output frames as the engine made them - arrays of send stamps, ids, payloads and payload
    lengths - with ``can.Message`` objects built only when asked (iteration, ``messages()``): the daemon
    writes the arrays to a kernel socket as ``struct can_frame`` records and builds no message per frame."""

    __slots__ = ("ts", "arb_id", "data", "length", "_msgs")

    def __init__(self, ts, arb_id, data, length):
        self.ts, self.arb_id, self.data, self.length = ts, arb_id, data, length
        self._msgs = None

    def __len__(self) -> int:
        return len(self.ts)

    def __iter__(self):
        return iter(self.messages())

    def messages(self) -> list[can.Message]:
        if self._msgs is None:
            rows = self.data.tobytes()
            self._msgs = [can.Message(timestamp=t, arbitration_id=a, is_extended_id=False, is_rx=False,
                                      data=rows[8 * k:8 * k + n])
                          for k, (t, a, n) in enumerate(zip(self.ts.tolist(), self.arb_id.tolist(),
                                                            self.length.tolist()))]
        return self._msgs


class Engine:
    """The whole gateway as a compiled state machine: frames in, frames out, no I/O."""

    def __init__(self, config, db=None, calibration=None):
        self.config = config
        self.db = db or load_dbc(config.bus.dbc)
        self.dec_tables = D.build_decoder(self.db)
        self.dec_state = D.new_state(N_WHEELS)
        self.enc_tables = E.build_encoder(self.db)
        self.enc_state = E.new_state(self.enc_tables)
        self._lengths = {m.frame_id: m.length for m in self.db.messages}
        self._output_names = {m.frame_id: m.name for m in self.db.messages}
        self._length_of_id = None
        cal = calibration or {}
        self.gf, self.gi = R.new_global_state()
        self.wf = np.zeros((N_WHEELS, W.WF_SIZE))
        self.wi = np.zeros((N_WHEELS, W.WI_SIZE), np.int64)
        self.rates = np.ones(N_WHEELS)
        self.last_out = np.full((N_WHEELS, W.OUT_SIZE), np.nan)
        self.specs = {}
        self.estimator_names = {}
        parts_f, parts_i = [], []
        off = np.zeros((N_WHEELS, 16), np.int64)
        nf = ni = 0

        def add(f, i, row, col):
            nonlocal nf, ni
            parts_f.append(np.asarray(f, np.float64))
            parts_i.append(np.asarray(i, np.int64))
            off[row, col:col + 4] = (nf, nf + len(f), ni, ni + len(i))
            nf += len(f)
            ni += len(i)

        for w, pos in enumerate(WHEELS):
            wf, wi = W.new_wheel_state()
            self.wf[w], self.wi[w] = wf, wi
            spec = config.wheels.get(pos)
            if spec is None:
                for col in (0, 4, 8, 12):
                    add(np.zeros(0), np.zeros(0, np.int64), w, col)
                continue
            self.specs[pos] = spec
            self.gi[R.GI_CONFIGURED + w] = 1
            self.rates[w] = spec.output_rate
            mode = {"sincos": W.MODE_SINCOS, "encoder": W.MODE_ENCODER, "both": W.MODE_FUSED}[sensor_of(spec.primary)]
            sc_name = spec.primary if mode == W.MODE_SINCOS else DEFAULT_SINCOS
            en_name = spec.primary if mode == W.MODE_ENCODER else DEFAULT_ENCODER
            self.estimator_names[pos] = (spec.primary, sc_name if spec.has_sincos else None,
                                         en_name if spec.has_encoder else None)
            th = spec.lock_thresholds
            c = self.wf[w]
            c[W.WF_RADIUS], c[W.WF_STALE_TIMEOUT] = spec.radius, spec.stale_timeout
            c[W.WF_LOCK_SPEED], c[W.WF_RELEASE_SPEED] = th.lock_speed, th.release_speed
            c[W.WF_MOVING_SPEED], c[W.WF_SLIP_MIN] = th.moving_speed, th.slip_min_speed
            c[W.WF_OUTPUT_RATE] = spec.output_rate
            wcal = cal.get(pos)
            c[W.WF_SENSOR_LAG] = float(getattr(wcal, "sensor_lag_s", 0.0) or 0.0)
            sc_corr = getattr(wcal, "sincos", None)
            c[W.WF_SC_SCALE] = 1.0 + (sc_corr.clock_ppm * 1e-6 if sc_corr is not None and sc_corr.clock_ppm else 0.0)
            k = self.wi[w]
            k[W.WI_HAS_SC], k[W.WI_HAS_EN], k[W.WI_MODE], k[W.WI_PPR] = spec.has_sincos, spec.has_encoder, mode, spec.ppr
            if spec.has_sincos:
                kind, f, i = sincos_kernel_state(make_estimator(sc_name, sample_rate=W.SINCOS_RATE,
                                                                periods=spec.periods, **spec.delays_for(sc_name)))
                k[W.WI_SC_KIND] = kind
                add(f, i, w, 0)
            else:
                add(np.zeros(0), np.zeros(0, np.int64), w, 0)
            if spec.has_encoder:
                kind, f, i = encoder_kernel_state(make_estimator(en_name, ppr=spec.ppr, **spec.delays_for(en_name)))
                k[W.WI_EN_KIND] = kind
                add(f, i, w, 4)
            else:
                add(np.zeros(0), np.zeros(0, np.int64), w, 4)
            (scf, sci), (enf, eni) = _calibration_arrays(wcal, spec)
            add(scf, sci, w, 8)
            add(enf, eni, w, 12)
        self.est_f = np.concatenate(parts_f) if parts_f else np.zeros(0)
        self.est_i = np.concatenate(parts_i) if parts_i else np.zeros(0, np.int64)
        self.est_off = off
        self.events = np.zeros((R.EVENTS_CAP, 4))
        self.scratch = np.zeros(32 + 35)   # run.py: outputs, model, the ellipse fit's work array
        self.rec = np.zeros(D.REC_SIZE)
        self.est = np.zeros(EST_SIZE)
        self.out_ts = np.zeros(OUT_CAPACITY)
        self.out_id = np.zeros(OUT_CAPACITY, np.int64)
        self.out_data = np.zeros((OUT_CAPACITY, 8), np.uint8)
        self._one = (np.zeros(1), np.zeros(1, np.int64), np.zeros(1, np.int64), np.zeros(1, np.int64),
                     np.zeros(1, np.int64), np.zeros((1, 8), np.uint8))
        self._fault_names = {pos: Fault.NONE for pos in self.specs}
        self.kernel_drops = 0
        self.tx_dropped = 0

    def set_learning(self, enabled: bool) -> None:
        """Online calibration on (the default) or off (``--no-learning``: the samples and edge times pass
        unchanged); the tone wheel's (learn_pitch) follows the same switch, so every configured wheel has it."""
        from . import learn as L
        for w, pos in enumerate(WHEELS):
            spec = self.specs.get(pos)
            if spec is not None:
                self.wi[w, W.WI_LEARN + L.LI_ENABLED] = 1 if enabled else 0

    # ------------------------------------------------------------ start-up
    def warm_up(self) -> float:
        """Compile (first start after install) or load from numba's cache every compiled entry point, on a
        throwaway engine of the same configuration, so that the first real frame costs what any frame costs.
        Returns the seconds it took. The daemon calls it before it opens the bus (READY=1 comes after)."""
        import time
        t0 = time.perf_counter()
        twin = type(self)(self.config, db=self.db)
        twin._drain_events = lambda: twin.gi.__setitem__(R.GI_NEVENTS, 0)   # its decisions are not the gateway's
        sc = self.db.get_message_by_name("SINCOS_FL")
        frame = can.Message(timestamp=1.0, arbitration_id=sc.frame_id, is_extended_id=False, data=bytes(8))
        twin.on_frames([frame])
        twin.on_message(can.Message(timestamp=1.001, arbitration_id=sc.frame_id, is_extended_id=False,
                                    data=bytes(8)))
        twin.on_time(2.5)
        twin.counters()
        return time.perf_counter() - t0

    # ------------------------------------------------------------ the compiled calls
    def _args(self):
        d, s = self.dec_tables, self.dec_state
        return (self.gf, self.gi, self.wf, self.wi, self.last_out, self.rates, self.est_f, self.est_i,
                self.est_off, d.ids, d.sig_i, d.sig_f, s.st_i, s.st_f, s.counts, self.enc_tables, self.enc_state,
                self.events, self.scratch, self.rec, self.est)

    def feed(self, ts, arb_id, flags, dlc, dlen, data):
        """Frames in arrival order (columns); returns the output frames as (ts, arb_id, data) arrays."""
        n = len(ts)
        parts = []
        j = 0
        args = self._args()
        while True:
            j, m = R.process_frames(*args, ts, arb_id, flags, dlc, dlen, data, j, n, self.out_ts, self.out_id,
                                    self.out_data, 0)
            if m:
                parts.append((self.out_ts[:m].copy(), self.out_id[:m].copy(), self.out_data[:m].copy()))
            if j >= n:
                break
        self._drain_events()
        if len(parts) == 1:
            return parts[0]
        if not parts:
            return np.zeros(0), np.zeros(0, np.int64), np.zeros((0, 8), np.uint8)
        return tuple(np.concatenate([p[k] for p in parts]) for k in range(3))

    def process_table(self, table):
        """A ``FrameTable`` (a log chunk, a socket drain) in arrival order: the outputs as (ts, arb_id, data)."""
        flags = np.empty(len(table), np.int64)
        D.fold_flags(table.is_ext, table.is_remote, table.is_error, table.is_fd, table.is_rx, flags)
        data = table.data if table.data.shape[1] == 8 else np.ascontiguousarray(table.data[:, :8])
        return self.feed(np.ascontiguousarray(table.ts, np.float64), np.ascontiguousarray(table.arb_id, np.int64),
                         flags, np.ascontiguousarray(table.dlc, np.int64), np.ascontiguousarray(table.dlen, np.int64),
                         data)

    def output_lengths(self, ids) -> np.ndarray:
        """Payload bytes of each output frame (by id, from the DBC)."""
        ids = np.asarray(ids, np.int64)
        if len(ids) and ids.max() >= 0x800:      # an extended id in a user's DBC: by name, frame by frame
            return np.fromiter((self._lengths.get(a, 8) for a in ids.tolist()), np.int64, len(ids))
        if self._length_of_id is None:           # standard ids: one table lookup per batch
            self._length_of_id = np.full(0x800, 8, np.int64)
            for a, n in self._lengths.items():
                if a < 0x800:
                    self._length_of_id[a] = n
        return self._length_of_id[ids]

    def _outputs(self, ts, ids, data) -> OutputFrames:
        return OutputFrames(ts, ids, data, self.output_lengths(ids))

    def _messages(self, ts, ids, data) -> list[can.Message]:
        return self._outputs(ts, ids, data).messages()

    def _columns(self, msgs):
        n = len(msgs)
        ts = np.fromiter((m.timestamp for m in msgs), np.float64, n)
        ids = np.fromiter((m.arbitration_id for m in msgs), np.int64, n)
        flags = np.fromiter((D.message_flags(m) for m in msgs), np.int64, n)
        dlc = np.fromiter((m.dlc for m in msgs), np.int64, n)
        dlen = np.fromiter((len(m.data) for m in msgs), np.int64, n)
        data = np.zeros((n, 8), np.uint8)
        for k, m in enumerate(msgs):
            b = bytes(m.data[:8])
            if b:
                data[k, :len(b)] = np.frombuffer(b, np.uint8)
        return ts, ids, flags, dlc, dlen, data

    def on_table(self, table) -> list[can.Message]:
        """A ``FrameTable`` (the daemon's socket drain): the outputs as ``can.Message`` objects."""
        return self._messages(*self.process_table(table))

    def outputs_of_table(self, table) -> OutputFrames:
        """``on_table``, the outputs as arrays (``OutputFrames``): the daemon's path to a kernel socket."""
        return self._outputs(*self.process_table(table))

    def on_frames(self, msgs) -> list[can.Message]:
        """python-can messages in arrival order, each preceded by the timer rule (a batch = frame by frame)."""
        msgs = list(msgs)
        if not msgs:
            return []
        return self._messages(*self.feed(*self._columns(msgs)))

    def on_message(self, msg: can.Message) -> list[can.Message]:
        """One received frame (its ``timestamp`` is the arrival time) without the timer rule."""
        ts, ids, flags, dlc, dlen, data = self._columns([msg])
        d, s = self.dec_tables, self.dec_state
        m = R.on_frame(self.gf, self.gi, self.wf, self.wi, self.last_out, self.rates, self.est_f, self.est_i,
                       self.est_off, d.ids, d.sig_i, d.sig_f, s.st_i, s.st_f, s.counts, self.enc_tables,
                       self.enc_state, self.events, self.scratch, self.rec, self.est, self.scratch[16:16 + W.OUT_SIZE],
                       ts[0], ids[0], flags[0], dlc[0], dlen[0], data[0], self.out_ts, self.out_id, self.out_data, 0)
        self._drain_events()
        return self._messages(self.out_ts[:m], self.out_id[:m], self.out_data[:m])

    def on_time(self, now: float) -> list[can.Message]:
        """The quiet-bus timer at bus time ``now``: outputs whose tick passed more than GRACE ago, unsent."""
        return self.outputs_of_time(now).messages()

    def outputs_of_time(self, now: float) -> OutputFrames:
        """``on_time``, the outputs as arrays (``OutputFrames``)."""
        m = 0
        if math.isfinite(now):
            s = self.dec_state
            m = R.timer_outputs(self.gf, self.gi, self.wf, self.wi, self.last_out, self.rates, s.counts,
                                self.enc_tables, self.enc_state, self.events, self.scratch, self.est_f, self.est_off,
                                float(now), self.out_ts,
                                self.out_id, self.out_data, 0)
            self._drain_events()
        return self._outputs(self.out_ts[:m].copy(), self.out_id[:m].copy(), self.out_data[:m].copy())

    def start_clock(self, t: float) -> None:
        """Start the output grid at bus time ``t`` before the first frame (the daemon, at start-up)."""
        if self.gf[R.GF_START] != self.gf[R.GF_START]:
            t = R.to_microseconds(float(t))
            R.begin(self.gf, self.gi, self.wf, self.rates, t)
            self.gf[R.GF_LAST_TIME] = t

    # ------------------------------------------------------------ log lines for what the engine decided
    def _drain_events(self) -> None:
        n = int(self.gi[R.GI_NEVENTS])
        if not n:
            return
        for t, kind, w, value in self.events[:min(n, R.EVENTS_CAP)].tolist():
            pos = WHEELS[int(w)] if w >= 0 else None
            if kind == R.EV_LOCK:
                log.info("%s %s at t=%.3f", pos, "LOCKED" if value else "lock released", t)
            elif kind == R.EV_FAULT:
                new = Fault(int(value))
                (log.warning if new else log.info)("%s fault %s -> %s at t=%.3f", pos,
                                                      self._fault_names[pos].name, new.name, t)
                self._fault_names[pos] = new
            elif kind == R.EV_FOREIGN:
                aid = int(value)
                log.warning("foreign sender: a frame with the gateway's own output id 0x%03X (%s) from another "
                            "node at t=%.3f (a second gateway, a replay tool, a spoofer?); GATEWAY_STATUS."
                            "ForeignSender = 1 while it lasts; the gateway keeps sending", aid,
                            self._output_names.get(aid, "?"), t)
            elif kind == R.EV_FOREIGN_END:
                log.warning("foreign sender gone: %d frames on the gateway's own output ids in that episode "
                            "(%d since start)", int(value), int(self.dec_state.counts[D.C_FOREIGN]))
            elif kind == R.EV_LATE:
                k = int(self.gi[R.GI_LATE_FRAMES])
                if k <= 10 or k % 1000 == 0:
                    log.warning("late frame %d: arrival t=%.6f, but the timer already sent the outputs up to "
                                "t=%.6f without it", k, t, value)
        if n > R.EVENTS_CAP:
            log.warning("%d engine events not logged (more than %d in one call)", n - R.EVENTS_CAP, R.EVENTS_CAP)
        self.gi[R.GI_NEVENTS] = 0

    # ------------------------------------------------------------ what the daemon and the tests read
    def report_lost(self, n: int) -> None:
        """Input frames known lost outside the engine (kernel receive-queue drops): GATEWAY_STATUS.FramesLost."""
        self.kernel_drops += n
        self.gi[R.GI_KERNEL_DROPS] = self.kernel_drops

    def report_recording(self, failing: bool) -> None:
        """--record cannot write (disk full, read-only, I/O error): GATEWAY_STATUS.RecordingFailing."""
        self.gi[R.GI_RECORDING_FAILING] = 1 if failing else 0

    def report_tx_dropped(self, total: int) -> None:
        """Output frames the transmit queue refused so far (the daemon's send policy drops them)."""
        self.tx_dropped = total

    @property
    def start(self):
        t = self.gf[R.GF_START]
        return None if t != t else float(t)

    def next_due(self) -> float | None:
        """Earliest pending tick of any periodic output (bus clock), or None before the first frame."""
        return None if self.start is None else float(self.gf[R.GF_DUE_AT])

    def last_time(self) -> float:
        """Bus time of the newest frame or tick seen."""
        return float(self.gf[R.GF_LAST_TIME])

    @property
    def stats(self):
        gi, gf = self.gi, self.gf
        return SimpleNamespace(received=int(gi[R.GI_RECEIVED]), accepted=int(gi[R.GI_ACCEPTED]),
                               ignored=int(gi[R.GI_IGNORED]), rejected=D.rejected_counts(self.dec_state.counts),
                               sent=Counter({k: int(gi[R.GI_SENT + j]) for j, k in enumerate(R.SENT_NAMES)
                                             if gi[R.GI_SENT + j]}),
                               skipped_ticks=int(gi[R.GI_SKIPPED_TICKS]), timer_outputs=int(gi[R.GI_TIMER_OUTPUTS]),
                               last_timer_output=float(gf[R.GF_LAST_TIMER_OUTPUT]),
                               late_frames=int(gi[R.GI_LATE_FRAMES]))

    @property
    def wheels(self) -> dict:
        return {pos: WheelView(self, WHEELS.index(pos)) for pos in self.specs}

    @property
    def last_outputs(self) -> dict:
        out = {}
        for pos in self.specs:
            o = self.last_out[WHEELS.index(pos)]
            if o[W.O_QUALITY] == o[W.O_QUALITY]:
                out[pos] = SimpleNamespace(speed=float(o[W.O_SPEED]), accel=float(o[W.O_ACCEL]),
                                           quality=int(o[W.O_QUALITY]), source=SOURCE_NAMES[int(o[W.O_SOURCE])],
                                           t_estimate=float(o[W.O_T]), held=bool(o[W.O_HELD]))
        return out

    def counters(self) -> dict:
        """Every counter, for the log, GATEWAY_STATUS and tests."""
        counts = self.dec_state.counts
        st = self.stats
        return {
            "received": st.received, "accepted": st.accepted, "ignored": st.ignored,
            "rejected": dict(st.rejected), "flagged": dict(D.flagged_counts(counts)),
            "lost_input_frames": int(counts[D.C_LOST]) + self.kernel_drops,
            "foreign_frames": int(counts[D.C_FOREIGN]), "out_of_sequence": int(counts[D.C_OUT_OF_SEQUENCE]),
            "kernel_drops": self.kernel_drops, "tx_dropped": self.tx_dropped,
            "sent": dict(st.sent), "skipped_ticks": st.skipped_ticks, "late_frames": st.late_frames,
            "saturated": E.saturated_total(self.enc_state),
            "wheels": {pos: v.counter_dict() for pos, v in self.wheels.items()},
        }


class WheelView:
    """Read-only view of one wheel's state in the engine (logs, tests, the daemon's status line)."""

    def __init__(self, engine: Engine, w: int):
        self._e, self._w = engine, w
        self.position = WHEELS[w]
        self.spec = engine.specs[self.position]
        self.faults = SimpleNamespace(code=self._code, active=self._active, raised=self._raised())

    def _code(self, t):
        return Fault(W.fault_code(self._e.wf[self._w], float(t)))

    def _active(self, t):
        wf = self._e.wf[self._w]
        return [Fault(int(c)) for c in W.SEVERITY if W.fault_active(wf, int(c), float(t))]

    def _raised(self):
        wi = self._e.wi[self._w]
        return {f: int(wi[W.WI_RAISED + int(f)]) for f in Fault if f}

    def _estimate(self, base, valid, source):
        if not valid:
            return None
        e = self._e.wf[self._w, base:base + EST_SIZE]
        return Estimate(float(e[EST_T]), float(e[EST_SPEED]), float(e[EST_ACCEL]), float(e[EST_RADIUS]), source,
                        bool(e[EST_STALE]))

    @property
    def sc_est(self):
        return self._estimate(W.WF_SC_EST, self._e.wi[self._w, W.WI_SC_VALID], "sincos")

    @property
    def enc_est(self):
        return self._estimate(W.WF_EN_EST, self._e.wi[self._w, W.WI_EN_VALID], "encoder")

    @property
    def fused_est(self):
        src = int(self._e.wi[self._w, W.WI_FU_SRC])
        return self._estimate(W.WF_FU_EST, src != W.SRC_NONE, SOURCE_NAMES[src])

    @property
    def lock(self):
        wf, wi = self._e.wf[self._w], self._e.wi[self._w]
        return SimpleNamespace(locked=bool(wi[W.WI_LOCKED]), slip=float(wf[W.WF_SLIP]))

    def fault_class(self, t) -> int:
        return int(W.fault_class(self._e.wf[self._w], float(t)))

    def counter_dict(self) -> dict:
        wi = self._e.wi[self._w]
        d = {name: int(wi[W.WI_CNT + j]) for j, name in enumerate(W.COUNTER_NAMES)}
        d["faults_raised"] = {f.name: n for f, n in self._raised().items() if n}
        if self.spec.has_sincos:
            from ..learning_state import wheel_report
            d["learning"] = wheel_report(self._e, self.position)
        if self.spec.has_encoder:   # the tone wheel's online tooth table (gateway.engine.learn_pitch)
            from .learn_pitch import pitch_report
            d["tone_wheel_learning"] = pitch_report(self._e, self.position)
        return d
