"""Which trackers a command runs: our presets and config variants, and the OpenCV peers.

``--preset P`` is our tracker built from ``TrackerConfig(preset=P)``; ``--variant NAME=JSON`` is our
tracker built from ``TrackerConfig(**JSON)``, its results filed under NAME; ``--peer`` is an OpenCV
tracker. Every spec is checked here, before any frame is decoded, so a typo costs nothing.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from core.interface import SingleObjectTracker

OURS = "ours"
PEER = "peer"
# A tracker name becomes a folder (<out>/<name>/) and a DIR:TRACKER selector, so it stays plain.
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._+-]*")


class SpecError(ValueError):
    """A --preset / --variant / --peer that cannot run; the message says why."""


@dataclass(frozen=True)
class TrackerSpec:
    """One tracker to run. ``config`` is the JSON object given to ``TrackerConfig`` (ours only)."""

    kind: str  # OURS or PEER
    name: str  # names its results: <out>/<name>/<sequence>.txt and report.json's trackers[name]
    config: dict[str, Any] = field(default_factory=dict)
    # ours only: (N, K) = fail over every N-th frame from a checkpoint kept every K frames
    # (:mod:`core.eval.failover`, run --failover-every N --checkpoint-frames K)
    failover: tuple[int, int] | None = None

    def build(self) -> SingleObjectTracker:
        """A fresh tracker: ``core.Tracker`` for ours (wrapped in :class:`CheckpointFailover`
        when ``failover`` is set), an :class:`OpenCVPeer` for a peer."""
        if self.kind == OURS:
            from .ours import build_tracker

            if self.failover is not None:
                from .failover import CheckpointFailover

                return CheckpointFailover(build_tracker(self.config), *self.failover)
            return build_tracker(self.config)
        if self.kind == PEER:
            from .peers import OpenCVPeer

            return OpenCVPeer(self.name)
        raise ValueError(f"unknown tracker kind {self.kind!r}")

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"kind": self.kind, "name": self.name, "config": self.config}
        if self.failover is not None:
            out["failover"] = {"every": self.failover[0], "checkpoint_frames": self.failover[1]}
        return out

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> TrackerSpec:
        failover = data.get("failover")
        return cls(
            kind=str(data["kind"]),
            name=str(data["name"]),
            config=dict(data["config"]),
            failover=(int(failover["every"]), int(failover["checkpoint_frames"])) if failover else None,
        )

    def describe(self) -> dict[str, Any]:
        """What report.json records about this tracker: its kind and its effective config."""
        if self.kind == OURS:
            from .ours import effective_config

            out = {"kind": OURS, "requested": self.config, "config": effective_config(self.config)}
            if self.failover is not None:
                out["failover"] = self.to_json()["failover"]
            return out
        import cv2

        return {"kind": PEER, "config": {"opencv": cv2.__version__, "parameters": "OpenCV defaults"}}


def parse_variant(text: str) -> tuple[str, dict[str, Any]]:
    """``NAME=JSON`` -> (NAME, the JSON object); a clear SpecError for anything else."""
    name, sep, payload = text.partition("=")
    name = name.strip()
    if not sep or not name:
        raise SpecError(
            f'--variant {text!r}: expected NAME=JSON, e.g. full-k0=\'{{"preset":"full","kappa":0}}\''
        )
    if not _NAME.fullmatch(name):
        raise SpecError(f"--variant {name!r}: a name is letters, digits and . _ + - (it names a folder)")
    try:
        config = json.loads(payload)
    except json.JSONDecodeError as exc:
        raise SpecError(
            f"--variant {name}: not valid JSON ({exc.msg} at character {exc.pos}): {payload!r}"
        ) from None
    if not isinstance(config, dict):
        raise SpecError(
            f"--variant {name}: the JSON must be an object of TrackerConfig fields, got {payload!r}"
        )
    return name, config


def specs_from_args(presets: list[str], variants: list[str], peers: list[str]) -> list[TrackerSpec]:
    """Every requested tracker, checked (configs validated, models opened), names unique."""
    from .ours import TrackerUnavailableError, check_config
    from .peers import PEER_FACTORIES

    specs = [TrackerSpec(OURS, preset, {"preset": preset}) for preset in dict.fromkeys(presets)]
    specs += [TrackerSpec(OURS, *parse_variant(text)) for text in variants]
    for spec in specs:
        option = f"--preset {spec.name}" if spec.config == {"preset": spec.name} else f"--variant {spec.name}"
        try:
            check_config(spec.config)
        except TrackerUnavailableError as exc:
            raise SpecError(f"{option}: {exc}") from None
    for peer in dict.fromkeys(peers):
        if peer not in PEER_FACTORIES:
            raise SpecError(f"unknown --peer {peer!r}; known: {', '.join(PEER_FACTORIES)}")
        specs.append(TrackerSpec(PEER, peer))
    names = [spec.name for spec in specs]
    repeated = sorted({name for name in names if names.count(name) > 1})
    if repeated:
        raise SpecError(f"tracker names collide: {', '.join(repeated)} (each result needs its own name)")
    return specs
