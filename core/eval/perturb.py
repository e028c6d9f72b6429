"""``run --perturb N``: each sequence tracked N times, from slightly shifted first boxes.

Whether a correlation filter keeps a fragile target is chaotic: a one-pixel change of the first
box can flip it, and with a few dozen sequences one such flip moves the mean by points. Pass k
starts from the first ground-truth box shifted by ``OFFSETS[k]`` pixels (x, y), width and height
unchanged; every pass is scored against the true ground truth, and a sequence's scores are the
mean of its passes' curves. Pass 0 is the unshifted start, so ``--perturb 1`` is the plain
one-pass evaluation.

Result files: pass 0 keeps the OTB name ``<tracker>/<sequence>.txt``; pass k >= 1 is
``<tracker>/<sequence>.pass<k>.txt``. This module imports nothing heavy: the command line uses it
before the thread pools are pinned.
"""

from __future__ import annotations

# (dx, dy) in pixels, in the order the passes use them: the unshifted start, the four diagonal
# one-pixel neighbours, then the four two-pixel steps along the axes. Never reorder: a run with
# N passes uses the first N, and compare pairs two runs only when those agree.
OFFSETS: tuple[tuple[int, int], ...] = (
    (0, 0),
    (1, 1),
    (-1, -1),
    (1, -1),
    (-1, 1),
    (2, 0),
    (0, 2),
    (-2, 0),
    (0, -2),
)
MAX_PASSES = len(OFFSETS)


def offsets(passes: int) -> list[tuple[int, int]]:
    """The offsets of a run with ``passes`` passes (ValueError outside 1..MAX_PASSES)."""
    if not 1 <= passes <= MAX_PASSES:
        raise ValueError(f"the number of passes must be 1 to {MAX_PASSES}, got {passes}")
    return list(OFFSETS[:passes])


def shifted(box: tuple[float, float, float, float], pass_index: int) -> tuple[float, float, float, float]:
    """The start box of pass ``pass_index``: ``box`` moved by its offset, size unchanged."""
    dx, dy = OFFSETS[pass_index]
    x, y, w, h = box
    return x + dx, y + dy, w, h


def result_name(sequence: str, pass_index: int) -> str:
    """The result file of one pass, inside ``<out>/<tracker>/``."""
    return f"{sequence}.txt" if pass_index == 0 else f"{sequence}.pass{pass_index}.txt"


def format_offsets(chosen: list[tuple[int, int]] | list[list[int]]) -> str:
    """``(0, 0), (+1, +1), (−1, −1)`` for the summaries."""

    def signed(value: int) -> str:
        return "0" if value == 0 else f"{value:+d}".replace("-", "−")

    return ", ".join(f"({signed(dx)}, {signed(dy)})" for dx, dy in chosen)
