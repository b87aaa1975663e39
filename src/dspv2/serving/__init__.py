"""Serving: a websocket + msgpack policy server and a light robot-side client (no torch)."""
