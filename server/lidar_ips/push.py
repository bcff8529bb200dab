"""The live-push hub: fan-out of poses and events to browsers and integrations.

Every message is a JSON object with a ``type`` ("pose", "node_status", "reference_revision",
...). Publishing never waits: the hub stores the message in each matching subscriber's
*pending map*, keyed by what the message is about (its type plus node, or site and
reference). A newer message about the same thing replaces the older one still pending, so a
slow client gets the latest state of every node, in the order the things last changed, and a
subscriber's backlog is bounded by the number of distinct things, never by time or rate.

The hub lives on the event loop thread; publishers on other threads hand messages over with
``loop.call_soon_threadsafe(hub.publish, message)``.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

logger = logging.getLogger(__name__)

Message = Mapping[str, Any]
_Key = tuple[str, str, str]


def message_key(message: Message) -> _Key:
    """What ``message`` is about: the slot it takes in a pending map.

    Poses and node status are per node; reference revisions per site and reference; anything
    else per type and site (one slot), so an unknown type can never grow a backlog.
    """
    kind = str(message.get("type", ""))
    site = str(message.get("site", ""))
    if "node" in message:
        return (kind, site, str(message["node"]))
    if "ref_id" in message:
        return (kind, site, str(message["ref_id"]))
    return (kind, site, "")


@dataclass(frozen=True)
class Filter:
    """Which messages a subscriber wants: ``None`` fields match everything."""

    sites: frozenset[str] | None = None
    nodes: frozenset[str] | None = None

    def matches(self, message: Message) -> bool:
        if self.sites is not None and str(message.get("site", "")) not in self.sites:
            return False
        if self.nodes is not None and "node" in message:
            return str(message["node"]) in self.nodes
        return True


@dataclass(eq=False)
class Subscription:
    """One subscriber's pending messages; read them with :meth:`next_batch`."""

    filter: Filter
    _pending: dict[_Key, Message] = field(default_factory=dict)
    _ready: asyncio.Event = field(default_factory=asyncio.Event)
    closed: bool = False
    delivered: int = 0
    #: messages replaced by a newer one about the same thing before they were sent
    superseded: int = 0

    def offer(self, message: Message) -> None:
        key = message_key(message)
        if key in self._pending:
            # Move it to the end: the batch lists things in the order they last changed.
            del self._pending[key]
            self.superseded += 1
        self._pending[key] = message
        self._ready.set()

    @property
    def depth(self) -> int:
        return len(self._pending)

    async def next_batch(self) -> list[Message]:
        """Wait until something is pending (or the hub closes), then take all of it."""
        while not self._pending and not self.closed:
            self._ready.clear()
            await self._ready.wait()
        batch = list(self._pending.values())
        self._pending.clear()
        self._ready.clear()
        self.delivered += len(batch)
        return batch

    def close(self) -> None:
        self.closed = True
        self._ready.set()


class PushHub:
    """Subscribers and the non-blocking :meth:`publish` that feeds them."""

    def __init__(self) -> None:
        self._subs: set[Subscription] = set()
        self.published = 0

    def subscribe(self, flt: Filter | None = None, initial: Iterable[Message] = ()) -> Subscription:
        """A new subscription, primed with ``initial`` (for example every node's last pose)."""
        sub = Subscription(flt or Filter())
        for message in initial:
            if sub.filter.matches(message):
                sub.offer(message)
        self._subs.add(sub)
        return sub

    def unsubscribe(self, sub: Subscription) -> None:
        self._subs.discard(sub)
        sub.close()

    def publish(self, message: Message) -> None:
        """Offer ``message`` to every matching subscriber; never blocks, never raises."""
        self.published += 1
        for sub in self._subs:
            if sub.filter.matches(message):
                sub.offer(message)

    @property
    def subscribers(self) -> int:
        return len(self._subs)

    def max_depth(self) -> int:
        """The deepest pending map (a queue-depth metric)."""
        return max((s.depth for s in self._subs), default=0)

    def close(self) -> None:
        for sub in list(self._subs):
            self.unsubscribe(sub)
