"""Live teleoperation of the tip with nullspace body control (paper §2.2)."""
