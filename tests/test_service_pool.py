"""The worker pool with real worker processes: a real step, admission control, and recovery from
a crashed or hung worker."""

from __future__ import annotations

import asyncio
import os

import pytest

from service.errors import ServiceError
from service.pool import WorkerPool

from helpers.warmup import first_frames_after

QUEUE = {"queue_max": 64, "queue_wait_s": 2.0}  # the admission queue of the tests that wait


# Three targets of very different cost: one `full` with ten ADMM iterations and 31 scales (23-27
# ms an update here, where each `baseline` one takes 4-6 ms), and two `baseline`. With 15 scales
# the tracker speed-ups of 2026-12-17 brought the slow one down to 15-20 ms, close enough to two
# baseline updates plus a move that a hiccup on one frame could undo the placement.
UNEVEN_CONFIGS = [
    {"preset": "full", "admm_iterations": 10, "num_scales": 31},
    {"preset": "baseline"},
    {"preset": "baseline"},
]


def _uneven_boxes(seq) -> list[tuple[float, ...]]:
    return [seq.first_box, (100.0, 90.0, 40.0, 40.0), (280.0, 60.0, 30.0, 36.0)]


def _pure_boxes(seq, boxes, configs, n: int) -> list[list]:
    """Each target's boxes on frames 0..n-1 from the pure step(), one target at a time."""
    from service.step import step

    refs = []
    for box, config in zip(boxes, configs):
        state, out = step(None, seq.frames[0], {"op": "init", "config": config, "box": list(box)})
        ref = [out["box"]]
        for i in range(1, n):
            state, out = step(state, seq.frames[i], {"op": "update"})
            ref.append(out["box"])
        refs.append(ref)
    return refs


async def _init_targets(pool: WorkerPool, sid: str, jpeg: bytes, boxes, configs):
    """Session `sid`'s targets t0, t1, ... initialised on `jpeg` and committed as version 1:
    (target ids, their states, their results)."""
    from service.pool import TargetStep

    tids = [f"t{i}" for i in range(len(boxes))]
    steps = [
        TargetStep(t, {"op": "init", "config": c, "box": list(b)}, None)
        for t, c, b in zip(tids, configs, boxes)
    ]
    states, results, _ = await pool.step_frame(jpeg, steps, {}, sid=sid, ver=0)
    pool.committed(sid, 1)
    return tids, states, results


def _two_workers() -> WorkerPool:
    return WorkerPool(
        2, max_inflight=4, max_pixels=10**7, max_tasks_per_child=None, step_timeout_s=30.0, **QUEUE
    )


@pytest.fixture
async def pool():
    p = WorkerPool(1, max_inflight=1, max_pixels=10**7, max_tasks_per_child=None, step_timeout_s=5.0, **QUEUE)
    await p.start()
    yield p
    await p.close()


@pytest.fixture
async def hasty_pool():
    """One worker, two slots and a 0.5 s step limit: for the hung-step tests."""
    p = WorkerPool(1, max_inflight=2, max_pixels=10**7, max_tasks_per_child=None, step_timeout_s=0.5, **QUEUE)
    await p.start()
    yield p
    await p.close()


async def test_step_runs_the_tracker_in_the_worker(pool, jpeg_sequence):
    seq = jpeg_sequence
    state, out = await pool.step(
        None, seq.frames[0], {"op": "init", "box": list(seq.first_box), "config": {"preset": "baseline"}}
    )
    assert out["state"] == "initialized" and len(state) == out["state_bytes"]
    state2, out2 = await pool.step(state, seq.frames[1], {"op": "update"})
    assert out2["state"] in ("tracking", "uncertain", "lost") and out2["age"] == 1
    assert {"queue", "decode", "track", "state_codec", "worker"} <= set(out2["latency_ms"])
    _, bad = await pool.step(state2, seq.frames[2][:300], {"op": "update"})
    assert bad["error"]["code"] == "invalid_image"


async def test_saturated_pool_refuses_instead_of_queueing(pool, jpeg_frame):
    slow = {"op": "init", "box": [200, 150, 17, 50], "config": {"preset": "baseline"}, "delay_ms": 600}
    busy = asyncio.create_task(pool.step(None, jpeg_frame, slow))
    await asyncio.sleep(0.2)
    with pytest.raises(ServiceError) as err:
        await pool.ping(wait=False)
    assert err.value.code == "overloaded" and err.value.retry_after_s
    # a caller that may wait (a lossless stream) gets the slot once it frees up
    assert await pool.ping(wait=True) > 0
    assert (await busy)[1]["state"] == "initialized"


async def test_crashed_worker_answers_503_and_is_replaced(pool):
    before = await pool.ping()
    with pytest.raises(ServiceError) as err:
        await pool.call({"op": "crash"})
    assert err.value.code == "overloaded"
    assert not pool.alive  # readiness flips while the replacement starts
    after = await pool.ping(wait=True)
    assert after != before and pool.restarts == 1
    for _ in range(100):
        if pool.alive:
            break
        await asyncio.sleep(0.05)
    assert pool.alive


async def test_hung_step_times_out_and_the_worker_is_replaced(hasty_pool, jpeg_frame):
    pool = hasty_pool
    before = await pool.ping()
    hang = {"op": "init", "box": [200, 150, 17, 50], "delay_ms": 5000}
    with pytest.raises(ServiceError) as err:
        await pool.step(None, jpeg_frame, hang)
    assert err.value.code == "overloaded" and "longer than" in err.value.detail
    assert await pool.ping(wait=True) != before


async def test_a_hung_step_whose_caller_went_away_still_times_out(hasty_pool, jpeg_frame):
    """The client went away mid-frame (its caller cancelled): the exchange left reading the
    reply still has the step's limit, so a hung worker is replaced, not waited for."""
    pool = hasty_pool
    before = await pool.ping()
    hang = {"op": "init", "box": [200, 150, 17, 50], "delay_ms": 6000}
    caller = asyncio.create_task(pool.step(None, jpeg_frame, hang))
    await asyncio.sleep(0.1)
    caller.cancel()
    await asyncio.gather(caller, return_exceptions=True)
    await asyncio.sleep(1.0)  # twice the step's limit, well before the 6 s step would end
    assert pool.restarts == 1
    assert await pool.ping(wait=True) != before


async def test_closing_the_pool_answers_the_callers_waiting_for_a_worker(jpeg_frame):
    pool = WorkerPool(
        1, max_inflight=2, max_pixels=10**7, max_tasks_per_child=None, step_timeout_s=30.0, **QUEUE
    )
    await pool.start()
    slow = {"op": "init", "box": [200, 150, 17, 50], "config": {"preset": "baseline"}, "delay_ms": 2000}
    busy = asyncio.create_task(pool.step(None, jpeg_frame, slow))
    await asyncio.sleep(0.2)
    waiting = asyncio.create_task(pool.ping())  # admitted, waiting for the only worker
    await asyncio.sleep(0.2)
    await pool.close()
    async with asyncio.timeout(1):
        with pytest.raises(ServiceError) as err:
            await waiting
    assert err.value.code == "overloaded"
    await asyncio.gather(busy, return_exceptions=True)


async def test_cancelled_caller_leaves_the_worker_usable(pool, jpeg_frame):
    slow = {"op": "init", "box": [200, 150, 17, 50], "config": {"preset": "baseline"}, "delay_ms": 400}
    task = asyncio.create_task(pool.step(None, jpeg_frame, slow))
    await asyncio.sleep(0.1)
    task.cancel()
    pid = await pool.ping(wait=True)  # the orphaned reply was drained, not read by us
    assert pid > 0 and pool.restarts == 0


async def test_affinity_cache_gives_the_pure_results(pool, jpeg_sequence):
    """Frames that come back to the worker holding the session's tracker travel without the
    state blob; the results equal the pure step(), and a frame whose commit was lost is never
    stepped from the worker's newer, uncommitted tracker."""
    from service.step import step

    seq = jpeg_sequence
    init = {"op": "init", "box": list(seq.first_box), "config": {"preset": "baseline"}}
    ref_states, ref = [None], []
    for i in range(4):
        st, out = step(ref_states[-1], seq.frames[i], init if i == 0 else {"op": "update"})
        ref_states.append(st)
        ref.append(out["box"])

    s0, o0 = await pool.step(None, seq.frames[0], init, session=("a", 0))
    pool.committed("a", 1)
    s1, o1 = await pool.step(s0, seq.frames[1], {"op": "update"}, session=("a", 1))
    pool.committed("a", 2)
    assert pool.affinity_hits == 1
    # frame 2 is stepped (from the cache) but its commit is lost, e.g. another replica won
    await pool.step(s1, seq.frames[2], {"op": "update"}, session=("a", 2))
    assert pool.affinity_hits == 2
    # the retry of frame 2 starts again from committed version 2: it must carry the blob
    s2, o2 = await pool.step(s1, seq.frames[2], {"op": "update"}, session=("a", 2))
    assert pool.affinity_hits == 2
    pool.committed("a", 3)
    _, o3 = await pool.step(s2, seq.frames[3], {"op": "update"}, session=("a", 3))
    assert pool.affinity_hits == 3
    assert [o["box"] for o in (o0, o1, o2, o3)] == ref
    assert s1 == ref_states[2] and s2 == ref_states[3]


async def test_frames_that_keep_their_state_are_answered_before_the_worker_learns(pool, jpeg_sequence):
    """Under `checkpoint` between checkpoints (a live tracker, emit_state false) the worker
    answers once the target is located and learns after: the boxes are still the library's,
    and the worker is not handed another request before it has learned (the exported state
    equals the library's after the same updates). A frame that must emit its state waits for
    the learning as before."""
    from core import Tracker, TrackerConfig
    from service.step import decode_jpeg

    seq = jpeg_sequence
    init = {"op": "init", "box": list(seq.first_box), "config": {"preset": "full"}}
    library = Tracker(TrackerConfig(preset="full"))
    library.init(decode_jpeg(seq.frames[0]), seq.first_box)
    expected = [library.update(decode_jpeg(frame)).to_dict()["box"] for frame in seq.frames[1:6]]

    state, _ = await pool.step(None, seq.frames[0], init, session=("e", 0))
    pool.committed("e", 1)
    boxes = []
    for i, frame in enumerate(seq.frames[1:6], start=1):
        emit = i == 5  # a checkpoint: the blob comes back, after the learning
        # learn_delay_ms (test-only): the learning outlasts this process's turnaround even on a
        # busy machine, so the next frame is written behind it every time
        params = {"op": "update", "emit_state": emit, "learn_delay_ms": 100}
        blob, out = await pool.step(state, frame, params, session=("e", i))
        pool.committed("e", i + 1)
        boxes.append(out["box"])
        if emit:
            assert blob == library.state_bytes()
    assert boxes == expected
    assert pool.early_answers == 4  # frames 1-4; frame 5 emitted its state
    # each frame after an early answer was written behind the learning (the worker learned,
    # then read it), and still stepped the learned model: the exported state is the library's
    assert pool.queued_behind_learning == 4
    held = pool.held("e", 6)
    assert await pool.export("e", held) == {"t0": library.state_bytes()}


async def test_a_failed_learning_after_an_early_answer_restarts_from_the_stored_state(pool, jpeg_sequence):
    """The learning after an early answer fails (the test-only frame param `fail_learning`):
    that tracker is freed, so the next frame, already queued behind the learning with the
    tracker's tag, is a cache miss and is stepped again from the stored blob (its fallback), as
    after a failover. Its box is then the library's update of the stored state on that frame,
    and the worker is neither replaced nor left taken."""
    from service.pool import TargetStep
    from service.step import step

    seq = jpeg_sequence
    init = {"op": "init", "box": list(seq.first_box), "config": {"preset": "full"}}
    stored, _ = step(None, seq.frames[0], init)
    _, from_stored = step(stored, seq.frames[2], {"op": "update"})

    state, _ = await pool.step(None, seq.frames[0], init, session=("f", 0))
    assert state == stored
    pool.committed("f", 1)
    pid = await pool.ping()
    params = {"op": "update", "emit_state": False}
    # not current: the stored blob is older than the live tracker, so the frame waits for it
    await pool.step_frame(
        seq.frames[1],
        [TargetStep("t0", params, stored, current=False)],
        {"fail_learning": True, "learn_delay_ms": 100},
        sid="f",
        ver=1,
    )
    pool.committed("f", 2)
    _, results, _ = await pool.step_frame(
        seq.frames[2], [TargetStep("t0", params, stored, current=False)], {}, sid="f", ver=2
    )
    assert pool.early_answers == 1  # frame 2's tracker came from the blob: it emits its state
    assert pool.queued_behind_learning == 1
    assert pool.affinity_hits == 1  # frame 1 only
    assert results[0]["box"] == from_stored["box"]
    assert pool.restarts == 0 and await pool.ping() == pid


async def test_two_workers_two_sessions_interleaved_equal_the_pure_step(jpeg_sequence):
    """Sessions hop between workers (whichever is idle); cached or not, every result equals the
    pure step() on the committed states."""
    from service.step import step

    seq = jpeg_sequence
    init = {"op": "init", "box": list(seq.first_box), "config": {"preset": "baseline"}}
    ref_state, ref = None, []
    for i in range(6):
        ref_state, out = step(ref_state, seq.frames[i], init if i == 0 else {"op": "update"})
        ref.append(out["box"])
    pool = WorkerPool(
        2, max_inflight=4, max_pixels=10**7, max_tasks_per_child=None, step_timeout_s=30.0, **QUEUE
    )
    await pool.start()
    try:
        states, boxes = {"a": None, "b": None}, {"a": [], "b": []}

        async def one(sid, i, delay_ms):
            params = init if i == 0 else {"op": "update"}
            st, out = await pool.step(
                states[sid], seq.frames[i], {**params, "delay_ms": delay_ms}, session=(sid, i)
            )
            states[sid] = st
            boxes[sid].append(out["box"])
            pool.committed(sid, i + 1)

        for i in range(6):  # uneven delays shuffle which worker is idle for whom
            await asyncio.gather(one("a", i, 30 * (i % 2)), one("b", i, 30 * ((i + 1) % 2)))
        assert boxes["a"] == ref and boxes["b"] == ref
        assert pool.affinity_hits > 0
    finally:
        await pool.close()


async def test_workers_set_their_own_environment_and_leave_ours_alone(monkeypatch, jpeg_frame):
    """Each worker sets the thread variables and OpenCV's pixel cap for itself, before it loads
    numpy or OpenCV; the API process's environment stays as it was (the pool used to write them
    into it)."""
    from service.worker import PIXEL_CAP_ENV, THREAD_ENV

    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    for name in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS", PIXEL_CAP_ENV):
        monkeypatch.delenv(name, raising=False)
    ours = dict(os.environ)
    small_cap = 300 * 200  # below the 360x240 test frame
    pool = WorkerPool(
        1, max_inflight=1, max_pixels=small_cap, max_tasks_per_child=None, step_timeout_s=30.0, **QUEUE
    )
    await pool.start()
    try:
        assert dict(os.environ) == ours
        header, _, _ = await pool.call({"op": "ping"})
        assert header["env"] == {**THREAD_ENV, PIXEL_CAP_ENV: str(small_cap)}
        # the cap really reached OpenCV in the worker: it refuses to decode the frame
        _, out = await pool.step(None, jpeg_frame, {"op": "init", "box": [200, 150, 17, 50]})
        assert out["error"]["code"] == "image_too_large", out
    finally:
        await pool.close()


def test_worker_messages_carry_header_and_raw_payload_exactly():
    """The worker channel's codec: the first length counts the rest, the header is JSON (with
    floats to the last digit), the payload comes back byte for byte; a header length that runs
    past the message is refused."""
    import struct

    from service.framing import FramingError
    from service.worker import pack, unpack

    header = {"op": "frame", "box": [0.1, 1e-05, 123.456789012345], "tags": {"t0": "ab"}, "n": 2**40}
    payload = os.urandom(5000) + b"\x00\xff"
    message = pack(header, payload)
    (n,) = struct.unpack(">I", message[:4])
    assert n == len(message) - 4
    assert unpack(message[4:]) == (header, payload)
    assert unpack(pack({"op": "ping"})[4:]) == ({"op": "ping"}, b"")
    with pytest.raises(FramingError):
        unpack(struct.pack(">I", 10_000) + b"{}")


def test_worker_warm_up_leaves_the_first_frames_nothing_to_do():
    """A worker's warm-up (what it runs before it reports ready) ran the tracker's init and
    update and opened the most accurate preset's backbone: the first frames of every preset then
    compile no kernel and open no model."""
    from core import TrackerConfig
    from core.deep import available
    from core.deep.registry import resolve_backbone

    backbone = TrackerConfig(preset="full-deep").deep_backbone
    deep_built = backbone in available()
    presets = ["baseline", "full"] + (["full-deep"] if deep_built else [])
    got = first_frames_after("from service.step import warm_worker; warm_worker()", presets)
    assert not any(got["before"].values()) and sum(got["warm"].values()) > 0
    assert got["after_first_frames"] == got["warm"]
    assert got["opened_by_first_frames"] == []
    if deep_built:
        assert got["opened_by_warm_up"] == [str(resolve_backbone(backbone)[1])]
    else:
        pytest.skip(f"deep model {backbone} not built: the warm-up's deep half was not checked")


async def test_a_frames_targets_go_to_the_workers_holding_them_in_any_order(jpeg_sequence):
    """Four targets of one session on two idle workers: each frame is two requests, each to the
    worker that holds its targets (no blobs sent), whatever order the targets are listed in,
    and every target's result equals the pure step()."""
    from service.pool import TargetStep
    from service.step import step

    seq = jpeg_sequence
    boxes = [seq.first_box, (100.0, 90.0, 40.0, 40.0), (280.0, 60.0, 30.0, 36.0), (40.0, 120.0, 36.0, 48.0)]
    init = {"op": "init", "config": {"preset": "baseline"}}
    refs = []
    for box in boxes:
        state, out = step(None, seq.frames[0], {**init, "box": list(box)})
        ref = [out["box"]]
        for i in range(1, 4):
            state, out = step(state, seq.frames[i], {"op": "update"})
            ref.append(out["box"])
        refs.append(ref)
    pool = WorkerPool(
        2, max_inflight=4, max_pixels=10**7, max_tasks_per_child=None, step_timeout_s=30.0, **QUEUE
    )
    await pool.start()
    try:
        tids = [f"t{i}" for i in range(len(boxes))]
        steps = [TargetStep(t, {**init, "box": list(b)}, None) for t, b in zip(tids, boxes)]
        states, results, _ = await pool.step_frame(seq.frames[0], steps, {}, sid="m", ver=0)
        pool.committed("m", 1)
        got = {t: [r["box"]] for t, r in zip(tids, results)}
        for i in range(1, 4):
            order = tids[::-1] if i % 2 else tids[1:] + tids[:1]
            hits = pool.affinity_hits
            steps = [TargetStep(t, {"op": "update"}, states[t]) for t in order]
            states, results, _ = await pool.step_frame(seq.frames[i], steps, {}, sid="m", ver=i)
            pool.committed("m", i + 1)
            assert pool.affinity_hits == hits + 2, "each request went to the worker holding its targets"
            for t, r in zip(order, results):
                got[t].append(r["box"])
        assert [got[t] for t in tids] == refs
    finally:
        await pool.close()


async def test_a_frames_targets_are_split_by_cost_not_by_count(jpeg_sequence):
    """Three targets on two workers, one slow and two `baseline` (UNEVEN_CONFIGS). The init deals them by count (slow + baseline |
    baseline); once placed by their measured update times, the slow target's worker steps it
    alone, and the baseline target that moved (its blob travelled once) gives the same
    boxes as the pure step()."""
    from service.pool import TargetStep

    seq, configs = jpeg_sequence, UNEVEN_CONFIGS
    boxes = _uneven_boxes(seq)
    refs = _pure_boxes(seq, boxes, configs, 5)
    pool = _two_workers()
    await pool.start()
    try:
        tids, states, results = await _init_targets(pool, "c", seq.frames[0], boxes, configs)
        held = pool.held("c", 1)
        assert held["t0"][0] is held["t2"][0] is not held["t1"][0], "the init is dealt by count"
        got = {t: [r["box"]] for t, r in zip(tids, results)}
        for i in range(1, 5):
            steps = [TargetStep(t, {"op": "update"}, states[t]) for t in tids]
            states, results, _ = await pool.step_frame(seq.frames[i], steps, {}, sid="c", ver=i)
            pool.committed("c", i + 1)
            held = pool.held("c", i + 1)
            alone = [t for t in tids if held[t][0] is held["t0"][0]]
            if i >= 2:  # placed by update times (frame 1 is placed by the init's)
                assert alone == ["t0"], f"frame {i}: the slow target's worker also steps {alone[1:]}"
            for t, r in zip(tids, results):
                got[t].append(r["box"])
        assert [got[t] for t in tids] == refs
    finally:
        await pool.close()


async def _trackers_on(pool: WorkerPool, worker) -> set[tuple[str, str]]:
    """The (session, target) trackers `worker` holds, as it reports them."""
    header, _, ran_on = await pool.call({"op": "ping"}, wait=True, prefer=worker, sticky=True)
    assert ran_on is worker
    return {(sid, tid) for sid, tid in header["held"]}


async def test_moved_removed_and_forgotten_targets_free_their_trackers(jpeg_sequence):
    """When the split moves a target to another worker, the worker it left frees its tracker with
    its next request (not at cache eviction): every tracker is held by exactly one worker, the
    one the pool sends it to. A removed target's tracker and, once the session is forgotten,
    all of them are freed the same way."""
    from service.pool import TargetStep

    seq, configs = jpeg_sequence, UNEVEN_CONFIGS
    pool = _two_workers()
    await pool.start()
    try:
        tids, states, _ = await _init_targets(pool, "c", seq.frames[0], _uneven_boxes(seq), configs)
        workers = {w for w, _ in pool.held("c", 1).values()}
        assert len(workers) == 2
        moved = set()
        for i in range(1, 5):
            before = {t: w for t, (w, _) in pool.held("c", i).items()}
            steps = [TargetStep(t, {"op": "update"}, states[t]) for t in tids]
            states, _, _ = await pool.step_frame(seq.frames[i], steps, {}, sid="c", ver=i)
            pool.committed("c", i + 1)
            moved |= {t for t, (w, _) in pool.held("c", i + 1).items() if before[t] is not w}
        assert moved, "the split moved no target (the slow one should end up alone)"
        held = pool.held("c", 5)
        for worker in workers:
            expected = {("c", t) for t, (w, _) in held.items() if w is worker}
            assert await _trackers_on(pool, worker) == expected
        # t0 (the slow target, alone on its worker) and t1 are removed: the next frame steps t2
        # alone, and t0's worker, which gets no request for this session, still frees its tracker
        assert all(held[t][0] is not held["t0"][0] for t in ("t1", "t2"))
        left = ["t2"]
        steps = [TargetStep(t, {"op": "update"}, states[t]) for t in left]
        await pool.step_frame(seq.frames[5], steps, {}, sid="c", ver=5)
        pool.committed("c", 6)
        held = pool.held("c", 6)
        assert set(held) == set(left)
        for worker in workers:
            expected = {("c", t) for t, (w, _) in held.items() if w is worker}
            assert await _trackers_on(pool, worker) == expected
        pool.forget("c")
        for worker in workers:
            assert await _trackers_on(pool, worker) == set()
    finally:
        await pool.close()


async def test_a_crashed_worker_loses_only_the_trackers_it_held(jpeg_sequence):
    """Two targets of one session on two workers; the worker holding t1 crashes (serving
    another request). t0's tracker, on the other worker, stays held: the next frame steps it
    there without its blob, in the same request as t1 coming back from its blob, and both
    boxes are the pure step()'s."""
    from service.pool import TargetStep
    from service.step import step

    seq = jpeg_sequence
    boxes = [seq.first_box, (100.0, 90.0, 40.0, 40.0)]
    init = {"op": "init", "config": {"preset": "baseline"}}
    refs = []
    for box in boxes:
        state, out = step(None, seq.frames[0], {**init, "box": list(box)})
        _, out1 = step(state, seq.frames[1], {"op": "update"})
        refs.append([out["box"], out1["box"]])
    pool = _two_workers()
    await pool.start()
    try:
        tids = ["t0", "t1"]
        steps = [TargetStep(t, {**init, "box": list(b)}, None) for t, b in zip(tids, boxes)]
        states, results, _ = await pool.step_frame(seq.frames[0], steps, {}, sid="m", ver=0)
        pool.committed("m", 1)
        held = pool.held("m", 1)
        assert held["t0"][0] is not held["t1"][0]
        with pytest.raises(ServiceError):
            await pool.call({"op": "crash"}, prefer=held["t1"][0])
        assert pool.restarts == 1
        assert set(pool.held("m", 1)) == {"t0"}, "the other worker's tracker is still held"
        hits = pool.affinity_hits
        steps = [TargetStep(t, {"op": "update"}, states[t]) for t in tids]
        _, results1, _ = await pool.step_frame(seq.frames[1], steps, {}, sid="m", ver=1)
        assert pool.affinity_hits == hits + 1
        assert [[r0["box"], r1["box"]] for r0, r1 in zip(results, results1)] == refs
    finally:
        await pool.close()


async def test_a_pinned_target_the_split_would_move_hands_its_state_back_then_moves(jpeg_sequence):
    """Durability `checkpoint` between checkpoints: every target's stored blob is older than its
    live tracker, so each is pinned to its worker. The slow target's worker also holds a
    baseline one; that one is asked for its state (`emit_state`) on the next frame, and on the
    frame after, its blob current again, it moves. Boxes stay the pure step()'s."""
    from service.pool import TargetStep

    seq, configs, n = jpeg_sequence, UNEVEN_CONFIGS, 6
    boxes = _uneven_boxes(seq)
    refs = _pure_boxes(seq, boxes, configs, n)
    pool = _two_workers()
    await pool.start()
    try:
        tids, states, results = await _init_targets(pool, "p", seq.frames[0], boxes, configs)
        stored = dict(states)  # what the store holds: the init states (the first checkpoint)
        # as on the frames between two checkpoints: no stored blob is the live tracker's
        current = dict.fromkeys(tids, False)
        got = {t: [r["box"]] for t, r in zip(tids, results)}
        emitted_at, alone_at = {}, None
        for i in range(1, n):
            steps = [
                TargetStep(t, {"op": "update", "emit_state": False}, stored[t], current[t]) for t in tids
            ]
            states, results, _ = await pool.step_frame(seq.frames[i], steps, {}, sid="p", ver=i)
            pool.committed("p", i + 1)
            for t in tids:  # as the session manager keeps them
                current[t] = bool(states[t])
                if states[t]:
                    stored[t] = states[t]
                    emitted_at.setdefault(t, i)
            held = pool.held("p", i + 1)
            if alone_at is None and [t for t in tids if held[t][0] is held["t0"][0]] == ["t0"]:
                alone_at = i
            for t, r in zip(tids, results):
                got[t].append(r["box"])
        assert "t2" in emitted_at and "t0" not in emitted_at, emitted_at
        assert alone_at is not None and alone_at > emitted_at["t2"], (emitted_at, alone_at)
        assert [got[t] for t in tids] == refs
    finally:
        await pool.close()


async def test_a_request_that_cannot_be_sent_leaves_the_worker_and_the_live_tracker(pool, jpeg_sequence):
    """A frame whose request cannot be encoded (an integer past 64 bits) fails before it reaches
    the worker, whether the worker was idle or still learning from the last early answer: the
    worker stays in the pool, and the session's live tracker stays held, so the next frame is
    stepped on it (boxes equal the library's, no blob travels)."""
    from core import Tracker, TrackerConfig
    from service.pool import TargetStep
    from service.step import decode_jpeg

    seq = jpeg_sequence
    library = Tracker(TrackerConfig(preset="full"))
    library.init(decode_jpeg(seq.frames[0]), seq.first_box)
    expected = [library.update(decode_jpeg(frame)).to_dict()["box"] for frame in seq.frames[1:3]]

    with pytest.raises(TypeError):  # idle worker
        await pool.call({"op": "ping", "n": 2**70})
    pid = await pool.ping(wait=False)

    init = {"op": "init", "box": list(seq.first_box), "config": {"preset": "full"}}
    state, _ = await pool.step(None, seq.frames[0], init, session=("u", 0))
    pool.committed("u", 1)
    params = {"op": "update", "emit_state": False}
    _, first, _ = await pool.step_frame(seq.frames[1], [TargetStep("t0", params, state)], {}, sid="u", ver=1)
    pool.committed("u", 2)
    # the worker is learning from frame 1 now: this request would be queued behind it
    with pytest.raises(TypeError):
        await pool.step_frame(
            seq.frames[2], [TargetStep("t0", {**params, "n": 2**70}, state)], {}, sid="u", ver=2
        )
    async with asyncio.timeout(10):
        _, second, _ = await pool.step_frame(
            seq.frames[2], [TargetStep("t0", params, state)], {}, sid="u", ver=2
        )
    assert [first[0]["box"], second[0]["box"]] == expected
    assert pool.affinity_hits == 2  # frames 1 and 2 both stepped the live tracker
    assert pool.restarts == 0 and await pool.ping(wait=False) == pid


async def test_a_frame_refused_by_admission_leaves_the_live_tracker_held(jpeg_sequence):
    """`overloaded` from admission means the frame never reached a worker: the session's live
    tracker must stay held, so the next frame carries on from it instead of the stored blob."""
    from service.pool import TargetStep

    seq = jpeg_sequence
    pool = WorkerPool(
        2, max_inflight=1, max_pixels=10**7, max_tasks_per_child=None, step_timeout_s=30.0, **QUEUE
    )
    await pool.start()
    try:
        init = {"op": "init", "box": list(seq.first_box), "config": {"preset": "baseline"}}
        state, _ = await pool.step(None, seq.frames[0], init, session=("v", 0))
        pool.committed("v", 1)
        held = pool.held("v", 1)
        slow = {"op": "init", "box": list(seq.first_box), "config": {"preset": "baseline"}, "delay_ms": 500}
        busy = asyncio.create_task(pool.step(None, seq.frames[0], slow))
        await asyncio.sleep(0.2)  # the only admission slot is taken
        with pytest.raises(ServiceError) as err:
            await pool.step_frame(
                seq.frames[1], [TargetStep("t0", {"op": "update"}, state)], {}, sid="v", ver=1
            )
        assert err.value.code == "overloaded"
        assert pool.held("v", 1) == held
        await busy
        await pool.step_frame(seq.frames[1], [TargetStep("t0", {"op": "update"}, state)], {}, sid="v", ver=1)
        assert pool.affinity_hits == 1
    finally:
        await pool.close()


async def test_uncommitted_frames_are_remembered_for_a_bounded_number_of_sessions(
    pool, jpeg_sequence, monkeypatch
):
    """A session whose last frame never commits (the store refused it, the session was deleted
    mid-frame) must not stay in the pool's books for the replica's life: beyond HOLDERS_MAX the
    oldest uncommitted frame is forgotten, and committing it later holds nothing."""
    import service.pool

    monkeypatch.setattr(service.pool, "HOLDERS_MAX", 2)
    seq = jpeg_sequence
    init = {"op": "init", "box": list(seq.first_box), "config": {"preset": "baseline"}}
    for sid in ("a", "b", "c"):
        await pool.step(None, seq.frames[0], init, session=(sid, 0))
    for sid in ("b", "c", "a"):  # "a", the oldest, was forgotten before its commit came
        pool.committed(sid, 1)
    assert pool.held("a", 1) == {}
    assert set(pool.held("b", 1)) == {"t0"} and set(pool.held("c", 1)) == {"t0"}


async def test_a_frame_is_admitted_whole_not_one_request_at_a_time(jpeg_sequence):
    """`max_inflight` counts frames: a realtime frame whose targets are split over two idle
    workers takes one admission slot, and is either refused before any of its requests reaches
    a worker or runs whole. Admitted per request, the second request of such a frame was
    refused while the first had already stepped its target's live tracker."""
    from service.pool import TargetStep

    seq = jpeg_sequence
    boxes = [seq.first_box, (100.0, 90.0, 40.0, 40.0)]
    configs = [{"preset": "baseline"}, {"preset": "baseline"}]
    refs = _pure_boxes(seq, boxes, configs, 3)
    pool = WorkerPool(
        2, max_inflight=1, max_pixels=10**7, max_tasks_per_child=None, step_timeout_s=30.0, **QUEUE
    )
    await pool.start()
    try:
        tids, states, results = await _init_targets(pool, "w", seq.frames[0], boxes, configs)
        got = {t: [r["box"]] for t, r in zip(tids, results)}
        steps = [TargetStep(t, {"op": "update"}, states[t]) for t in tids]
        # an idle pool: the frame's two requests run side by side on one slot
        states, results, _ = await pool.step_frame(seq.frames[1], steps, {}, sid="w", ver=1)
        pool.committed("w", 2)
        assert pool.affinity_hits == 2, "both requests went to the workers holding their targets"
        for t, r in zip(tids, results):
            got[t].append(r["box"])
        held = pool.held("w", 2)
        # the only slot taken: the whole frame is refused, and no live tracker was stepped
        slow = {"op": "init", "box": list(seq.first_box), "config": {"preset": "baseline"}, "delay_ms": 500}
        busy = asyncio.create_task(pool.step(None, seq.frames[0], slow))
        await asyncio.sleep(0.2)
        steps = [TargetStep(t, {"op": "update"}, states[t]) for t in tids]
        with pytest.raises(ServiceError) as err:
            await pool.step_frame(seq.frames[2], steps, {}, sid="w", ver=2)
        assert err.value.code == "overloaded"
        assert pool.held("w", 2) == held
        await busy
        states, results, _ = await pool.step_frame(seq.frames[2], steps, {}, sid="w", ver=2)
        for t, r in zip(tids, results):
            got[t].append(r["box"])
        assert [got[t] for t in tids] == refs, "the refused frame left both trackers where they were"
    finally:
        await pool.close()
