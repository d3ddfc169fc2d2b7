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


# ---------------------------------------------------------------- reading any log, errors that name the line
class LogFormatError(ValueError):
    """A log cannot be read: the message names the file, the line (text formats) and what was expected."""


#: what each format's reader expects, for the error messages (by suffix, as python-can chooses the reader)
EXPECTED = {
    ".log": "a candump -L line '(SECONDS.FRACTION) CHANNEL ID#HEXDATA'",
    ".asc": "a Vector ASC log (frame lines like '0.001000 1 80 Rx d 8 00 11 22 33 44 55 66 77')",
    ".csv": "python-can's CSV 'timestamp,arbitration_id,extended,remote,error,dlc,data'",
    ".trc": "a PEAK TRC log (message lines after its ';' header)",
    ".blf": "a Vector BLF log",
    ".mf4": "an ASAM MDF4 bus-logging file",
    ".db": "python-can's SQLite log",
}


def _suffix(p) -> tuple[str, bool]:
    """The format suffix (lower case) and whether the file is gzip-compressed (``x.log.gz``)."""
    sfx = [s.lower() for s in p.suffixes]
    if sfx and sfx[-1] == ".gz":
        return (sfx[-2] if len(sfx) >= 2 else ""), True
    return (sfx[-1] if sfx else ""), False


def expected_format(path) -> str:
    from pathlib import Path
    return EXPECTED.get(_suffix(Path(path))[0], "a log python-can reads")


class _NumberedLines:
    """A text file that counts the lines python-can's reader has taken from it (for error messages)."""

    def __init__(self, fh):
        self.fh, self.lineno, self.line = fh, 0, ""

    def __iter__(self):
        return self

    def __next__(self):
        line = self.readline()
        if not line:
            raise StopIteration
        return line

    def readline(self, *args):
        try:
            line = self.fh.readline(*args)
        except UnicodeDecodeError:
            self.lineno, self.line = self.lineno + 1, ""
            raise
        if line:
            self.lineno += 1
            self.line = line
        return line

    def __getattr__(self, name):
        return getattr(self.fh, name)


class _SkippedLines:
    """python-can's TRC reader logs a line it cannot parse and goes on: here that line is an error, located."""

    LOGGER = "can.io.trc"

    def __init__(self, where):
        self.where, self.first = where, None

    def filter(self, record) -> bool:
        if "Failed to parse message" not in record.msg:
            return True
        if self.first is None:
            self.first = self.where()
        return False

    def __enter__(self):
        import logging
        logging.getLogger(self.LOGGER).addFilter(self)
        return self

    def __exit__(self, *exc):
        import logging
        logging.getLogger(self.LOGGER).removeFilter(self)


def read_messages(path):
    """Every message of a log of any format python-can reads (by suffix), as its own reader gives them.

    Unlike ``can.LogReader`` an unreadable file raises ``LogFormatError`` naming the file, the line number (text
    formats) and what was expected; a missing file raises ``FileNotFoundError``. Returns an iterator: the file
    is read as it is consumed and closed when it is exhausted."""
    import gzip
    from pathlib import Path

    from can.io.generic import TextIOMessageReader
    from can.io.player import MESSAGE_READERS
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"log {p} does not exist")
    suffix, gz = _suffix(p)
    cls = MESSAGE_READERS.get(suffix)
    if cls is None:
        raise LogFormatError(f"{p}: unknown log format {suffix or '(no suffix)'!r}; expected one of "
                             f"{', '.join(sorted(MESSAGE_READERS))} (optionally .gz)")
    expected = EXPECTED.get(suffix, f"a {suffix} log")
    lines = None
    try:
        if issubclass(cls, TextIOMessageReader):
            lines = _NumberedLines(gzip.open(p, "rt") if gz else p.open("r"))
            reader = cls(lines)
        else:
            reader = cls(gzip.open(p, "rb") if gz else str(p))
    except Exception as exc:   # each reader raises its own kinds (BLFParseError, MdfException, ...) on a bad header
        if lines is not None:
            lines.close()
        raise LogFormatError(f"{p}: not readable as {expected} ({reader_reason(exc)})") from None
    return _messages(p, reader, lines, expected)


def _messages(p, reader, lines, expected: str):
    skipped = _SkippedLines(lambda: (lines.lineno, lines.line) if lines is not None else (0, ""))
    try:
        with skipped:
            it = iter(reader)
            while True:
                try:
                    msg = next(it)
                except StopIteration:
                    break
                except Exception as exc:    # python-can's parse error: the line that caused it is named
                    raise _located(p, lines, expected, exc) from None
                if skipped.first is not None:
                    break
                yield msg
        if skipped.first is not None:
            lines.lineno, lines.line = skipped.first
            raise _located(p, lines, expected, LogFormatError("python-can skips it"))
    finally:
        stop = getattr(reader, "stop", None)
        if stop:
            stop()


def reader_reason(exc: Exception) -> str:
    """python-can's own words for what went wrong (first line), or the exception's kind when it has none."""
    if isinstance(exc, UnicodeDecodeError):
        return f"not {exc.encoding} text"
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


def line_error(path, lineno: int, exc: Exception, expected: str, line: str = "") -> LogFormatError:
    """``FILE:LINE: reason; expected ..., got '...'`` (the line shortened to 60 characters)."""
    got = line.strip()
    got = got if len(got) <= 60 else got[:57] + "..."
    return LogFormatError(f"{path}:{lineno}: unreadable line ({reader_reason(exc)}); expected {expected}"
                          + (f", got {got!r}" if got else ""))


def _located(p, lines, expected: str, exc: Exception) -> LogFormatError:
    if lines is None:
        return LogFormatError(f"{p}: not readable as {expected} ({reader_reason(exc)})")
    return line_error(p, lines.lineno, exc, expected, lines.line)
