"""MAVLink 2 message signing: keys, key files, signing and verification (floor 1).

The spec (mavlink.io, "Message Signing"): a signed MAVLink 2 frame has bit 0 of
``incompat_flags`` set and 13 bytes after the CRC: ``link_id`` (1 byte), a
48-bit little-endian ``timestamp`` in 10 µs units since 2015-01-01 00:00 UTC,
and the first 6 bytes of ``SHA-256(secret_key + header + payload + CRC +
link_id + timestamp)``. A receiver keeps the last timestamp per ``(link_id,
sysid, compid)`` stream and rejects a frame whose timestamp is not newer; a
stream it has not seen yet is rejected when its timestamp is more than one
minute behind the receiver's own timestamp (the maximum of its clock and every
timestamp it has verified).

Unlike pymavlink's ``MAVLink.check_signature`` -- which stores the stream's
timestamp *before* it checks the HMAC, so one forged frame with a far-future
timestamp makes every later honest frame of that stream "old" -- :class:`Verifier`
checks the HMAC first and only then compares and records the timestamp.

Key files (:func:`load_key`), one of, decided in this order:

1. **text** (the file is printable ASCII; one non-empty line, surrounding
   whitespace and the line end ignored):

   a. exactly 64 hex digits -> those 32 bytes (``openssl rand -hex 32``); 56..72 hex
      digits other than 64 are refused (a mistyped hex key, not a passphrase);
   b. anything else -> a **passphrase**: key = SHA-256(passphrase as ASCII), exactly
      what MAVProxy's ``signing setup PASSPHRASE`` / ``signing key PASSPHRASE``
      send and use (so a user's existing MAVProxy key works: put the passphrase in
      the file). MAVProxy takes one word, so a passphrase with inner whitespace
      is refused as ambiguous;

2. **binary**: exactly 32 raw bytes (``head -c 32 /dev/urandom``).

Empty files, several non-empty lines, non-ASCII text and binary files of another
size are refused with :class:`SigningError` naming the file; a key file that
others can read (mode ``o+r``) gives a :class:`KeyFileWarning`.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import stat
import string
import time
import warnings
from collections.abc import Callable
from pathlib import Path

__all__ = [
    "KEY_LEN",
    "NEW_STREAM_WINDOW",
    "SIGNATURE_LEN",
    "SIGNING_EPOCH_UNIX_S",
    "SIGNING_MODES",
    "VERIFY_REASONS",
    "KeyFileWarning",
    "Signer",
    "SigningError",
    "SigningPolicy",
    "Verifier",
    "frame_signature",
    "load_key",
    "parse_key",
    "passphrase_to_key",
    "timestamp_from_unix",
]

KEY_LEN = 32
"""Bytes of a MAVLink 2 secret key."""
SIGNATURE_LEN = 13
"""Bytes of the signature block (link id 1 + timestamp 6 + signature 6)."""
SIGNING_EPOCH_UNIX_S = 1420070400
"""2015-01-01 00:00:00 UTC in Unix seconds: the signing timestamp's epoch."""
NEW_STREAM_WINDOW = 60 * 100_000
"""A new stream may be at most this far (10 µs units: one minute) behind our timestamp."""
MAX_TIMESTAMP = (1 << 48) - 1
VERIFY_REASONS = ("unsigned", "bad_signature", "replayed", "stale_stream")
"""Why :meth:`Verifier.verify` rejects a frame: no signature; HMAC wrong (or wrong key, or
a corrupted frame); timestamp not newer than the stream's last; a new stream more than a minute
behind our timestamp."""
SIGNING_MODES = ("off", "require", "accept_unsigned")
"""``off``: signatures are neither checked nor made; ``require``: unsigned and failing frames are
dropped; ``accept_unsigned``: signed frames must verify, unsigned ones pass but are counted."""

try:  # native CRC (pymavlink depends on fastcrc); pymavlink's pure-Python one otherwise
    from fastcrc.crc16 import mcrf4xx as _crc16
except ImportError:  # pragma: no cover
    from pymavlink.generator.mavcrc import x25crc as _X25

    def _crc16(data: bytes, crc: int = 0xFFFF) -> int:
        c = _X25()
        c.crc = crc
        c.accumulate(bytes(data))
        return c.crc


class SigningError(ValueError):
    """A bad key, key file or signing setting; the message names it."""


class KeyFileWarning(UserWarning):
    """A key file others can read."""


def passphrase_to_key(passphrase: str) -> bytes:
    """MAVProxy's rule: the 32-byte key is SHA-256 of the passphrase's ASCII bytes."""
    try:
        raw = passphrase.encode("ascii")
    except UnicodeEncodeError:
        raise SigningError("signing passphrase must be ASCII (MAVProxy encodes it as ASCII)") from None
    return hashlib.sha256(raw).digest()


_HEX = frozenset(string.hexdigits)
_PRINTABLE = frozenset(string.printable.encode("ascii"))


def parse_key(data: bytes, where: str = "key") -> tuple[bytes, str]:
    """Key file contents -> ``(32-byte key, kind)`` with kind ``hex``, ``passphrase`` or ``raw``.

    See the module docstring for the rule; raises :class:`SigningError` naming ``where``.
    """
    if not data:
        raise SigningError(f"{where}: empty key file")
    if all(b in _PRINTABLE for b in data):
        lines = [ln.strip() for ln in data.decode("ascii").splitlines() if ln.strip()]
        if not lines:
            raise SigningError(f"{where}: key file holds only whitespace")
        if len(lines) > 1:
            raise SigningError(f"{where}: {len(lines)} non-empty lines; a key file holds one passphrase, one 64-hex-digit key "
                               "or 32 raw bytes")
        line = lines[0]
        if len(line) == 2 * KEY_LEN and all(c in _HEX for c in line):
            return bytes.fromhex(line), "hex"
        if any(c.isspace() for c in line):
            raise SigningError(f"{where}: passphrase contains whitespace (MAVProxy's 'signing setup' takes one word); "
                               "use one word, a 64-hex-digit key or 32 raw bytes")
        if all(c in _HEX for c in line) and 56 <= len(line) <= 72:
            raise SigningError(f"{where}: {len(line)} hex digits looks like a mistyped hex key (exactly 64 are needed)")
        return passphrase_to_key(line), "passphrase"
    if len(data) != KEY_LEN:
        raise SigningError(f"{where}: a binary key file must hold exactly {KEY_LEN} bytes, this one has {len(data)}")
    return bytes(data), "raw"


def load_key(path: str | os.PathLike) -> bytes:
    """Read a key file (format: module docstring); warns (:class:`KeyFileWarning`) if others can read it."""
    p = Path(path)
    try:
        st = p.stat()
        if not stat.S_ISREG(st.st_mode):
            raise SigningError(f"{p}: not a regular file")
        data = p.read_bytes()
    except OSError as exc:
        raise SigningError(f"{p}: cannot read key file ({exc.strerror or exc})") from None
    key, _ = parse_key(data, str(p))
    if st.st_mode & stat.S_IROTH:
        warnings.warn(f"{p}: signing key file is readable by every user (chmod 600 it)", KeyFileWarning, stacklevel=2)
    return key


def timestamp_from_unix(unix_s: float) -> int:
    """Unix seconds -> signing timestamp (10 µs units since 2015-01-01 UTC; 0 before it)."""
    return max(0, int((unix_s - SIGNING_EPOCH_UNIX_S) * 100_000))


def frame_signature(key: bytes, signed_part: bytes | bytearray | memoryview) -> bytes:
    """The 6 signature bytes: SHA-256(key + header + payload + CRC + link_id + timestamp)[:6]."""
    h = hashlib.sha256(key)
    h.update(signed_part)
    return h.digest()[:6]


def _check_key(key: bytes) -> bytes:
    if not isinstance(key, (bytes, bytearray)) or len(key) != KEY_LEN:
        raise SigningError(f"signing key must be {KEY_LEN} bytes, got {type(key).__name__} of length {len(key) if hasattr(key, '__len__') else '?'}")
    return bytes(key)


class Signer:
    """Signs outgoing MAVLink 2 frames of one link.

    ``Signer(key, link_id=0)``; :meth:`sign` turns an unsigned v2 frame (as pymavlink packs it)
    into a signed one. Timestamps: the clock (``clock()`` Unix seconds) in 10 µs units, strictly
    increasing (``last + 1`` when the clock has not moved on).
    """

    def __init__(self, key: bytes, link_id: int = 0, *, clock: Callable[[], float] = time.time) -> None:
        self.key = _check_key(key)
        if not (isinstance(link_id, int) and 0 <= link_id <= 255):
            raise SigningError(f"link_id must be 0..255, got {link_id!r}")
        self.link_id = link_id
        self.clock = clock
        self.timestamp = 0
        """Timestamp of the last signed frame."""
        self.signed = 0

    def next_timestamp(self) -> int:
        ts = max(timestamp_from_unix(self.clock()), self.timestamp + 1)
        self.timestamp = min(ts, MAX_TIMESTAMP)
        return self.timestamp

    def sign(self, frame: bytes | bytearray, crc_extra: int) -> bytes:
        """Signed copy of the unsigned MAVLink 2 ``frame``: flag set, CRC redone (``crc_extra`` of its
        message), signature block appended. Raises :class:`SigningError` for a MAVLink 1 or signed frame."""
        if len(frame) < 12 or frame[0] != 0xFD:
            raise SigningError("only MAVLink 2 frames can be signed")
        if frame[2] & 0x01:
            raise SigningError("frame is already signed")
        b = bytearray(frame)
        b[2] |= 0x01
        crc = _crc16(bytes((crc_extra,)), _crc16(memoryview(b)[1:-2], 0xFFFF))
        b[-2] = crc & 0xFF
        b[-1] = crc >> 8
        ts = self.next_timestamp()
        b.append(self.link_id)
        b += ts.to_bytes(6, "little")
        b += frame_signature(self.key, b)
        self.signed += 1
        return bytes(b)


class Verifier:
    """Checks signed MAVLink 2 frames; one per edge (all its links share the replay state).

    ``verify(frame) -> None`` (good) or a reason of :data:`VERIFY_REASONS`, counted in
    ``counters``. The HMAC is checked first; only a frame that verifies may compare and then
    advance its stream's timestamp.

    ``timeline``: ``live`` -- our timestamp is the max of the clock and every verified
    timestamp (the spec); ``log`` -- no clock, only the verified timestamps (a recorded log checked
    on its own timeline: a log verified hours after recording would otherwise be "too old").
    ``max_streams`` bounds the stream table (the least recently added stream is forgotten).
    """

    def __init__(self, key: bytes, *, timeline: str = "live", clock: Callable[[], float] = time.time, max_streams: int = 4096) -> None:
        self.key = _check_key(key)
        if timeline not in ("live", "log"):
            raise SigningError(f"timeline must be 'live' or 'log', got {timeline!r}")
        self.timeline = timeline
        self.clock = clock
        self.max_streams = int(max_streams)
        self.streams: dict[tuple[int, int, int], int] = {}
        """Last verified timestamp per ``(link_id, sysid, compid)``."""
        self.max_seen = 0
        self.counters = dict.fromkeys(("ok", *VERIFY_REASONS), 0)

    def now(self) -> int:
        """Our timestamp: the max of the clock (live) and every verified timestamp."""
        if self.timeline == "live":
            return max(timestamp_from_unix(self.clock()), self.max_seen)
        return self.max_seen

    def verify(self, frame: bytes | bytearray | memoryview) -> str | None:
        """Check one whole frame (v1 or v2); None if it is signed and good, else the reason (counted)."""
        c = self.counters
        n = len(frame)
        if n < 12 + SIGNATURE_LEN or frame[0] != 0xFD or not frame[2] & 0x01 or n != frame[1] + 12 + SIGNATURE_LEN:
            c["unsigned"] += 1
            return "unsigned"
        if not hmac.compare_digest(frame_signature(self.key, frame[:-6]), bytes(frame[-6:])):
            c["bad_signature"] += 1
            return "bad_signature"
        ts = int.from_bytes(frame[-12:-6], "little")
        stream = (frame[-13], frame[5], frame[6])
        last = self.streams.get(stream)
        if last is not None:
            if ts <= last:
                c["replayed"] += 1
                return "replayed"
        elif ts + NEW_STREAM_WINDOW < self.now():
            c["stale_stream"] += 1
            return "stale_stream"
        elif len(self.streams) >= self.max_streams:
            self.streams.pop(next(iter(self.streams)))
        self.streams[stream] = ts
        if ts > self.max_seen:
            self.max_seen = ts
        c["ok"] += 1
        return None


class SigningPolicy:
    """What an edge does about signing: its key, mode (:data:`SIGNING_MODES`) and shared :class:`Verifier`.

    ``SigningPolicy()`` = off; ``SigningPolicy(key)`` = require; ``SigningPolicy(key, allow_unsigned=True)``
    = accept_unsigned; ``SigningPolicy.from_key_file(path, ...)``. ``timeline='log'`` verifies a
    recorded log on its own timeline. :meth:`signer` makes a link's :class:`Signer` (None when off).
    """

    def __init__(self, key: bytes | None = None, *, allow_unsigned: bool = False, timeline: str = "live",
                 clock: Callable[[], float] = time.time) -> None:
        self.key = None if key is None else _check_key(key)
        if allow_unsigned and self.key is None:
            raise SigningError("allow_unsigned needs a signing key (without one nothing is checked)")
        self.allow_unsigned = bool(allow_unsigned)
        self.clock = clock
        self.verifier = None if self.key is None else Verifier(self.key, timeline=timeline, clock=clock)

    @classmethod
    def from_key_file(cls, path: str | os.PathLike | None, *, allow_unsigned: bool = False, timeline: str = "live") -> "SigningPolicy":
        """Policy from a key file (None = off; ``allow_unsigned`` without a file is an error)."""
        if path is None:
            if allow_unsigned:
                raise SigningError("--allow-unsigned needs --signing-key-file")
            return cls()
        return cls(load_key(path), allow_unsigned=allow_unsigned, timeline=timeline)

    @property
    def mode(self) -> str:
        if self.key is None:
            return "off"
        return "accept_unsigned" if self.allow_unsigned else "require"

    def signer(self, link_id: int = 0) -> Signer | None:
        return None if self.key is None else Signer(self.key, link_id, clock=self.clock)

    def __repr__(self) -> str:
        return f"SigningPolicy(mode={self.mode!r})"
