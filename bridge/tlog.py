"""The .tlog telemetry-log format (floor 1: imports nothing of the bridge).

Format (MAVProxy's / QGroundControl's): a sequence of records, each an 8-byte
big-endian timestamp in microseconds since the Unix epoch followed by one raw
MAVLink packet (v1 ``0xFE`` or v2 ``0xFD``, signature included). pymavlink's
``mavutil.mavlink_connection("x.tlog")`` reads what :class:`TlogWriter` writes.

MAVProxy puts the number of the link a packet came in on in the timestamp's low
2 bits (pymavlink's log reader exposes it as ``_link``): :func:`iter_tlog` with
``with_link=True`` yields it as the record's third item (:func:`record_link`);
the timestamp itself is returned unchanged, as recorded.

:class:`TlogWriter` is what the links use (``link.recorder``) to log what they
admitted and what they sent (pymavlink's ``setup_logfile`` logs nothing on UDP
links and never what is sent). ``write(t_us, packet, link=k)`` stores link
number ``k`` (0..3) in the low 2 bits, as MAVProxy does.
"""

from __future__ import annotations

import os
import struct
from collections.abc import Iterator
from pathlib import Path
from typing import Any, BinaryIO

__all__ = ["LINK_BITS", "TlogError", "TlogWriter", "iter_tlog", "read_tlog", "record_link"]

_TS = struct.Struct(">Q")
_V1, _V2 = 0xFE, 0xFD
LINK_BITS = 0x3
"""Mask of the link number in a record's timestamp (MAVProxy's convention)."""


class TlogError(ValueError):
    """A .tlog that cannot be read; the message names the file and the offset."""


def record_link(t_us: int) -> int:
    """Link number (0..3) a record's timestamp carries in its low 2 bits."""
    return int(t_us) & LINK_BITS


class TlogWriter:
    """Append ``(t_us, packet)`` records to a .tlog file.

    ``TlogWriter(path)`` creates/truncates the file; use as a context manager or
    call :meth:`close`. ``write`` never raises on a full disk: errors are counted
    in ``errors`` and the record is dropped.
    """

    def __init__(self, path: str | os.PathLike, *, flush_every: int = 256) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f: BinaryIO | None = open(self.path, "wb")
        self.records = 0
        self.errors = 0
        self.flush_every = flush_every

    def write(self, t_us: int, packet: bytes | bytearray, link: int | None = None) -> None:
        """One record: ``t_us`` (int microseconds since the epoch) + the raw packet.

        ``link`` (0..3): stored in the timestamp's low 2 bits (MAVProxy's link number);
        None keeps ``t_us`` as given.
        """
        if self._f is None:
            self.errors += 1
            return
        t = int(t_us) & 0xFFFFFFFFFFFFFFFF
        if link is not None:
            t = (t & ~LINK_BITS) | (int(link) & LINK_BITS)
        try:
            self._f.write(_TS.pack(t))
            self._f.write(packet)
            self.records += 1
            if self.records % self.flush_every == 0:
                self._f.flush()
        except (OSError, ValueError):
            self.errors += 1

    def close(self) -> None:
        if self._f is not None:
            try:
                self._f.close()
            except OSError:
                self.errors += 1
            self._f = None

    def __enter__(self) -> "TlogWriter":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def _packet_len(buf: bytes, off: int) -> int:
    """Length of the packet starting at ``buf[off]`` (0 if not a packet start, -1 if cut)."""
    magic = buf[off]
    if magic == _V2:
        if off + 3 > len(buf):
            return -1
        n = 12 + buf[off + 1]
        if buf[off + 2] & 0x01:
            n += 13
        return n
    if magic == _V1:
        if off + 2 > len(buf):
            return -1
        return 8 + buf[off + 1]
    return 0


def iter_tlog(path: str | os.PathLike, *, strict: bool = True, with_link: bool = False) -> Iterator[Any]:
    """Yield ``(t_us, packet bytes)`` records of a .tlog (``(t_us, packet, link)`` with ``with_link``).

    With ``strict`` (default) a record that is not a MAVLink packet, or a file cut
    mid-record, raises :class:`TlogError` naming the offset; otherwise reading stops there.
    """
    p = Path(path)
    try:
        buf = p.read_bytes()
    except OSError as exc:
        raise TlogError(f"{p}: cannot read ({exc.strerror or exc})") from None
    off, n = 0, len(buf)
    while off < n:
        if off + 9 > n:
            if strict:
                raise TlogError(f"{p}: truncated record at byte {off}")
            return
        (t_us,) = _TS.unpack_from(buf, off)
        plen = _packet_len(buf, off + 8)
        if plen <= 0 or off + 8 + plen > n:
            if strict:
                raise TlogError(f"{p}: no MAVLink packet at byte {off + 8} (record {off})")
            return
        pkt = buf[off + 8: off + 8 + plen]
        yield (t_us, pkt, t_us & LINK_BITS) if with_link else (t_us, pkt)
        off += 8 + plen


def read_tlog(path: str | os.PathLike, *, strict: bool = True, with_link: bool = False) -> list[Any]:
    """All records of a .tlog (see :func:`iter_tlog`)."""
    return list(iter_tlog(path, strict=strict, with_link=with_link))
