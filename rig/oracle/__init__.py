"""The reference model as an oracle: a shadow of the firmware port on the simulated board that
receives the same inputs as a target, a comparator of what both show from outside, and the
scenario generator behind ``rig scenarios`` (docs/oracle.md)."""
