"""Who is speaking: sysids bound to the link and source they were first heard on (floor 1).

As mavlink-router learns systems per endpoint, :class:`IdentityRegistry` binds a
sysid to the *source* it was first heard from -- ``(link, address)``: a UDP peer
address, a TCP connection, a .tlog's link number -- and learns every ``(sysid,
compid)`` pair that arrives from that source (a vehicle's autopilot, companion,
camera... all come through its own link). One registry is shared by every link
of an edge.

- A sysid is **bound only by a HEARTBEAT**: any other packet from a sysid nobody is
  bound to yet is refused (``unbound``), so a single forged position or report sent
  before a vehicle is first heard cannot take its identity (a vehicle's autopilot
  sends a HEARTBEAT first and every second). Rebinding needs a HEARTBEAT too.
- The same sysid from a **second source** is an identity conflict: the packet is
  refused (the caller drops it, never fuses it), the conflict is counted and kept
  as an :class:`IdentityEvent` (both sources, first/last time, packets) in a
  bounded list; the bound vehicle goes on as before -- nothing it sent is touched.
- With a **roster** (sysids), any other sysid is refused and counted.
- A bound source silent for ``rebind_after_s`` (default 10 s), or released (its TCP
  connection closed), may be replaced: the new source is bound and a ``rebind``
  event records it.
- **Companion components** (docs/reliability.md, "Companion computers"): a link the edge declares a
  companion link (:meth:`IdentityRegistry.allow_companions`, a ``?companion`` link URL) may speak for a
  vehicle whose autopilot is bound elsewhere -- only with a companion compid (:data:`COMPANION_COMPIDS`,
  MAV_COMP_ID_ONBOARD_COMPUTER 191 and its siblings), only while that sysid's autopilot binding is live
  (heard within ``rebind_after_s``), only HEARTBEAT and SWARM_PEER_REPORT (anything else is refused,
  ``companion_message``), and bound by its own HEARTBEAT to one source with the same conflict / rebind
  rules as a vehicle's. Any other link, or any other compid on a companion link, is judged as before:
  a spoofer claiming a bound sysid from a second source is still a conflict.
- Memory is bounded: at most 256 sysids (a byte), ``max_events`` events,
  ``max_conflicts`` tracked conflicting (sysid, source) pairs.

Times are the caller's clock in seconds (the edge passes the tlog timestamp, so a
replay binds exactly as the live run did).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Hashable, Iterable
from dataclasses import dataclass, field
from typing import Any

__all__ = ["COMPANION_COMPIDS", "COMPANION_MSGIDS", "IDENTITY_COUNTERS", "Binding", "IdentityEvent", "IdentityRegistry", "describe_source"]

IDENTITY_COUNTERS = ("admitted", "bound", "unbound", "conflict_packets", "conflicts", "not_in_roster", "rebinds", "conflicts_forgotten",
                     "companions_bound", "companion_admitted", "companion_refused")
"""``admitted`` packets; ``bound`` sysids bound (first HEARTBEAT heard); ``unbound`` packets refused because no
HEARTBEAT has bound their sysid yet; ``conflict_packets`` refused for a conflict;
``conflicts`` distinct (sysid, second source) pairs seen; ``not_in_roster`` packets refused by the
roster; ``rebinds`` sysids moved to a new source; ``conflicts_forgotten`` conflict records evicted;
``companions_bound`` companion components bound on a companion link (first HEARTBEAT, or a rebind);
``companion_admitted`` packets admitted through a companion binding (also in ``admitted``); ``companion_refused``
packets a companion binding does not carry (a message other than HEARTBEAT / SWARM_PEER_REPORT)."""

COMPANION_COMPIDS = frozenset((191, 194, 195, 196))
"""MAV_COMP_ID_ONBOARD_COMPUTER, _ONBOARD_COMPUTER2, 3 and 4: the component ids a companion link may speak with."""

COMPANION_MSGIDS = frozenset((0, 54000))
"""What a companion binding carries: HEARTBEAT and the swarmguard dialect's SWARM_PEER_REPORT (id pinned against
the dialect in tests/test_companion.py; this floor-1 module cannot import the dialect)."""

HEARTBEAT_ID = 0
"""MAVLink HEARTBEAT's message id: the only message that binds a sysid to a source."""

Source = Hashable
"""``(link_name, address)``: e.g. ``("udpin://0.0.0.0:14540", ("127.0.0.1", 14580))``, ``(path, 0)``."""


def describe_source(source: Any) -> str:
    """``("udpin://0.0.0.0:14540", ("127.0.0.1", 5))`` -> ``"udpin://0.0.0.0:14540 from 127.0.0.1:5"``."""
    if isinstance(source, tuple) and len(source) == 2:
        link, addr = source
        if isinstance(addr, tuple) and len(addr) >= 2:
            return f"{link} from {addr[0]}:{addr[1]}"
        if isinstance(addr, int):
            return f"{link} link {addr}"
        return f"{link} from {addr}"
    return str(source)


@dataclass
class IdentityEvent:
    """One identity event: ``kind`` ``conflict`` (a second source used a bound sysid) or ``rebind``."""

    kind: str
    sysid: int
    compid: int
    """Component id of the first packet of the event."""
    bound: str
    """The source the sysid is bound to (for a rebind: the old one)."""
    claimant: str
    """The second source (for a rebind: the new binding)."""
    first_s: float
    last_s: float
    packets: int = 1

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "sysid": self.sysid, "compid": self.compid, "bound": self.bound, "claimant": self.claimant,
                "first_s": self.first_s, "last_s": self.last_s, "packets": self.packets}


@dataclass
class Binding:
    """A sysid bound to its source."""

    source: Any
    first_s: float
    last_s: float
    compids: set[int] = field(default_factory=set)
    released: bool = False
    """The source is gone (TCP connection closed): the next source binds at once."""


class IdentityRegistry:
    """Sysid -> source bindings shared by an edge's links (see module docstring).

    ``admit(sysid, compid, source, now_s, msgid) -> None`` (admitted) or the refusal reason
    (``"not_in_roster"``, ``"unbound"``, ``"identity_conflict"``, ``"companion_message"``).
    """

    def __init__(self, roster: Iterable[int] | None = None, *, rebind_after_s: float = 10.0, max_events: int = 256,
                 max_conflicts: int = 1024) -> None:
        if isinstance(rebind_after_s, bool) or not isinstance(rebind_after_s, (int, float)) or not rebind_after_s > 0 or math.isnan(rebind_after_s):
            raise ValueError(f"rebind_after_s must be a number > 0 (seconds; inf = never), got {rebind_after_s!r}")
        self.roster = None if roster is None else frozenset(int(s) for s in roster)
        for s in self.roster or ():
            if not 1 <= s <= 255:
                raise ValueError(f"roster sysid {s} is not in 1..255")
        self.rebind_after_s = float(rebind_after_s)
        self.bindings: dict[int, Binding] = {}
        self.events: deque[IdentityEvent] = deque(maxlen=max_events)
        """Conflict and rebind events, oldest first (bounded)."""
        self.max_conflicts = int(max_conflicts)
        self._conflicts: dict[tuple[int, Any], IdentityEvent] = {}
        self.counters = dict.fromkeys(IDENTITY_COUNTERS, 0)
        self.companion_links: set[str] = set()
        """Link names (a source's first item) that may carry companion components (:meth:`allow_companions`)."""
        self.companions: dict[int, Binding] = {}
        """Sysid -> the companion component's binding (on a companion link)."""

    def allow_companions(self, link: str) -> None:
        """Declare ``link`` (a link name, a source's first item) a companion link (see the module docstring)."""
        self.companion_links.add(link)

    def _admit_companion(self, sysid: int, compid: int, source: Any, now_s: float, msgid: int) -> str | None:
        """A companion compid on a companion link, its sysid's autopilot bound to another source."""
        c = self.counters
        if self.roster is not None and sysid not in self.roster:
            c["not_in_roster"] += 1
            return "not_in_roster"
        b = self.bindings.get(sysid)
        if b is None or b.released or now_s - b.last_s > self.rebind_after_s:
            c["unbound"] += 1  # a companion speaks only for a vehicle whose autopilot is heard
            return "unbound"
        if msgid not in COMPANION_MSGIDS:
            c["companion_refused"] += 1
            return "companion_message"
        cb = self.companions.get(sysid)
        if cb is not None and cb.source == source:
            cb.last_s = now_s
            cb.compids.add(compid)
            c["admitted"] += 1
            c["companion_admitted"] += 1
            return None
        stale = cb is None or cb.released or now_s - cb.last_s > self.rebind_after_s
        if msgid != HEARTBEAT_ID and stale:
            c["unbound"] += 1
            return "unbound"
        if stale:
            if cb is not None:
                self.events.append(IdentityEvent("rebind", sysid, compid, describe_source(cb.source), describe_source(source), now_s, now_s))
                c["rebinds"] += 1
            self.companions[sysid] = Binding(source, now_s, now_s, {compid})
            c["companions_bound"] += 1
            c["admitted"] += 1
            c["companion_admitted"] += 1
            return None
        return self._conflict(sysid, compid, cb, source, now_s)

    def admit(self, sysid: int, compid: int, source: Any, now_s: float, msgid: int = HEARTBEAT_ID) -> str | None:
        """Check one packet's sender (``msgid``: its message id); None = admitted (and learned), else why it is refused."""
        b = self.bindings.get(sysid)
        if b is not None and b.source == source:  # the hot path: a bound vehicle's own link
            b.last_s = now_s
            if compid not in b.compids:
                b.compids.add(compid)
            self.counters["admitted"] += 1
            return None
        if compid in COMPANION_COMPIDS and self.companion_links and isinstance(source, tuple) and source and source[0] in self.companion_links:
            return self._admit_companion(sysid, compid, source, now_s, msgid)
        if self.roster is not None and sysid not in self.roster:
            self.counters["not_in_roster"] += 1
            return "not_in_roster"
        c = self.counters
        if msgid != HEARTBEAT_ID and (b is None or b.released or now_s - b.last_s > self.rebind_after_s):
            c["unbound"] += 1
            return "unbound"
        if b is None:
            self.bindings[sysid] = Binding(source, now_s, now_s, {compid})
            c["bound"] += 1
            c["admitted"] += 1
            return None
        if b.released or now_s - b.last_s > self.rebind_after_s:
            self.events.append(IdentityEvent("rebind", sysid, compid, describe_source(b.source), describe_source(source), now_s, now_s))
            self.bindings[sysid] = Binding(source, now_s, now_s, {compid})
            c["rebinds"] += 1
            c["admitted"] += 1
            return None
        return self._conflict(sysid, compid, b, source, now_s)

    def _conflict(self, sysid: int, compid: int, b: Binding, source: Any, now_s: float) -> str:
        """A second source for bound ``b``: refused, counted, kept as an event."""
        c = self.counters
        c["conflict_packets"] += 1
        key = (sysid, source)
        ev = self._conflicts.get(key)
        if ev is None:
            ev = IdentityEvent("conflict", sysid, compid, describe_source(b.source), describe_source(source), now_s, now_s, 0)
            if len(self._conflicts) >= self.max_conflicts:
                self._conflicts.pop(next(iter(self._conflicts)))
                c["conflicts_forgotten"] += 1
            self._conflicts[key] = ev
            self.events.append(ev)
            c["conflicts"] += 1
        ev.packets += 1
        ev.last_s = now_s
        return "identity_conflict"

    def release(self, source: Any) -> None:
        """The source is gone (e.g. its TCP connection closed): its sysids may rebind at once."""
        for b in (*self.bindings.values(), *self.companions.values()):
            if b.source == source:
                b.released = True

    def identities(self, link: str | None = None) -> dict[int, tuple[Any, tuple[int, ...]]]:
        """``{sysid: (source, compids)}``, all or those bound on link ``link`` (the source's first item)."""
        return {s: (b.source, tuple(sorted(b.compids))) for s, b in sorted(self.bindings.items())
                if link is None or (isinstance(b.source, tuple) and b.source and b.source[0] == link)}

    def conflicts(self) -> list[IdentityEvent]:
        """The conflict events kept (oldest first)."""
        return [e for e in self.events if e.kind == "conflict"]

    def summary(self) -> dict[str, Any]:
        """JSON-able: counters, bindings (sysid -> source, compids, first/last heard) and events."""
        return {
            "counters": dict(self.counters),
            "roster": None if self.roster is None else sorted(self.roster),
            "bindings": {str(s): {"source": describe_source(b.source), "compids": sorted(b.compids), "first_s": b.first_s,
                                  "last_s": b.last_s} for s, b in sorted(self.bindings.items())},
            "companions": {str(s): {"source": describe_source(b.source), "compids": sorted(b.compids), "first_s": b.first_s,
                                    "last_s": b.last_s} for s, b in sorted(self.companions.items())},
            "companion_links": sorted(self.companion_links),
            "events": [e.to_dict() for e in self.events],
        }
