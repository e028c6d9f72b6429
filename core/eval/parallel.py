"""``--jobs N``: sequences spread over N worker processes, with results identical to one process.

Each worker is ``python -m core.eval.parallel``, a child process that runs every tracker on the
sequences it is handed, exactly as :func:`core.eval.runner.run_all` does in-process (same decoding,
same warm-up, same tracker calls). Parent and worker talk in JSON lines over the worker's stdin
and stdout, never pickle:

* parent -> worker: one job line ``{"specs", "sequences_dir", "manifest", "max_frames", "threads",
  "passes"}``, then one ``{"sequence": NAME}`` line per task; closing stdin ends the worker.
* worker -> parent: ``{"frames": k}`` as frames are tracked (the progress bar), then per task
  ``{"runs": [...]}`` (each tracker's and pass's 1-based boxes, seconds, CPU seconds, stats) or
  ``{"error": ...}``.

A task is one sequence with all its passes (``--perturb``), so each worker decodes a sequence once.

Boxes travel as JSON numbers, which Python writes and reads back bit for bit, and the parent
scores them against its own ground truth, so every number matches ``--jobs 1``. Timings do not:
the workers share the machine's cores, so each tracker's speed depends on what the others run.
"""

from __future__ import annotations

import json
import os
import queue
import subprocess
import sys
import threading
from pathlib import Path
from typing import IO, Any

import numpy as np

from .metrics import evaluate_boxes
from .otb import Sequence
from .runner import SequenceResult, SequenceRun, group_passes
from .specs import TrackerSpec

REPO = Path(__file__).resolve().parents[2]
PROGRESS_EVERY = 20  # frames per progress message: often enough for the bar, few enough lines


def run_to_wire(run: SequenceRun) -> dict[str, Any]:
    return {
        "tracker": run.tracker,
        "sequence": run.sequence,
        "boxes": run.boxes.tolist(),
        "seconds": run.seconds,
        "cpu_seconds": run.cpu_seconds,
        "stats": run.stats,
        "pass": run.pass_index,
    }


def run_from_wire(data: dict[str, Any], sequence: Sequence) -> SequenceRun:
    boxes = np.asarray(data["boxes"], dtype=np.float64).reshape(-1, 4)
    return SequenceRun(
        tracker=str(data["tracker"]),
        sequence=sequence.name,
        boxes=boxes,
        seconds=float(data["seconds"]),
        cpu_seconds=float(data["cpu_seconds"]),
        scores=evaluate_boxes(boxes, sequence.groundtruth),
        stats=dict(data["stats"]),
        pass_index=int(data["pass"]),
    )


class _Worker:
    """One worker process and its two pipes."""

    def __init__(self, job: dict[str, Any]):
        env = dict(os.environ)  # the parent's thread pins (OMP_NUM_THREADS, ...) carry over
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), env.get("PYTHONPATH")) if p)
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "core.eval.parallel"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            env=env,
            cwd=REPO,
        )
        self.send(job)

    def send(self, message: dict[str, Any]) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(json.dumps(message) + "\n")
        self.proc.stdin.flush()

    def receive(self) -> dict[str, Any] | None:
        """The next message, or None when the worker has gone."""
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        return json.loads(line) if line else None

    def close(self) -> int:
        assert self.proc.stdin is not None
        try:
            self.proc.stdin.close()
        except BrokenPipeError:
            pass
        return self.proc.wait()


def run_parallel(
    specs: list[TrackerSpec],
    sequences: list[Sequence],
    *,
    jobs: int,
    threads: int,
    sequences_dir: str | Path,
    manifest: str | Path | None,
    max_frames: int | None,
    progress=None,
    passes: int = 1,
) -> dict[str, list[SequenceResult]]:
    """What :func:`core.eval.runner.run_all` returns, computed by ``jobs`` worker processes.

    The longest sequences are handed out first, so the workers finish at about the same time. The
    first error (a tracker crash, a worker that died) stops new tasks and is raised as RuntimeError
    once the running ones are done.
    """
    job = {
        "specs": [spec.to_json() for spec in specs],
        "sequences_dir": str(sequences_dir),
        "manifest": str(manifest) if manifest else None,
        "max_frames": max_frames,
        "threads": threads,
        "passes": passes,
    }
    by_name = {sequence.name: sequence for sequence in sequences}
    tasks: queue.SimpleQueue[str] = queue.SimpleQueue()
    for sequence in sorted(sequences, key=len, reverse=True):
        tasks.put(sequence.name)
    done: dict[str, list[SequenceRun]] = {}
    errors: list[str] = []
    lock = threading.Lock()

    def serve(worker: _Worker) -> None:
        try:
            while not errors:
                try:
                    name = tasks.get_nowait()
                except queue.Empty:
                    return
                worker.send({"sequence": name})
                while True:
                    message = worker.receive()
                    if message is None:
                        with lock:
                            errors.append(f"a worker process died while running {name}")
                        return
                    if "frames" in message:
                        if progress is not None:
                            with lock:
                                progress.update(message["frames"])
                    elif "runs" in message:
                        runs = [run_from_wire(r, by_name[name]) for r in message["runs"]]
                        with lock:
                            done[name] = runs
                            if progress is not None:
                                progress.set_description(
                                    f"{len(done)}/{len(by_name)} sequences, {jobs} workers"
                                )
                        break
                    else:
                        with lock:
                            errors.append(str(message.get("error", message)))
                        return
        except Exception as exc:  # a garbled reply or a broken pipe: stop, saying so
            with lock:
                errors.append(f"talking to a worker process failed: {type(exc).__name__}: {exc}")
        finally:
            worker.close()

    workers = [_Worker(job) for _ in range(min(jobs, len(sequences)))]
    pool = [threading.Thread(target=serve, args=(worker,), daemon=True) for worker in workers]
    for thread in pool:
        thread.start()
    for thread in pool:
        thread.join()
    if errors:
        raise RuntimeError(errors[0])
    # the order run_all gives: sequences as listed, per tracker
    return group_passes(specs, sequences, (run for sequence in sequences for run in done[sequence.name]))


# ---------------------------------------------------------------- the worker process


def _worker_main(commands: IO[str], replies: IO[str]) -> int:
    import cv2

    from . import otb
    from .runner import run_sequence

    def reply(message: dict[str, Any]) -> None:
        replies.write(json.dumps(message) + "\n")
        replies.flush()

    job = json.loads(commands.readline())
    cv2.setNumThreads(int(job["threads"]))
    specs = [TrackerSpec.from_json(data) for data in job["specs"]]
    manifest = otb.load_manifest(job["manifest"])
    warmed: set[str] = set()
    for line in commands:
        name = json.loads(line)["sequence"]
        pending = 0

        def count_frame() -> None:
            nonlocal pending
            pending += 1
            if pending >= PROGRESS_EVERY:
                reply({"frames": pending})
                pending = 0

        try:
            sequence = otb.load_sequence(
                job["sequences_dir"], name, manifest.get(name), max_frames=job["max_frames"]
            )
            frames = otb.decode_frames(sequence)
            runs = run_sequence(specs, sequence, frames, warmed, count_frame, passes=int(job["passes"]))
            del frames
        except Exception as exc:  # run_sequence names the tracker; anything else is the data's
            reply({"error": str(exc) if isinstance(exc, RuntimeError) else f"{name}: {exc}"})
            return 1
        if pending:
            reply({"frames": pending})
        reply({"runs": [run_to_wire(run) for run in runs]})
    return 0


if __name__ == "__main__":
    # The replies get their own copy of stdout; fd 1 itself then points at stderr, so whatever a
    # library prints can never corrupt the protocol.
    replies = os.fdopen(os.dup(1), "w")
    os.dup2(2, 1)
    sys.exit(_worker_main(sys.stdin, replies))
