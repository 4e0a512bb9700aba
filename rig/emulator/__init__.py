"""The loopback emulator: the reference firmware on simulated hardware, reachable like a board.

It wires firmware_ref and rig.sim to real ptys and sockets; the protocol logic it serves
lives elsewhere (rig.rom, firmware_ref.net, firmware_ref.xrce).
"""
