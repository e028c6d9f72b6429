"""Service settings from the environment (prefix TRACKER_), e.g. TRACKER_REDIS_URL.

This is the one place each limit is defined, with its default; `create_app` passes the values
down to the store, the worker pool and the session manager, which have no defaults of their own
for them. (Test-only fault injection is not a setting: `api.faults`.)"""

from __future__ import annotations

from typing import TYPE_CHECKING, Literal

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

if TYPE_CHECKING:
    from service.sessions import SessionLimits

MiB = 1024 * 1024


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="TRACKER_", extra="ignore")

    # state store: empty = embedded in-process memory store (one machine, one process)
    redis_url: str = ""
    redis_prefix: str = "trk"
    redis_timeout_s: float = Field(2.0, gt=0)

    # worker pool
    pool_size: int = Field(2, ge=1, le=64)
    max_inflight: int = Field(0, ge=0, description="frames submitted at once; 0 = 2 x pool_size")
    max_tasks_per_child: int = Field(0, ge=0, description="recycle workers after N frames; 0 = never")
    step_timeout_s: float = Field(30.0, gt=0)
    # admission queue for REST, creates and lossless work when every slot is busy (FIFO);
    # realtime WebSocket frames never wait. 0 entries = refuse at once, as realtime frames are.
    admission_queue: int = Field(64, ge=0, description="requests waiting for a worker slot at most")
    admission_wait_s: float = Field(2.0, ge=0, description="longest wait for a slot before 503")

    # sessions
    max_sessions: int = Field(64, ge=1)
    max_targets_per_session: int = Field(16, ge=1, le=256)
    session_ttl_s: float = Field(300.0, gt=0)
    tombstone_grace_s: float = Field(3600.0, ge=0)
    lease_ms: int = Field(5000, ge=10)
    lease_wait_ms: int = Field(1000, ge=0)
    # durability (docs/api.md "Durability"): a `checkpoint` session commits a small record per
    # frame and its full tracker state every K frames or T ms, on drain and on shutdown.
    # Sessions created over the WebSocket default to `stream_durability`, REST ones to
    # every_frame; a create may choose either.
    stream_durability: Literal["every_frame", "checkpoint"] = "checkpoint"
    checkpoint_frames: int = Field(30, ge=1, description="K: frames between full-state commits")
    checkpoint_ms: int = Field(1000, ge=1, description="T: ms between full-state commits")

    # fair sharing between API keys (no effect with auth off): 0 = no limit (api/quota.py)
    key_max_sessions: int = Field(0, ge=0, description="live sessions per API key, over all replicas")
    key_frame_rate: float = Field(0.0, ge=0, description="frames/s per API key, on each replica")
    key_frame_burst: int = Field(0, ge=0, description="frames a key may send at once; 0 = 1 s of rate")

    # limits
    max_image_bytes: int = Field(4 * MiB, ge=1024)
    max_pixels: int = Field(3840 * 2160, ge=64)
    max_batch_frames: int = Field(64, ge=1)
    ws_max_message_bytes: int = Field(4 * MiB + 64 * 1024, ge=1024)
    ws_ping_interval_s: float = Field(20.0, gt=0)
    ws_send_timeout_s: float = Field(10.0, gt=0)
    ws_outbound_queue: int = Field(8, ge=2)
    ws_init_timeout_s: float = Field(10.0, gt=0)

    # auth: comma-separated API keys; empty = auth off (embedded single-machine mode only)
    api_keys: str = ""

    @property
    def api_key_list(self) -> list[str]:
        return [k.strip() for k in self.api_keys.split(",") if k.strip()]

    @property
    def effective_max_inflight(self) -> int:
        return self.max_inflight or 2 * self.pool_size

    def session_limits(self) -> SessionLimits:
        # Imported here: the session manager loads the tracker, and `python -m api` reads the
        # settings before that to launch the workers early.
        from service.sessions import SessionLimits

        return SessionLimits(
            max_sessions=self.max_sessions,
            max_targets_per_session=self.max_targets_per_session,
            session_ttl_s=self.session_ttl_s,
            max_image_bytes=self.max_image_bytes,
            max_pixels=self.max_pixels,
            lease_ms=self.lease_ms,
            lease_wait_ms=self.lease_wait_ms,
            key_max_sessions=self.key_max_sessions,
            stream_durability=self.stream_durability,
            checkpoint_frames=self.checkpoint_frames,
            checkpoint_ms=self.checkpoint_ms,
        )

    def public_limits(self) -> dict:
        return {
            "max_image_bytes": self.max_image_bytes,
            "max_pixels": self.max_pixels,
            "ws_max_message_bytes": self.ws_max_message_bytes,
            "max_batch_frames": self.max_batch_frames,
            "max_sessions": self.max_sessions,
            "max_targets_per_session": self.max_targets_per_session,
            "session_ttl_s": self.session_ttl_s,
            "admission_queue": self.admission_queue,
            "admission_wait_s": self.admission_wait_s,
            "key_max_sessions": self.key_max_sessions,
            "key_frame_rate": self.key_frame_rate,
            "stream_durability": self.stream_durability,
            "checkpoint_frames": self.checkpoint_frames,
            "checkpoint_ms": self.checkpoint_ms,
        }
