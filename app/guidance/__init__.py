"""Guidance and control: PN approach, PID terminal phase, acceleration to attitude (§4)."""
