"""Transport: the versioned WebSocket + msgpack protocol, its server and its client."""
