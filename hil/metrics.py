"""The paper's error table over hold windows: ground_station.metrics, under the name hil's code and tests use.

Log analysis lives in ground_station/ (DESIGN.md); hil/ scores its runs with
the very same functions, re-exported here.
"""
from ground_station.metrics import (
    BETA_MIN_SPEED, DEFAULT_WINDOW_S, PAPER, REST_SPEED, RunSeries, estimator_errors, hold_mask, meets_paper,
    moving_mask, stop_summary, table,
)

__all__ = ["BETA_MIN_SPEED", "DEFAULT_WINDOW_S", "PAPER", "REST_SPEED", "RunSeries", "estimator_errors",
           "hold_mask", "meets_paper", "moving_mask", "stop_summary", "table"]
