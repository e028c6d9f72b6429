"""`python -m api --host H --port P`: one uvicorn worker (scale with replicas, not workers)."""

from __future__ import annotations

import argparse
import logging


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m api", description=__doc__)
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=8000)
    parser.add_argument("--log-level", default="info")
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    from api.settings import Settings
    from service.pool import launch_worker

    # The workers first: each spends seconds importing and warming the tracker, and they can do
    # that while this process imports the app (which loads the tracker too), not after it.
    settings = Settings()
    launched = [launch_worker(settings.max_pixels) for _ in range(settings.pool_size)]

    import uvicorn

    from api.app import create_app

    uvicorn.run(
        create_app(settings, launched_workers=launched),
        host=args.host,
        port=args.port,
        workers=1,
        log_level=args.log_level,
        ws_max_size=settings.ws_max_message_bytes,
        ws_per_message_deflate=False,  # JPEG is already compressed; deflate only burns CPU
        ws_ping_interval=settings.ws_ping_interval_s,
        ws_ping_timeout=settings.ws_ping_interval_s,
        timeout_graceful_shutdown=20,
    )


if __name__ == "__main__":
    main()
