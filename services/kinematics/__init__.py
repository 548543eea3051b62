"""Kinematics of the cruciform continuum robot: model, inverse kinematics, planning and the Zenoh service."""
