"""Demonstration recording utilities (simulated experts written as LeRobot datasets)."""
