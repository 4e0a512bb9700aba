"""Link drivers from the rig to a robot or its emulator: DTLS and plaintext control, telemetry.

Each link owns its socket and offers a synchronous API with timeouts; none knows the firmware.
"""
