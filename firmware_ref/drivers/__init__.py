"""Drivers for the board's chips and peripherals, written against the HAL only.

They know registers, pins and units; they know nothing of safety policy, the bench or the
emulator (a failed bus transfer is raised as ``OSError`` for the caller to judge).
"""
