"""Crash-tolerant MCAP writer and truncation-aware reader (protocol.mcap_log)."""
import json
import os
import random
import select
import signal
import struct
import subprocess
import sys
import textwrap
import time
import warnings

import jsonschema
import pytest
from mcap.reader import make_reader

from protocol import keys
from protocol import messages as m
from protocol.mcap_log import LogTruncated, McapLogError, McapLogWriter, read_messages, summarize

SAMPLES = m.example_messages()

VID = "car1"


def _topic_for(msg: m.Message) -> str:
    cls = type(msg)
    if cls.stream:
        return keys.telemetry_key(VID, cls.stream)
    return {m.Command: keys.cmd_key(VID, "circle"), m.HilTruth: keys.hil_truth_key(VID),
            m.CanFrame: keys.can_frames_key(VID)}[cls]


def _read_all(path, **kw):
    with warnings.catch_warnings(record=True) as ws:
        warnings.simplefilter("always")
        it = read_messages(path, **kw)
        got = list(it)
    return it, got, [w for w in ws if issubclass(w.category, LogTruncated)]


def test_round_trip_every_message_type_and_foxglove(tmp_path):
    path = tmp_path / "all.mcap"
    written = []
    with McapLogWriter(path, profile="drift-hil") as w:
        for k in range(3):
            for name, msg in SAMPLES.items():
                t = 1_000_000_000 + 1000 * len(written)
                w.write_message(_topic_for(msg), msg, t)
                written.append((_topic_for(msg), name, t, msg.to_dict()))
            t = 2_000_000_000 + k
            pose = m.pose_in_frame(t, 1.0, 2.0, 0.5)
            w.write(keys.foxglove_topic(VID, "pose"), "foxglove.PoseInFrame", m.FOXGLOVE_POSE_IN_FRAME, pose, t)
            written.append((keys.foxglove_topic(VID, "pose"), "foxglove.PoseInFrame", t, pose))
            tf = m.frame_transform(t, 1.0, 2.0, 0.5)
            w.write(keys.foxglove_topic(VID, "tf"), "foxglove.FrameTransform", None, tf, t)  # schema looked up
            written.append((keys.foxglove_topic(VID, "tf"), "foxglove.FrameTransform", t, tf))
            log = m.log_from_event(SAMPLES["drift.Event"])
            w.write(keys.foxglove_topic(VID, "log"), "foxglove.Log", None, json.dumps(log).encode(), t)  # raw bytes
            written.append((keys.foxglove_topic(VID, "log"), "foxglove.Log", t, log))
    it, got, warns = _read_all(path)
    assert got == written
    assert it.finished and it.truncation is None and not warns and it.problems == []
    # decoded back into dataclasses, equal to the originals
    for topic, sname, _, d in got:
        if sname.startswith("drift."):
            assert m.decode(sname, json.dumps(d).encode()) == SAMPLES[sname]

    s = summarize(path)
    assert s.finished and s.truncation is None and s.statistics_match is True
    assert s.message_count == len(written) and s.profile == "drift-hil"
    assert s.start_ns == 1_000_000_000 and s.end_ns == 2_000_000_002
    st = s.topics[keys.telemetry_key(VID, "state")]
    assert (st.count, st.schema_name, st.message_encoding) == (3, "drift.State", "json")
    assert s.topics[keys.foxglove_topic(VID, "pose")].schema_name == "foxglove.PoseInFrame"
    assert len(s.topics) == len(SAMPLES) + 3
    assert "finished" in s.format() and "drift/car1/telemetry/state" in s.format()


def test_finished_file_is_standard_mcap_with_json_schemas(tmp_path):
    """mcap's own seeking reader finds the summary, and every channel's schema validates its messages."""
    path = tmp_path / "std.mcap"
    with McapLogWriter(path) as w:
        for i, msg in enumerate(SAMPLES.values()):
            w.write_message(_topic_for(msg), msg, 10 + i)
        w.write(keys.foxglove_topic(VID, "pose"), "foxglove.PoseInFrame", None, m.pose_in_frame(5, 0, 0, 0), 99)
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count == len(SAMPLES) + 1
        assert all(c.compression == "zstd" for c in summary.chunk_indexes)
        n = 0
        for schema, channel, message in reader.iter_messages():
            assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
            assert channel.topic == _topic_for(SAMPLES[schema.name]) if schema.name in SAMPLES else True
            jsonschema.Draft202012Validator(json.loads(schema.data)).validate(json.loads(message.data))
            n += 1
        assert n == len(SAMPLES) + 1
    # same-schema topics share one schema record
    with McapLogWriter(tmp_path / "two.mcap") as w:
        for vid in ("a", "b"):
            w.write_message(keys.telemetry_key(vid, "torque_cmd"), SAMPLES["drift.TorqueCmd"], 1)
    with open(tmp_path / "two.mcap", "rb") as f:
        summ = make_reader(f).get_summary()
        assert len(summ.schemas) == 1 and len(summ.channels) == 2


def test_topic_filter_and_raw_mode(tmp_path):
    path = tmp_path / "f.mcap"
    with McapLogWriter(path) as w:
        for i in range(10):
            w.write_message(keys.telemetry_key(VID, "torque_cmd"), m.TorqueCmd(t_ns=i, seq=i, tau=[0.0] * 4), i)
            w.write_message(keys.telemetry_key(VID, "event"), m.Event(t_ns=i, seq=i, level="info", source="t",
                                                                         text=str(i)), i)
    got = list(read_messages(path, topics=[keys.telemetry_key(VID, "event")]))
    assert [d["text"] for _, _, _, d in got] == [str(i) for i in range(10)]
    raw = list(read_messages(path, topics={keys.telemetry_key(VID, "torque_cmd")}, decode=False))
    assert len(raw) == 10 and m.decode("torque_cmd", raw[3][3]).seq == 3


def test_writer_rejects_misuse(tmp_path):
    w = McapLogWriter(tmp_path / "x.mcap", background_flush=False)
    topic = keys.telemetry_key(VID, "torque_cmd")
    w.write_message(topic, SAMPLES["drift.TorqueCmd"], 1)
    with pytest.raises(McapLogError, match="already registered with schema 'drift.TorqueCmd'"):
        w.write(topic, "drift.Event", None, {"a": 1}, 2)
    with pytest.raises(McapLogError, match="not JSON-encodable"):
        w.write("t/nan", "x", {"type": "object"}, {"a": float("nan")}, 2)
    with pytest.raises(McapLogError, match="not a known schema"):
        w.write("t/unknown", "nope.Nope", None, {"a": 1}, 2)
    with pytest.raises(McapLogError, match="log_time_ns must be >= 0"):
        w.write(topic, "drift.TorqueCmd", None, SAMPLES["drift.TorqueCmd"], -5)
    with pytest.raises(McapLogError, match="message must be"):
        w.write(topic, "drift.TorqueCmd", None, 12, 5)
    w.close()
    w.close()  # idempotent
    with pytest.raises(McapLogError, match="closed"):
        w.write_message(topic, SAMPLES["drift.TorqueCmd"], 3)
    it, got, _ = _read_all(tmp_path / "x.mcap")
    assert len(got) == 1 and it.finished
    bad = tmp_path / "notmcap.mcap"
    bad.write_bytes(b"PK\x03\x04 definitely a zip file")
    with pytest.raises(McapLogError, match="not an MCAP file"):
        list(read_messages(bad))


def test_chunks_end_on_size_and_on_age(tmp_path):
    topic = keys.telemetry_key(VID, "torque_cmd")
    # size-bounded: ~70-byte messages, 2 KiB chunks
    w = McapLogWriter(tmp_path / "size.mcap", chunk_size_bytes=2048, background_flush=False)
    for i in range(1000):
        w.write_message(topic, m.TorqueCmd(t_ns=i, seq=i, tau=[0.1, 0.2, 0.3, 0.4]), i)
    w.close()
    s = summarize(tmp_path / "size.mcap")
    assert s.message_count == 1000
    assert 35 <= s.chunk_count <= 60 and s.chunk_count == w.chunk_count

    # age-bounded from the write path, no background thread: messages 0.15 s apart on an injected clock,
    # 0.1 s interval
    now = [0.0]
    w = McapLogWriter(tmp_path / "age.mcap", max_chunk_interval_s=0.1, background_flush=False, clock=lambda: now[0])
    for i in range(4):
        w.write_message(topic, m.TorqueCmd(t_ns=i, seq=i, tau=[0.0] * 4), i)
        now[0] += 0.15
    # every second write finds its chunk older than the interval and ends it, itself included
    assert w.chunk_count == 2
    it, got, warns = _read_all(tmp_path / "age.mcap")  # file still open: unfinished
    assert len(got) == 4 and it.truncation is not None and warns
    w.close()


def test_background_flusher_writes_out_a_quiet_stream(tmp_path):
    """One message and then silence: the timer must push it to disk within ~the interval."""
    path = tmp_path / "quiet.mcap"
    w = McapLogWriter(path, max_chunk_interval_s=0.2)
    w.write_message(keys.telemetry_key(VID, "safety"), SAMPLES["drift.Safety"], 42)
    t0 = time.monotonic()
    seen = 0
    while time.monotonic() - t0 < 3.0:  # bounded poll
        it, got, _ = _read_all(path)
        seen = len(got)
        if seen:
            break
        time.sleep(0.05)
    waited = time.monotonic() - t0
    w.close()
    assert seen == 1 and it.truncation is not None and not it.truncation.data_complete
    assert waited < 1.0


CHILD = textwrap.dedent("""
    import sys, time
    from protocol import keys, messages as m
    from protocol.mcap_log import McapLogWriter
    w = McapLogWriter(sys.argv[1], chunk_size_bytes=1 << 24, max_chunk_interval_s=0.5)
    topics = [keys.telemetry_key("car1", s) for s in ("torque_cmd", "event")]
    deadline = time.monotonic() + 20.0
    i = 0
    while time.monotonic() < deadline:
        t = time.monotonic_ns()
        w.write_message(topics[0], m.TorqueCmd(t_ns=t, seq=i, tau=[0.1, 0.2, 0.3, 0.4]), t)
        if i % 10 == 0:
            w.write_message(topics[1], m.Event(t_ns=t, seq=i // 10, level="info", source="child", text=str(i)), t)
        if i == 0:
            print("ready", flush=True)
        i += 1
        time.sleep(0.002)
    w.close()
    print("finished", flush=True)
""")


def test_sigkill_loses_less_than_a_second(tmp_path):
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(path)], stdout=subprocess.PIPE,
                            cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    try:
        ready, _, _ = select.select([proc.stdout], [], [], 30.0)
        assert ready and proc.stdout.readline().strip() == b"ready"
        time.sleep(2.0)
        assert proc.poll() is None, "writer exited on its own"
        t_kill = time.monotonic_ns()
        os.kill(proc.pid, signal.SIGKILL)
        assert proc.wait(timeout=10) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
        proc.stdout.close()

    it, got, warns = _read_all(path)
    assert it.truncation is not None and not it.finished and len(warns) == 1
    tc = [(t, d) for topic, _, t, d in got if topic.endswith("torque_cmd")]
    seqs = [d["seq"] for _, d in tc]
    assert seqs == list(range(len(seqs)))  # a clean prefix: nothing missing in the middle
    first, last = tc[0][0], tc[-1][0]
    lost_s = (t_kill - last) / 1e9
    print(f"SIGKILL: kept {len(tc)} torque_cmd messages, lost the last {lost_s:.3f} s")
    assert 0 < lost_s < 1.0, f"lost {lost_s:.3f} s of messages"
    assert (last - first) / 1e9 > 1.0  # wrote ~2 s, kept more than 1 s
    ev = [d for topic, _, _, d in got if topic.endswith("event")]
    assert [d["seq"] for d in ev] == list(range(len(ev))) and len(ev) >= len(tc) // 10 - 1
    s = summarize(path)
    assert not s.finished and s.message_count == len(got) and s.statistics_match is None
    assert s.topics[keys.telemetry_key("car1", "torque_cmd")].count == len(tc)
    assert s.topics[keys.telemetry_key("car1", "torque_cmd")].end_ns == last
    assert "UNFINISHED" in s.format()


def _finished_file(tmp_path):
    path = tmp_path / "full.mcap"
    with McapLogWriter(path, chunk_size_bytes=1500, background_flush=False) as w:
        for i in range(400):
            w.write_message(keys.telemetry_key(VID, "torque_cmd"), m.TorqueCmd(t_ns=i, seq=i, tau=[i * 0.001] * 4), i)
            if i % 3 == 0:
                w.write_message(keys.telemetry_key(VID, "state"), SAMPLES["drift.State"], i)
            if i % 50 == 0:
                w.write(keys.foxglove_topic(VID, "pose"), "foxglove.PoseInFrame", None,
                        m.pose_in_frame(i, i * 0.1, 0.0, 0.0), i)
        w.add_metadata("vehicle", {"profile": "sim", "tau_max": 0.8})
    return path


def test_truncation_at_random_offsets_is_reported_cleanly(tmp_path):
    path = _finished_file(tmp_path)
    data = path.read_bytes()
    size = len(data)
    full = list(read_messages(path))
    assert len(full) == 400 + 134 + 8
    # footer: opcode, length, summary_start, summary_offset_start, crc; then the 8-byte magic
    op, _, summary_start, _, _ = struct.unpack("<BQQQI", data[-8 - 29:-8])
    assert op == 0x02 and 0 < summary_start < size
    rng = random.Random(20240611)
    offsets = sorted(set(rng.sample(range(size), 120)) | {0, 1, 7, 8, 9, 30, summary_start - 13, summary_start,
                                                         summary_start + 5, size - 9, size - 8, size - 1})
    cut = tmp_path / "cut.mcap"
    prev = 0
    for off in offsets:
        cut.write_bytes(data[:off])
        it, got, warns = _read_all(cut)  # nothing may escape
        assert got == full[:len(got)], off  # an exact prefix
        assert len(got) >= prev, off  # more file never yields fewer messages
        prev = len(got)
        tr = it.truncation
        assert tr is not None and len(warns) == 1 and tr.file_size == off and 0 <= tr.good_bytes <= off
        assert "\n" not in tr.reason and str(tr).startswith(str(cut))
        if off >= summary_start - 13:
            assert len(got) == len(full), off
        assert tr.data_complete == (off >= summary_start), off
        s = summarize(cut)
        assert s.message_count == len(got) and not s.finished and s.truncation == tr
    # the data loss is bounded by one chunk: at most ~1.5 KB of messages beyond the cut
    cut.write_bytes(data[: size // 2])
    _, got, _ = _read_all(cut)
    assert len(got) > len(full) * 0.4


def test_damaged_chunk_is_skipped_and_reported(tmp_path):
    path = _finished_file(tmp_path)
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    victim = chunks[len(chunks) // 2]
    data = bytearray(path.read_bytes())
    data[victim.chunk_start_offset + victim.chunk_length - 20] ^= 0xFF  # inside the compressed payload
    path.write_bytes(bytes(data))
    full_n = 400 + 134 + 8
    it, got, warns = _read_all(path)
    assert it.truncation is None and not warns and it.finished
    assert len(it.problems) == 1 and "unreadable" in it.problems[0]
    assert 0 < full_n - len(got) < 40  # one chunk's worth missing, the rest read
    s = summarize(path)
    assert s.statistics_match is False and "differ" in s.format()


def test_unfinished_file_written_by_an_open_writer(tmp_path):
    """A live file (writer still open) reads up to the last ended chunk, with a truncation report."""
    path = tmp_path / "live.mcap"
    w = McapLogWriter(path, background_flush=False)
    it, got, warns = _read_all(path)
    assert got == [] and it.truncation is not None and "no footer" in it.truncation.reason
    for i in range(5):
        w.write_message(keys.telemetry_key(VID, "torque_cmd"), m.TorqueCmd(t_ns=i, seq=i, tau=[0.0] * 4), i)
    w.flush()
    w.write_message(keys.telemetry_key(VID, "torque_cmd"), m.TorqueCmd(t_ns=9, seq=9, tau=[0.0] * 4), 9)
    it, got, warns = _read_all(path)
    assert [d["seq"] for _, _, _, d in got] == [0, 1, 2, 3, 4] and len(warns) == 1
    w.close()
    it, got, warns = _read_all(path)
    assert len(got) == 6 and it.finished and not warns


def test_fast_write_paths_give_the_bytes_of_the_plain_mcap_api(tmp_path, monkeypatch):
    """write_encoded / write_batch / write_message on the in-place fast path vs write() on mcap's own
    add_message: the same file, byte for byte, through size- and time-bounded chunk ends."""
    rng = random.Random(7)
    ops = []
    t = 1_000
    for i in range(3000):
        t += rng.choice([0, 1, 1000, 250_000, 3_000_000])
        name = rng.choice(sorted(SAMPLES))
        late = rng.choice([0, 0, 0, 2_000_000, 900_000_000])  # out-of-order log times: the time ranges
        ops.append((rng.choice(["encoded", "message", "batch", "dict", "str"]), name, max(0, t - late), i))

    def run(path, fast):
        monkeypatch.setattr(McapLogWriter, "fast_path", fast)
        now = [0.0]
        w = McapLogWriter(path, chunk_size_bytes=20_000, max_chunk_interval_s=0.5, background_flush=False,
                          clock=lambda: now[0])
        assert (w._fast is not None) == fast
        batch = []
        for kind, name, t, i in ops:
            if batch and t * 1e-9 != now[0]:  # a batch is written at the clock its messages came at
                w.write_batch(*batch[0][:2], [b[2:] for b in batch])
                batch = []
            now[0] = t * 1e-9
            msg = SAMPLES[name]
            topic = _topic_for(msg)
            if not fast:  # the reference: one plain write() per record
                w.write(topic, name, type(msg).schema_json if kind == "message" else None, msg.encode(), t,
                        sequence=msg.seq if kind == "message" else i)
                continue
            if kind != "batch" and batch:
                w.write_batch(*batch[0][:2], [b[2:] for b in batch])
                batch = []
            if kind == "encoded":
                w.write_encoded(topic, name, msg.encode(), t, i)
            elif kind == "message":
                w.write_message(topic, msg, t)
            elif kind == "dict":
                w.write(topic, name, None, msg.to_dict(), t, sequence=i)
            elif kind == "str":
                w.write_encoded(topic, name, msg.encode().decode(), t, i)  # not bytes: the checked path
            else:
                if batch and batch[0][0] != topic:
                    w.write_batch(*batch[0][:2], [b[2:] for b in batch])
                    batch = []
                batch.append((topic, name, msg.encode(), t, i))
        if batch:
            w.write_batch(*batch[0][:2], [b[2:] for b in batch])
        w.close()
        return w.chunk_count

    a, b = tmp_path / "plain.mcap", tmp_path / "fast.mcap"
    ca, cb = run(a, False), run(b, True)
    assert ca == cb > 20
    assert a.read_bytes() == b.read_bytes()
    assert summarize(b).statistics_match is True


def test_write_encoded_and_batch_check_their_input(tmp_path):
    w = McapLogWriter(tmp_path / "x.mcap", background_flush=False)
    with pytest.raises(McapLogError, match="log_time_ns must be >= 0"):
        w.write_encoded("a", "drift.Event", b"{}", -1)
    with pytest.raises(McapLogError, match="must be a dict, Message or JSON bytes"):
        w.write_batch("a", "drift.Event", [(b"{}", 1, 0), (3.5, 2, 1)])
    w.write_encoded("a", "drift.Event", b"{}", 5)
    with pytest.raises(McapLogError, match="already registered with schema 'drift.Event'"):
        w.write_batch("a", "drift.State", [(b"{}", 6, 0)])
    w.close()
    with pytest.raises(McapLogError, match="writer is closed"):
        w.write_encoded("a", "drift.Event", b"{}", 7)
    it, got, _ = _read_all(tmp_path / "x.mcap", decode=False)
    assert [(tp, t, d) for tp, _, t, d in got] == [("a", 1, b"{}"), ("a", 5, b"{}")]
