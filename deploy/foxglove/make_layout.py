"""Write deploy/foxglove/drift-hil.json: the Foxglove layout for a car's live stream or its MCAP log.

    python deploy/foxglove/make_layout.py [VEHICLE] > deploy/foxglove/drift-hil.json

The layout is the app's own import format (Layouts -> Import from file): a panel config per id and a
split tree. Topics come from protocol.keys, so a renamed key shows up in tests/test_foxglove_layout.py
(it regenerates this file and checks every message path against the channels' JSON Schemas).

Panels: a 3D view of the car's pose (dead reckoning, and the virtual car's truth in HIL) in the world
frame with its trail drawn as Y over X; r, beta and u against their references; the four wheel
torques, commanded against measured; the supervisor's state over time, and the event log.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from protocol import keys  # noqa: E402

WHEELS = ("FL", "FR", "RL", "RR")


def _series(path: str, label: str, color: str | None = None) -> dict:
    s = {"value": path, "enabled": True, "timestampMethod": "receiveTime", "label": label}
    if color:
        s["color"] = color
    return s


def _plot(title: str, series: list[dict], **extra) -> dict:
    return {"title": title, "paths": series, "showLegend": True, "legendDisplay": "floating",
            "showXAxisLabels": True, "showYAxisLabels": True, "isSynced": True, "xAxisVal": "timestamp",
            "followingViewWidth": 20, **extra}


def layout(vid: str = "car0") -> dict:
    st, tq, fb = (keys.telemetry_key(vid, s) for s in ("state", "torque_cmd", "feedback"))
    truth = keys.hil_truth_key(vid)
    cfg = {
        "3D!pose": {
            "followTf": "world", "followMode": "follow-none", "scene": {}, "transforms": {},
            "cameraState": {"distance": 30, "perspective": False, "phi": 0, "thetaOffset": 0,
                            "targetOffset": [0, 0, 0], "target": [0, 0, 0], "targetOrientation": [0, 0, 0, 1],
                            "fovy": 45, "near": 0.5, "far": 5000},
            "topics": {keys.foxglove_topic(vid, "pose"): {"visible": True, "type": "arrow", "color": "#1f77b4"},
                       keys.hil_foxglove_topic(vid, "pose"): {"visible": True, "type": "arrow",
                                                              "color": "#2ca02c"}},
            "layers": {"grid": {"visible": True, "layerId": "foxglove.Grid", "frameId": "world", "size": 40,
                                "divisions": 40, "lineWidth": 1, "color": "#808080"}},
        },
        "Plot!trail": _plot("trail: Y over X [m] (estimate, HIL truth)",
                            [_series(f"{st}.Y", "estimate", "#1f77b4"), _series(f"{truth}.Y", "truth", "#2ca02c")],
                            xAxisVal="custom", xAxisPath={"value": f"{st}.X", "enabled": True},
                            followingViewWidth=None),
        "Plot!r": _plot("yaw rate r [rad/s]", [_series(f"{st}.r", "r"), _series(f"{st}.ref.r", "r ref")]),
        "Plot!beta": _plot("sideslip beta [rad]", [_series(f"{st}.beta_est", "beta est"),
                                                   _series(f"{st}.ref.beta", "beta ref"),
                                                   _series(f"{truth}.beta", "beta truth (HIL)")]),
        "Plot!u": _plot("speed u [m/s]", [_series(f"{st}.u", "u"), _series(f"{st}.ref.u", "u ref")]),
        **{f"Plot!tau{w}": _plot(f"torque {w} [N m]", [_series(f"{tq}.tau[{i}]", f"{w} commanded"),
                                                       _series(f"{fb}.tau_meas[{i}]", f"{w} measured")])
           for i, w in enumerate(WHEELS)},
        "StateTransitions!safety": {"title": "safety state",
                                    "paths": [{"value": f"{keys.telemetry_key(vid, 'safety')}.state",
                                               "timestampMethod": "receiveTime", "label": "supervisor"},
                                              {"value": f"{st}.phase", "timestampMethod": "receiveTime",
                                               "label": "phase"}],
                                    "isSynced": True},
        "RosOut!events": {"title": "events (agent, supervisor, commands)", "searchTerms": [], "minLogLevel": 1,
                          "topicToRender": keys.foxglove_topic(vid, "log")},
        "RawMessages!safety": {"title": "last safety message", "topicPath": keys.telemetry_key(vid, "safety"),
                               "diffEnabled": False, "expansion": "all"},
    }
    torques = {"direction": "column",
               "first": {"direction": "row", "first": "Plot!tauFL", "second": "Plot!tauFR"},
               "second": {"direction": "row", "first": "Plot!tauRL", "second": "Plot!tauRR"}}
    tree = {
        "direction": "row", "splitPercentage": 38,
        "first": {"direction": "column", "splitPercentage": 60,
                  "first": {"direction": "column", "first": "3D!pose", "second": "Plot!trail"},
                  "second": {"direction": "column", "splitPercentage": 35, "first": "StateTransitions!safety",
                             "second": {"direction": "row", "first": "RosOut!events",
                                        "second": "RawMessages!safety", "splitPercentage": 65}}},
        "second": {"direction": "column", "splitPercentage": 55,
                   "first": {"direction": "column", "first": "Plot!r",
                             "second": {"direction": "column", "first": "Plot!beta", "second": "Plot!u"},
                             "splitPercentage": 33},
                   "second": torques},
    }
    return {"configById": cfg, "globalVariables": {}, "userNodes": {}, "playbackConfig": {"speed": 1},
            "layout": tree}


def render(vid: str = "car0") -> str:
    return json.dumps(layout(vid), indent=2) + "\n"


if __name__ == "__main__":
    sys.stdout.write(render(sys.argv[1] if len(sys.argv) > 1 else "car0"))
