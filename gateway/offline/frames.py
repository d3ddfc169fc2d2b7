"""A whole log as columns: one numpy array per ``can.Message`` attribute.

``FrameTable`` is what the fast offline path works on. It holds exactly the
information of the ``can.Message`` objects python-can's readers produce (so
``to_messages`` rebuilds them attribute for attribute, which the tests compare
against ``can.LogReader``) and can be built from any iterable of messages
(``from_messages``: every format other than candump ``.log`` is read by
python-can and converted here).
"""
from __future__ import annotations

from dataclasses import dataclass

import can
import numpy as np

#: attributes compared between two messages (``same_message``); everything python-can's readers set
MESSAGE_FIELDS = ("timestamp", "arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "is_fd",
                  "bitrate_switch", "error_state_indicator", "is_rx", "dlc", "data", "channel")


def message_key(m: can.Message) -> tuple:
    """Every attribute of a message that a reader sets, as a comparable tuple (data as bytes)."""
    return (m.timestamp, m.arbitration_id, m.is_extended_id, m.is_remote_frame, m.is_error_frame, m.is_fd,
            m.bitrate_switch, m.error_state_indicator, m.is_rx, m.dlc, bytes(m.data), m.channel)


@dataclass
class FrameTable:
    ts: np.ndarray          # float64, msg.timestamp
    arb_id: np.ndarray      # int64
    is_ext: np.ndarray      # bool
    is_remote: np.ndarray   # bool
    is_error: np.ndarray    # bool
    is_fd: np.ndarray       # bool
    brs: np.ndarray         # bool
    esi: np.ndarray         # bool
    is_rx: np.ndarray       # bool
    dlc: np.ndarray         # int64 (msg.dlc: may differ from the data length, e.g. remote frames)
    dlen: np.ndarray        # int64, len(msg.data)
    data: np.ndarray        # uint8 (n, width >= 8), zero padded beyond dlen
    chan: np.ndarray        # int32 index into ``channels``
    channels: list          # channel values (str, int or None), as python-can gives them

    def __len__(self) -> int:
        return len(self.ts)

    # ------------------------------------------------------------ conversions
    @classmethod
    def empty(cls) -> "FrameTable":
        z = np.zeros(0, bool)
        return cls(np.zeros(0), np.zeros(0, np.int64), z, z, z, z, z, z, z, np.zeros(0, np.int64),
                   np.zeros(0, np.int64), np.zeros((0, 8), np.uint8), np.zeros(0, np.int32), [])

    @classmethod
    def from_messages(cls, messages) -> "FrameTable":
        msgs = list(messages)
        n = len(msgs)
        if n == 0:
            return cls.empty()
        width = max(8, max(len(m.data) for m in msgs))
        chan_index: dict = {}
        channels: list = []

        def ci(c):
            key = (type(c), c)
            i = chan_index.get(key)
            if i is None:
                i = chan_index[key] = len(channels)
                channels.append(c)
            return i

        data = np.zeros((n, width), np.uint8)
        dlen = np.fromiter((len(m.data) for m in msgs), np.int64, n)
        if np.all(dlen == 8) and width == 8:
            data[:] = np.frombuffer(b"".join(bytes(m.data) for m in msgs), np.uint8).reshape(n, 8)
        else:
            for i, m in enumerate(msgs):
                if m.data:
                    data[i, :len(m.data)] = np.frombuffer(bytes(m.data), np.uint8)
        b = lambda attr: np.fromiter((bool(getattr(m, attr)) for m in msgs), bool, n)
        return cls(ts=np.fromiter((m.timestamp for m in msgs), np.float64, n),
                   arb_id=np.fromiter((m.arbitration_id for m in msgs), np.int64, n),
                   is_ext=b("is_extended_id"), is_remote=b("is_remote_frame"), is_error=b("is_error_frame"),
                   is_fd=b("is_fd"), brs=b("bitrate_switch"), esi=b("error_state_indicator"), is_rx=b("is_rx"),
                   dlc=np.fromiter((m.dlc for m in msgs), np.int64, n), dlen=dlen, data=data,
                   chan=np.fromiter((ci(m.channel) for m in msgs), np.int32, n), channels=channels)

    def to_messages(self) -> list[can.Message]:
        out = []
        ts, aid, ext, rem, err = self.ts.tolist(), self.arb_id.tolist(), self.is_ext.tolist(), \
            self.is_remote.tolist(), self.is_error.tolist()
        fd, brs, esi, rx = self.is_fd.tolist(), self.brs.tolist(), self.esi.tolist(), self.is_rx.tolist()
        dlc, dlen, chan = self.dlc.tolist(), self.dlen.tolist(), self.chan.tolist()
        rows = self.data.tobytes()
        w = self.data.shape[1]
        for i in range(len(ts)):
            m = can.Message(timestamp=ts[i], arbitration_id=aid[i], is_extended_id=ext[i],
                            is_remote_frame=rem[i], is_error_frame=err[i], is_fd=fd[i], bitrate_switch=brs[i],
                            error_state_indicator=esi[i], is_rx=rx[i], dlc=dlc[i],
                            data=rows[i * w:i * w + dlen[i]], channel=self.channels[chan[i]])
            out.append(m)
        return out

    def take(self, idx) -> "FrameTable":
        return FrameTable(self.ts[idx], self.arb_id[idx], self.is_ext[idx], self.is_remote[idx],
                          self.is_error[idx], self.is_fd[idx], self.brs[idx], self.esi[idx], self.is_rx[idx],
                          self.dlc[idx], self.dlen[idx], self.data[idx], self.chan[idx], self.channels)

    @staticmethod
    def concat_rows(parts: list["FrameTable"], order: np.ndarray) -> "FrameTable":
        """Concatenate tables (with their own channel lists) and reorder rows by ``order``."""
        parts = [p for p in parts if len(p)]
        if not parts:
            return FrameTable.empty()
        width = max(p.data.shape[1] for p in parts)
        channels: list = []
        index: dict = {}
        chans = []
        for p in parts:
            remap = np.zeros(max(1, len(p.channels)), np.int32)
            for j, c in enumerate(p.channels):
                key = (type(c), c)
                if key not in index:
                    index[key] = len(channels)
                    channels.append(c)
                remap[j] = index[key]
            chans.append(remap[p.chan] if len(p.chan) else p.chan)
        datas = []
        for p in parts:
            d = p.data
            if d.shape[1] < width:
                d = np.concatenate([d, np.zeros((len(d), width - d.shape[1]), np.uint8)], axis=1)
            datas.append(d)
        cat = lambda name: np.concatenate([getattr(p, name) for p in parts])
        t = FrameTable(cat("ts"), cat("arb_id"), cat("is_ext"), cat("is_remote"), cat("is_error"), cat("is_fd"),
                       cat("brs"), cat("esi"), cat("is_rx"), cat("dlc"), cat("dlen"), np.concatenate(datas),
                       np.concatenate(chans).astype(np.int32), channels)
        return t if order is None else t.take(order)
