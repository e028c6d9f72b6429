"""A frame whose caller goes away mid-step (a WebSocket closed, the stream stopped at shutdown)
still runs to its commit: the pool and the store learn where the live tracker is, so a
`checkpoint` session's next frame, or the drain's flush, carries on from it instead of falling
back to the checkpoint (a real worker pool and the embedded memory store)."""

from __future__ import annotations

import asyncio

from api.settings import Settings
from service.sessions import SessionManager
from service.stores.memory import MemoryStore

from helpers.pools import one_worker_pool
from helpers.reference import library_boxes

CONFIG = {"preset": "baseline"}


async def test_an_abandoned_frame_is_committed_and_the_session_carries_on_from_it(jpeg_sequence):
    seq = jpeg_sequence
    frames = seq.frames[:7]
    expected = library_boxes(frames, seq.first_box, CONFIG)
    settings = Settings()
    async with one_worker_pool(settings) as pool:
        manager = SessionManager(MemoryStore(tombstone_grace_ms=1000), pool, settings.session_limits())
        rec, _ = await manager.create(
            frames[0], list(seq.first_box), CONFIG, owner=None, durability="checkpoint"
        )
        sid = rec.session_id
        boxes = []
        for i in (1, 2, 3):
            result, _ = await manager.push_frame(sid, i, frames[i], owner=None)
            boxes.append(result["box"])
        manager.step_delay_ms = 300  # frame 4 is still in the worker when its caller leaves
        caller = asyncio.create_task(manager.push_frame(sid, 4, frames[4], owner=None))
        await asyncio.sleep(0.05)
        caller.cancel()
        await asyncio.gather(caller, return_exceptions=True)
        manager.step_delay_ms = 0
        await manager.settle(5.0)
        info = await manager.info(sid, owner=None)
        assert info["last_seq"] == 4  # committed although nobody waited for it
        replay, replayed = await manager.push_frame(sid, 4, frames[4], owner=None)
        assert replayed
        boxes.append(replay["box"])
        result, _ = await manager.push_frame(sid, 5, frames[5], owner=None)
        assert "resumed_from_seq" not in result  # the live tracker, not the checkpoint
        boxes.append(result["box"])
        # the drain's flush saves the live tracker as the checkpoint, after a frame in flight
        manager.step_delay_ms = 300
        caller = asyncio.create_task(manager.push_frame(sid, 6, frames[6], owner=None))
        await asyncio.sleep(0.05)
        caller.cancel()
        await asyncio.gather(caller, return_exceptions=True)
        await manager.settle(5.0)
        assert await manager.flush_checkpoints(0) == 1
        info = await manager.info(sid, owner=None)
        assert (info["last_seq"], info["checkpoint_seq"]) == (6, 6)
        assert boxes == expected[1:6]
