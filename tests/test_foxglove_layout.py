"""deploy/foxglove/drift-hil.json: regenerated from its script, and every path in it exists in the log's schemas.

A message path is `<topic>.<field>[.<field>|[i]]...`; each topic must be one the recorder writes for car0
and each field a property of that channel's JSON Schema (protocol.messages), index within the array's
length. So a renamed stream, field or key breaks this test instead of leaving an empty plot.
"""
from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

from protocol import keys
from protocol import messages as m

DIR = Path(__file__).resolve().parents[1] / "deploy" / "foxglove"
LAYOUT = DIR / "drift-hil.json"


def _schemas(vid: str) -> dict[str, dict]:
    out = {keys.telemetry_key(vid, s): c.json_schema() for s, c in m.STREAM_TYPES.items()}
    out[keys.hil_truth_key(vid)] = m.HilTruth.json_schema()
    out[keys.foxglove_topic(vid, "pose")] = out[keys.hil_foxglove_topic(vid, "pose")] = \
        m.json_schema("foxglove.PoseInFrame")
    out[keys.foxglove_topic(vid, "log")] = m.json_schema("foxglove.Log")
    return out


def _variants(schema: dict) -> list[dict]:
    """The schema and, for a nullable or union one, each alternative (anyOf / oneOf)."""
    return [schema] + [v for k in ("anyOf", "oneOf") for v in schema.get(k, [])]


def _types(schema: dict) -> set:
    out = set()
    for v in _variants(schema):
        t = v.get("type")
        out |= set(t) if isinstance(t, list) else ({t} if t else set())
        if "enum" in v or "const" in v:
            out.add("enum")
    return out


def _resolve(schema: dict, rest: str) -> dict:
    """The sub-schema a field path (".a.b[2]") names, or AssertionError naming the bad step."""
    for name, idx in re.findall(r"\.([A-Za-z_]\w*)|\[(\d+)\]", rest):
        if name:
            obj = next((v for v in _variants(schema) if name in v.get("properties", {})), None)
            assert obj is not None, f"no field {name!r} (has {sorted(schema.get('properties', {}))})"
            schema = obj["properties"][name]
        else:
            arr = next((v for v in _variants(schema) if "items" in v), None)
            assert arr is not None, f"[{idx}] on a non-array"
            n = arr.get("maxItems")
            assert n is None or int(idx) < n, f"index {idx} >= {n}"
            schema = arr["items"]
    return schema


def _paths(cfg: dict):
    for pid, c in cfg.items():
        for s in c.get("paths", []):
            yield pid, s["value"]
        if "xAxisPath" in c:
            yield pid, c["xAxisPath"]["value"]


def test_layout_file_is_what_the_script_writes():
    got = subprocess.run([sys.executable, str(DIR / "make_layout.py")], capture_output=True, text=True, timeout=60)
    assert got.returncode == 0, got.stderr
    assert got.stdout == LAYOUT.read_text(), "run: python deploy/foxglove/make_layout.py > deploy/foxglove/drift-hil.json"


def test_every_message_path_and_topic_exists_in_the_schemas():
    d = json.loads(LAYOUT.read_text())
    cfg, schemas = d["configById"], _schemas("car0")
    seen = 0
    for pid, path in _paths(cfg):
        topic = next((t for t in sorted(schemas, key=len, reverse=True) if path.startswith(t + ".")), None)
        assert topic is not None, f"{pid}: {path}: not a recorded topic"
        leaf = _resolve(schemas[topic], path[len(topic):])
        assert _types(leaf) & {"number", "integer", "string", "enum"}, (pid, path, leaf)  # a plottable leaf
        seen += 1
    assert seen >= 20
    for pid, c in cfg.items():
        for t in c.get("topics", {}):
            assert t in schemas, (pid, t)
        for k in ("topicToRender", "topicPath"):
            if k in c:
                assert c[k] in schemas, (pid, c[k])
    assert cfg["RosOut!events"]["topicToRender"] == keys.foxglove_topic("car0", "log")


def test_split_tree_places_every_panel_once():
    d = json.loads(LAYOUT.read_text())

    def leaves(node):
        if isinstance(node, str):
            return [node]
        assert node["direction"] in ("row", "column")
        return leaves(node["first"]) + leaves(node["second"])

    ids = leaves(d["layout"])
    assert sorted(ids) == sorted(d["configById"]) and len(set(ids)) == len(ids)
    wanted = {"3D", "Plot", "StateTransitions", "RosOut"}
    assert wanted <= {i.split("!")[0] for i in ids}
    torques = [i for i in ids if i.startswith("Plot!tau")]
    assert len(torques) == 4
