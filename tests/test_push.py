"""The push hub: filters, latest state per thing for slow clients, bounded backlogs."""

from __future__ import annotations

import asyncio

from hypothesis import given, settings
from hypothesis import strategies as st

from lidar_ips.push import Filter, PushHub, message_key


def _pose(node: str, t: float, site: str = "room") -> dict[str, object]:
    return {"type": "pose", "node": node, "site": site, "t": t, "x_mm": t}


def test_a_subscriber_gets_what_was_published_in_order() -> None:
    async def run() -> list[object]:
        hub = PushHub()
        sub = hub.subscribe()
        hub.publish(_pose("a", 1.0))
        hub.publish(_pose("b", 2.0))
        return [m["node"] for m in await sub.next_batch()]

    assert asyncio.run(run()) == ["a", "b"]


def test_a_slow_subscriber_gets_the_latest_pose_of_each_node_only() -> None:
    async def run() -> tuple[list[tuple[object, object]], int]:
        hub = PushHub()
        sub = hub.subscribe()
        for i in range(1000):
            hub.publish(_pose("a", float(i)))
            hub.publish(_pose("b", float(i) + 0.5))
        hub.publish(_pose("a", 5000.0))
        batch = await sub.next_batch()
        return [(m["node"], m["t"]) for m in batch], sub.superseded

    batch, superseded = asyncio.run(run())
    # b changed last before a's final pose: the order is that of the last change.
    assert batch == [("b", 999.5), ("a", 5000.0)]
    assert superseded == 1999


def test_filters_by_site_and_node() -> None:
    async def run() -> tuple[list[object], list[object]]:
        hub = PushHub()
        by_site = hub.subscribe(Filter(sites=frozenset({"room"})))
        by_node = hub.subscribe(Filter(nodes=frozenset({"b"})))
        hub.publish(_pose("a", 1.0, site="room"))
        hub.publish(_pose("b", 1.0, site="hall"))
        hub.publish({"type": "reference_revision", "site": "room", "ref_id": "A"})
        s = [m.get("node", m.get("ref_id")) for m in await by_site.next_batch()]
        n = [m.get("node", m.get("ref_id")) for m in await by_node.next_batch()]
        return s, n

    s, n = asyncio.run(run())
    assert s == ["a", "A"]
    # a node filter still lets site-wide events (no node field) through
    assert n == ["b", "A"]


def test_next_batch_waits_and_close_wakes_it() -> None:
    async def run() -> tuple[bool, list[object]]:
        hub = PushHub()
        sub = hub.subscribe()
        waiter = asyncio.create_task(sub.next_batch())
        await asyncio.sleep(0.01)
        pending_before = not waiter.done()
        hub.unsubscribe(sub)
        return pending_before, list(await asyncio.wait_for(waiter, 1.0))

    pending, batch = asyncio.run(run())
    assert pending and batch == []


def test_initial_messages_prime_a_new_subscription() -> None:
    async def run() -> list[object]:
        hub = PushHub()
        sub = hub.subscribe(Filter(nodes=frozenset({"b"})), initial=[_pose("a", 1), _pose("b", 2)])
        return [m["node"] for m in await sub.next_batch()]

    assert asyncio.run(run()) == ["b"]


@settings(max_examples=200, deadline=None)
@given(
    st.lists(
        st.fixed_dictionaries(
            {
                "type": st.sampled_from(["pose", "node_status", "x"]),
                "node": st.sampled_from(["a", "b", "c"]),
                "site": st.sampled_from(["s1", "s2"]),
            }
        ),
        max_size=300,
    )
)
def test_the_backlog_is_bounded_by_distinct_things(messages: list[dict[str, str]]) -> None:
    hub = PushHub()
    sub = hub.subscribe()
    for m in messages:
        hub.publish(m)
    distinct = {message_key(m) for m in messages}
    assert sub.depth == len(distinct) <= 3 * 3 * 2
    assert hub.max_depth() == sub.depth
