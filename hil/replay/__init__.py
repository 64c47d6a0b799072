"""`hil replay`: a logged run replayed against a fresh agent, and against the plant.

Two replays, both deterministic, so CI can demand identity:

- agent replay (agent.py): the CAN frames the agent received are fed, step
  by step on a simulated clock, to a fresh `vehicle_agent.loop.Agent` built
  as the lockstep runner builds it, with the logged ground-station commands
  at their steps; the frames it sends are compared with the logged ones.
  Same code and parameters -> byte-identical; a changed controller -> the
  first diverging frame and the torque deltas.
- plant replay (plant.py): the virtual car (plant + ODrive and IMU
  emulators) is driven by the logged transmitted frames from the logged
  initial state and its trajectory compared with the logged truth within
  stated tolerances; the emulators' own output is compared with the frames
  the agent received.
- optionally (`--closed-loop`, rerun.py), the run is flown again from its
  metadata with the replay's agent, and the report table's deltas are printed.

Sources sit behind one small interface (log.py's `ReplayLog`, made by
readers.py's `open_log`): an MCAP run log (hil run / LockstepRun), or a raw
CAN capture that python-can's `can.LogReader` reads (candump `-L` `.log`,
and its other formats), whose frames decode.py checks against the DBC.
config.py builds the agent and the car from options and the log's metadata;
cli.py is the command line.

Bad input (not a log, truncated, missing channels) is a `ReplayError` with a
message, never a traceback.
"""
from .agent import AgentReplayResult, FrameDiff, agent_replay
from .cli import REGENERATE_HINT, add_replay_parser, cmd_replay, main
from .config import ReplayOptions, _profile, agent_config, dump_toml, plant_config
from .decode import DecodeCheck, decode_check
from .log import STATE_KEYS, LoggedFrame, ReplayError, ReplayLog, agent_sent, describe_frame
from .plant import DEFAULT_TOLERANCES, PlantReplayResult, plant_replay
from .readers import open_log, read_capture, read_mcap, read_metadata
from .rerun import ClosedLoopResult, closed_loop_rerun, run_config_from_log

__all__ = [
    "AgentReplayResult", "ClosedLoopResult", "DEFAULT_TOLERANCES", "DecodeCheck", "FrameDiff", "LoggedFrame",
    "PlantReplayResult", "REGENERATE_HINT", "ReplayError", "ReplayLog", "ReplayOptions", "STATE_KEYS",
    "_profile", "add_replay_parser", "agent_config", "agent_replay", "agent_sent", "closed_loop_rerun",
    "cmd_replay", "decode_check", "describe_frame", "dump_toml", "main", "open_log", "plant_config",
    "plant_replay", "read_capture", "read_mcap", "read_metadata", "run_config_from_log",
]
