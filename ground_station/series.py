"""A recorded run read back as a RunSeries: HIL truth joined with what the agent said.

The reading side of hil.runlog's files (and of the ground station's
recordings of a HIL run): `hil/<vid>/truth` samples, each with the agent's
phase, reference and estimates from the latest `drift/<vid>/telemetry/state`
at or before it.
"""
from __future__ import annotations

from typing import Optional

import numpy as np

from protocol import keys
from protocol.mcap_log import read_messages

from .metrics import RunSeries


def load_series(path: str, vehicle_id: Optional[str] = None) -> RunSeries:
    """Truth samples joined with the agent's phase/reference (latest state at or before each truth sample)."""
    truth, states = [], []
    it = read_messages(path)
    for topic, schema, t, d in it:
        if schema == "drift.HilTruth" and (vehicle_id is None or topic == keys.hil_truth_key(vehicle_id)):
            truth.append(d)
        elif schema == "drift.State" and (vehicle_id is None or topic == keys.telemetry_key(vehicle_id, "state")):
            states.append(d)
    if not truth:
        raise ValueError(f"{path}: no hil/<vehicle>/truth channel (not a HIL log?)")
    if not states:
        raise ValueError(f"{path}: no drift/<vehicle>/telemetry/state channel")
    ts = np.array([s["t_ns"] for s in states])
    tt = np.array([d["t_ns"] for d in truth])
    idx = np.searchsorted(ts, tt, side="right") - 1
    ok = idx >= 0
    idx = np.maximum(idx, 0)
    phase = [states[i]["phase"] if o else "idle" for i, o in zip(idx, ok)]
    ref = np.array([[states[i]["ref"]["u"], states[i]["ref"]["beta"], states[i]["ref"]["r"]] for i in idx])
    arr = lambda k: np.array([d[k] for d in truth], float)
    return RunSeries(
        t=(tt - tt[0]) * 1e-9, phase=phase, ref_u=ref[:, 0], ref_beta=ref[:, 1], ref_r=ref[:, 2],
        u=arr("u"), beta=arr("beta"), r=arr("r"),
        tau=np.array([d["tau"] for d in truth], float), tau_cmd=np.array([d["tau_cmd"] for d in truth], float),
        X=arr("X"), Y=arr("Y"), v=arr("v"),
        beta_est=_state_field(states, idx, ok, "beta_est"), beta_std=_state_field(states, idx, ok, "beta_std"),
        beta_int=_state_field(states, idx, ok, "beta_int"),
    )


def _state_field(states, idx, ok, key):
    """A nullable State field sampled at the truth times; None when the agent never sent it."""
    vals = np.array([states[i].get(key) if o else None for i, o in zip(idx, ok)], dtype=object)
    if all(v is None for v in vals):
        return None
    return np.array([np.nan if v is None else v for v in vals], float)
