"""The flight report: the paper's figures, a summary and one HTML page from a flight log.

``rooflander report LOG [--out DIR]`` calls :func:`write_report`. Matplotlib is imported
only here, never by the flight process.
"""

from app.report.page import ReportFiles, default_report_dir, write_report

__all__ = ["ReportFiles", "default_report_dir", "write_report"]
