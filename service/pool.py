"""A bounded pool of worker processes running `service.step.step`.

Admission control: at most `max_inflight` frames are submitted at once (running + waiting in the
executor's queue). A caller that cannot wait (REST, realtime WebSocket) gets 503 `overloaded` at
once; a lossless stream waits for a slot (it has stopped reading its socket meanwhile, so the
wait is bounded by the number of connections, not by frames). A worker that dies takes the
executor down (BrokenProcessPool): the pool is rebuilt and the frames in flight answer 503.
"""
from __future__ import annotations

import asyncio
import logging
import multiprocessing
import os
import time
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool

from service import step as step_module
from service.errors import ServiceError

log = logging.getLogger(__name__)

# Inherited by spawned workers: one thread per numeric library, so processes x threads <= cores.
_WORKER_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
               "NUMBA_NUM_THREADS": "1"}


class WorkerPool:
    def __init__(self, size: int, *, max_inflight: int | None = None, max_pixels: int,
                 max_tasks_per_child: int | None = None, step_timeout_s: float = 30.0):
        self.size = size
        self.max_inflight = max_inflight or 2 * size
        self.max_pixels = max_pixels
        self.max_tasks_per_child = max_tasks_per_child
        self.step_timeout_s = step_timeout_s
        self._slots = asyncio.Semaphore(self.max_inflight)
        self._executor: ProcessPoolExecutor | None = None
        self._generation = 0
        self._rebuild_lock = asyncio.Lock()
        self.inflight = 0
        self.restarts = 0
        self._rebuilding: asyncio.Task | None = None  # held so the task is not collected

    @property
    def alive(self) -> bool:
        return self._executor is not None

    def _new_executor(self) -> ProcessPoolExecutor:
        os.environ.update(_WORKER_ENV)
        os.environ["OPENCV_IO_MAX_IMAGE_PIXELS"] = str(self.max_pixels)
        return ProcessPoolExecutor(
            max_workers=self.size, mp_context=multiprocessing.get_context("spawn"),
            initializer=step_module.warm_worker, initargs=(self.max_pixels,),
            max_tasks_per_child=self.max_tasks_per_child)

    async def start(self) -> None:
        """Start every worker and wait until each has imported and warmed the tracker."""
        self._executor = self._new_executor()
        loop = asyncio.get_running_loop()
        pids = await asyncio.gather(*(loop.run_in_executor(self._executor, step_module.worker_pid)
                                      for _ in range(self.size)))
        log.info("worker pool up: %d processes %s", self.size, sorted(set(pids)))

    async def close(self) -> None:
        if self._executor is not None:
            executor, self._executor = self._executor, None
            await asyncio.get_running_loop().run_in_executor(
                None, lambda: executor.shutdown(wait=True, cancel_futures=True))

    async def _rebuild(self, generation: int) -> None:
        async with self._rebuild_lock:
            if generation != self._generation:
                return  # someone else already rebuilt it
            self._generation += 1
            self.restarts += 1
            broken, self._executor = self._executor, None
            if broken is not None:
                broken.shutdown(wait=False, cancel_futures=True)
            log.warning("worker pool broken; rebuilding (restart %d)", self.restarts)
            await self.start()

    async def run(self, fn, *args, wait: bool = False):
        """Run fn(*args) in a worker. wait=False: 503 overloaded when every slot is taken."""
        if self._executor is None:
            raise ServiceError("overloaded", "worker pool is restarting", retry_after_s=1)
        if not wait and self._slots.locked():
            raise ServiceError("overloaded", f"all {self.max_inflight} worker slots are busy",
                               retry_after_s=1)
        await self._slots.acquire()
        self.inflight += 1
        generation = self._generation
        try:
            executor = self._executor
            if executor is None:
                raise ServiceError("overloaded", "worker pool is restarting", retry_after_s=1)
            future = asyncio.get_running_loop().run_in_executor(executor, fn, *args)
            return await asyncio.wait_for(future, self.step_timeout_s)
        except BrokenProcessPool:
            self._rebuilding = asyncio.get_running_loop().create_task(self._rebuild(generation))
            raise ServiceError("overloaded", "a worker process died; the pool is being rebuilt",
                               retry_after_s=1) from None
        except asyncio.TimeoutError:
            raise ServiceError("overloaded", f"frame took longer than {self.step_timeout_s} s",
                               retry_after_s=1) from None
        finally:
            self.inflight -= 1
            self._slots.release()

    async def step(self, state: bytes | None, jpeg: bytes, params: dict, *, wait: bool = False):
        params = {**params, "submitted": time.perf_counter()}
        return await self.run(step_module.step, state, jpeg, params, wait=wait)
