"""Serving a policy to a robot: wire format (msgpack-numpy, openpi-compatible), websocket server,
client and action-chunk broker. See `robot_dift.serve.server` for the protocol."""
