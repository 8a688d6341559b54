"""Wire formats every side imports (numpy + msgpack only): the openpi msgpack-numpy codec and JSON-safe conversion."""
