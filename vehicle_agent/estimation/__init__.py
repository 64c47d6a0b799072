"""Sideslip estimators: the paper's open-loop integrator (baseline) and a UKF on the paper's model."""
from .integrator import BetaIntegrator
from .ukf import FLAGS, MEAS_NAMES, STATE_NAMES, SideslipUKF, UkfEstimate, UkfMeasurement
from .ukf_tuning import TuningError, UkfTuning

__all__ = [
    "BetaIntegrator", "SideslipUKF", "UkfTuning", "UkfMeasurement", "UkfEstimate", "TuningError",
    "FLAGS", "STATE_NAMES", "MEAS_NAMES",
]
