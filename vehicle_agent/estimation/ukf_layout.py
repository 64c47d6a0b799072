"""The sideslip UKF's state and measurement vectors: the index names the filter and both backends share.

One definition, imported by ukf.py (the filter), ukf_filterpy.py (the numpy
reference backend) and ukf_kernel.py (the compiled one), so the three can
never disagree about which entry is which.
"""
from __future__ import annotations

IU, IV, IR, IBG, IBX, IBY, IK, IDR, IDU = range(9)
# IDR, IDU: the yaw and longitudinal disturbances d_r [rad/s^2], d_u [m/s^2]; they exist only with the
# grip state (n = 6 without grip, 7 with grip alone, 9 with both)
STATE_NAMES = ("u", "v", "r", "b_gyro", "b_ax", "b_ay", "grip", "d_r", "d_u")
MEAS_NAMES = ("gyro_r", "ax", "ay", "w_fl", "w_fr", "w_rl", "w_rr")
DIM_Z = 7
