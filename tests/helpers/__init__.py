"""What the test modules share, so that no test module imports another's private helpers.

- `processes`: `python -m api` as a child process (`ServiceProcess`, `Replica`), a private
  `redis-server` (`RedisServer`), free ports, process memory.
- `rest`: one `create` / `create_sid` / `frame` / `info` helper for the REST calls, and
  `assert_problem` for problem+json answers; a Prometheus text parser.
- `ws`: WebSocket URLs and binary frame messages, and `RawWebSocket`, a client that never reads.
- `data`: where the shared OTB sequences are, and real frames re-encoded as JPEG.
- `reference`: what a library user gets from `core.Tracker` on the same JPEGs (the results the
  service must equal).
- `synthetic`: generated clips with their true boxes (a moving object, occluders, jumps), IoU.
- `fuzz`: the fuzz suites' base JPEG, its live session and the mutated-JPEG strategy.

The fixtures built on these live in `tests/conftest.py`.
"""
