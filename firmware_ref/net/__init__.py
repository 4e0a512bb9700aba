"""The robot's network control channels: DTLS 1.2 PSK server, plaintext UDP, telemetry.

Sans-I/O throughout: callers own sockets and time; nothing here knows the bench or the rig.
"""
