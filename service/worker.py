"""A worker process and the messages it exchanges with the API process.

The API process talks to each worker over its own Unix socket pair, without threads in between
and without pickle: every message is

    [u32 big-endian length][u32 header length][UTF-8 JSON header][raw payload]

(the part after the first length is `service.framing`'s WebSocket message; the JSON here is
orjson's, both ends being ours: a frame's request and reply cost 55 us of stdlib json). A step
request carries the tracker
state blob and the JPEG as the payload; the reply carries the new state blob. The worker serves
one request at a time, so a session's state is only ever touched by one process at once. A
request names a session's frame and some of its targets (a several-target frame may be split
across workers): the JPEG is decoded once per request, whatever the number of targets. The
worker keeps the trackers it produced last (`TrackerCache`), so the next frame of a target that
comes back to it needs neither the state blob on the socket nor `Tracker.from_state`.
"""

from __future__ import annotations

import os
import secrets
import socket
import struct
import time
from collections import OrderedDict

import orjson

from service.framing import decode_message, encode_message

_LEN = struct.Struct(">I")

# One thread per numeric library, so that processes x threads <= cores: the pool runs one worker
# per core. numpy's BLAS, OpenMP and numba read these once, when they load.
THREAD_ENV = {
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "NUMBA_NUM_THREADS": "1",
}
# OpenCV refuses to decode images with more pixels than this: the second line of defence behind
# the JPEG header check of the API process.
PIXEL_CAP_ENV = "OPENCV_IO_MAX_IMAGE_PIXELS"


# glibc malloc: big temporaries (feature planes, spectra: 0.1-4 MB each, several per frame) come
# from the heap instead of fresh mmap()s. With glibc's dynamic threshold a worker could stay below
# them after its warm-up and then page-fault every frame's arrays anew: the `full` update took
# 16.5-18 ms instead of 13-14.5 (bag 640x480, /tmp probes with and without, same process kind).
# Fixed thresholds keep them in the heap; peak RSS was unchanged (303 MB).
MALLOC_MMAP_THRESHOLD = 32 * 1024 * 1024
MALLOC_TRIM_THRESHOLD = 128 * 1024 * 1024


def tune_allocator() -> bool:
    """Set the worker's malloc thresholds (above); False where libc has no mallopt (not glibc)."""
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    m_trim_threshold, m_mmap_threshold = -1, -3  # <malloc.h>
    return bool(mallopt(m_mmap_threshold, MALLOC_MMAP_THRESHOLD)) and bool(
        mallopt(m_trim_threshold, MALLOC_TRIM_THRESHOLD)
    )


def worker_environment(max_pixels: int) -> dict[str, str]:
    """The environment variables a worker sets for itself before it loads any numeric library."""
    return {**THREAD_ENV, PIXEL_CAP_ENV: str(max_pixels)}


def pack(header: dict, payload: bytes = b"") -> bytes:
    body = encode_message(header, payload, dumps=orjson.dumps)
    return _LEN.pack(len(body)) + body


def unpack(body: bytes) -> tuple[dict, bytes]:
    """A message after its first length: (header, payload)."""
    return decode_message(body, loads=orjson.loads)


def _recv_exactly(sock: socket.socket, n: int) -> bytes:
    buf = bytearray(n)
    view, got = memoryview(buf), 0
    while got < n:
        k = sock.recv_into(view[got:], n - got)
        if k == 0:
            raise EOFError("API process went away")
        got += k
    return bytes(buf)


def _recv_message(sock: socket.socket) -> tuple[dict, bytes]:
    (n,) = _LEN.unpack(_recv_exactly(sock, _LEN.size))
    return unpack(_recv_exactly(sock, n))


class TrackerCache:
    """The live trackers this worker produced last, by (session, target), each under a fresh tag.

    The API process sends a frame without the state blobs when it knows this worker holds the
    committed state of those targets (it names the tags); a miss is answered with `cache_miss`
    and the request comes again with the blobs. An entry is taken out while a frame runs on it,
    so a failure half-way can never leave a half-updated tracker behind.
    """

    def __init__(self, entries: int = 128):
        self._entries = entries
        self._trackers: OrderedDict[tuple[str, str], tuple[str, object]] = OrderedDict()

    def take(self, sid: str, tid: str, tag: str):
        entry = self._trackers.pop((sid, tid), None)
        return entry[1] if entry is not None and entry[0] == tag else None

    def put(self, sid: str, tid: str, tracker) -> str:
        tag = secrets.token_hex(8)
        self._trackers[(sid, tid)] = (tag, tracker)
        while len(self._trackers) > self._entries:
            self._trackers.popitem(last=False)
        return tag

    def peek(self, sid: str, tid: str, tag: str):
        """The tracker under `tag`, left in place (None when this worker no longer has it)."""
        entry = self._trackers.get((sid, tid))
        return entry[1] if entry is not None and entry[0] == tag else None

    def drop(self, sid: str, tid: str, tag: str) -> None:
        """Free the tracker held under `tag` (not a newer one of the same target)."""
        entry = self._trackers.get((sid, tid))
        if entry is not None and entry[0] == tag:
            del self._trackers[(sid, tid)]

    def keys(self) -> list[list[str]]:
        return [list(key) for key in self._trackers]

    def keep_only(self, sid: str, live: set[str]) -> None:
        """Free the trackers of `sid`'s targets that are gone (removed since)."""
        for key in [key for key in self._trackers if key[0] == sid and key[1] not in live]:
            del self._trackers[key]


def _step_frame(header: dict, payload: bytes, cache: TrackerCache) -> tuple[dict, bytes, list | None]:
    """One frame of one session for some of its targets: `targets` is a list of {tid, params,
    state_len, cached}; the payload is their state blobs (those not cached) and then the JPEG.
    The third value: when the answer goes back before the learning (`early` in the reply), the
    [(sid, tid, tracker)] whose learning `_finish_learning` runs after it; else None."""
    from service.step import advance_frame, answers_early

    sid, targets = header.get("sid"), header["targets"]
    if sid and "live" in header:
        cache.keep_only(sid, set(header["live"]))
    states, offset, hit = [], 0, False
    for target in targets:
        tag = target.get("cached")
        if tag and sid:
            tracker = cache.take(sid, target["tid"], tag)
            if tracker is None:
                return {"ok": False, "error": "cache_miss"}, b"", None
            states.append(tracker)
            hit = True
        else:
            n = target["state_len"]
            states.append(payload[offset : offset + n] if n else None)
            offset += n
            if sid:
                cache.take(sid, target["tid"], "")  # whatever this worker held is superseded
    jpeg = payload[offset:]
    early = bool(sid) and answers_early(states, [t["params"] for t in targets])
    outs, frame = advance_frame(
        jpeg, [(st, t["params"]) for st, t in zip(states, targets)], header["params"], early=early
    )
    if outs is None:
        return {"ok": True, "error": frame["error"], "cached_hit": hit}, b"", None
    results, tags, blobs, pending = [], {}, [], []
    for target, (new_state, out, tracker) in zip(targets, outs):
        results.append(out)
        blobs.append(new_state)
        if sid:
            tags[target["tid"]] = cache.put(sid, target["tid"], tracker)
            pending.append((sid, target["tid"], tracker))
    reply = {
        "ok": True,
        "frame": frame,
        "results": results,
        "lens": [len(b) for b in blobs],
        "tags": tags,
        "cached_hit": hit,
    }
    if early:
        reply["early"] = True  # a `learned` message follows
    return reply, b"".join(blobs), pending if early else None


def _finish_learning(pending: list, *, fail: bool = False) -> dict:
    """Run the learning an early answer left pending; the `learned` message. A failure frees
    those trackers, so the session's next frame is a cache miss and starts from the store.
    `fail`: test-only (the frame param `fail_learning`), the learning raises at its end (after
    the learning's real time, so a test's next frame is queued behind it as a real one is)."""
    t0 = time.perf_counter()
    try:
        for _sid, _tid, tracker in pending:
            tracker.finish_update()
        if fail:
            raise RuntimeError("fail_learning was asked for (test-only)")
    except Exception as exc:  # the model is half-updated: nothing may step it again
        return {"op": "learned", "ok": False, "error": f"{type(exc).__name__}: {exc}", "drop": pending}
    return {"op": "learned", "ok": True, "learn_ms": (time.perf_counter() - t0) * 1000.0}


def _export(header: dict, cache: TrackerCache) -> tuple[dict, bytes, None]:
    """The state blobs of trackers this worker holds, named by (sid, tid, tag), left in place: a
    `checkpoint` session's state committed at drain, or when it has been idle (no step)."""
    blobs = []
    for target in header["targets"]:
        tracker = cache.peek(header["sid"], target["tid"], target["cached"])
        if tracker is None:
            return {"ok": False, "error": "cache_miss"}, b"", None
        blobs.append(tracker.state_bytes())
    return {"ok": True, "lens": [len(b) for b in blobs]}, b"".join(blobs), None


def _handle(header: dict, payload: bytes, cache: TrackerCache) -> tuple[dict, bytes, list | None]:
    for sid, tid, tag in header.get("drop", ()):  # trackers the pool moved elsewhere
        cache.drop(sid, tid, tag)
    op = header.get("op")
    if op == "frame":
        return _step_frame(header, payload, cache)
    if op == "export":
        return _export(header, cache)
    if op == "ping":  # also says what the worker set for itself (tests, debugging)
        env = {name: os.environ.get(name) for name in (*THREAD_ENV, PIXEL_CAP_ENV)}
        return {"ok": True, "pid": os.getpid(), "env": env, "held": cache.keys()}, b"", None
    if op == "crash":  # test-only: die the way a native crash would
        os._exit(70)
    return {"ok": False, "error": f"unknown op {op!r}"}, b"", None


def worker_main(sock: socket.socket, max_pixels: int) -> None:
    """Entry point of a worker process (multiprocessing spawn target)."""
    # First of all, in this process only: nothing numeric is loaded yet (this module and what
    # spawn imported to reach it are standard library, orjson and service.framing), and the API
    # process's own environment stays as it was.
    os.environ.update(worker_environment(max_pixels))
    tune_allocator()
    import signal

    # Ctrl-C in a terminal reaches the whole process group: let the API process shut down
    # gracefully and finish the frames in flight instead of losing its workers first.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    from service.step import warm_worker

    warm_worker()
    sock.sendall(pack({"op": "ready", "pid": os.getpid()}))
    cache = TrackerCache()
    while True:
        try:
            header, payload = _recv_message(sock)
        except EOFError:
            return
        started = time.perf_counter()
        reply, out, pending = _handle(header, payload, cache)
        reply["busy_ms"] = (time.perf_counter() - started) * 1000.0
        sock.sendall(pack(reply, out))
        if pending is not None:  # answered early: learn now, before the next request
            params = header.get("params", {})
            if params.get("learn_delay_ms"):  # test-only: a learning long enough to queue behind
                time.sleep(params["learn_delay_ms"] / 1000.0)
            learned = _finish_learning(pending, fail=bool(params.get("fail_learning")))
            for sid, tid, _tracker in learned.pop("drop", ()):
                cache.take(sid, tid, "")  # frees it whatever its tag
            sock.sendall(pack(learned))
