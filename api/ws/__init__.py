"""WebSocket streaming: `/v1/sessions/{id}/stream` (an existing session) and `/v1/stream` (a
session created in-band by the first message). The wire format is in docs/api.md.

- `routes`: the two endpoints: authenticate, accept, read `mode`, say hello, run the stream.
- `auth`: the three ways a WebSocket client authenticates (a header, the `bearer.<key>`
  subprotocol, or a first `auth` message).
- `pipeline`: one connection's receiver, processor and sender tasks and the inboxes between them.
- `messages`: the messages and close codes the server sends.
- `transport`: closing a connection, and dropping the TCP connection of a client that stopped
  reading (a workaround that reaches into uvicorn, kept in that one module).
"""
