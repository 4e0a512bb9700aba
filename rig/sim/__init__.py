"""The emulator's simulated hardware: chips, relay, motors, button, sensors, flash, world.

Models behave like the parts on the real board at their pins and registers; they know nothing
of the firmware's internals.
"""
