"""The bench host: the program beside a real board that serves the bench API (JSON lines, the
emulator's protocol) from the fault and instrument board (docs/bench-host.md)."""
