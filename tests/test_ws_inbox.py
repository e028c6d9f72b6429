"""The stream inboxes (api/ws/pipeline.py) on their own: what waits, what is replaced, and that
a realtime inbox's target changes are bounded (a flood of them waits instead of growing)."""

from __future__ import annotations

import asyncio

from api.ws.pipeline import MAX_QUEUED_CHANGES, FrameItem, RealtimeInbox


def item(kind: str, seq: int) -> FrameItem:
    return FrameItem(kind=kind, seq=seq, jpeg=b"", box=None, received=0.0)


async def settle() -> None:
    for _ in range(5):  # let every ready task run
        await asyncio.sleep(0)


async def test_realtime_inbox_newest_frame_wins():
    inbox = RealtimeInbox()
    assert await inbox.put(item("frame", 1)) is None
    replaced = await inbox.put(item("frame", 2))
    assert replaced is not None and replaced.seq == 1
    got = await inbox.get()
    assert got is not None and got.seq == 2


async def test_realtime_inbox_changes_queue_in_order_ahead_of_the_frame():
    inbox = RealtimeInbox()
    await inbox.put(item("frame", 5))
    await inbox.put(item("add_target", 3))  # older than the waiting frame: the frame stays
    await inbox.put(item("reinit", 4))
    got = [await inbox.get() for _ in range(3)]
    assert [(g.kind, g.seq) for g in got if g is not None] == [("add_target", 3), ("reinit", 4), ("frame", 5)]


async def test_realtime_inbox_holds_a_bounded_number_of_changes_then_put_waits():
    inbox = RealtimeInbox()
    for seq in range(MAX_QUEUED_CHANGES):
        async with asyncio.timeout(1):
            await inbox.put(item("reinit", seq))
    blocked = asyncio.create_task(inbox.put(item("reinit", MAX_QUEUED_CHANGES)))
    await settle()
    assert not blocked.done()  # the receiver waits here: it stops reading the socket
    first = await inbox.get()
    assert first is not None and first.seq == 0
    async with asyncio.timeout(1):
        await blocked
    seqs = []
    for _ in range(MAX_QUEUED_CHANGES):
        got = await inbox.get()
        assert got is not None
        seqs.append(got.seq)
    assert seqs == list(range(1, MAX_QUEUED_CHANGES + 1))  # none lost, none reordered


async def test_closing_a_realtime_inbox_releases_a_waiting_put():
    inbox = RealtimeInbox()
    for seq in range(MAX_QUEUED_CHANGES):
        await inbox.put(item("add_target", seq))
    blocked = asyncio.create_task(inbox.put(item("add_target", MAX_QUEUED_CHANGES)))
    await settle()
    assert not blocked.done()
    inbox.close(discard=True)
    async with asyncio.timeout(1):
        assert await blocked is None
    async with asyncio.timeout(1):
        assert await inbox.get() is None
