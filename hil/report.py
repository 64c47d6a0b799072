"""`hil report`: ground_station.report (the paper's table for a logged run, and the plot), re-exported.

`hil report` and `ground-station report` run the same code; it lives with
the rest of the log analysis in ground_station/ (DESIGN.md).
"""
from ground_station.report import WHEELS, format_table, guess_scenario, plot, report, run_table, sideslip_traces

__all__ = ["WHEELS", "format_table", "guess_scenario", "plot", "report", "run_table", "sideslip_traces"]
