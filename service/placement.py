"""Which worker steps which of a frame's targets.

A session's targets are tracked in parallel, one request per worker, and the frame is done when
the slowest request is. The targets do not cost the same (a target being re-detected costs two
or three times another), so splitting them by count leaves one worker waiting for the other:
8 targets of `full` measured at +15 % over a perfect split of their cost. They are placed by
their last measured update time instead.

A worker that holds a target's live tracker steps it without its state blob travelling, and for a
`checkpoint` session whose stored blob is older than that tracker it must (the live tracker is
the only up-to-date copy: the target is pinned there). So every target stays where it is unless
moving it to another worker makes the frame shorter by more than the move costs; targets nobody
holds (new ones, or those of a worker that is gone) go, longest first, to the least loaded worker.
"""

from __future__ import annotations

from collections.abc import Hashable, Mapping, Sequence
from typing import Protocol, TypeVar

# What a target costs on the frame it moves to a worker that does not hold it: its blob over the
# socket, `Tracker.from_state` there and the state it then hands back (`full` at 640x480:
# about 2-3 ms of a 14 ms update). Counted in the move's load, so a move must pay for itself.
MOVE_COST_MS = 3.0
# A move is made only when it shortens the frame by more than this, so that update times that
# jitter by a millisecond do not send targets back and forth.
MIN_GAIN_MS = 1.0


class HasTid(Protocol):
    @property
    def tid(self) -> str: ...


T = TypeVar("T", bound=HasTid)
W = TypeVar("W", bound=Hashable)


def place(
    targets: Sequence[T],
    workers: Sequence[W],
    *,
    cost: Mapping[str, float],
    home: Mapping[str, W],
    pinned: frozenset[str] | set[str] = frozenset(),
) -> list[tuple[W, list[T]]]:
    """Split `targets` over `workers` -> [(worker, its targets)] for the workers that got any.

    `cost`: tid -> the target's expected update time (ms); a target without one costs the mean of
    the others. `home`: tid -> the worker holding its live tracker. `pinned`: targets that must
    stay at home (their home must be in `workers`). The result is deterministic for given
    inputs (ties go to the earlier worker, targets keep their input order within a worker)."""
    if not workers:
        raise ValueError("place() needs at least one worker")
    known = [cost[t.tid] for t in targets if t.tid in cost]
    default = sum(known) / len(known) if known else 1.0
    slots: dict[W, list[T]] = {w: [] for w in workers}

    def load_of(t: T, worker: W) -> float:
        moved = t.tid in home and home[t.tid] != worker
        return cost.get(t.tid, default) + (MOVE_COST_MS if moved else 0.0)

    def load(worker: W) -> float:
        return sum(load_of(t, worker) for t in slots[worker])

    loose = []
    for t in targets:
        if t.tid in home and home[t.tid] in slots:
            slots[home[t.tid]].append(t)
        elif t.tid in pinned:
            raise ValueError(f"pinned target {t.tid} has no home among the workers")
        else:
            loose.append(t)
    for t in sorted(loose, key=lambda t: -cost.get(t.tid, default)):  # longest first (LPT)
        best = min(workers, key=lambda w: (load(w) + load_of(t, w), len(slots[w])))
        slots[best].append(t)

    # Then move single targets off the slowest worker while that shortens the frame. Each move
    # lowers the longest load or stops, so this ends; it is bounded anyway.
    for _ in range(len(targets)):
        loads = {w: load(w) for w in workers}
        top = max(workers, key=lambda w: loads[w])
        span = loads[top]
        best_move, best_span = None, span - MIN_GAIN_MS
        for t in slots[top]:
            if t.tid in pinned:
                continue
            for w in workers:
                if w == top:
                    continue
                rest = max((loads[o] for o in workers if o not in (top, w)), default=0.0)
                new_span = max(span - load_of(t, top), loads[w] + load_of(t, w), rest)
                if new_span < best_span:
                    best_move, best_span = (t, w), new_span
        if best_move is None:
            break
        t, w = best_move
        slots[top].remove(t)
        slots[w].append(t)
    order = {t.tid: i for i, t in enumerate(targets)}
    return [(w, sorted(ts, key=lambda t: order[t.tid])) for w, ts in slots.items() if ts]
