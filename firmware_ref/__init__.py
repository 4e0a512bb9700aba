"""Reference port of the ESP32-S3 robot firmware's logic, in Python.

Pure logic over the small HAL in :mod:`firmware_ref.hal`; it knows nothing of the
bench, the emulator or the operating system's clock.
"""

__version__ = "0.1.0"
