"""The bundled simulated world: quadrotor, car and road, phone, cameras, PX4-like autopilot.

``app`` never imports ``sim``; only the command line's simulator commands do.
"""
