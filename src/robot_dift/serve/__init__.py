"""Serving a policy to a robot: wire format (msgpack-numpy, openpi-compatible, structural limits),
request checks, per-connection episodes, the batching policy thread, the websocket server, client
and action-chunk broker. docs/serving.md has the protocol and every limit."""
