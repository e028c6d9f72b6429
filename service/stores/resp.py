"""A lean RESP2 pipeline to one Redis server, for the round trip the store makes on every frame.

    pipe = RespPipeline.for_redis_py(redis_client.connection_pool, timeout_s=2.0, connect_timeout_s=1.0)
    replies = await pipe.execute([("EVALSHA", sha, 3, *keys, *args), ("ZADD", key, "XX", "GT", 1, m)])

Why it exists: redis-py's asyncio client runs about 690 Python calls for the commit's pipeline
(EVALSHA and two ZADDs). The API process waits about 30 ms for a worker between two commits, and
on the VMs we measure on it then runs with cold caches: the same pipeline took 0.8-1.0 ms through
redis-py and 0.45-0.50 ms written to an asyncio stream and parsed by hiredis, which redis-py
itself uses as its parser (docs/BENCHMARKS.md, Service). This module does only that. The
commands are packed by `hiredis.pack_command` and written in one piece, and the replies are read
with `hiredis.Reader`, in order.

What it does not do, on purpose: TLS, RESP3, Cluster redirections, retries with backoff. The
store uses it only where redis-py would open a plain TCP or Unix connection to one server
(`for_redis_py` returns None otherwise), and keeps redis-py for the rest. A round trip is sent
again, on a fresh connection, only when a pooled connection turns out to be dead before a byte
of the reply came back (Redis restarted, or closed it as idle), as redis-py retries on a
connection error; the store's writes are compare-and-sets, so a repeated one is refused, never
applied twice.

An error reply comes back in its place in the list as a `RespError`, as the other replies do.
A connection that failed, timed out or was cancelled mid-exchange is closed, never reused: its
next bytes could be the reply to a command its caller gave up on.
"""

from __future__ import annotations

import asyncio
from collections.abc import Sequence

import hiredis

READ_CHUNK = 65536
MAX_IDLE = 16  # connections kept open between round trips; more are opened while needed


class RespError(Exception):
    """An error reply from the server (its message as Redis wrote it, e.g. 'NOSCRIPT ...')."""


class RespConnectionError(Exception):
    """No connection could be made, it broke, or the exchange ran past the timeout."""


class _Connection:
    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter):
        self.reader, self.writer = reader, writer
        self.parser = hiredis.Reader(replyError=RespError)
        self.used = False  # has answered a round trip before
        self.received = 0  # bytes read in the current round trip

    async def exchange(self, payload: bytes, n: int) -> list:
        self.received = 0
        self.writer.write(payload)
        await self.writer.drain()
        replies: list = []
        while len(replies) < n:
            reply = self.parser.gets()
            if reply is False:  # incomplete: read more
                data = await self.reader.read(READ_CHUNK)
                if not data:
                    raise EOFError("Redis closed the connection")
                self.received += len(data)
                self.parser.feed(data)
                continue
            replies.append(reply)
        self.used = True
        return replies

    def close(self) -> None:
        self.writer.close()


class RespPipeline:
    def __init__(
        self,
        *,
        host: str = "127.0.0.1",
        port: int = 6379,
        path: str | None = None,
        db: int = 0,
        username: str | None = None,
        password: str | None = None,
        timeout_s: float,
        connect_timeout_s: float,
    ):
        """A TCP server at host:port, or a Unix socket at `path`; `db`, `username`, `password`
        as in the Redis URL; `timeout_s` bounds each round trip, `connect_timeout_s` each
        connect (with its AUTH and SELECT)."""
        self._address = (host, port, path)
        self._hello: list[tuple] = []  # sent first on every new connection
        if password is not None:
            self._hello.append(("AUTH", username, password) if username else ("AUTH", password))
        if db:
            self._hello.append(("SELECT", db))
        self._timeout_s, self._connect_timeout_s = timeout_s, connect_timeout_s
        self._idle: list[_Connection] = []
        self._closed = False
        self.round_trips = 0

    @classmethod
    def for_redis_py(cls, pool, *, timeout_s: float, connect_timeout_s: float) -> RespPipeline | None:
        """The same server, database and credentials as a redis-py asyncio ConnectionPool's; None
        when that pool's connections are anything but plain TCP or Unix ones (TLS, a credential
        provider, RESP3): then the caller keeps redis-py."""
        from redis.asyncio.connection import Connection, UnixDomainSocketConnection

        kwargs = pool.connection_kwargs
        if kwargs.get("credential_provider") is not None or kwargs.get("protocol") not in (None, 2, "2"):
            return None
        common = dict(
            db=int(kwargs.get("db") or 0),
            username=kwargs.get("username"),
            password=kwargs.get("password"),
            timeout_s=timeout_s,
            connect_timeout_s=connect_timeout_s,
        )
        if pool.connection_class is Connection:
            return cls(host=kwargs.get("host", "localhost"), port=int(kwargs.get("port", 6379)), **common)
        if pool.connection_class is UnixDomainSocketConnection:
            return cls(path=kwargs["path"], **common)
        return None

    async def _connect(self) -> _Connection:
        host, port, path = self._address
        try:
            async with asyncio.timeout(self._connect_timeout_s):
                if path is not None:
                    reader, writer = await asyncio.open_unix_connection(path)
                else:
                    reader, writer = await asyncio.open_connection(host, port)
                conn = _Connection(reader, writer)
                if self._hello:
                    try:
                        replies = await conn.exchange(
                            b"".join(hiredis.pack_command(c) for c in self._hello), len(self._hello)
                        )
                    except BaseException:
                        conn.close()
                        raise
                    for reply in replies:
                        if isinstance(reply, RespError):
                            conn.close()
                            raise reply
        except (OSError, EOFError, TimeoutError) as exc:
            raise RespConnectionError(f"cannot connect to Redis: {exc or type(exc).__name__}") from None
        return conn

    async def execute(self, commands: Sequence[tuple]) -> list:
        """Send `commands` (argument tuples: str, bytes, int or float) in one write and return
        their replies in order (bytes, int, None, lists; a `RespError` for an error reply)."""
        if self._closed:
            raise RespConnectionError("the pipeline is closed")
        payload = b"".join(hiredis.pack_command(c) for c in commands)
        while True:
            conn = self._idle.pop() if self._idle else await self._connect()
            try:
                async with asyncio.timeout(self._timeout_s):
                    replies = await conn.exchange(payload, len(commands))
            except TimeoutError:  # before OSError, its base class
                conn.close()
                raise RespConnectionError(f"no reply from Redis within {self._timeout_s} s") from None
            except (OSError, EOFError) as exc:
                conn.close()
                if conn.used and not conn.received:  # pooled, dead before a byte came back
                    continue
                raise RespConnectionError(f"Redis connection lost: {exc or type(exc).__name__}") from None
            except BaseException:  # cancelled: the reply may still come, on this connection
                conn.close()
                raise
            self.round_trips += 1
            if len(self._idle) < MAX_IDLE and not self._closed:
                self._idle.append(conn)
            else:
                conn.close()
            return replies

    async def close(self) -> None:
        self._closed = True
        idle, self._idle = self._idle, []
        for conn in idle:
            conn.close()
