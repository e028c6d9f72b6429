"""Redis session store: shared by all replicas, so any replica can serve any session.

Keys (hash-tagged on the session id so each per-session script stays in one cluster slot):

    {p}:{sid}:s        hash   ver, seq, meta (JSON), last (JSON), processed, dropped,
                              blobs (JSON: target id -> blob id)
    {p}:{sid}:b:<id>   string one target's tracker state blob (one per target and committed version)
    {p}:{sid}:lock     string lease token, PX = lease
    {p}:{sid}:known    string "created" | "deleted"; outlives the hash so expiry/deletion -> 410
    {p}:{p}:sessions   zset   sid -> expiry (ms); counts live sessions for max_sessions
    {p}:{p}:owner:<f>  zset   the same for the sessions of one API key (fingerprint f), for
                              max_per_owner (TRACKER_KEY_MAX_SESSIONS)

On a Redis Cluster (URL scheme `redis+cluster://`, or `rediss+cluster://`) every per-session key,
each target's blob included, lands in the slot of its `{sid}` tag, so each Lua script below runs
on one node. The indexes are the only cross-session keys: they share the slot of the `{p}` tag,
so no script touches them together with a session's keys. Create reserves a place in them first
(`_RESERVE`: the max_sessions and per-key checks, atomically), a commit slides their scores in
the same pipelined round trip (ZADD XX GT: never re-adds a deleted session; only once the keys
would outlive the score, which then leads their expiry by up to 1 s, so an ended session may be
counted that much longer), and a delete removes
the session from them after its keys. A create that fails after its reservation leaves entries
that expire with the TTL. The owner of a session is remembered from its last create / read on
this replica (a commit always follows a read). Single Redis runs the same code.

A commit writes each target's new blob under a fresh key with a plain SET, then runs a small Lua
compare-and-set (lease token and `ver`, the fencing token) that points the hash at all of them
at once, deletes the blobs they replace (and those of removed targets) and slides the TTL of
every key; both go in one pipelined round trip. So a frame of a several-target session is
applied whole or not at all: until the script runs, the hash names the old blobs only. Passing a
half-megabyte blob through a Lua script as an argument costs about twice a plain SET, hence the
indirection (commit 1.7 -> 1.1 ms, docs/BENCHMARKS.md, Service). A losing writer's blobs are
deleted (and would expire anyway).

Each replica keeps the last state blobs it saw per session, keyed by `ver`: a read then fetches
the blobs only when another replica has committed since. `ver` names one immutable state, so the
cache is exact, never stale (read 0.64 -> 0.14 ms, same section). Connection errors become 503
state_store_unavailable; the client retries with backoff, has timeouts and health checks, so it
reconnects by itself after a Redis restart.

On a single Redis, the round trip of a commit or a create goes through `service.stores.resp`, a
lean pipeline that writes the same commands and parses the replies with hiredis; redis-py's
asyncio client spent 0.4 ms more of Python on each (a commit paced as frames are: 661-667 against
1,060-1,094 us p50, bench/bench_store_commit.py). Everything else, and everything on a Cluster,
goes through redis-py.
"""

from __future__ import annotations

import json
import secrets
import time
from collections import OrderedDict
from typing import Any

import orjson
import redis.asyncio as aioredis
from redis.asyncio.retry import Retry
from redis.backoff import ExponentialBackoff
from redis.exceptions import ConnectionError as RedisConnectionError
from redis.exceptions import NoScriptError, RedisError
from redis.exceptions import TimeoutError as RedisTimeoutError

from service.errors import ServiceError
from service.recent import put_recent
from service.stores.base import SessionRecord, expired_error, not_found_error, quota_error
from service.stores.resp import RespConnectionError, RespError, RespPipeline

# A commit slides the indexes' scores only once the session's keys would outlive them, and then
# puts them this far past the keys' expiry (a tenth of the TTL when that is shorter).
INDEX_SLIDE_LEAD_MS = 1000

# KEYS: index, owner index   ARGV: sid, now_ms, ttl_ms, max_sessions, max_per_owner (0 = no
# per-key limit: the owner index is left alone). Drops expired entries, then takes a place for
# sid: 1 taken, 0 max_sessions are live, -1 the owner has max_per_owner live sessions.
_RESERVE = """
local expires = tonumber(ARGV[2]) + tonumber(ARGV[3])
local per_owner = tonumber(ARGV[5])
-- sid already has its place: this call's first run took it (a retry after a lost reply);
-- session ids are fresh random ones, never reserved twice otherwise
if redis.call('ZSCORE', KEYS[1], ARGV[1]) then return 1 end
redis.call('ZREMRANGEBYSCORE', KEYS[1], '-inf', ARGV[2])
if redis.call('ZCARD', KEYS[1]) >= tonumber(ARGV[4]) then return 0 end
if per_owner > 0 then
  redis.call('ZREMRANGEBYSCORE', KEYS[2], '-inf', ARGV[2])
  if redis.call('ZCARD', KEYS[2]) >= per_owner then return -1 end
  redis.call('ZADD', KEYS[2], expires, ARGV[1])
end
redis.call('ZADD', KEYS[1], expires, ARGV[1])
return 1
"""

# KEYS: s, known, blob keys...   ARGV: ttl_ms, grace_ms, seq, meta, last, blobs (JSON target
# id -> blob id). The place in the indexes was reserved before (_RESERVE).
_CREATE = """
redis.call('HSET', KEYS[1], 'ver', 1, 'seq', ARGV[3], 'meta', ARGV[4], 'last', ARGV[5],
           'processed', 1, 'dropped', 0, 'blobs', ARGV[6])
redis.call('PEXPIRE', KEYS[1], ARGV[1])
redis.call('SET', KEYS[2], 'created', 'PX', tonumber(ARGV[1]) + tonumber(ARGV[2]))
return 1
"""

# KEYS: s, lock, known, new blob keys...   ARGV: token, ver, seq, last, meta ('' = keep),
# dropped, ttl_ms, grace_ms, blobs (JSON target id -> new blob id, '' = keep the stored one;
# targets left out are removed), blob key prefix, processed increment. Every key it touches
# (the old blobs too: blob key prefix) carries the session's {sid} tag.
# Every check comes before the first write to the session, so a refused commit changes nothing
# but its own new blobs, which it deletes: only those the hash does not name. A commit Redis
# already applied can arrive a second time (a pipeline re-sent after a lost reply, redis-py's
# retry after a timeout: same keys, same blob ids); refused then, it must not delete the blobs
# its first run stored. A blob key whose SET was refused (-OOM) is missing: -5, before any write.
_COMMIT = """
local holder = redis.call('GET', KEYS[2])
local f = redis.call('HMGET', KEYS[1], 'ver', 'blobs')
local function refuse(code)
  local named = {}
  if f[2] then for _, id in pairs(cjson.decode(f[2])) do named[ARGV[10] .. id] = true end end
  for i = 4, #KEYS do if not named[KEYS[i]] then redis.call('DEL', KEYS[i]) end end
  return code
end
if ARGV[1] == '' then
  if holder then return refuse(-1) end
elseif holder ~= ARGV[1] then return refuse(-1) end
if not f[1] then return refuse(-2) end
if tonumber(f[1]) ~= tonumber(ARGV[2]) then return refuse(-3) end
for i = 4, #KEYS do if redis.call('EXISTS', KEYS[i]) == 0 then return refuse(-5) end end
local old = cjson.decode(f[2])
local new = cjson.decode(ARGV[9])
for tid, id in pairs(new) do
  if id == '' then
    if not old[tid] then return refuse(-4) end
    new[tid] = old[tid]
  end
end
local new_ver = tonumber(f[1]) + 1
for tid, id in pairs(old) do
  if new[tid] ~= id then redis.call('DEL', ARGV[10] .. id) end
end
redis.call('HSET', KEYS[1], 'ver', new_ver, 'seq', ARGV[3], 'last', ARGV[4],
           'blobs', cjson.encode(new))
if ARGV[5] ~= '' then redis.call('HSET', KEYS[1], 'meta', ARGV[5]) end
redis.call('HINCRBY', KEYS[1], 'processed', ARGV[11])
redis.call('HINCRBY', KEYS[1], 'dropped', ARGV[6])
redis.call('PEXPIRE', KEYS[1], ARGV[7])
for _, id in pairs(new) do redis.call('PEXPIRE', ARGV[10] .. id, ARGV[7]) end
redis.call('SET', KEYS[3], 'created', 'PX', tonumber(ARGV[7]) + tonumber(ARGV[8]))
redis.call('DEL', KEYS[2])
return new_ver
"""

# The record's fields, then the blobs as {target id, blob, ...} only when the caller's cached
# version (ARGV[1] of _READ, ARGV[3] of _ACQUIRE_READ) is another one; a blob that has expired
# comes back as false.
_RECORD = """
local function record(s, cached_ver, prefix)
  local f = redis.call('HMGET', s, 'ver', 'seq', 'meta', 'last', 'processed', 'dropped', 'blobs')
  local blobs = false
  if f[1] ~= cached_ver then
    blobs = {}
    for tid, id in pairs(cjson.decode(f[7])) do
      table.insert(blobs, tid)
      table.insert(blobs, redis.call('GET', prefix .. id))
    end
  end
  return {f[1], f[2], f[3], f[4], f[5], f[6], redis.call('PTTL', s), blobs}
end
"""

# KEYS: s, known   ARGV: cached ver ('' = none), blob key prefix. One round trip.
_READ = (
    _RECORD
    + """
if redis.call('EXISTS', KEYS[1]) == 0 then return {false, redis.call('GET', KEYS[2])} end
return record(KEYS[1], ARGV[1], ARGV[2])
"""
)

# KEYS: s, known, lock   ARGV: token, lease_ms, cached ver ('' = none), blob key prefix.
# _READ plus the lease, in one round trip: {0} when someone else holds the lease; no lease is
# taken for a session that is gone.
_ACQUIRE_READ = (
    _RECORD
    + """
if redis.call('EXISTS', KEYS[1]) == 0 then return {false, redis.call('GET', KEYS[2])} end
if not redis.call('SET', KEYS[3], ARGV[1], 'NX', 'PX', ARGV[2]) then
  -- the same token: this call's first run took the lease (a retry after a lost reply)
  if redis.call('GET', KEYS[3]) ~= ARGV[1] then return {0} end
end
return record(KEYS[1], ARGV[3], ARGV[4])
"""
)

# KEYS: lock   ARGV: token
_RELEASE = """
if redis.call('GET', KEYS[1]) == ARGV[1] then return redis.call('DEL', KEYS[1]) end
return 0
"""

# KEYS: s, lock, known   ARGV: grace_ms, blob key prefix. The indexes are left to the caller.
_DELETE = """
local blobs = redis.call('HGET', KEYS[1], 'blobs')
if not blobs then return 0 end
for _, id in pairs(cjson.decode(blobs)) do redis.call('DEL', ARGV[2] .. id) end
redis.call('DEL', KEYS[1], KEYS[2])
-- a grace of 0 keeps no tombstone (PX 0 is an error, and the delete would stop half way)
if tonumber(ARGV[1]) > 0 then redis.call('SET', KEYS[3], 'deleted', 'PX', ARGV[1]) else redis.call('DEL', KEYS[3]) end
return 1
"""

CLUSTER_SCHEMES = {"redis+cluster": "redis", "rediss+cluster": "rediss"}


def _dumps(value) -> bytes:
    """JSON for Redis: orjson's (a commit's result record costs 25 us in the stdlib's, 1 in
    orjson's). Reads keep `json.loads`, which also reads what earlier versions wrote."""
    return orjson.dumps(value)


def _now_ms() -> int:
    return int(time.time() * 1000)


class RedisStore:
    kind = "redis"

    def __init__(
        self,
        url: str,
        *,
        prefix: str,
        socket_timeout_s: float,
        tombstone_grace_ms: int,
        connect_timeout_s: float = 1.0,
        health_check_interval_s: float = 5.0,
        state_cache_entries: int = 256,
    ):
        """`prefix`, `socket_timeout_s` and `tombstone_grace_ms` are the service's settings
        (`open_store` passes them); the rest are how this client talks to Redis."""
        self.prefix = prefix
        self._grace_ms = tombstone_grace_ms
        # sid -> (ver, {target id: blob}) this replica wrote or read last. `ver` names one
        # immutable state, so a hit is exact; a miss (another replica committed since) just
        # fetches the blobs.
        self._cache: OrderedDict[str, tuple[int, dict[str, bytes]]] = OrderedDict()
        self._cache_entries = state_cache_entries
        # sid -> owner fingerprint, from this replica's last create / read of the session: which
        # per-key index a commit slides and a delete leaves
        self._owners: OrderedDict[str, str] = OrderedDict()
        # sid -> the score (ms) this replica last gave the session in the indexes, a little
        # past its keys' expiry: a commit slides them only once its keys would outlive it
        self._slid: OrderedDict[str, int] = OrderedDict()
        # Retry a couple of times with a short backoff so one dropped connection (Redis restart,
        # idle socket closed) is invisible; a Redis that stays down surfaces as 503 quickly.
        options: dict[str, Any] = dict(
            retry=Retry(ExponentialBackoff(cap=0.2, base=0.02), retries=2),
            retry_on_error=[RedisConnectionError, RedisTimeoutError, ConnectionResetError],
            socket_timeout=socket_timeout_s,
            socket_connect_timeout=connect_timeout_s,
            health_check_interval=health_check_interval_s,
        )
        scheme, sep, rest = url.partition("://")
        self.cluster = scheme in CLUSTER_SCHEMES
        self.redis: aioredis.Redis | aioredis.RedisCluster
        self._lean: RespPipeline | None = None  # a Cluster's commands go to their slots' nodes
        if self.cluster:
            # Any node of the cluster will do: the client learns the slot map from it and follows
            # MOVED / ASK redirections when slots move.
            self.redis = aioredis.RedisCluster.from_url(CLUSTER_SCHEMES[scheme] + sep + rest, **options)
        else:
            single = aioredis.Redis.from_url(url, **options)
            self.redis = single
            # the per-frame round trip (commit, create) on a single Redis: redis-py costs 0.4 ms
            # more of cold Python per commit (service.stores.resp); None over TLS
            self._lean = RespPipeline.for_redis_py(
                single.connection_pool, timeout_s=socket_timeout_s, connect_timeout_s=connect_timeout_s
            )
        self._reserve = self.redis.register_script(_RESERVE)
        self._create = self.redis.register_script(_CREATE)
        self._commit = self.redis.register_script(_COMMIT)
        self._read = self.redis.register_script(_READ)
        self._acquire_read = self.redis.register_script(_ACQUIRE_READ)
        self._release = self.redis.register_script(_RELEASE)
        self._delete = self.redis.register_script(_DELETE)

    # ------------------------------------------------------------------ keys and helpers

    def _base(self, sid: str) -> str:
        return f"{self.prefix}:{{{sid}}}"

    def _keys(self, sid: str) -> tuple[str, str, str]:
        base = self._base(sid)
        return f"{base}:s", f"{base}:lock", f"{base}:known"

    def _blob_prefix(self, sid: str) -> str:
        return f"{self._base(sid)}:b:"

    @property
    def _index(self) -> str:
        return f"{self.prefix}:{{{self.prefix}}}:sessions"

    def _owner_index(self, owner: str | None) -> str:
        return f"{self.prefix}:{{{self.prefix}}}:owner:{owner or '-'}"

    def _note_slid(self, sid: str, score: int) -> None:
        put_recent(self._slid, sid, score, max(self._cache_entries, 1024))

    async def _stored_owner(self, sid: str) -> str:
        """The owner the session's record names ("" for none), remembered. A commit that slides
        the indexes must slide the owner's too, or the key's quota would stop counting a live
        session once its entry there expired."""
        meta = await self._call(self.redis.hget(self._keys(sid)[0], "meta"))
        if not meta:
            return ""  # gone: the commit's script says so
        self._note_owner(sid, json.loads(meta))
        return self._owners.get(sid, "")

    def _note_owner(self, sid: str, meta: dict) -> None:
        """Remember the session's owner ("" for none, so that no commit asks Redis again)."""
        put_recent(self._owners, sid, meta.get("owner") or "", max(self._cache_entries, 1024))

    async def _call(self, coro):
        """Run one Redis operation; turn every transport failure into a 503."""
        try:
            return await coro
        except NoScriptError:
            raise  # handled by the caller: load the script and retry
        except (RedisConnectionError, RedisTimeoutError, RespConnectionError, OSError) as exc:
            raise ServiceError(
                "state_store_unavailable", f"Redis unreachable: {exc}", retry_after_s=1
            ) from None
        except (RedisError, RespError) as exc:  # RespError: the lean pipeline refused at AUTH / SELECT
            raise ServiceError("state_store_unavailable", f"Redis error: {exc}", retry_after_s=1) from None

    async def _set_then_script(
        self, blobs: dict[str, bytes], ttl_ms: int, script, keys: list, args: list, extra: tuple = ()
    ):
        """SET the blobs (key -> bytes) and run `script` in one round trip (`extra`: more
        commands, as argument tuples, to send after it); the script's reply. EVALSHA directly:
        redis-py's pipelined scripts check SCRIPT EXISTS first, which costs a second round trip.
        On a single Redis the round trip goes through the lean pipeline (`service.stores.resp`),
        on a Cluster through redis-py's, which routes each command to its slot's node."""
        commands: list[tuple] = [("SET", key, blob, "PX", ttl_ms) for key, blob in blobs.items()]
        commands.append(("EVALSHA", script.sha, len(keys), *keys, *args))
        commands.extend(extra)
        for attempt in (1, 2):
            try:
                if self._lean is not None:
                    return await self._lean_script_reply(commands, len(blobs))
                async with self.redis.pipeline(transaction=False) as pipe:
                    for command in commands:
                        pipe.execute_command(*command)
                    replies = await self._call(pipe.execute())
                    return replies[len(blobs)]
            except NoScriptError:  # Redis restarted and lost its script cache
                if attempt == 2:
                    raise
                await self._call(self.redis.script_load(script.script))

    async def _lean_script_reply(self, commands: list[tuple], index: int):
        """The reply to commands[index] (a script) over the lean pipeline; errors as redis-py's
        path raises them (NoScriptError), 503 state_store_unavailable otherwise."""
        assert self._lean is not None
        replies = await self._call(self._lean.execute(commands))
        reply = replies[index]
        if isinstance(reply, RespError) and str(reply).startswith("NOSCRIPT"):
            raise NoScriptError(str(reply))
        failed = next((r for r in replies if isinstance(r, RespError)), None)
        if failed is not None:
            raise ServiceError("state_store_unavailable", f"Redis error: {failed}", retry_after_s=1)
        return reply

    def _remember(self, sid: str, ver: int, states: dict[str, bytes]) -> None:
        if self._cache_entries <= 0:
            return
        put_recent(self._cache, sid, (ver, states), self._cache_entries)

    async def _missing(self, sid: str):
        """The 404 / 410 for a session whose hash is gone."""
        _s, _lock, known = self._keys(sid)
        self._cache.pop(sid, None)
        marker = await self._call(self.redis.get(known))
        if marker == b"deleted":
            return expired_error(sid, "deleted")
        if marker == b"created":
            return expired_error(sid, "expired")
        return not_found_error(sid)

    # ------------------------------------------------------------------ the interface

    async def create(self, sid, *, meta, states, last, seq, ttl_ms, max_sessions, max_per_owner=0):
        s, _lock, known = self._keys(sid)
        states = {tid: bytes(blob) for tid, blob in states.items()}
        ids = {tid: f"{tid}.{secrets.token_hex(8)}" for tid in states}
        blobs = {self._blob_prefix(sid) + ids[tid]: blob for tid, blob in states.items()}
        now = _now_ms()
        owner = meta.get("owner")
        per_owner = max_per_owner if owner is not None else 0
        reserved = await self._call(
            self._reserve(
                keys=[self._index, self._owner_index(owner)], args=[sid, now, ttl_ms, max_sessions, per_owner]
            )
        )
        if reserved == 0:
            raise ServiceError(
                "too_many_sessions",
                f"{max_sessions} sessions are open",
                retry_after_s=max(1.0, ttl_ms / 1000),
            )
        if reserved == -1:
            raise quota_error(max_per_owner, ttl_ms)
        self._note_owner(sid, meta)
        self._note_slid(sid, now + ttl_ms)
        await self._set_then_script(
            blobs,
            ttl_ms,
            self._create,
            [s, known, *blobs],
            [ttl_ms, self._grace_ms, seq, _dumps(meta), _dumps(last), _dumps(ids)],
        )
        self._remember(sid, 1, states)
        return SessionRecord(
            session_id=sid,
            ver=1,
            seq=seq,
            meta=meta,
            states=dict(states),
            last=last,
            processed=1,
            dropped=0,
            expires_at_ms=now + ttl_ms,
        )

    async def acquire(self, sid, lease_ms):
        _s, lock, _known = self._keys(sid)
        token = secrets.token_hex(16)
        got = await self._call(self.redis.set(lock, token, nx=True, px=lease_ms))
        return token if got else None

    async def release(self, sid, token):
        _s, lock, _known = self._keys(sid)
        await self._call(self._release(keys=[lock], args=[token]))

    async def read(self, sid):
        s, _lock, known = self._keys(sid)
        cached = self._cache.get(sid)
        reply = await self._call(
            self._read(keys=[s, known], args=[str(cached[0]) if cached else "", self._blob_prefix(sid)])
        )
        return self._record(sid, reply, cached)

    async def acquire_read(self, sid, lease_ms):
        s, lock, known = self._keys(sid)
        cached = self._cache.get(sid)
        token = secrets.token_hex(16)
        reply = await self._call(
            self._acquire_read(
                keys=[s, known, lock],
                args=[token, lease_ms, str(cached[0]) if cached else "", self._blob_prefix(sid)],
            )
        )
        if reply[0] == 0:
            return None
        return token, self._record(sid, reply, cached)

    def _record(self, sid: str, reply: list, cached) -> SessionRecord:
        """A SessionRecord from a _READ / _ACQUIRE_READ reply (404 / 410 raised)."""
        if not reply[0]:
            self._cache.pop(sid, None)
            marker = reply[1]
            if marker == b"deleted":
                raise expired_error(sid, "deleted")
            if marker == b"created":
                raise expired_error(sid, "expired")
            raise not_found_error(sid)
        ver, seq, meta, last, processed, dropped, pttl, flat = reply
        ver = int(ver)
        if flat is None:
            if cached is None or cached[0] != ver:
                # the blobs changed a moment after the script looked: the session is ending anyway
                raise expired_error(sid, "expired")
            states = dict(cached[1])  # our cached copy is the current version
        else:
            states = {flat[i].decode(): flat[i + 1] for i in range(0, len(flat), 2)}
            if any(blob is None for blob in states.values()):
                # a blob expired a moment before its hash: the session is ending anyway
                raise expired_error(sid, "expired")
            self._remember(sid, ver, dict(states))
        meta = json.loads(meta)
        self._note_owner(sid, meta)
        return SessionRecord(
            session_id=sid,
            ver=ver,
            seq=int(seq),
            meta=meta,
            states=states,
            last=json.loads(last) if last else None,
            processed=int(processed or 0),
            dropped=int(dropped or 0),
            expires_at_ms=_now_ms() + max(int(pttl), 0),
        )

    async def commit(self, sid, *, token, ver, seq, states, last, ttl_ms, meta=None, dropped=0, processed=1):
        s, lock, known = self._keys(sid)
        # The token is unique per writer, so racing writers never share a blob key (an unleased
        # commit names its blobs with a nonce of its own).
        tag = token or secrets.token_hex(16)
        ids = {tid: "" if blob is None else f"{tid}.{tag}" for tid, blob in states.items()}
        blobs = {
            self._blob_prefix(sid) + ids[tid]: bytes(blob) for tid, blob in states.items() if blob is not None
        }
        expires_ms = _now_ms() + ttl_ms
        owner = self._owners.get(sid)

        # The indexes are in another slot (cluster): their scores slide beside the script. Two
        # ZADDs on every frame cost 30-50 us of the API process and a fifth of Redis' work on a
        # small-record commit, so they go only once the keys would outlive the score, and then
        # put it INDEX_SLIDE_LEAD_MS (or a tenth of the TTL) past the keys' expiry. The score
        # never falls behind the keys: a live session is never dropped from an index (ZADD XX
        # would not put it back); an ended one may be counted up to that lead longer.
        slide_indexes: list[tuple] = []
        score = 0
        if expires_ms > self._slid.get(sid, 0):
            if owner is None:  # the memo dropped it (a thousand newer sessions): ask the record
                owner = await self._stored_owner(sid)
            score = expires_ms + min(INDEX_SLIDE_LEAD_MS, ttl_ms // 10)
            slide_indexes.append(("ZADD", self._index, "XX", "GT", score, sid))
            if owner:
                slide_indexes.append(("ZADD", self._owner_index(owner), "XX", "GT", score, sid))

        result = await self._set_then_script(
            blobs,
            ttl_ms,
            self._commit,
            [s, lock, known, *blobs],
            [
                token or "",
                ver,
                seq,
                _dumps(last),
                _dumps(meta) if meta is not None else "",
                int(dropped),
                ttl_ms,
                self._grace_ms,
                _dumps(ids),
                self._blob_prefix(sid),
                int(processed),
            ],
            extra=tuple(slide_indexes),
        )
        if slide_indexes:  # noted once Redis has them (the ZADDs run whatever the script says)
            self._note_slid(sid, score)
        if result == -5:  # a blob's SET was refused (Redis out of memory): nothing was applied
            raise ServiceError("state_store_unavailable", "Redis did not store a state blob", retry_after_s=1)
        if result == -1:
            raise ServiceError("session_busy", "lease lost before commit; result discarded", session_id=sid)
        if result == -2:
            await self._drop_from_indexes(sid)  # gone: stop counting it
            raise await self._missing(sid)
        if result == -3:
            raise ServiceError("session_busy", "session changed during this frame; discarded", session_id=sid)
        if result == -4:
            raise ServiceError("internal", "commit keeps targets the session does not have")
        cached = self._cache.get(sid)
        if cached is not None and cached[0] == ver:
            kept = cached[1]
            self._remember(
                sid,
                int(result),
                {tid: kept[tid] if blob is None else bytes(blob) for tid, blob in states.items()},
            )
        elif all(blob is not None for blob in states.values()):
            self._remember(sid, int(result), {tid: bytes(blob) for tid, blob in states.items()})
        else:
            self._cache.pop(sid, None)  # kept blobs this replica has not seen: read them next time
        return int(result)

    async def delete(self, sid):
        s, lock, known = self._keys(sid)
        self._cache.pop(sid, None)
        removed = await self._call(
            self._delete(keys=[s, lock, known], args=[self._grace_ms, self._blob_prefix(sid)])
        )
        await self._drop_from_indexes(sid)
        if not removed:
            raise await self._missing(sid)

    async def _drop_from_indexes(self, sid: str) -> None:
        """Remove sid from the session index, and from its owner's when known."""
        self._slid.pop(sid, None)
        async with self.redis.pipeline(transaction=False) as pipe:
            pipe.zrem(self._index, sid)
            owner = self._owners.pop(sid, None)
            if owner:
                pipe.zrem(self._owner_index(owner), sid)
            await self._call(pipe.execute())

    async def count(self):
        await self._call(self.redis.zremrangebyscore(self._index, "-inf", _now_ms()))
        return int(await self._call(self.redis.zcard(self._index)))

    async def ping(self):
        try:
            return bool(await self.redis.ping())
        except (RedisError, OSError):
            return False

    async def close(self):
        if self._lean is not None:
            await self._lean.close()
        await self.redis.aclose()
