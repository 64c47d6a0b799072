"""The sideslip UKF's state and measurement vectors: the index names the filter and both backends share.

One definition, imported by ukf.py (the filter), ukf_filterpy.py (the numpy
reference backend) and ukf_kernel.py (the compiled one), so the three can
never disagree about which entry is which.
"""
from __future__ import annotations

IU, IV, IR, IBG, IBX, IBY, IK = range(7)
STATE_NAMES = ("u", "v", "r", "b_gyro", "b_ax", "b_ay", "grip")
MEAS_NAMES = ("gyro_r", "ax", "ay", "w_fl", "w_fr", "w_rl", "w_rr")
DIM_Z = 7
