"""One contract, three backends: the memory store, the Redis store on a single redis-server and the
Redis store on a real 3-master Redis Cluster must agree on lease, compare-and-set commit, sliding
TTL, tombstones and the session cap."""

from __future__ import annotations

import asyncio
import contextlib
import secrets
import time

import pytest

from service.errors import ServiceError
from service.stores import open_store
from service.stores.redis import RedisStore

TTL_MS = 60_000
GRACE_MS = 60_000  # how long an ended session answers 410
TIMEOUT_S = 2.0


def _redis_target(request, kind: str) -> tuple[str, str]:
    """(URL, key prefix) of the single Redis or of the Redis Cluster; the prefix is private to
    the test (the single Redis' keys are removed afterwards, the cluster is private to the run)."""
    if kind == "redis":
        return request.getfixturevalue("redis_url"), request.getfixturevalue("redis_prefix")
    return request.getfixturevalue("redis_cluster").url, f"test-{secrets.token_hex(4)}"


@pytest.fixture(params=["redis", "redis-cluster"])
def redis_target(request) -> tuple[str, str]:
    return _redis_target(request, request.param)


@pytest.fixture(params=["memory", "redis", "redis-cluster"])
async def open_test_store(request):
    """Call with a tombstone grace to get the memory store, or the Redis store on one Redis or
    on the cluster, as the service opens them (`open_store`); all are closed afterwards."""
    url, prefix = ("", "unused") if request.param == "memory" else _redis_target(request, request.param)
    opened = []

    def open_one(tombstone_grace_ms: int = GRACE_MS):
        s = open_store(url, tombstone_grace_ms=tombstone_grace_ms, prefix=prefix, socket_timeout_s=TIMEOUT_S)
        opened.append(s)
        return s

    yield open_one
    for s in opened:
        await s.close()


@pytest.fixture
async def store(open_test_store):
    return open_test_store()


def _redis_store(url: str, prefix: str, **options) -> RedisStore:
    return RedisStore(
        url, **{"prefix": prefix, "socket_timeout_s": TIMEOUT_S, "tombstone_grace_ms": GRACE_MS, **options}
    )


async def _create(store, sid="s1", ttl_ms=TTL_MS, max_sessions=100):
    return await store.create(
        sid,
        meta={"frame_size": {"w": 4, "h": 3}},
        states={"t0": b"\x00state-0"},
        last={"seq": 0},
        seq=0,
        ttl_ms=ttl_ms,
        max_sessions=max_sessions,
    )


async def test_create_read_roundtrip(store):
    rec = await _create(store)
    assert rec.ver == 1
    got = await store.read("s1")
    assert (got.ver, got.seq, got.states, got.last, got.meta) == (
        1,
        0,
        {"t0": b"\x00state-0"},
        {"seq": 0},
        {"frame_size": {"w": 4, "h": 3}},
    )
    assert got.expires_at_ms > 0 and got.processed == 1


async def test_commit_bumps_version_and_releases_lease(store):
    await _create(store)
    token = await store.acquire("s1", 2000)
    assert token
    assert await store.acquire("s1", 2000) is None  # lease held
    new_ver = await store.commit(
        "s1", token=token, ver=1, seq=1, states={"t0": b"state-1"}, last={"seq": 1}, ttl_ms=TTL_MS, dropped=2
    )
    assert new_ver == 2
    rec = await store.read("s1")
    assert (rec.ver, rec.seq, rec.states, rec.dropped, rec.processed) == (2, 1, {"t0": b"state-1"}, 2, 2)
    assert await store.acquire("s1", 2000) is not None  # commit released the lease


async def test_commit_with_stale_version_is_refused(store):
    await _create(store)
    token = await store.acquire("s1", 2000)
    with pytest.raises(ServiceError) as err:
        await store.commit("s1", token=token, ver=7, seq=1, states={"t0": b"x"}, last={}, ttl_ms=TTL_MS)
    assert err.value.code == "session_busy"
    assert (await store.read("s1")).states["t0"] == b"\x00state-0"


async def test_commit_after_lease_expired_is_refused(store):
    """A writer paused past its lease cannot overwrite what a newer writer committed."""
    await _create(store)
    slow = await store.acquire("s1", 50)
    await asyncio.sleep(0.12)
    fast = await store.acquire("s1", 2000)
    assert fast is not None
    assert (
        await store.commit("s1", token=fast, ver=1, seq=1, states={"t0": b"fast"}, last={}, ttl_ms=TTL_MS)
        == 2
    )
    with pytest.raises(ServiceError) as err:
        await store.commit("s1", token=slow, ver=1, seq=1, states={"t0": b"slow"}, last={}, ttl_ms=TTL_MS)
    assert err.value.code == "session_busy"
    assert (await store.read("s1")).states["t0"] == b"fast"


async def test_an_unleased_commit_needs_the_version_and_nobody_holding_the_lease(store):
    """The one-round-trip frame of a writer that knows the record it committed last: it wins
    only on an unchanged version while no lease is held, so it can never overwrite a frame
    another writer applied or is applying."""
    await _create(store)
    assert (
        await store.commit(
            "s1", token=None, ver=1, seq=1, states={"t0": b"one"}, last={"seq": 1}, ttl_ms=TTL_MS
        )
        == 2
    )
    rec = await store.read("s1")
    assert (rec.ver, rec.seq, rec.states, rec.processed) == (2, 1, {"t0": b"one"}, 2)
    with pytest.raises(ServiceError) as err:  # another writer committed version 2 meanwhile
        await store.commit("s1", token=None, ver=1, seq=2, states={"t0": b"late"}, last={}, ttl_ms=TTL_MS)
    assert err.value.code == "session_busy"
    token = await store.acquire("s1", 2000)
    with pytest.raises(ServiceError) as err:  # another writer holds the lease
        await store.commit("s1", token=None, ver=2, seq=2, states={"t0": b"racing"}, last={}, ttl_ms=TTL_MS)
    assert err.value.code == "session_busy"
    assert (await store.read("s1")).states["t0"] == b"one"
    # the lease holder is not disturbed, and after it the unleased writer can go on
    assert (
        await store.commit("s1", token=token, ver=2, seq=2, states={"t0": b"two"}, last={}, ttl_ms=TTL_MS)
        == 3
    )
    assert (
        await store.commit("s1", token=None, ver=3, seq=3, states={"t0": None}, last={}, ttl_ms=TTL_MS) == 4
    )
    rec = await store.read("s1")
    assert (rec.ver, rec.seq, rec.states) == (4, 3, {"t0": b"two"})


async def test_an_unleased_commit_on_a_session_gone_is_404_or_410(store):
    await _create(store)
    await store.delete("s1")
    with pytest.raises(ServiceError) as err:
        await store.commit("s1", token=None, ver=1, seq=1, states={"t0": b"x"}, last={}, ttl_ms=TTL_MS)
    assert err.value.code in ("session_expired", "session_not_found")


async def test_release_only_own_lease(store):
    await _create(store)
    token = await store.acquire("s1", 2000)
    await store.release("s1", "not-my-token")
    assert await store.acquire("s1", 2000) is None
    await store.release("s1", token)
    assert await store.acquire("s1", 2000) is not None


async def test_unknown_session_is_404(store):
    with pytest.raises(ServiceError) as err:
        await store.read("nope")
    assert err.value.code == "session_not_found"


async def test_deleted_session_leaves_410_tombstone(store):
    await _create(store)
    await store.delete("s1")
    for op in (store.read("s1"), store.delete("s1")):
        with pytest.raises(ServiceError) as err:
            await op
        assert (err.value.code, err.value.extra["reason"]) == ("session_expired", "deleted")


async def test_tombstones_last_the_grace_they_are_given(open_test_store):
    """Both stores keep a 410 for exactly the configured grace, then answer 404 (the memory
    store used to ignore TRACKER_TOMBSTONE_GRACE_S and keep its own hour)."""
    store = open_test_store(tombstone_grace_ms=1000)
    await _create(store, "deleted")
    await _create(store, "idle", ttl_ms=100)
    await store.delete("deleted")
    await asyncio.sleep(0.3)  # "idle" expired 0.2 s ago; both within their grace
    for sid, reason in (("deleted", "deleted"), ("idle", "expired")):
        with pytest.raises(ServiceError) as err:
            await store.read(sid)
        assert (err.value.code, err.value.extra["reason"]) == ("session_expired", reason)
    await asyncio.sleep(1.0)  # past the grace for both (1 s after the delete, 1 s after the expiry)
    for sid in ("deleted", "idle"):
        with pytest.raises(ServiceError) as err:
            await store.read(sid)
        assert err.value.code == "session_not_found"


async def test_idle_session_expires_to_410_and_traffic_slides_ttl(store):
    await _create(store, ttl_ms=300)
    for seq in (1, 2, 3):  # a commit every 150 ms keeps a 300 ms TTL alive
        await asyncio.sleep(0.15)
        token = await store.acquire("s1", 1000)
        rec = await store.read("s1")
        await store.commit("s1", token=token, ver=rec.ver, seq=seq, states={"t0": b"s"}, last={}, ttl_ms=300)
    await asyncio.sleep(0.4)
    with pytest.raises(ServiceError) as err:
        await store.read("s1")
    assert (err.value.code, err.value.extra["reason"]) == ("session_expired", "expired")


async def test_max_sessions_counts_live_sessions_only(store):
    await _create(store, "a", max_sessions=2)
    await _create(store, "b", ttl_ms=100, max_sessions=2)
    with pytest.raises(ServiceError) as err:
        await _create(store, "c", max_sessions=2)
    assert err.value.code == "too_many_sessions"
    await asyncio.sleep(0.15)  # "b" expires, freeing a slot
    await _create(store, "c", max_sessions=2)
    assert await store.count() == 2
    await store.delete("a")
    assert await store.count() == 1


async def test_ping(store):
    assert await store.ping() is True


async def test_redis_down_is_state_store_unavailable():
    """A Redis that does not answer surfaces as 503 state_store_unavailable, never a crash."""
    store = _redis_store("redis://127.0.0.1:1/0", "unused", connect_timeout_s=0.2, socket_timeout_s=0.2)
    try:
        assert await store.ping() is False
        with pytest.raises(ServiceError) as err:
            await store.read("s1")
        assert err.value.code == "state_store_unavailable" and err.value.status == 503
    finally:
        await store.close()


async def test_two_redis_replicas_never_read_a_stale_cached_state(redis_target):
    """Each replica caches the state it last saw by version; after the other replica commits,
    a read must return the new state, not the cached one."""
    a, b = _redis_store(*redis_target), _redis_store(*redis_target)
    try:
        await _create(a)
        for i, (writer, reader) in enumerate([(a, b), (b, a), (a, a), (b, b), (a, b)], start=1):
            rec = await writer.read("s1")
            token = await writer.acquire("s1", 2000)
            await writer.commit(
                "s1",
                token=token,
                ver=rec.ver,
                seq=i,
                states={"t0": f"v{i}".encode()},
                last={"seq": i},
                ttl_ms=TTL_MS,
            )
            got = await reader.read("s1")
            assert (got.ver, got.states, got.seq) == (i + 1, {"t0": f"v{i}".encode()}, i)
    finally:
        await a.close()
        await b.close()


@contextlib.asynccontextmanager
async def _store_and_raw_client(redis_url, prefix):
    """A RedisStore under `prefix` and a plain client on the same Redis (or cluster), to look
    behind it."""
    import redis.asyncio as aioredis

    store = _redis_store(redis_url, prefix)
    raw = (
        aioredis.RedisCluster.from_url(redis_url.replace("+cluster", ""))
        if store.cluster
        else aioredis.Redis.from_url(redis_url)
    )
    try:
        yield store, raw
    finally:
        await raw.aclose()
        await store.close()


async def test_redis_keeps_one_blob_per_target(redis_target):
    """Committed, refused and deleted writes leave no orphan state blobs behind (here: one
    target, so one blob)."""
    redis_url, redis_prefix = redis_target
    async with _store_and_raw_client(redis_url, redis_prefix) as (store, raw):
        await _create(store)
        for i in range(1, 4):
            token = await store.acquire("s1", 2000)
            await store.commit("s1", token=token, ver=i, seq=i, states={"t0": b"s"}, last={}, ttl_ms=TTL_MS)
        token = await store.acquire("s1", 2000)
        with pytest.raises(ServiceError):
            await store.commit("s1", token=token, ver=1, seq=9, states={"t0": b"x"}, last={}, ttl_ms=TTL_MS)
        blobs = [k async for k in raw.scan_iter(match=f"{redis_prefix}:*:b:*")]
        assert len(blobs) == 1
        assert await raw.pttl(blobs[0]) > 0
        await store.delete("s1")
        assert [k async for k in raw.scan_iter(match=f"{redis_prefix}:*:b:*")] == []


async def test_redis_commits_slide_the_session_indexes_only_when_the_keys_would_outlive_them(redis_target):
    """The indexes' scores (what counts a session, overall and per key) move with a commit only
    once the session's keys would outlive them, and then lead the keys' expiry by a tenth of
    the TTL (at most 1 s): back-to-back commits leave them, one 250 ms later (TTL 2 s: a 200 ms
    lead) slides both again. The scores never fall behind the keys' expiry."""
    redis_url, prefix = redis_target
    async with _store_and_raw_client(redis_url, prefix) as (store, raw):
        await _create_for(store, "x1", "key-x", ttl_ms=2000, max_per_owner=5)
        index, owner_index = store._index, store._owner_index("key-x")
        s_key = store._keys("x1")[0]

        async def scores():
            return await raw.zscore(index, "x1"), await raw.zscore(owner_index, "x1")

        async def commit(seq):
            token, rec = await store.acquire_read("x1", 2000)
            await store.commit(
                "x1", token=token, ver=rec.ver, seq=seq, states={"t0": None}, last={}, ttl_ms=2000
            )
            keys_expire = time.time() * 1000 + await raw.pttl(s_key)
            got = await scores()
            assert got[0] == got[1] and got[0] >= keys_expire - 5, (got, keys_expire)  # never behind
            return got

        first = await commit(1)  # the create's score was the keys' expiry: led from here on
        assert await commit(2) == first and await commit(3) == first
        await asyncio.sleep(0.25)
        later = await commit(4)
        assert later[0] > first[0] + 200
        assert await store.count() == 1


async def test_redis_store_reloads_scripts_after_a_script_cache_flush(redis_target):
    """After a Redis restart the script cache is empty; commits must still go through."""
    async with _store_and_raw_client(*redis_target) as (store, raw):
        await raw.script_flush()
        await _create(store)
        await raw.script_flush()
        token = await store.acquire("s1", 2000)
        assert (
            await store.commit("s1", token=token, ver=1, seq=1, states={"t0": b"s"}, last={}, ttl_ms=TTL_MS)
            == 2
        )


async def test_acquire_read_takes_lease_and_record_together(store):
    await _create(store)
    got = await store.acquire_read("s1", 2000)
    assert got is not None
    token, rec = got
    assert (rec.ver, rec.states) == (1, {"t0": b"\x00state-0"})
    assert await store.acquire_read("s1", 2000) is None  # the lease is held
    await store.commit("s1", token=token, ver=1, seq=1, states={"t0": b"n"}, last={}, ttl_ms=TTL_MS)
    token2, rec2 = await store.acquire_read("s1", 2000)
    assert (rec2.ver, rec2.states) == (2, {"t0": b"n"})
    await store.release("s1", token2)
    with pytest.raises(ServiceError) as err:
        await store.acquire_read("nope", 2000)
    assert err.value.code == "session_not_found"
    await store.delete("s1")
    with pytest.raises(ServiceError) as err:
        await store.acquire_read("s1", 2000)
    assert err.value.code == "session_expired"


# ---------------------------------------------------------------- several targets in one session


async def _create_three(store, sid="m1"):
    return await store.create(
        sid,
        meta={"targets": ["a", "b", "c"]},
        states={"a": b"a0", "b": b"b0", "c": b"c0"},
        last={"seq": 0},
        seq=0,
        ttl_ms=TTL_MS,
        max_sessions=100,
    )


async def test_several_targets_round_trip_as_one_record(store):
    rec = await _create_three(store)
    assert rec.states == {"a": b"a0", "b": b"b0", "c": b"c0"}
    got = await store.read("m1")
    assert got.states == {"a": b"a0", "b": b"b0", "c": b"c0"}


async def test_a_frame_commits_every_target_and_seq_together(store):
    await _create_three(store)
    token, rec = await store.acquire_read("m1", 2000)
    states = {"a": b"a1", "b": b"b1", "c": b"c1"}
    assert (
        await store.commit(
            "m1", token=token, ver=rec.ver, seq=1, states=states, last={"seq": 1}, ttl_ms=TTL_MS
        )
        == 2
    )
    got = await store.read("m1")
    assert (got.ver, got.seq, got.states, got.last) == (2, 1, states, {"seq": 1})


async def test_a_refused_frame_leaves_every_target_as_it_was(store):
    """All-or-nothing: a writer whose lease is gone changes no target at all (not the first
    ones it wrote, not the seq)."""
    await _create_three(store)
    slow = await store.acquire("m1", 50)
    await asyncio.sleep(0.12)
    with pytest.raises(ServiceError) as err:
        await store.commit(
            "m1", token=slow, ver=1, seq=1, states={"a": b"X", "b": b"X", "c": b"X"}, last={}, ttl_ms=TTL_MS
        )
    assert err.value.code == "session_busy"
    got = await store.read("m1")
    assert (got.ver, got.seq, got.states) == (1, 0, {"a": b"a0", "b": b"b0", "c": b"c0"})


async def _change_targets(store, sid, states, ttl_ms=TTL_MS):
    """Commit a change of targets only (nothing tracked: processed + 0, seq unchanged)."""
    token, rec = await store.acquire_read(sid, 2000)
    return await store.commit(
        sid, token=token, ver=rec.ver, seq=rec.seq, states=states, last={}, ttl_ms=ttl_ms, processed=0
    )


async def test_commit_keeps_adds_and_removes_targets(store):
    await _create_three(store)
    await _change_targets(store, "m1", {"a": b"a1", "b": None, "d": b"d0"})  # b kept, c removed, d added
    got = await store.read("m1")
    assert (got.ver, got.seq, got.processed) == (2, 0, 1)
    assert got.states == {"a": b"a1", "b": b"b0", "d": b"d0"}


async def test_commit_cannot_keep_a_target_the_session_does_not_have(store):
    await _create_three(store)
    token, rec = await store.acquire_read("m1", 2000)
    with pytest.raises(ServiceError) as err:
        await store.commit("m1", token=token, ver=rec.ver, seq=1, states={"zz": None}, last={}, ttl_ms=TTL_MS)
    assert err.value.code == "internal"
    assert (await store.read("m1")).states == {"a": b"a0", "b": b"b0", "c": b"c0"}


async def test_redis_frees_a_removed_targets_blob_at_once(redis_target):
    """One blob per live target, none left behind by a removal, a refused frame or a delete; on
    the cluster every key of the session, each target's blob included, is in the session's slot
    (the commit script deletes and expires blobs it finds in the hash)."""
    redis_url, redis_prefix = redis_target
    async with _store_and_raw_client(redis_url, redis_prefix) as (store, raw):

        async def blob_keys():
            return sorted([k async for k in raw.scan_iter(match=f"{redis_prefix}:*:b:*")])

        await _create_three(store)
        assert len(await blob_keys()) == 3
        if store.cluster:
            keys = [k async for k in raw.scan_iter(match=f"{redis_prefix}:{{m1}}:*")]
            assert len(keys) == 5  # hash, tombstone marker, three blobs
            assert len({raw.keyslot(k) for k in keys}) == 1
        token, rec = await store.acquire_read("m1", 2000)
        await store.commit(
            "m1", token=token, ver=rec.ver, seq=1, states={"a": b"a1", "b": b"b1"}, last={}, ttl_ms=TTL_MS
        )
        keys = await blob_keys()
        assert len(keys) == 2 and not any(b":c." in k for k in keys)
        token, rec = await store.acquire_read("m1", 2000)
        await store.commit("m1", token=token, ver=rec.ver, seq=1, states={"a": None}, last={}, ttl_ms=TTL_MS)
        assert len(await blob_keys()) == 1
        token = await store.acquire("m1", 2000)
        with pytest.raises(ServiceError):
            await store.commit(
                "m1", token=token, ver=1, seq=9, states={"a": b"x", "q": b"y"}, last={}, ttl_ms=TTL_MS
            )
        assert len(await blob_keys()) == 1
        for key in await blob_keys():
            assert await raw.pttl(key) > 0
        await store.delete("m1")
        assert await blob_keys() == []


async def test_two_redis_replicas_agree_on_kept_and_removed_targets(redis_target):
    """A replica whose cached version is stale reads every target again, including the ones
    another replica kept without rewriting them."""
    a, b = _redis_store(*redis_target), _redis_store(*redis_target)
    try:
        await _create_three(a)
        assert (await b.read("m1")).states == {"a": b"a0", "b": b"b0", "c": b"c0"}
        token, rec = await a.acquire_read("m1", 2000)
        await a.commit(
            "m1", token=token, ver=rec.ver, seq=1, states={"a": b"a1", "c": None}, last={}, ttl_ms=TTL_MS
        )
        assert (await b.read("m1")).states == {"a": b"a1", "c": b"c0"}
        token, rec = await b.acquire_read("m1", 2000)
        await b.commit(
            "m1", token=token, ver=rec.ver, seq=2, states={"a": None, "c": b"c2"}, last={}, ttl_ms=TTL_MS
        )
        assert (await a.read("m1")).states == {"a": b"a1", "c": b"c2"}
        assert (await b.read("m1")).states == {"a": b"a1", "c": b"c2"}
    finally:
        await a.close()
        await b.close()


async def test_cluster_spreads_sessions_over_its_masters_and_counts_them_all(redis_cluster):
    """On the cluster each session's keys share one slot (its `{sid}` tag), different sessions
    land on different masters, and the session count still covers all of them."""
    import redis.asyncio as aioredis

    prefix = f"test-{secrets.token_hex(4)}"
    store = _redis_store(redis_cluster.url, prefix)
    raw = aioredis.RedisCluster.from_url(redis_cluster.node_url)
    try:
        sids = [f"s{i}" for i in range(24)]
        for sid in sids:
            await _create(store, sid)
        assert await store.count() == len(sids)
        masters = set()
        for sid in sids:
            keys = [k async for k in raw.scan_iter(match=f"{prefix}:{{{sid}}}:*")]
            assert len(keys) == 3  # hash, tombstone marker, state blob
            slots = {raw.keyslot(k) for k in keys}
            assert len(slots) == 1, f"{sid}: keys in slots {slots}"
            masters.add(raw.get_node_from_key(keys[0]).name)
        assert len(masters) == 3, f"24 sessions should reach all 3 masters, got {masters}"
        await store.delete(sids[0])
        assert await store.count() == len(sids) - 1
    finally:
        await raw.aclose()
        await store.close()


async def _create_for(store, sid, owner, *, ttl_ms=TTL_MS, max_per_owner=2):
    return await store.create(
        sid,
        meta={"frame_size": {"w": 4, "h": 3}, "owner": owner},
        states={"t0": b"s"},
        last={"seq": 0},
        seq=0,
        ttl_ms=ttl_ms,
        max_sessions=100,
        max_per_owner=max_per_owner,
    )


async def test_per_key_quota_counts_each_keys_live_sessions(store):
    """`max_per_owner` caps one API key's live sessions; other keys and anonymous sessions are
    not affected; an expired or deleted session frees its place."""
    await _create_for(store, "a1", "key-a")
    await _create_for(store, "a2", "key-a", ttl_ms=150)
    with pytest.raises(ServiceError) as err:
        await _create_for(store, "a3", "key-a")
    assert (err.value.code, err.value.status) == ("session_quota_exceeded", 429)
    assert err.value.retry_after_s >= 1
    await _create_for(store, "b1", "key-b")  # another key has its own quota
    for sid in ("n1", "n2", "n3"):  # no key (auth off): no quota
        await _create_for(store, sid, None)
    await asyncio.sleep(0.2)  # a2 expired
    await _create_for(store, "a3", "key-a")
    await store.read("a1")
    await store.delete("a1")
    await _create_for(store, "a4", "key-a")
    with pytest.raises(ServiceError):
        await _create_for(store, "a5", "key-a")


async def test_per_key_quota_follows_the_sliding_ttl(store):
    """A session kept alive by commits keeps its place in its key's quota past its first TTL."""
    await _create_for(store, "c1", "key-c", ttl_ms=300, max_per_owner=1)
    token, rec = await store.acquire_read("c1", 2000)
    await store.commit("c1", token=token, ver=rec.ver, seq=1, states={"t0": b"s"}, last={}, ttl_ms=TTL_MS)
    await asyncio.sleep(0.4)  # past the create's TTL, well within the commit's
    with pytest.raises(ServiceError) as err:
        await _create_for(store, "c2", "key-c", max_per_owner=1)
    assert err.value.code == "session_quota_exceeded"


async def test_per_key_quota_counts_sessions_not_targets_and_target_commits_slide_it(store):
    """A three-target session takes one place in its key's quota and in the session count; a
    commit that adds and removes targets slides both like a frame does (on the cluster the
    indexes are in another slot than the session's script)."""

    async def create(sid, ttl_ms=TTL_MS):
        return await store.create(
            sid,
            meta={"owner": "key-m", "targets": ["a", "b", "c"]},
            states={"a": b"a0", "b": b"b0", "c": b"c0"},
            last={"seq": 0},
            seq=0,
            ttl_ms=ttl_ms,
            max_sessions=100,
            max_per_owner=2,
        )

    await create("m1", ttl_ms=300)
    await _change_targets(store, "m1", {"a": None, "b": b"b1", "d": b"d0"})
    await asyncio.sleep(0.4)  # past the create's TTL, well within the commit's
    assert await store.count() == 1
    await create("m2")
    with pytest.raises(ServiceError) as err:
        await create("m3")
    assert err.value.code == "session_quota_exceeded"
    assert (await store.read("m1")).states == {"a": b"a0", "b": b"b1", "d": b"d0"}


# ------------------------------------------------------------------ a write Redis applied, sent again
# A pipeline is sent a second time after Redis ran the first (the lean pipeline re-sends when a
# pooled connection dies before the reply; redis-py retries after a timeout): the same keys, the
# same blob ids. Each script must treat its own earlier run as what it is, never as a rival's.


async def test_a_commit_applied_then_sent_again_leaves_the_session_intact(redis_target):
    """Refused the second time (its lease is gone), the commit used to delete the blobs as a
    losing writer's, which were the ones its first run had just stored: the session then read
    as expired for good and still held its place."""
    store = _redis_store(*redis_target)
    try:
        await _create(store)
        token, rec = await store.acquire_read("s1", 5000)
        args = {"token": token, "ver": rec.ver, "seq": 1, "states": {"t0": b"state-1"}, "last": {"seq": 1}}
        assert await store.commit("s1", ttl_ms=TTL_MS, **args) == 2
        with pytest.raises(ServiceError) as again:
            await store.commit("s1", ttl_ms=TTL_MS, **args)  # the same request, once more
        assert again.value.code == "session_busy"
        store._cache.clear()  # read what Redis has, not this replica's copy
        got = await store.read("s1")
        assert (got.ver, got.seq, got.states) == (2, 1, {"t0": b"state-1"})
    finally:
        await store.close()


async def test_a_commit_whose_blob_redis_did_not_store_changes_nothing(redis_target, monkeypatch):
    """A blob's SET refused (Redis at maxmemory, noeviction: -OOM) while the script still runs:
    503, and the session keeps its last state. Before, the script deleted the old blob and
    pointed the record at the blob that was never stored."""
    store = _redis_store(*redis_target)
    try:
        await _create(store)
        send = store._set_then_script

        async def sets_refused(blobs, ttl_ms, script, keys, args, extra=()):
            return await send({}, ttl_ms, script, keys, args, extra)

        monkeypatch.setattr(store, "_set_then_script", sets_refused)
        with pytest.raises(ServiceError) as err:
            await store.commit(
                "s1", token=None, ver=1, seq=1, states={"t0": b"state-1"}, last={"seq": 1}, ttl_ms=TTL_MS
            )
        assert err.value.code == "state_store_unavailable"
        store._cache.clear()
        got = await store.read("s1")
        assert (got.ver, got.seq, got.states) == (1, 0, {"t0": b"\x00state-0"})
    finally:
        await store.close()


async def test_a_lease_taken_then_asked_for_again_with_its_token_is_granted(redis_target, monkeypatch):
    """The retry of an acquire whose first run took the lease finds the lock holding its own
    token. Before, it answered "held by someone else", and the session stayed locked by a lease
    nobody held for the whole lease time."""
    import service.stores.redis as redis_store

    store = _redis_store(*redis_target)
    try:
        await _create(store)
        monkeypatch.setattr(redis_store.secrets, "token_hex", lambda n=16: "f" * (2 * n))
        first = await store.acquire_read("s1", 5000)
        retried = await store.acquire_read("s1", 5000)  # the same call's second run
        assert first is not None and retried is not None and retried[0] == first[0]
        monkeypatch.undo()
        assert await store.acquire_read("s1", 5000) is None  # another caller still waits
    finally:
        await store.close()


async def test_a_place_reserved_then_asked_for_again_is_the_same_place(redis_target):
    """The retry of a create's reservation finds its session in the index and takes no second
    place. Before, with a per-key quota of 1 the retry was refused (the first run's place
    counted), and the phantom place blocked the key for the session's TTL."""
    store = _redis_store(*redis_target)
    try:
        now = int(time.time() * 1000)
        args = ["s1", now, TTL_MS, 100, 1]
        keys = [store._index, store._owner_index("key-x")]
        assert await store._call(store._reserve(keys=keys, args=args)) == 1
        assert await store._call(store._reserve(keys=keys, args=args)) == 1  # the retry
        assert await store._call(store._reserve(keys=keys, args=["s2", now, TTL_MS, 100, 1])) == -1
    finally:
        await store.close()


async def test_a_delete_without_a_tombstone_grace_removes_the_session(open_test_store):
    """TRACKER_TOMBSTONE_GRACE_S=0 is allowed: the session goes, nothing is counted, and its id
    answers 404 at once. Before, Redis refused the tombstone's `PX 0` half way through the
    delete: 503, and the session stayed counted."""
    store = open_test_store(tombstone_grace_ms=0)
    await _create(store)
    await store.delete("s1")
    assert await store.count() == 0
    with pytest.raises(ServiceError) as err:
        await store.read("s1")
    assert err.value.code == "session_not_found"


async def test_a_live_session_stays_counted_in_its_keys_quota_when_the_owner_memo_lost_it(redis_target):
    """The store remembers each session's owner for the commits that slide the owner's index.
    A long-lived session whose entry the memo dropped (a thousand newer sessions on the replica)
    must still be counted: the commit asks the record. Before, only the global index slid, the
    owner's entry expired under the live session, and the key got a second session past its
    quota of one."""
    store = _redis_store(*redis_target)
    try:
        meta = {"frame_size": {"w": 4, "h": 3}, "owner": "key-x"}
        common = {"last": {"seq": 0}, "seq": 0, "ttl_ms": 1000, "max_sessions": 100, "max_per_owner": 1}
        await store.create("long", meta=meta, states={"t0": b"s"}, **common)
        store._owners.clear()  # what a thousand newer sessions do to the memo
        ver = 1
        for i in range(6):  # 1.8 s of traffic, past the first TTL: each commit slides it
            ver = await store.commit(
                "long", token=None, ver=ver, seq=i + 1, states={"t0": None}, last={"seq": i + 1}, ttl_ms=1000
            )
            await asyncio.sleep(0.3)
        with pytest.raises(ServiceError) as err:
            await store.create("second", meta=meta, states={"t0": b"s"}, **common)
        assert err.value.code == "session_quota_exceeded"
    finally:
        await store.close()
