"""The lean RESP pipeline (service.stores.resp) against a real Redis: replies in order and in
their types, error replies in place, binary blobs, AUTH and SELECT, a dead pooled connection,
a server that is down, a timeout and a cancellation that must not leave a reply behind for the
next caller, concurrent callers. And the store: a single Redis uses the pipeline, a Cluster does not."""

from __future__ import annotations

import asyncio
import os
import secrets

import pytest
import redis
import redis.asyncio as aioredis

from service.stores.redis import RedisStore
from service.stores.resp import RespConnectionError, RespError, RespPipeline
from tests.helpers.processes import RedisServer

TIMEOUT_S = 2.0


def lean(url: str, **options) -> RespPipeline:
    client = aioredis.Redis.from_url(url)
    pipe = RespPipeline.for_redis_py(
        client.connection_pool,
        timeout_s=options.pop("timeout_s", TIMEOUT_S),
        connect_timeout_s=options.pop("connect_timeout_s", 1.0),
    )
    assert pipe is not None
    return pipe


async def test_replies_come_back_in_order_with_their_types(redis_url, redis_prefix):
    pipe = lean(redis_url)
    k = f"{redis_prefix}:k"
    blob = os.urandom(700_000) + b"\r\n$-1\r\n"  # binary, with RESP-looking bytes in it
    replies = await pipe.execute(
        [
            ("SET", k, blob, "PX", 60_000),
            ("GET", k),
            ("STRLEN", k),
            ("GET", f"{redis_prefix}:missing"),
            ("RPUSH", f"{redis_prefix}:l", "a", 2, 2.5),
            ("LRANGE", f"{redis_prefix}:l", 0, -1),
        ]
    )
    assert replies == [b"OK", blob, len(blob), None, 3, [b"a", b"2", b"2.5"]]
    await pipe.close()


async def test_an_error_reply_comes_back_in_its_place(redis_url, redis_prefix):
    pipe = lean(redis_url)
    k = f"{redis_prefix}:s"
    replies = await pipe.execute([("SET", k, "text"), ("INCR", k), ("EVALSHA", "0" * 40, 0), ("GET", k)])
    assert replies[0] == b"OK" and replies[3] == b"text"
    assert isinstance(replies[1], RespError) and "not an integer" in str(replies[1])
    assert isinstance(replies[2], RespError) and str(replies[2]).startswith("NOSCRIPT")
    # the connection is still in step: the next round trip gets its own reply
    assert await pipe.execute([("GET", k)]) == [b"text"]
    await pipe.close()


async def test_a_pooled_connection_killed_by_the_server_is_replaced(redis_url, redis_prefix):
    pipe = lean(redis_url)
    (conn_id,) = await pipe.execute([("CLIENT", "ID")])
    assert redis.Redis.from_url(redis_url).client_kill_filter(_id=conn_id) == 1
    k = f"{redis_prefix}:after-kill"
    assert await pipe.execute([("SET", k, "1"), ("GET", k)]) == [b"OK", b"1"]
    (new_id,) = await pipe.execute([("CLIENT", "ID")])
    assert new_id != conn_id
    assert pipe.round_trips == 3
    await pipe.close()


async def test_a_server_that_is_down_answers_connection_error_then_recovers():
    server = RedisServer()
    try:
        pipe = lean(server.url)
        assert await pipe.execute([("PING",)]) == [b"PONG"]
        server.stop()
        with pytest.raises(RespConnectionError):
            await pipe.execute([("PING",)])
        server.start()
        assert await pipe.execute([("PING",)]) == [b"PONG"]
        await pipe.close()
    finally:
        server.stop()


async def test_auth_and_database_come_from_the_url():
    server = RedisServer()
    try:
        password = secrets.token_hex(8)
        redis.Redis(port=server.port).config_set("requirepass", password)
        url = f"redis://:{password}@127.0.0.1:{server.port}/3"
        pipe = lean(url)
        assert await pipe.execute([("SET", "where", "db3")]) == [b"OK"]
        check = redis.Redis(port=server.port, password=password, db=3)
        assert check.get("where") == b"db3"
        assert redis.Redis(port=server.port, password=password, db=0).get("where") is None
        wrong = lean(f"redis://:wrong@127.0.0.1:{server.port}/3")
        with pytest.raises(RespError):
            await wrong.execute([("PING",)])
        await pipe.close()
    finally:
        server.stop()


async def test_a_timed_out_round_trip_never_hands_its_late_reply_to_the_next(redis_url, redis_prefix):
    pipe = lean(redis_url, timeout_s=0.2)
    key = f"{redis_prefix}:queue"
    with pytest.raises(RespConnectionError, match="no reply"):
        await pipe.execute([("BLPOP", key, 1)])  # blocks for 1 s, longer than the timeout
    redis.Redis.from_url(redis_url).rpush(key, "late")
    assert await pipe.execute([("ECHO", "mine")]) == [b"mine"]
    await pipe.close()


async def test_a_cancelled_round_trip_never_hands_its_reply_to_the_next(redis_url, redis_prefix):
    pipe = lean(redis_url)
    key = f"{redis_prefix}:queue"
    waiting = asyncio.ensure_future(pipe.execute([("BLPOP", key, 1)]))
    await asyncio.sleep(0.1)
    waiting.cancel()
    with pytest.raises(asyncio.CancelledError):
        await waiting
    redis.Redis.from_url(redis_url).rpush(key, "late")
    assert await pipe.execute([("ECHO", "mine")]) == [b"mine"]
    await pipe.close()


async def test_concurrent_callers_each_get_their_own_replies(redis_url, redis_prefix):
    pipe = lean(redis_url)

    async def one(i: int):
        k = f"{redis_prefix}:c{i}"
        return await pipe.execute([("SET", k, i), ("INCRBY", k, i), ("GET", k)])

    replies = await asyncio.gather(*(one(i) for i in range(40)))
    assert replies == [[b"OK", 2 * i, str(2 * i).encode()] for i in range(40)]
    await pipe.close()
    with pytest.raises(RespConnectionError, match="closed"):
        await pipe.execute([("PING",)])


async def test_a_single_redis_commits_through_the_lean_pipeline_and_a_cluster_does_not(
    redis_url, redis_prefix, redis_cluster
):
    single = RedisStore(redis_url, prefix=redis_prefix, socket_timeout_s=TIMEOUT_S, tombstone_grace_ms=1000)
    assert single._lean is not None
    meta = {"targets": [{"target_id": "t0", "label": None, "init_box": [1, 2, 3, 4]}]}
    rec = await single.create(
        "s1", meta=meta, states={"t0": b"blob"}, last={"seq": 0}, seq=0, ttl_ms=60_000, max_sessions=10
    )
    before = single._lean.round_trips
    ver = await single.commit(
        "s1", token=None, ver=rec.ver, seq=1, states={"t0": None}, last={}, ttl_ms=60_000
    )
    assert ver == rec.ver + 1 and single._lean.round_trips == before + 1
    assert (await single.read("s1")).states == {"t0": b"blob"}
    await single.close()
    cluster = RedisStore(
        redis_cluster.url,
        prefix=f"test-{secrets.token_hex(4)}",
        socket_timeout_s=TIMEOUT_S,
        tombstone_grace_ms=1000,
    )
    assert cluster._lean is None
    await cluster.close()


def test_tls_urls_keep_redis_py():
    client = aioredis.Redis.from_url("rediss://127.0.0.1:6380/0")
    assert RespPipeline.for_redis_py(client.connection_pool, timeout_s=1.0, connect_timeout_s=1.0) is None
