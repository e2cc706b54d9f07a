"""Guidance and control: PN approach, PID terminal phase, acceleration to attitude (§4).

Import from the modules (``app.guidance.controller``, ``app.guidance.laws``,
``app.guidance.attitude``); this package file stays empty so that ``app.config`` can
import ``app.guidance.config`` without pulling in the estimator.
"""
