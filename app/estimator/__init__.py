"""Relative-motion Kalman filter of the drone and the landing pad (paper §3).

``filter.RelativeEstimator`` is the class the simulator and the flight application call;
``state`` the state layout and ``Estimate``; ``models/`` one pure file per sensor;
``kalman`` the dense reference predict/update; ``block`` the fast per-axis core;
``status`` the fusion records and counters. See docs/estimator.md.
"""
