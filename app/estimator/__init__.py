"""Relative-motion Kalman filter of the drone and the landing pad (paper §3)."""
