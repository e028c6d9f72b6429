"""What a replica remembers about sessions it no longer serves: the sessions waiting for a
checkpoint flush, the last committed records kept for the one-call fast path, and a removed
target's checkpoint bookkeeping (a real worker pool; the memory store, or a real Redis where two
replicas share one)."""

from __future__ import annotations

import asyncio

import pytest

from api.settings import Settings
from service.sessions import SessionManager
from service.stores.memory import MemoryStore
from service.stores.redis import RedisStore

from helpers.pools import one_worker_pool

CONFIG = {"preset": "baseline"}


@pytest.fixture
async def pool():
    async with one_worker_pool() as p:
        yield p


def _redis(url: str, prefix: str) -> RedisStore:
    return RedisStore(url, prefix=prefix, socket_timeout_s=2.0, tombstone_grace_ms=60_000)


async def test_a_checkpoint_session_deleted_elsewhere_leaves_the_flush_list(
    pool, jpeg_sequence, redis_url, redis_prefix
):
    """Replica A holds a `checkpoint` session's live tracker, and the client deletes the session
    through replica B. A's next flush finds it gone and forgets it. Before, every flush round
    (the idle flusher runs every T/2) asked Redis again, for the life of the process."""
    seq = jpeg_sequence
    store_a, store_b = _redis(redis_url, redis_prefix), _redis(redis_url, redis_prefix)
    try:
        a = SessionManager(store_a, pool, Settings().session_limits())
        b = SessionManager(store_b, pool, Settings().session_limits())
        rec, _ = await a.create(
            seq.frames[0], list(seq.first_box), CONFIG, owner=None, durability="checkpoint"
        )
        sid = rec.session_id
        for i in (1, 2):
            await a.push_frame(sid, i, seq.frames[i], owner=None)
        assert sid in a._dirty
        await b.delete(sid, owner=None)
        assert await a.flush_checkpoints(0) == 0
        assert sid not in a._dirty and sid not in a._local
    finally:
        await store_a.close()
        await store_b.close()


async def test_checkpoint_seq_forgets_a_removed_target(pool, jpeg_sequence):
    """docs/api.md: `checkpoint_seq` is the oldest frame a target's stored state belongs to.
    Before, a removed target's entry stayed in the checkpoint's books and held it at that
    target's last checkpoint for good."""
    seq = jpeg_sequence
    settings = Settings(checkpoint_frames=2, checkpoint_ms=600_000)
    manager = SessionManager(MemoryStore(tombstone_grace_ms=1000), pool, settings.session_limits())
    x, y, w, h = seq.first_box
    rec, _ = await manager.create(
        seq.frames[0], None, CONFIG, owner=None, boxes=[[x, y, w, h], [x + 2, y + 2, w, h]],
        durability="checkpoint",
    )  # fmt: skip
    sid = rec.session_id
    await manager.remove_target(sid, "t1", owner=None)
    for i in (1, 2, 3, 4):
        await manager.push_frame(sid, i, seq.frames[i], owner=None)
    info = await manager.info(sid, owner=None)
    stored = (await manager.store.read(sid)).meta["checkpoint"]["seqs"]
    assert list(stored) == ["t0"] and info["checkpoint_seq"] == stored["t0"] > 0


async def test_the_records_of_expired_sessions_do_not_stay_in_memory(pool, jpeg_sequence):
    """The last committed record (a whole tracker state per target) of up to 4096 sessions is
    kept for the fast path. Those of sessions that have expired go with the next commit, not
    after 4096 newer sessions (about 1.4 GB of one-target `baseline` states)."""
    seq = jpeg_sequence
    settings = Settings(session_ttl_s=0.5)
    manager = SessionManager(MemoryStore(tombstone_grace_ms=1000), pool, settings.session_limits())
    for _ in range(6):
        rec, _ = await manager.create(seq.frames[0], list(seq.first_box), CONFIG, owner=None)
        await manager.push_frame(rec.session_id, 1, seq.frames[1], owner=None)
    assert len(manager._local) == 6
    await asyncio.sleep(0.7)  # all six have expired
    rec, _ = await manager.create(seq.frames[0], list(seq.first_box), CONFIG, owner=None)
    await manager.push_frame(rec.session_id, 1, seq.frames[1], owner=None)
    assert list(manager._local) == [rec.session_id]
