"""Serving: openpi's websocket + msgpack policy protocol (server, client) for ACoT checkpoints."""
