"""The flight log: every measurement, estimate, setpoint and event, in MCAP with JSON schemas.

Opens in Foxglove and PlotJuggler. See docs/operations.md.
"""

from app.flightlog.reader import LogRecord, read_flight_log
from app.flightlog.writer import FlightLogWriter

__all__ = ["FlightLogWriter", "LogRecord", "read_flight_log"]
