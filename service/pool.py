"""A bounded pool of worker processes, each running the tracker step (`service.step.advance`).

Each worker is a spawned process reached over its own Unix socket pair (`service.worker`): the
event loop writes the request and awaits the reply directly, with no executor threads to wake on
the way (those hops cost 1-1.5 ms each way after a step on this machine, see
docs/BENCHMARKS.md), and nothing is pickled: headers are JSON, blobs are raw bytes.

Admission control (`service.admission`): at most `max_inflight` frames hold a slot at once
(running + waiting for an idle worker). A realtime WebSocket frame that finds none free is refused
at once (503 `overloaded`, reported as dropped); REST calls, creates and lossless work wait in one
FIFO queue bounded in entries (`queue_max`) and time (`queue_wait_s`), then 503 with a Retry-After
from the measured drain rate. A worker that dies or runs past `step_timeout_s` is killed and
replaced; the frame it had answers 503 and nothing is committed.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import multiprocessing
import socket
import struct
import time
from collections import OrderedDict
from dataclasses import dataclass, replace

from service.admission import Admission, Observer
from service.errors import ServiceError
from service.placement import place
from service.recent import put_recent
from service.worker import pack, unpack, worker_main

log = logging.getLogger(__name__)

_LEN = struct.Struct(">I")
READY_TIMEOUT_S = 180.0  # a cold worker imports the tracker and compiles its numba paths
HOLDERS_MAX = 4096  # sessions whose worker affinity is remembered


class WorkerDied(Exception):
    pass


@dataclass(frozen=True)
class TargetStep:
    """One target's part of a frame: its id, its step params ({op, box, config}) and its
    committed state blob (None for an init). `current`: the blob is the state of the tracker a
    worker holds for it (False: an older checkpoint, so the target must stay with that worker)."""

    tid: str
    params: dict
    state: bytes | None
    current: bool = True


def _unsent(exc: BaseException) -> None:
    """Mark an exception `call` raises before its request reached a worker (for `step_frame`)."""
    exc._tracker_unsent = True  # type: ignore[attr-defined]


def _was_unsent(reply) -> bool:
    return isinstance(reply, BaseException) and getattr(reply, "_tracker_unsent", False)


def _retrieve(done: asyncio.Future) -> None:
    """Mark a finished exchange's (or its answer's) exception as seen: its caller may have left."""
    if not done.cancelled():
        done.exception()


class _Worker:
    """One worker process and the API process's end of its socket."""

    def __init__(self, process, reader: asyncio.StreamReader, writer: asyncio.StreamWriter):
        self.process = process
        self.reader = reader
        self.writer = writer
        self.tasks_done = 0
        # [sid, tid, tag] of trackers this worker holds that another worker has taken over (or
        # whose session is gone): sent with its next request, so that it frees them at once
        # instead of keeping them until its cache evicts them
        self.stale: list[list[str]] = []
        # While the worker learns from a frame it has answered (`early`): done once its exchange
        # has read the `learned` message. One request may be written behind that learning
        # (`queued`); the worker reads it as soon as it has learned.
        self.learning: asyncio.Future | None = None
        self.queued = False

    @property
    def pid(self) -> int:
        return self.process.pid

    def is_alive(self) -> bool:
        return self.process.is_alive() and not self.writer.is_closing()

    async def receive(self) -> tuple[dict, bytes]:
        try:
            (n,) = _LEN.unpack(await self.reader.readexactly(_LEN.size))
            return unpack(await self.reader.readexactly(n))
        except (asyncio.IncompleteReadError, ConnectionError) as exc:
            raise WorkerDied(f"worker {self.pid} went away: {exc}") from None

    def send(self, header: dict, payload: bytes = b"") -> None:
        """Write a request (the transport sends what it can at once); `drain` waits for the rest."""
        self.write(pack(header, payload))

    def write(self, message: bytes) -> None:
        """Write a packed request (`pack`)."""
        try:
            self.writer.write(message)
        except ConnectionError as exc:
            raise WorkerDied(f"worker {self.pid} went away: {exc}") from None

    async def drain(self) -> None:
        try:
            await self.writer.drain()
        except ConnectionError as exc:
            raise WorkerDied(f"worker {self.pid} went away: {exc}") from None

    async def call(self, header: dict, payload: bytes = b"") -> tuple[dict, bytes]:
        self.send(header, payload)
        await self.drain()
        return await self.receive()

    def kill(self) -> None:
        with contextlib.suppress(Exception):
            self.writer.close()
        if self.process.is_alive():
            self.process.kill()
        self.process.join(timeout=5)


def launch_worker(max_pixels: int) -> tuple[multiprocessing.process.BaseProcess, socket.socket]:
    """Start one worker process (spawn) and return it with the API process's end of its socket.
    Only the standard library is needed, so `python -m api` launches the pool's workers before
    it imports the app: their warm-up then runs while the API process imports (start-up,
    docs/BENCHMARKS.md), instead of after."""
    ours, theirs = socket.socketpair()
    process = multiprocessing.get_context("spawn").Process(
        target=worker_main, args=(theirs, max_pixels), daemon=True, name="tracker-worker"
    )
    process.start()
    theirs.close()
    return process, ours


class WorkerPool:
    def __init__(
        self,
        size: int,
        *,
        max_inflight: int,
        max_pixels: int,
        max_tasks_per_child: int | None,
        step_timeout_s: float,
        queue_max: int,
        queue_wait_s: float,
        on_admission: Observer | None = None,
    ):
        """The limits are the service's settings (`api.settings`), passed in; none has a default
        here. `max_tasks_per_child=None`: workers are never recycled."""
        self.size = size
        self.max_inflight = max_inflight
        self.max_pixels = max_pixels
        self.max_tasks_per_child = max_tasks_per_child
        self.step_timeout_s = step_timeout_s
        self.admission = Admission(
            self.max_inflight, queue_max=queue_max, wait_s=queue_wait_s, observe=on_admission
        )
        self._idle: list[_Worker] = []
        self._idle_changed = asyncio.Event()
        self._workers: set[_Worker] = set()
        # Session affinity: sid -> (ver, {target id: (worker, tag)}) when those workers hold,
        # under `tag`, the trackers of the state committed as version `ver`; `_pending` has the
        # same for frames not yet committed (`committed()` promotes them).
        self._holders: OrderedDict[str, tuple[int, dict[str, tuple[_Worker, str]]]] = OrderedDict()
        self._pending: OrderedDict[str, tuple[int, dict[str, tuple[_Worker, str]]]] = OrderedDict()
        # sid -> {target id: its last update time (ms)}, what the next frame's split weighs
        self._costs: OrderedDict[str, dict[str, float]] = OrderedDict()
        self._replacing: set[asyncio.Task] = set()  # held so the tasks are not collected
        self._closed = False
        self.inflight = 0
        self.restarts = 0
        self.affinity_hits = 0  # frames sent without their state blob
        self.early_answers = 0  # replies that came back before the worker learned from the frame
        self.queued_behind_learning = 0  # requests written to a worker while it was still learning

    @property
    def alive(self) -> bool:
        """Every worker is up (none is being replaced) and the pool is not shut down."""
        return not self._closed and len(self._workers) == self.size and not self._replacing

    # ------------------------------------------------------------------ lifecycle

    async def _spawn(self, launched=None) -> _Worker:
        """Launch a worker (or take one `launch_worker` started) and wait until it is ready."""
        process, ours = launched or launch_worker(self.max_pixels)
        reader, writer = await asyncio.open_unix_connection(sock=ours, limit=2**20)
        worker = _Worker(process, reader, writer)
        try:
            async with asyncio.timeout(READY_TIMEOUT_S):
                header, _ = await worker.receive()
        except (TimeoutError, WorkerDied):
            worker.kill()
            raise
        if header.get("op") != "ready":
            worker.kill()
            raise WorkerDied(f"worker {worker.pid} said {header!r} instead of ready")
        return worker

    async def start(self, launched: list | None = None) -> None:
        """Start every worker and wait until each has imported and warmed the tracker. `launched`:
        workers already started by `launch_worker` (with this pool's max_pixels), used first."""
        early = list(launched or [])[: self.size]
        early += [None] * (self.size - len(early))
        workers = await asyncio.gather(*(self._spawn(w) for w in early))
        for worker in workers:
            self._workers.add(worker)
            self._release(worker)
        log.info("worker pool up: %d processes %s", self.size, sorted(w.pid for w in workers))

    async def close(self) -> None:
        self._closed = True
        self._idle_changed.set()  # the callers waiting for a worker learn that none will come
        self.admission.close()
        for task in list(self._replacing):
            task.cancel()
        for worker in list(self._workers):
            worker.kill()
        self._workers.clear()

    def _replace(self, worker: _Worker, why: str) -> None:
        """Kill `worker` and start a new one in the background."""
        if worker not in self._workers:
            return
        self._workers.discard(worker)
        self._idle_changed.set()  # a frame waiting for this worker (sticky) may take another now
        # Only the trackers this worker held are lost: a session's targets on the other workers
        # keep theirs (under `checkpoint` those are the only current copies).
        for table in (self._holders, self._pending):
            for sid, (ver, held) in list(table.items()):
                if any(w is worker for w, _ in held.values()):
                    table[sid] = (ver, {tid: h for tid, h in held.items() if h[0] is not worker})
        worker.kill()
        if self._closed:
            return
        self.restarts += 1
        log.warning("replacing worker %s (%s); restart %d", worker.pid, why, self.restarts)
        task = asyncio.get_running_loop().create_task(self._respawn())
        self._replacing.add(task)
        task.add_done_callback(self._replacing.discard)

    async def _respawn(self) -> None:
        while not self._closed:
            try:
                worker = await self._spawn()
            except (TimeoutError, WorkerDied, OSError) as exc:
                log.error("worker failed to start (%s); retrying", exc)
                await asyncio.sleep(1.0)
                continue
            self._workers.add(worker)
            self._release(worker)
            return

    # ------------------------------------------------------------------ calls

    def _release(self, worker: _Worker) -> None:
        self._idle.append(worker)
        self._idle_changed.set()

    async def _idle_worker(
        self, prefer: _Worker | None = None, sticky: bool = False
    ) -> tuple[_Worker, asyncio.Future | None]:
        """An idle worker, `prefer` if it is idle (it holds the session's tracker). `sticky`:
        wait for `prefer` while it is alive, rather than take another. Returns (worker, the
        learning to wait for before reading its reply, or None).

        `prefer` still learning from its last answered frame is taken at once when it is the
        one to wait for anyway (sticky, or no other worker is idle): the request is written
        behind the learning, so the worker starts on it the moment it has learned instead of
        after its `learned` message has woken this process and the request has woken it."""
        while True:
            if self._closed:
                raise ServiceError("overloaded", "the worker pool is shut down", retry_after_s=1)
            if (
                prefer is not None
                and prefer.learning is not None
                and not prefer.queued
                and prefer in self._workers
                and (sticky or not self._idle)
            ):
                prefer.queued = True
                self.queued_behind_learning += 1
                return prefer, prefer.learning
            if prefer is not None and prefer in self._idle:
                worker = prefer
            elif self._idle and not (sticky and prefer in self._workers):
                worker = self._idle[0]
            else:
                self._idle_changed.clear()
                await self._idle_changed.wait()
                continue
            self._idle.remove(worker)
            if worker in self._workers and worker.is_alive():
                return worker, None
            self._replace(worker, "found dead while idle")

    async def call(
        self,
        header: dict,
        payload: bytes = b"",
        *,
        wait: bool = False,
        prefer: _Worker | None = None,
        fallback=None,
        sticky: bool = False,
    ):
        """One request to one worker; returns (reply header, payload, worker).
        wait=False: 503 overloaded when every slot is taken; wait=True: wait in the admission
        queue (bounded), 503 when it is full or the wait runs out. `prefer`: the worker to use
        if idle; `fallback() -> (header, payload)`: the self-contained request (state blob
        included) to send when another worker is taken instead, or when the preferred one
        answers `cache_miss`. `sticky`: wait for `prefer` (while it lives) instead of taking
        another worker."""
        async with self._admitted(wait):
            return await self._send(header, payload, prefer=prefer, fallback=fallback, sticky=sticky)

    @contextlib.asynccontextmanager
    async def _admitted(self, wait: bool):
        """One admission slot, held for the block: a whole frame's, however many requests it
        makes (`max_inflight` counts frames)."""
        try:
            await self.admission.enter(wait=wait)  # 503 overloaded when refused (or shut down)
        except BaseException as exc:
            _unsent(exc)
            raise
        self.inflight += 1
        try:
            yield
        finally:
            self.inflight -= 1
            self.admission.leave()

    async def _send(self, header: dict, payload: bytes, *, prefer, fallback, sticky: bool):
        """`call` without the admission: the caller holds a slot."""
        worker, learning = await self._idle_worker(prefer, sticky)
        try:  # nothing has reached the worker yet: on any failure here it goes back as it was
            if prefer is not None and worker is not prefer and fallback is not None:
                header, payload = fallback()
            if worker.stale:
                header = {**header, "drop": worker.stale}
            message = pack(header, payload)
        except BaseException as exc:
            self._untake(worker, learning)
            _unsent(exc)
            raise
        worker.stale = []
        try:
            # The request goes out now; the rest of the exchange runs in a task of its own
            # (`_exchange`), which hands the reply to `answer` and gives the worker back when
            # the worker is done: a caller that goes away (a WebSocket closed mid-frame) must
            # not leave a reply unread on the worker's socket.
            worker.write(message)
            loop = asyncio.get_running_loop()
            answer: asyncio.Future = loop.create_future()
            answer.add_done_callback(_retrieve)
            exchange = loop.create_task(self._exchange(worker, fallback, answer, learning))
            exchange.add_done_callback(_retrieve)
            if learning is not None:  # the step's time starts when the worker is free, as it
                await asyncio.shield(learning)  # did when this wait was in _idle_worker
            async with asyncio.timeout(self.step_timeout_s):
                reply = await asyncio.shield(answer)
        except WorkerDied:
            self._replace(worker, "died during a frame")
            raise ServiceError(
                "overloaded", "a worker process died; it is being replaced", retry_after_s=1
            ) from None
        except TimeoutError:
            self._replace(worker, "step timeout")
            raise ServiceError(
                "overloaded", f"frame took longer than {self.step_timeout_s} s", retry_after_s=1
            ) from None
        return (*reply, worker)

    def _untake(self, worker: _Worker, learning: asyncio.Future | None) -> None:
        """Give back a worker `_idle_worker` handed out, before any request was written to it:
        to the idle queue, or (taken behind its learning) to the exchange still learning, which
        releases it when the learning is over."""
        if learning is not None:
            worker.queued = False
            self.queued_behind_learning -= 1
        elif worker in self._workers:
            self._release(worker)

    async def _exchange(
        self, worker: _Worker, fallback, answer: asyncio.Future, behind: asyncio.Future | None = None
    ) -> None:
        """The rest of a request `call` has sent: its reply (the fallback's on a cache miss) goes
        to `answer`. `behind`: the learning this request was written behind; the replies before
        it are the previous exchange's to read. A reply marked `early` came before the worker
        learned from the frame: the worker stays taken until its `learned` message (a failed
        learning has freed those trackers; the session's next frame starts from the store).
        Then the worker goes back, or to the request queued behind the learning."""
        learning: asyncio.Future | None = None
        try:
            if behind is not None:
                await asyncio.shield(behind)  # cancelling this exchange must not cancel it
                if worker not in self._workers:
                    raise WorkerDied(f"worker {worker.pid} was replaced while it learned")
            # the step's own limit, here too: a caller that went away (a closed WebSocket) no
            # longer times it, and a hung worker must still be replaced
            async with asyncio.timeout(self.step_timeout_s):
                await worker.drain()
                reply = await worker.receive()
                if reply[0].get("error") == "cache_miss" and fallback is not None:
                    reply = await worker.call(*fallback())
            if reply[0].get("early"):
                self.early_answers += 1
                learning = worker.learning = asyncio.get_running_loop().create_future()
                self._idle_changed.set()  # a frame waiting for this worker may queue behind it now
            answer.set_result(reply)
            if learning is not None:
                async with asyncio.timeout(self.step_timeout_s):
                    learned, _ = await worker.receive()
                if not learned.get("ok"):
                    log.warning("worker %s failed to learn from a frame it answered: %s", worker.pid, learned)
        except BaseException as exc:
            if not answer.done():
                if isinstance(exc, asyncio.CancelledError):
                    answer.cancel()
                else:
                    answer.set_exception(exc)
            self._finished(worker, ok=False, learning=learning)
            raise
        self._finished(worker, ok=True, learning=learning)

    def _finished(self, worker: _Worker, *, ok: bool, learning: asyncio.Future | None = None) -> None:
        """Back to the idle queue after an exchange, unless it failed, the worker is due, or a
        request was written behind its learning (that request's exchange has the worker now)."""
        if learning is not None:
            worker.learning = None
            if not learning.done():
                learning.set_result(ok)  # the queued exchange, if any, reads from here on
        if not ok:
            self._replace(worker, "exchange failed")
            return
        worker.tasks_done += 1
        if worker.queued:
            worker.queued = False
            return
        if self.max_tasks_per_child and worker.tasks_done >= self.max_tasks_per_child:
            self._replace(worker, "recycled after max_tasks_per_child")
        elif worker in self._workers:
            self._release(worker)

    async def step(
        self,
        state: bytes | None,
        jpeg: bytes,
        params: dict,
        *,
        wait: bool = False,
        session: tuple[str, int] | None = None,
    ):
        """step(state, jpeg, params) in a worker -> (new state, result dict): `step_frame` for a
        session of one target (target id "t0"), with that target's result as the frame's."""
        sid, ver = session if session is not None else (None, None)
        frame_params = {k: v for k, v in params.items() if k in ("delay_ms", "learn_delay_ms")}
        states, results, frame = await self.step_frame(
            jpeg, [TargetStep("t0", params, state or None)], frame_params, wait=wait, sid=sid, ver=ver
        )
        if results is None:
            return None, frame
        out = results[0]
        out["frame_size"] = frame["frame_size"]
        out["latency_ms"] = {**frame["latency_ms"], **out["latency_ms"]}
        return (states["t0"] or None), out

    async def step_frame(
        self,
        jpeg: bytes,
        targets: list[TargetStep],
        params: dict,
        *,
        wait: bool = False,
        sid: str | None = None,
        ver: int | None = None,
        keep: list[str] | None = None,
    ):
        """One frame of a session for `targets` -> ({target id: new state}, [result per target, in
        order], frame dict {frame_size, latency_ms}); on a failure (None, None, {"error": ...}).

        The targets are split over as many workers as are idle now (at least one request, at
        most one per target) by their last measured cost (`service.placement`), so a frame's
        targets are tracked in parallel when cores are free; each request decodes the JPEG
        once. `sid`, `ver` name the session and the committed version the states belong to: a
        worker that holds a target's tracker of exactly that version gets it without the blob.
        `keep`: the session's other live targets, not stepped on this frame (their trackers stay
        where they are). A held target whose blob is not `current` waits for its holder instead
        of travelling. Call `committed(sid, new_ver)` after the store accepted the frame."""
        params = {**params, "submitted": time.perf_counter()}
        t0 = time.perf_counter()
        held = self._holders.get(sid) if sid is not None else None
        held_targets = held[1] if held is not None and held[0] == ver else {}
        costs = self._costs.get(sid, {}) if sid is not None else {}
        chunks = self._split(targets, held_targets, costs)
        keep = keep or []
        live = [t.tid for t in targets] + keep
        replies: list = []
        # one slot for the whole frame: refused, none of its requests has reached a worker
        async with self._admitted(wait):
            requests = [
                self._step_chunk(jpeg, worker, chunk, params, held_targets, live, sid=sid)
                for worker, chunk in chunks
            ]
            if len(requests) == 1:  # the usual frame: awaited here, without a task for gather
                try:
                    replies.append(await requests[0])
                except Exception as exc:
                    replies.append(exc)
            else:
                replies = await asyncio.gather(*requests, return_exceptions=True)
        if sid is not None and not all(_was_unsent(reply) for reply in replies):
            # whatever was held is superseded by this frame; a frame none of whose requests
            # reached a worker (refused by admission) leaves the trackers where they are
            self._holders.pop(sid, None)
        done: list[tuple[dict, bytes, _Worker]] = []
        for reply in replies:
            if isinstance(reply, BaseException):
                raise reply
            done.append(reply)
        for header, _, _ in done:
            if "error" in header:
                return None, None, {"error": header["error"]}
        states: dict[str, bytes] = {}
        by_tid: dict[str, dict] = {}
        pending = {tid: held_targets[tid] for tid in keep if tid in held_targets}
        latency = {"queue": 0.0, "decode": 0.0, "worker": 0.0}
        frame_size = None
        for (_, chunk), (header, payload, worker) in zip(chunks, done):
            offset = 0
            for target, out, n in zip(chunk, header["results"], header["lens"]):
                states[target.tid] = payload[offset : offset + n]
                offset += n
                by_tid[target.tid] = out
                if target.tid in header.get("tags", {}):
                    pending[target.tid] = (worker, header["tags"][target.tid])
            frame = header["frame"]
            frame_size = frame["frame_size"]
            lat = frame["latency_ms"]
            latency["queue"] = max(latency["queue"], lat["queue"])
            latency["decode"] += lat["decode"]  # one decode per request
            latency["worker"] = max(latency["worker"], lat["worker"])  # the requests ran side by side
        if sid is not None:
            # bounded like `_holders`: a session whose last frame never committed (refused by
            # the store, deleted mid-frame) would otherwise stay here for the replica's life
            put_recent(self._pending, sid, ((ver or 0) + 1, pending), HOLDERS_MAX)
            # a held tracker that this frame did not carry on where it was (its target moved to
            # another worker, or was removed) is freed with its worker's next request
            for tid, (worker, tag) in held_targets.items():
                now = pending.get(tid)
                if now is None or now[0] is not worker:
                    worker.stale.append([sid, tid, tag])
            measured = {tid: out["latency_ms"]["track"] for tid, out in by_tid.items()}
            put_recent(
                self._costs,
                sid,
                {**{tid: c for tid, c in costs.items() if tid in keep}, **measured},
                HOLDERS_MAX,
            )
        # the way back from the workers: their reply on the socket, the event loop
        pool_ms = (time.perf_counter() - t0) * 1000.0
        latency["return"] = max(0.0, pool_ms - latency["queue"] - latency["worker"])
        return states, [by_tid[t.tid] for t in targets], {"frame_size": frame_size, "latency_ms": latency}

    def _split(
        self, targets: list[TargetStep], held: dict[str, tuple[_Worker, str]], costs: dict[str, float]
    ) -> list[tuple[_Worker | None, list[TargetStep]]]:
        """[(worker, its targets)]: one request per worker idle now (at least one, at most one
        per target). The workers used are those holding a pinned target (a held target whose
        blob is not current), then the other holders, the most held cost first, then idle ones;
        `service.placement.place` decides which targets each steps. None: no worker is free or
        holds any, the request takes the first that frees up. A pinned target the split would
        rather move is asked for its state (`emit_state`), which unpins it from the next frame."""
        home = {
            t.tid: held[t.tid][0]
            for t in targets
            if t.tid in held and t.state and held[t.tid][0] in self._workers
        }
        pinned = {t.tid for t in targets if t.tid in home and not t.current}
        k = max(1, min(len(targets), self.size, len(self._idle)))
        must = list(dict.fromkeys(home[tid] for tid in home if tid in pinned))
        held_cost: dict[_Worker, float] = {}
        for tid, worker in home.items():
            held_cost[worker] = held_cost.get(worker, 0.0) + costs.get(tid, 0.0)
        others = sorted((w for w in held_cost if w not in must), key=lambda w: -held_cost[w])
        idle = [w for w in self._idle if w not in held_cost]
        workers: list[_Worker | None] = [*must, *(others + idle)[: max(0, k - len(must))]]
        if not workers:
            workers = [None]
        plan = place(targets, workers, cost=costs, home=home, pinned=pinned)
        if not pinned:
            return plan
        # A pinned target that would be moved if it could hands its state back this frame (its
        # blob then becomes the stored, current one), so that it can move on the next.
        wish = place(targets, workers, cost=costs, home=home)
        release = {t.tid for w, ts in wish for t in ts if t.tid in pinned and home[t.tid] is not w}
        return [
            (w, [replace(t, params={**t.params, "emit_state": True}) if t.tid in release else t for t in ts])
            for w, ts in plan
        ]

    async def _step_chunk(self, jpeg, worker, chunk, params, held_targets, live, *, sid):
        """One worker request for `chunk` (some targets of one frame), meant for `worker`:
        (header, payload, worker it ran on). The targets `worker` holds go without their blobs.
        The frame's caller holds its admission slot."""

        def request(cached: dict[str, str]):
            blobs = [b"" if t.tid in cached else (t.state or b"") for t in chunk]
            entries = []
            for t, b in zip(chunk, blobs):
                entry = {"tid": t.tid, "params": t.params, "state_len": len(b)}
                if t.tid in cached:
                    entry["cached"] = cached[t.tid]
                entries.append(entry)
            header = {"op": "frame", "sid": sid, "params": params, "live": live, "targets": entries}
            return header, b"".join(blobs) + jpeg

        cached = {
            t.tid: held_targets[t.tid][1]
            for t in chunk
            if worker is not None and t.tid in held_targets and t.state and held_targets[t.tid][0] is worker
        }
        # a pinned target's holder is waited for: its live tracker is the only current copy
        sticky = any(not t.current for t in chunk if t.tid in cached)
        header, payload, ran_on = await self._send(
            *request(cached),
            prefer=worker,
            fallback=(lambda: request({})) if cached else None,
            sticky=sticky,
        )
        if not header.get("ok"):
            raise ServiceError("internal", f"worker refused the request: {header.get('error')}")
        if header.get("cached_hit"):
            self.affinity_hits += 1
        return header, payload, ran_on

    def committed(self, sid: str, ver: int) -> None:
        """The store accepted the frame just stepped for `sid` as version `ver`."""
        pending = self._pending.pop(sid, None)
        if pending is not None and pending[0] == ver:
            alive = {tid: held for tid, held in pending[1].items() if held[0] in self._workers}
            put_recent(self._holders, sid, (ver, alive), HOLDERS_MAX)

    def carried(self, sid: str, ver: int, new_ver: int) -> None:
        """The store committed `new_ver` for `sid` without stepping it (a target removed): the
        trackers held for `ver` are those of `new_ver`. (The worker frees a removed target's
        tracker at the session's next frame, which lists the live targets.)"""
        held = self._holders.get(sid)
        if held is not None and held[0] == ver:
            self._holders[sid] = (new_ver, held[1])

    def held(self, sid: str, ver: int) -> dict[str, tuple[_Worker, str]]:
        """{target id: (worker, tag)} for the targets of `sid` whose trackers of committed
        version `ver` a worker holds ({} when none, or for another version)."""
        held = self._holders.get(sid)
        return dict(held[1]) if held is not None and held[0] == ver else {}

    async def export(self, sid: str, held: dict[str, tuple[_Worker, str]]) -> dict[str, bytes] | None:
        """The state blobs of held trackers (`held` from `held()`), each from the worker that
        holds it, without stepping anything; None when a worker no longer has one."""
        by_worker: dict[_Worker, list[tuple[str, str]]] = {}
        for tid, (worker, tag) in held.items():
            by_worker.setdefault(worker, []).append((tid, tag))
        blobs: dict[str, bytes] = {}
        for worker, entries in by_worker.items():
            if worker not in self._workers:
                return None
            header = {"op": "export", "sid": sid, "targets": [{"tid": t, "cached": g} for t, g in entries]}
            reply, payload, _ = await self.call(header, wait=True, prefer=worker, sticky=True)
            if not reply.get("ok"):
                return None
            offset = 0
            for (tid, _), n in zip(entries, reply["lens"]):
                blobs[tid] = payload[offset : offset + n]
                offset += n
        return blobs

    def forget(self, sid: str) -> None:
        """The session is gone: its trackers are freed with each holder's next request."""
        for table in (self._holders, self._pending):
            _, held = table.pop(sid, (0, {}))
            for tid, (worker, tag) in held.items():
                worker.stale.append([sid, tid, tag])
        self._costs.pop(sid, None)

    async def ping(self, *, wait: bool = True) -> int:
        """The pid of the worker that answered (tests, health checks)."""
        header, _, _ = await self.call({"op": "ping"}, wait=wait)
        return header["pid"]
