"""How much of a session's tracker state each frame commits: `every_frame` or `checkpoint`.

every_frame  Every commit carries each stepped target's full state (about 0.4 MB for `full`).
             Any replica resumes any frame exactly.
checkpoint   A frame stepped on the live tracker the worker already holds commits only the small
             record (seq, last result, counters); the full state goes with the commit every K
             frames or T ms, on a frame that adds or re-initialises a target, when an idle
             session's state is flushed, and at drain and shutdown. A tracker that had to be
             restored from the store (its worker is gone) starts from the last checkpoint,
             re-centred on the last committed box (`Tracker.recenter`); that frame's result
             carries `resumed_from_seq`, and its state becomes the new checkpoint.

The checkpoint bookkeeping lives in the session's meta (`meta["checkpoint"]`): the seq each
target's stored blob belongs to, and the processed-frame count and wall time of the last
scheduled checkpoint. It is written only with a checkpoint, so the per-frame record stays small.
"""

from __future__ import annotations

from dataclasses import dataclass

from service.errors import ServiceError

EVERY_FRAME = "every_frame"
CHECKPOINT = "checkpoint"
MODES = (EVERY_FRAME, CHECKPOINT)


def choose_mode(durability, config: dict | None, default: str) -> tuple[str, dict | None]:
    """The session's mode from a create: the `durability` field, or the same key inside
    `config` (where a client may put it with the rest of the session's settings), or `default`.
    Returns (mode, the tracker config without that key)."""
    if isinstance(config, dict) and "durability" in config:
        config = dict(config)
        inner = config.pop("durability")
        if durability is not None and durability != inner:
            raise ServiceError("invalid_config", "durability is given twice, with different values")
        durability = inner
    if durability is None or durability == "":
        return default, config
    if durability not in MODES:
        raise ServiceError("invalid_config", f"durability must be one of {', '.join(MODES)}")
    return durability, config


@dataclass(frozen=True)
class CheckpointPolicy:
    """K (`frames`) and T (`ms`): a scheduled checkpoint is due when either has passed since the
    last one."""

    frames: int
    ms: int

    @staticmethod
    def initial(tids, seq: int, now_ms: int) -> dict:
        """The bookkeeping of a session just created (its init states are stored)."""
        return {"seqs": dict.fromkeys(tids, seq), "processed": 1, "at_ms": now_ms}

    def due(self, ckpt: dict, processed_after: int, now_ms: int) -> bool:
        return processed_after - ckpt["processed"] >= self.frames or now_ms - ckpt["at_ms"] >= self.ms

    @staticmethod
    def update_params(ckpt: dict, tid: str, last_seq: int, last_box, *, emit: bool) -> dict:
        """A target's update params: its state emitted or not, and the box to re-centre on if
        its stored blob is older than the last applied frame and the live tracker is gone."""
        params: dict = {"op": "update", "emit_state": emit}
        if ckpt["seqs"].get(tid) != last_seq and last_box is not None:
            params["recenter"] = last_box
        return params

    @staticmethod
    def after(ckpt: dict, emitted, seq: int, *, scheduled: bool, processed: int, now_ms: int) -> dict:
        """The bookkeeping once the targets in `emitted` had their state stored at `seq`."""
        out = {**ckpt, "seqs": {**ckpt["seqs"], **dict.fromkeys(emitted, seq)}}
        if scheduled:
            out["processed"], out["at_ms"] = processed, now_ms
        return out

    @staticmethod
    def stale(ckpt: dict, tids, seq: int) -> list[str]:
        """The targets whose stored state is older than `seq`."""
        return [tid for tid in tids if ckpt["seqs"].get(tid) != seq]


def last_boxes(last: dict | None) -> dict[str, list[float]]:
    """{target id: [x, y, w, h]} of a stored result."""
    out = {}
    for entry in (last or {}).get("targets", []):
        box = entry.get("box")
        if isinstance(box, dict):
            out[entry["target_id"]] = [box["x"], box["y"], box["w"], box["h"]]
    return out
