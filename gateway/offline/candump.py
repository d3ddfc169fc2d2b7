"""Fast reader and writer for candump ``-L`` text logs (``.log``), numpy over the whole file.

python-can's ``CanutilsLogReader`` is the reference: ``read_candump`` gives
exactly the messages it gives (tested attribute by attribute, incl. extended
ids, remote and error frames, odd DLCs, R/T direction markers, channel names).

How: the file is read at once; lines of the regular form

    (SECONDS.FRACTION) CHANNEL ID#HEXDATA[ R|T]       (or ID#R[DLC] for a remote frame)

are grouped by their column layout (line length, positions of ``)``, the spaces,
``.`` and ``#``), and each group is parsed column-wise. Any other line (tabs,
CAN FD ``##``, odd hex lengths, non-ASCII, anything unusual) is handed, line by
line, to python-can's own reader, so its result is exactly python-can's; a line it
cannot parse raises ``LogFormatError`` naming the file and the line.

Timestamps: ``float("S.F")`` is the double nearest to the decimal; with
N = S*10^d + F < 2^53 that is the correctly rounded quotient N / 10^d, which is
what is computed here (no string-to-float conversion involved).
"""
from __future__ import annotations

import io
import locale
from pathlib import Path

import numpy as np

from .frames import EXPECTED, FrameTable, line_error

CAN_ERR_FLAG = 0x20000000
CAN_ERR_BUSERROR = 0x00000080

_HEX = np.full(256, 255, np.uint8)
for _i, _c in enumerate(b"0123456789abcdef"):
    _HEX[_c] = _i
for _i, _c in enumerate(b"ABCDEF"):
    _HEX[_c] = 10 + _i
_DIGIT = np.full(256, 255, np.uint8)
_DIGIT[48:58] = np.arange(10)
# characters allowed in a channel name on the fast path: printable ASCII except space ( ) #
_CHANOK = np.zeros(256, bool)
_CHANOK[0x21:0x7F] = True
for _c in b"()#":
    _CHANOK[_c] = False
_POW10 = [10 ** k for k in range(19)]
TWO53 = 2 ** 53


def _lines(buf: np.ndarray):
    """Start and end (exclusive, newline excluded) of every line, after universal-newline translation."""
    nl = np.flatnonzero(buf == 10)
    starts = np.concatenate(([0], nl + 1))
    ends = np.concatenate((nl, [len(buf)]))
    if starts[-1] == len(buf):      # file ends with a newline: no last partial line
        starts, ends = starts[:-1], ends[:-1]
    return starts.astype(np.int64), ends.astype(np.int64)


def _horner(cols: np.ndarray, table: np.ndarray, base: int):
    """Integer value of the digit columns (rows x width) and whether every character was a valid digit."""
    d = table[cols]
    if d.size and d.max() != 255:
        ok = np.ones(len(cols), bool)
    else:
        ok = np.all(d != 255, axis=1)
    if cols.shape[1] == 0:
        return np.zeros(len(cols), np.int64), ok
    v = d[:, 0].astype(np.int64)
    for j in range(1, cols.shape[1]):
        v *= base
        v += d[:, j]
    return v, ok


class _Group:
    """Parse lines of identical column layout."""

    def __init__(self, M: np.ndarray, rp: int, dot: int, sp1: int, sp2: int, sp3: int, hp: int):
        self.M, self.rp, self.dot, self.sp1, self.sp2, self.sp3, self.hp = M, rp, dot, sp1, sp2, sp3, hp

    def parse(self):
        M, rp, dot, sp1, sp2, sp3, hp = self.M, self.rp, self.dot, self.sp1, self.sp2, self.sp3, self.hp
        n, L = M.shape
        if rp != sp1 - 1:
            return None
        # the delimiters of this layout must be where the layout says, in every row (the fields' own character
        # classes exclude delimiters, so a row that passes has exactly this layout)
        ok = (M[:, 0] == ord("(")) & (M[:, rp] == ord(")")) & (M[:, dot] == ord(".")) & (M[:, sp1] == 32) & \
            (M[:, sp2] == 32) & (M[:, hp] == ord("#"))
        if sp3 >= 0:
            ok &= M[:, sp3] == 32
        end = sp3 if sp3 >= 0 else L
        # timestamp: digits '.' digits, at least one each side, value < 2^53
        nint, nfrac = dot - 1, rp - dot - 1
        if nint < 1 or nfrac < 0 or nint + nfrac > 18:
            return None
        ip, ok1 = _horner(M[:, 1:dot], _DIGIT, 10)
        fp, ok2 = _horner(M[:, dot + 1:rp], _DIGIT, 10) if nfrac else (np.zeros(n, np.int64), np.ones(n, bool))
        ok &= ok1 & ok2
        num = ip * _POW10[nfrac] + fp
        ok &= num < TWO53
        ts = num.astype(np.float64) / float(_POW10[nfrac])
        # channel
        cw = sp2 - sp1 - 1
        if cw < 1:
            return None
        chan_cols = np.ascontiguousarray(M[:, sp1 + 1:sp2])
        if not _CHANOK[chan_cols].all():
            ok &= np.all(_CHANOK[chan_cols], axis=1)
        # id
        iw = hp - sp2 - 1
        if iw < 1 or iw > 8:
            return None
        cid, ok3 = _horner(M[:, sp2 + 1:hp], _HEX, 16)
        ok &= ok3
        # data
        dw = end - hp - 1
        first = M[:, hp + 1] if dw > 0 else np.zeros(n, np.uint8)
        remote = (first == ord("R")) | (first == ord("r"))
        if dw > 0 and remote.any():
            if not remote.all() or dw > 3:
                return None          # mixed or unusual: let python-can decide
            if dw > 1:
                dlc, ok4 = _horner(M[:, hp + 2:end], _DIGIT, 10)
                ok &= ok4
            else:
                dlc = np.zeros(n, np.int64)
            data = np.zeros((n, 0), np.uint8)
            dlen = np.zeros(n, np.int64)
            is_remote = np.ones(n, bool)
        else:
            if dw % 2:
                return None
            nb = dw // 2
            h = _HEX[M[:, hp + 1:end]]
            if h.size and h.max() == 255:
                ok &= np.all(h != 255, axis=1)
            data = (h[:, 0::2] * 16 + h[:, 1::2]).astype(np.uint8) if nb else np.zeros((n, 0), np.uint8)
            dlc = np.full(n, nb, np.int64)
            dlen = np.full(n, nb, np.int64)
            is_remote = np.zeros(n, bool)
        # direction marker
        if sp3 >= 0:
            if L != sp3 + 2:
                return None
            d = M[:, sp3 + 1]
            ok &= (d == ord("R")) | (d == ord("r")) | (d == ord("T")) | (d == ord("t"))
            is_rx = (d == ord("R")) | (d == ord("r"))
        else:
            is_rx = np.ones(n, bool)
        return dict(ok=ok, ts=ts, chan_cols=chan_cols, cid=cid, ext=np.full(n, iw > 3), data=data, dlc=dlc,
                    dlen=dlen, is_remote=is_remote, is_rx=is_rx)


def _python_lines(path, raw: bytes, starts, ends, line_idx, enc: str, line0: int = 0) -> list:
    """python-can's own parsing of individual lines (its result is the reference); a line it cannot parse is a
    ``LogFormatError`` naming the file, the line number and python-can's reason."""
    from can.io.canutils import CanutilsLogReader
    out = []
    for i in line_idx:
        b = raw[starts[i]:ends[i]]
        try:
            text = b.decode(enc)
            msgs = list(CanutilsLogReader(io.StringIO(text)))
        except Exception as exc:     # python-can raises ValueError, IndexError ... for a malformed line
            raise line_error(path, line0 + i + 1, exc, EXPECTED[".log"], b.decode(enc, "replace")) from None
        out.append(msgs[0] if msgs else None)
    return out


def _layout(line: bytes):
    """Column layout of one line (positions of ')', '.', the spaces and '#'), or None if irregular."""
    rp = line.find(b")")
    sp = [i for i, c in enumerate(line) if c == 32]
    hp = line.find(b"#")
    dot = line.find(b".", 0, rp if rp >= 0 else 0)
    if rp < 0 or hp < 0 or dot < 0 or len(sp) not in (2, 3):
        return None
    sp1, sp2 = sp[0], sp[1]
    sp3 = sp[2] if len(sp) == 3 else -1
    if not (rp < sp1 < sp2 < hp) or (sp3 >= 0 and sp3 < hp):
        return None
    return rp, dot, sp1, sp2, sp3, hp


MIN_RUN = 64          # consecutive lines of one length parsed in place (a zero-copy 2-D view of the file)
MAX_LAYOUTS = 8       # layouts tried per block before the rest goes to python-can


def _parse_block(M: np.ndarray, line_idx: np.ndarray, enc: str, parts: list, order_parts: list,
                 slow: np.ndarray) -> None:
    todo = np.arange(len(M))
    for _ in range(MAX_LAYOUTS):
        if not len(todo):
            return
        lay = _layout(M[todo[0]].tobytes())
        if lay is None:
            slow[line_idx[todo[0]]] = True
            todo = todo[1:]
            continue
        sub = M[todo] if len(todo) != len(M) else M
        res = _Group(sub, *lay).parse()
        if res is None:
            ok = np.zeros(len(todo), bool)
        else:
            ok = res["ok"]
        if not ok[0]:
            slow[line_idx[todo[0]]] = True
        if ok.any():
            keep = np.flatnonzero(ok)
            parts.append(_table_from_group(res, keep, enc))
            order_parts.append(line_idx[todo[keep]])
        rest = np.flatnonzero(~ok)
        todo = todo[rest[rest > 0]] if len(rest) and rest[0] == 0 else todo[rest]
    slow[line_idx[todo]] = True


def _file_lines(path):
    """(raw bytes after universal-newline translation, the bytes as an array, line starts, line ends)."""
    raw = Path(path).read_bytes()
    if b"\r" in raw:                 # universal newlines, as a text-mode file gives them to python-can
        raw = raw.replace(b"\r\n", b"\n").replace(b"\r", b"\n")
    buf = np.frombuffer(raw, np.uint8)
    starts, ends = _lines(buf)
    return raw, buf, starts, ends


def read_candump(path, encoding: str | None = None) -> FrameTable:
    """All frames of a candump -L log, exactly as python-can's ``CanutilsLogReader`` reads them."""
    raw, buf, starts, ends = _file_lines(path)
    return _table_of_lines(path, raw, buf, starts, ends, encoding or locale.getpreferredencoding(False), 0)


def iter_candump(path, encoding: str | None = None, lines: int = 262_144):
    """``read_candump`` in pieces of ``lines`` lines, in file order: the same frames, as consecutive
    ``FrameTable``s (each with its own ``channels`` list), so that a consumer can work on one piece while
    the next is parsed. The file is read at once; an unreadable line raises when its piece is reached."""
    raw, buf, starts, ends = _file_lines(path)
    enc = encoding or locale.getpreferredencoding(False)
    for l0 in range(0, len(starts), lines):
        yield _table_of_lines(path, raw, buf, starts[l0:l0 + lines], ends[l0:l0 + lines], enc, l0)


def _table_of_lines(path, raw: bytes, buf: np.ndarray, starts, ends, enc: str, line0: int) -> FrameTable:
    """The frames of the lines ``starts``/``ends`` (offsets into ``buf``; ``line0`` lines of the file before
    them, for the line numbers of errors)."""
    if len(starts) == 0:
        return FrameTable.empty()
    lengths = ends - starts
    n_lines = len(starts)
    slow = np.zeros(n_lines, bool)          # lines for python-can
    parts: list[FrameTable] = []
    order_parts: list[np.ndarray] = []
    # runs of consecutive lines of one length; every line of a run but the file's last ends in a newline
    change = np.flatnonzero(np.diff(lengths)) + 1
    run_start = np.concatenate(([0], change)).astype(np.int64)
    run_len = np.diff(np.concatenate((run_start, [n_lines])))
    pool = []
    for r0, k in zip(run_start.tolist(), run_len.tolist()):
        L = int(lengths[r0])
        if L == 0:
            continue                        # empty lines: python-can skips them
        if k >= MIN_RUN:
            kk = k if (r0 + k < n_lines or ends[r0 + k - 1] < len(buf)) else k - 1
            if kk >= MIN_RUN:
                s0 = int(starts[r0])
                M = buf[s0:s0 + kk * (L + 1)].reshape(kk, L + 1)[:, :L]
                _parse_block(M, np.arange(r0, r0 + kk), enc, parts, order_parts, slow)
                if kk < k:
                    pool.append(np.arange(r0 + kk, r0 + k))
                continue
        pool.append(np.arange(r0, r0 + k))
    if pool:
        rest = np.concatenate(pool)
        rl = lengths[rest]
        for L in np.unique(rl):
            rows = rest[rl == L]
            M = buf[starts[rows, None] + np.arange(L)]
            _parse_block(M, rows, enc, parts, order_parts, slow)
    # python-can for the rest
    slow_idx = np.flatnonzero(slow)
    if len(slow_idx):
        msgs = _python_lines(path, raw, starts, ends, slow_idx, enc, line0)
        got = [i for i, m in zip(slow_idx, msgs) if m is not None]
        if got:
            parts.append(FrameTable.from_messages([m for m in msgs if m is not None]))
            order_parts.append(np.asarray(got, np.int64))
    if not parts:
        return FrameTable.empty()
    line_of_row = np.concatenate(order_parts)
    if len(parts) == 1 and np.all(np.diff(line_of_row) > 0):
        return parts[0]
    if np.all(np.diff(line_of_row) > 0):
        return FrameTable.concat_rows(parts, None)
    order = np.argsort(line_of_row, kind="stable")
    return FrameTable.concat_rows(parts, order)


def _table_from_group(res: dict, keep: np.ndarray, enc: str) -> FrameTable:
    n = len(keep)
    every = n == len(res["ok"])
    pick = (lambda a: a) if every else (lambda a: a[keep])
    cid = pick(res["cid"])
    err = ((cid & CAN_ERR_FLAG) != 0) & ((cid & CAN_ERR_BUSERROR) != 0)
    chan_cols = pick(res["chan_cols"])
    cw = chan_cols.shape[1]
    chan_bytes = np.ascontiguousarray(chan_cols).view(f"S{cw}").ravel()
    if np.all(chan_bytes == chan_bytes[0]):
        uniq, inv = chan_bytes[:1], np.zeros(n, np.int64)
    else:
        uniq, inv = np.unique(chan_bytes, return_inverse=True)
    channels = []
    for u in uniq:
        s = u.decode(enc)
        channels.append(int(s) if s.isdigit() else s)
    chan = inv.astype(np.int32)
    data = pick(res["data"])
    width = max(8, data.shape[1])
    if data.shape[1] < width:
        data = np.concatenate([data, np.zeros((n, width - data.shape[1]), np.uint8)], axis=1)
    dlc, dlen, is_rx = pick(res["dlc"]), pick(res["dlen"]), pick(res["is_rx"])
    ext, remote = pick(res["ext"]), pick(res["is_remote"])
    if err.any():
        dlc, dlen, is_rx, ext, remote, data = dlc.copy(), dlen.copy(), is_rx.copy(), ext.copy(), remote.copy(), \
            data.copy()
    aid = cid & 0x1FFFFFFF
    if err.any():
        # python-can: Message(timestamp=..., is_error_frame=True) and nothing else
        none_idx = len(channels)
        channels.append(None)
        chan[err] = none_idx
        aid = aid.copy()
        aid[err] = 0
        ext[err] = True
        remote[err] = False
        is_rx[err] = True
        dlc[err] = 0
        dlen[err] = 0
        data[err] = 0
    z = np.zeros(n, bool)
    return FrameTable(ts=pick(res["ts"]), arb_id=aid.astype(np.int64), is_ext=ext, is_remote=remote, is_error=err,
                      is_fd=z, brs=z.copy(), esi=z.copy(), is_rx=is_rx, dlc=dlc, dlen=dlen, data=data, chan=chan,
                      channels=channels)


# ---------------------------------------------------------------- writer
def _digits(values: np.ndarray, width: int) -> np.ndarray:
    """ASCII decimal digits (rows x width, zero padded on the left) of non-negative int64 values."""
    out = np.empty((len(values), width), np.uint8)
    v = values.copy()
    for j in range(width - 1, -1, -1):
        out[:, j] = 48 + v % 10
        v //= 10
    return out


_HEXCHARS = np.frombuffer(b"0123456789ABCDEF", np.uint8)


def format_candump(ts: np.ndarray, arb_id: np.ndarray, data: np.ndarray, dlen: np.ndarray, channel: str,
                   is_rx: bool = False) -> bytes | None:
    """candump -L text of standard-id data frames, byte for byte what ``CanutilsLogWriter`` writes.

    Returns None when the fast formatting cannot guarantee that (timestamps that are not a whole number of
    microseconds, negative or beyond 2^33 s, decreasing times, extended ids); the caller then uses python-can."""
    n = len(ts)
    if n == 0:
        return b""
    if np.any(arb_id > 0x7FF) or np.any(arb_id < 0):
        return None
    if not np.all(np.isfinite(ts)) or np.any(ts < 0) or np.any(ts >= 2.0 ** 33) or np.any(np.diff(ts) < 0):
        return None
    us = np.rint(ts * 1e6).astype(np.int64)
    if not np.array_equal(us / 1e6, ts):
        return None
    ip, fp = us // 1_000_000, us % 1_000_000
    nd = 1 + np.searchsorted(np.asarray(_POW10[1:], np.int64), ip, side="right")   # decimal digits of ip
    chan = channel.encode("ascii")
    tail = b" R\n" if is_rx else b" T\n"
    # (I.FFFFFF) chan III#DATA T\n  - lines of equal length are built as one 2-D block, column by column
    lens = 1 + nd + 7 + 2 + len(chan) + 1 + 3 + 1 + 2 * dlen + len(tail)
    change = np.flatnonzero(np.diff(lens)) + 1
    bounds = np.concatenate(([0], change, [n]))
    blocks = []
    for b0, b1 in zip(bounds[:-1].tolist(), bounds[1:].tolist()):
        k, L = b1 - b0, int(lens[b0])
        ndk, dl = int(nd[b0]), int(dlen[b0])
        B = np.empty((k, L), np.uint8)
        B[:, 0] = ord("(")
        B[:, 1:1 + ndk] = _digits(ip[b0:b1], ndk)
        p = 1 + ndk
        B[:, p] = ord(".")
        B[:, p + 1:p + 7] = _digits(fp[b0:b1], 6)
        p += 7
        B[:, p] = ord(")")
        B[:, p + 1] = 32
        p += 2
        B[:, p:p + len(chan)] = np.frombuffer(chan, np.uint8)
        p += len(chan)
        B[:, p] = 32
        a = arb_id[b0:b1]
        for j, shift in enumerate((8, 4, 0)):
            B[:, p + 1 + j] = _HEXCHARS[(a >> shift) & 0xF]
        B[:, p + 4] = ord("#")
        p += 5
        d = data[b0:b1, :dl]
        B[:, p:p + 2 * dl:2] = _HEXCHARS[d >> 4]
        B[:, p + 1:p + 2 * dl:2] = _HEXCHARS[d & 0xF]
        p += 2 * dl
        B[:, p:p + len(tail)] = np.frombuffer(tail, np.uint8)
        blocks.append(B.ravel())
    return np.concatenate(blocks).tobytes()
