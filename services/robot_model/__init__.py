"""The robot model library: description, constant-curvature FK/IK, plans, workspace (pure functions, no I/O)."""
