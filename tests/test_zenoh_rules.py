from protocol.zenoh_rules import session_overrides


def test_no_file_means_explicit_everything_and_no_scouting():
    o = dict(session_overrides(False))
    assert o == {"mode": '"peer"', "listen/endpoints": "[]", "connect/endpoints": "[]",
                 "scouting/multicast/enabled": "false", "scouting/gossip/enabled": "false"}


def test_file_keeps_its_endpoints_and_mode_unless_overridden():
    o = dict(session_overrides(True))
    assert "mode" not in o and "listen/endpoints" not in o and "connect/endpoints" not in o
    assert o["scouting/multicast/enabled"] == "false" and o["scouting/gossip/enabled"] == "false"
    o = dict(session_overrides(True, "client", connect=["tcp/127.0.0.1:7447"]))
    assert o["mode"] == '"client"' and o["connect/endpoints"] == '["tcp/127.0.0.1:7447"]'
