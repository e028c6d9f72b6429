"""Our tracker (``core.Tracker``) built from a ``TrackerConfig`` JSON object, for the harness.

``core`` is imported lazily: the harness must run the OpenCV peers even while the tracker core
is missing or broken, and say clearly why one of our trackers cannot run.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from core import Tracker


class TrackerUnavailableError(RuntimeError):
    """Our tracker cannot be built: core not importable, a config it rejects, or a missing model."""


def _import_core():
    try:
        from core import Tracker, TrackerConfig
    except Exception as exc:  # ImportError, or any error raised while core initialises
        raise TrackerUnavailableError(
            "our trackers need `from core import Tracker, TrackerConfig`, which failed: "
            f"{type(exc).__name__}: {exc}. Peers (--peer cv-CSRT --peer cv-KCF) still run."
        ) from exc
    return Tracker, TrackerConfig


def check_config(config: dict[str, Any]) -> None:
    """Build the config and one tracker from it now, so a bad field or a missing model fails
    before any frame is decoded (``core.Tracker`` opens a deep backbone when it is built)."""
    from pydantic import ValidationError

    Tracker, TrackerConfig = _import_core()
    try:
        validated = TrackerConfig(**config)
    except ValidationError as exc:
        raise TrackerUnavailableError(f"rejected by TrackerConfig: {_problems(exc)}") from exc
    except Exception as exc:  # the config's own checks outside pydantic
        raise TrackerUnavailableError(f"rejected by TrackerConfig: {exc}") from exc
    try:
        Tracker(validated)
    except Exception as exc:  # core.deep.ModelFileError and the like
        raise TrackerUnavailableError(f"{type(exc).__name__}: {exc}") from exc


def _problems(exc) -> str:
    """pydantic's errors on one line, without its links. An unknown preset leaves every field
    without a default ("Field required"); those follow from the preset error, so they are dropped."""
    errors = exc.errors()
    if any(e["type"] != "missing" for e in errors):
        errors = [e for e in errors if e["type"] != "missing"]
    parts = []
    for error in errors:
        where = ".".join(str(part) for part in error["loc"])
        if not where:
            parts.append(error["msg"])
        elif error["type"] == "missing":
            parts.append(f"{where}: {error['msg']}")
        else:
            parts.append(f"{where}: {error['msg']} (got {error['input']!r})")
    return "; ".join(parts)


def effective_config(config: dict[str, Any]) -> dict[str, Any]:
    """Every field of the config the tracker really runs with (the preset's defaults filled in)."""
    _, TrackerConfig = _import_core()
    return TrackerConfig(**config).model_dump(mode="json")


def build_tracker(config: dict[str, Any]) -> Tracker:
    """``core.Tracker(TrackerConfig(**config))``: it implements ``SingleObjectTracker`` itself."""
    tracker_class, config_class = _import_core()
    return tracker_class(config_class(**config))
