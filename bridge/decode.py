"""Frames -> messages: framing, CRC, signature, counted drops, the fast path (floor 2).

:class:`Decoder` is the robust parser every link (and replay, and the SITL's edge)
uses: bytes in, decoded pymavlink messages out; malformed bytes, bad CRCs,
truncated datagrams, unknown message ids, our own echo, unsigned / wrongly signed
/ replayed frames (per the :class:`~bridge.signing.SigningPolicy`), sysids off the
roster and identity conflicts (per the shared
:class:`~bridge.identity.IdentityRegistry`) are dropped and counted per reason in
:attr:`Decoder.counters` -- never raised. Float fields that are NaN/inf are *not*
a reason to drop a message (real autopilots send NaN for "unknown", e.g.
ArduPilot's HOME_POSITION ``q``): the gateway checks the fields it uses.

**Framing** is pymavlink's, byte for byte (its robust ``parse_buffer``): a run of
non-magic bytes is one malformed drop; a frame's length comes from its header and
the whole frame is consumed even when it then fails its CRC.

**Fast path**: MAVLink 2 frames of the messages that matter per gateway cycle
(:data:`FAST_MESSAGES`) are decoded here -- CRC with the dialect's ``crc_extra``
(native ``fastcrc``), one precompiled ``struct`` unpack, the message object built
without pymavlink's per-field loops -- into instances of pymavlink's own message
classes with the same ``__dict__`` pymavlink's ``decode`` gives (fields, ``_header``,
``_msgbuf``, ``_payload``, ``_crc``, ``_signed``, ``_link_id``...). Everything else
(MAVLink 1, other ids) goes through pymavlink's ``MAVLink.decode``. Tests pin the two
equal on hypothesis-fuzzed streams and recordings; ``bench/decode.py`` measures it.
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from typing import Any

from bridge.identity import IdentityRegistry
from bridge.signing import SigningPolicy

__all__ = ["COUNTER_NAMES", "FAST_MESSAGES", "GCS_COMPID", "GCS_SYSID", "Decoder", "dialect", "nonfinite_fields"]

GCS_SYSID = 255
"""System id the bridge sends with (a ground station)."""
GCS_COMPID = 190
"""Component id the bridge sends with (MAV_COMP_ID_MISSIONPLANNER)."""

COUNTER_NAMES = (
    "rx_bytes",
    "rx_packets",
    "rx_ok",
    "rx_fast",
    "rx_signed",
    "rx_unsigned",
    "drop_malformed",
    "drop_bad_crc",
    "drop_truncated",
    "drop_unknown_msg",
    "drop_own_echo",
    "drop_unsigned",
    "drop_bad_signature",
    "drop_replayed",
    "drop_stale_stream",
    "drop_unknown_sysid",
    "drop_unbound",
    "drop_identity_conflict",
    "drop_companion_message",
    "tx_packets",
    "tx_bytes",
    "tx_signed",
    "tx_errors",
    "tx_no_route",
)
"""Per-link counters. ``rx_packets``: frames framed (good or not); ``rx_ok``: messages delivered
(``rx_fast`` of them by the fast path; ``rx_signed`` with a verified signature, ``rx_unsigned``
accepted unsigned under ``accept_unsigned``). ``drop_*`` name why a frame was dropped, in the
order checked: malformed (bad prefix / incompat flags / undecodable), bad CRC, truncated (a
partial frame at a datagram's end), unknown message id, own echo (our sysid), unsigned, bad
signature, replayed (timestamp not newer than its stream's), stale stream (a new stream more
than a minute old), unknown sysid (not on the roster), unbound (a sysid no HEARTBEAT has bound to a source yet),
identity conflict (a bound sysid from another source), companion message (a companion link's companion component
sent something other than HEARTBEAT / SWARM_PEER_REPORT; bridge/identity.py)."""

FAST_MESSAGES = ("SWARM_PEER_REPORT", "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "HEARTBEAT", "HOME_POSITION",
                 "GPS_RAW_INT", "COMMAND_ACK", "STATUSTEXT", "ATTITUDE", "SYS_STATUS",
                 "VFR_HUD", "EXTENDED_SYS_STATE", "BATTERY_STATUS", "SYSTEM_TIME", "MISSION_CURRENT")
"""MAVLink 2 messages the fast path decodes (the rest go through pymavlink): the gateway's per-cycle kinds
and every telemetry stream an autopilot (and ``sim.sitl``) sends by default (``sim.sitl.streams``)."""

try:
    from fastcrc.crc16 import mcrf4xx as _crc16
except ImportError:  # pragma: no cover - pymavlink's own fallback then is pure Python as well
    _crc16 = None

_SIG_REASON = {"unsigned": "drop_unsigned", "bad_signature": "drop_bad_signature", "replayed": "drop_replayed",
               "stale_stream": "drop_stale_stream"}
_ID_REASON = {"not_in_roster": "drop_unknown_sysid", "unbound": "drop_unbound", "identity_conflict": "drop_identity_conflict",
              "companion_message": "drop_companion_message"}


def dialect() -> Any:
    """The swarmguard pymavlink dialect module (``common`` + ``SWARM_PEER_REPORT``)."""
    from sim.sitl import dialect as _d

    return _d.load()


class _Plan:
    """How to build one message class from its payload (the fast path)."""

    __slots__ = ("cls", "header", "msgid", "crc_extra", "extra", "csize", "unpack_from", "scalars", "arrays", "base", "ctor", "zeros",
                 "make", "order")

    def __init__(self, m: Any, cls: type) -> None:
        self.cls = cls
        self.header = m.MAVLink_header
        self.msgid = cls.id
        self.crc_extra = cls.crc_extra
        self.extra = bytes((cls.crc_extra,))
        self.csize = cls.unpacker.size
        self.unpack_from = cls.unpacker.unpack_from
        self.zeros = bytes(self.csize)
        wire_lens = cls.lengths
        tips, acc = [], 0
        for L in wire_lens:
            tips.append(acc)
            acc += L
        scalars, arrays, ctor = [], [], []
        for name, order, ftype in zip(cls.fieldnames, cls.orders, cls.fieldtypes):
            tip, L = tips[order], wire_lens[order]
            ctor.append((tip, L, ftype == "char"))
            if ftype == "char":
                continue
            if L == 1:
                scalars.append((name, tip))
            else:
                arrays.append((name, tip, tip + L))
        has_char = any(ft == "char" for ft in cls.fieldtypes)
        self.scalars = tuple(scalars)
        self.arrays = tuple(arrays)
        self.ctor = tuple(ctor) if has_char else None
        # the attributes pymavlink's constructor sets that do not depend on the packet
        proto = cls(*[b"" if is_char else ([0] * L if L > 1 else 0) for _, L, is_char in ctor])
        per_packet = {"_header", "_payload", "_msgbuf", "_crc", "_signed", "_link_id", *cls.fieldnames}
        self.base = {k: v for k, v in vars(proto).items() if k not in per_packet}
        self.base.setdefault("_signed", False)
        self.base.setdefault("_link_id", None)
        self.order = tuple(dict.fromkeys([*vars(proto), *self.base]))
        """Attribute order of a pymavlink-built instance."""

        self.make = self._compile()

    def _compile(self) -> Any:
        """``make(t, mbuf, crc, payload_end, incompat_flags, compat_flags, mlen, seq, sysid, compid)`` -> the
        message: generated source (like ``dataclasses``) that stores each attribute on a bare instance, its
        header's too (in ``MAVLink_header.__init__``'s order) -- CPython keeps them in the instance's inline
        values, the cheapest way to fill an object; measured no slower than a dict display and ~3x faster
        than pymavlink's decode loop."""
        env: dict[str, Any] = {"_new": object.__new__, "_cls": self.cls, "_list": list, "_H": self.header}
        head = ["h = _new(_H)", "h.mlen = mlen", "h.seq = seq", "h.srcSystem = sysid", "h.srcComponent = compid",
                f"h.msgId = {int(self.msgid)}", "h.incompat_flags = incompat", "h.compat_flags = compat"]
        if self.ctor is not None:  # char fields: pymavlink's constructor does the string handling -- exact by construction
            args = []
            for tip, L, is_char in self.ctor:
                if is_char:
                    args.append(f"t[{tip}].rstrip(b'\\x00')")
                elif L == 1:
                    args.append(f"t[{tip}]")
                else:
                    args.append(f"_list(t[{tip}:{tip + L}])")
            body = [*head, f"o = _cls({', '.join(args)})"]
            body += ["o._header = h", "o._msgbuf = mbuf", "o._payload = mbuf[6:payload_end]", "o._crc = crc"]
        else:  # in pymavlink's own attribute order, so instances share the class's cached keys
            per_packet = {"_header": "h", "_msgbuf": "mbuf", "_payload": "mbuf[6:payload_end]", "_crc": "crc"}
            per_packet.update({name: f"t[{tip}]" for name, tip in self.scalars})
            per_packet.update({name: f"_list(t[{a}:{b}])" for name, a, b in self.arrays})
            body = [*head, "o = _new(_cls)"]
            for k, name in enumerate(self.order):
                if name in per_packet:
                    body.append(f"o.{name} = {per_packet[name]}")
                else:
                    env[f"_b{k}"] = self.base[name]
                    body.append(f"o.{name} = _b{k}")
        body.append("return o")
        src = "def make(t, mbuf, crc, payload_end, incompat, compat, mlen, seq, sysid, compid):\n" + "".join(f"    {line}\n" for line in body)
        exec(compile(src, f"<bridge.decode fast path: {self.cls.msgname}>", "exec"), env)
        return env["make"]


_PLANS: dict[int, dict[int, _Plan]] = {}


def _plans(m: Any) -> dict[int, _Plan]:
    key = id(m)
    p = _PLANS.get(key)
    if p is None:
        p = {}
        if _crc16 is not None:
            for name in FAST_MESSAGES:
                cls = getattr(m, f"MAVLink_{name.lower()}_message", None)
                if cls is not None:
                    p[cls.id] = _Plan(m, cls)
        _PLANS[key] = p
    return p


def nonfinite_fields(msg: Any, names: Iterable[str] | None = None) -> tuple[str, ...]:
    """Names of ``msg``'s float fields (``names`` only, if given) that are NaN/inf (arrays: any element)."""
    import math

    out = []
    cls = type(msg)
    for name, ftype in zip(getattr(cls, "fieldnames", ()), getattr(cls, "fieldtypes", ())):
        if ftype not in ("float", "double") or (names is not None and name not in names):
            continue
        v = getattr(msg, name, None)
        vals = v if isinstance(v, (list, tuple)) else (v,)
        if not all(isinstance(x, (int, float)) and math.isfinite(x) for x in vals):
            out.append(name)
    return tuple(out)


class Decoder:
    """Robust MAVLink decoding of one byte stream (one per TCP connection / UDP peer).

    ``feed(data, datagram=..., source=..., now_s=...)`` -> the admitted messages; everything else
    is counted (see :data:`COUNTER_NAMES`).

    Args:
        allowed_sysids: roster of sysids accepted (None = any but our own; default the
            identity registry's roster).
        own_sysid: our own sysid; its messages (an echo of what we sent) are dropped.
        counters: dict to count into (shared by a link's decoders); a fresh one if None.
        signing: the edge's :class:`~bridge.signing.SigningPolicy` (None = off).
        identity: the edge's :class:`~bridge.identity.IdentityRegistry` (None = no binding).
        fast: use the fast path (False = pymavlink for every frame; same results).
    """

    def __init__(self, allowed_sysids: Iterable[int] | None = None, own_sysid: int = GCS_SYSID, counters: dict[str, int] | None = None, *,
                 signing: SigningPolicy | None = None, identity: IdentityRegistry | None = None, fast: bool = True) -> None:
        m = dialect()
        self._m = m
        self.parser = m.MAVLink(None, srcSystem=own_sysid, srcComponent=GCS_COMPID)
        self.parser.robust_parsing = True
        if allowed_sysids is None and identity is not None:
            self.allowed = identity.roster
        else:
            self.allowed = None if allowed_sysids is None else frozenset(int(s) for s in allowed_sysids)
        self.own_sysid = own_sysid
        self.counters = counters if counters is not None else dict.fromkeys(COUNTER_NAMES, 0)
        for k in COUNTER_NAMES:
            self.counters.setdefault(k, 0)
        self.signing = signing if signing is not None and signing.mode != "off" else None
        self._verify = None if self.signing is None else self.signing.verifier.verify
        self._allow_unsigned = self.signing is not None and self.signing.allow_unsigned
        self.identity = identity
        self._plans = _plans(m) if fast else {}
        self._Bad = m.MAVLink_bad_data
        self._MAVError = m.MAVError
        self._rest = b""

        self._rest = b""
        self.feed = self._make_feed()  # type: ignore[method-assign]  (a closure: no per-call attribute lookups)

    def reset(self) -> None:
        """Forget a partial frame (resync)."""
        self._rest = b""

    def buf_len(self) -> int:
        """Bytes of a partial frame waiting for more data."""
        return len(self._rest)

    def feed(self, data: bytes | bytearray, datagram: bool = False, source: Any = None, now_s: float | None = None) -> list[Any]:
        """Parse ``data``; returns the admitted messages in order.

        ``datagram=True`` drops (and counts) a partial frame at the end. ``source`` (the sender's
        ``(link, address)``) and ``now_s`` (seconds; default the wall clock) are for the identity
        registry. (Each instance replaces this method with the same code as a closure, see ``_make_feed``.)
        """
        return self._make_feed()(data, datagram, source, now_s)

    def _make_feed(self) -> Any:
        dec = self
        c = self.counters
        plans = self._plans
        crc16 = _crc16
        MAVError = self._MAVError
        decode = self.parser.decode
        own = self.own_sysid
        verify = self._verify
        allow_unsigned = self._allow_unsigned
        allowed = self.allowed
        admit = None if self.identity is None else self.identity.admit
        clock = time.time
        sig_reason, id_reason = _SIG_REASON, _ID_REASON

        def feed(data: bytes | bytearray, datagram: bool = False, source: Any = None, now_s: float | None = None) -> list[Any]:
            c["rx_bytes"] += len(data)
            rest = dec._rest
            if rest:
                buf = rest + bytes(data)
                dec._rest = b""
            else:
                buf = data if type(data) is bytes else bytes(data)
            n = len(buf)
            mv = memoryview(buf)
            out: list[Any] = []
            framed = fast = 0
            i = 0
            while i < n:
                magic = buf[i]
                if magic != 0xFD and magic != 0xFE:  # a run of garbage: one malformed drop (as pymavlink's robust parser)
                    j = i + 1
                    while j < n and buf[j] != 0xFD and buf[j] != 0xFE:
                        j += 1
                    framed += 1
                    c["drop_malformed"] += 1
                    i = j
                    continue
                if n - i < 3:
                    break
                mlen = buf[i + 1]
                if magic == 0xFD:
                    flags = buf[i + 2]
                    flen = mlen + (25 if flags & 0x01 else 12)
                else:
                    flags = 0
                    flen = mlen + 8
                if n - i < flen:
                    break
                start = i
                i += flen
                framed += 1
                if magic == 0xFD:
                    if flags & 0xFE:
                        c["drop_malformed"] += 1
                        continue
                    plan = plans.get(buf[start + 7] | (buf[start + 8] << 8) | (buf[start + 9] << 16))
                else:
                    plan = None
                if plan is not None:
                    end = start + 10 + mlen
                    crc = buf[end] | (buf[end + 1] << 8)
                    if crc16(plan.extra, crc16(mv[start + 1:end])) != crc:
                        c["drop_bad_crc"] += 1
                        continue
                    sysid = buf[start + 5]
                    if sysid == own:
                        c["drop_own_echo"] += 1
                        continue
                    mbuf = bytearray(mv[start:i])
                    msg = plan.make(plan.unpack_from(buf, start + 10) if mlen >= plan.csize else plan.unpack_from(buf[start + 10:end] + plan.zeros[mlen:]),
                                    mbuf, crc, end - start, flags, buf[start + 3], mlen, buf[start + 4], sysid, buf[start + 6])
                    fast += 1
                else:
                    mbuf = bytearray(mv[start:i])
                    try:
                        msg = decode(mbuf)
                    except MAVError as exc:
                        c["drop_bad_crc" if "CRC" in exc.message.upper() else "drop_malformed"] += 1
                        continue
                    except Exception:  # pymavlink failing in an unexpected way: count, go on
                        c["drop_malformed"] += 1
                        continue
                    if msg._type.startswith("UNKNOWN"):
                        c["drop_unknown_msg"] += 1
                        continue
                    sysid = msg._header.srcSystem
                    if sysid == own:
                        c["drop_own_echo"] += 1
                        continue
                if verify is not None:
                    if flags & 0x01:
                        why = verify(mbuf)
                        if why is not None:
                            c[sig_reason[why]] += 1
                            continue
                        msg._signed = True
                        msg._link_id = mbuf[-13]
                        c["rx_signed"] += 1
                    elif allow_unsigned:
                        c["rx_unsigned"] += 1
                    else:
                        c["drop_unsigned"] += 1
                        continue
                if allowed is not None and sysid not in allowed:
                    c["drop_unknown_sysid"] += 1
                    continue
                if admit is not None:
                    why = admit(sysid, mbuf[6] if magic == 0xFD else mbuf[4], source, clock() if now_s is None else now_s,
                                plan.msgid if plan is not None else msg._header.msgId)
                    if why is not None:
                        c[id_reason[why]] += 1
                        continue
                out.append(msg)
            mv.release()
            if i < n:
                if datagram:
                    c["drop_truncated"] += 1
                else:
                    dec._rest = buf[i:]
            if framed:
                c["rx_packets"] += framed
                if fast:
                    c["rx_fast"] += fast
                if out:
                    c["rx_ok"] += len(out)
            return out

        return feed
