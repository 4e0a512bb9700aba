"""Motion: kinematics of the mecanum base (pure math, no drivers)."""
