"""McapLog: decoded values and log times round-trip, and damaged or unusual files are read or refused
with a clear message. Fixtures are written by the real MCAP writers; only the corruption tests edit
bytes, on purpose."""
from __future__ import annotations

import json
import struct
from pathlib import Path

import pytest
import yaml
from mcap.reader import SeekingReader
from mcap.stream_reader import StreamReader
from mcap.records import Chunk
from mcap.writer import CompressionType, IndexType
from mcap.writer import Writer as McapWriter
from mcap_ros1.writer import Writer as Ros1Writer
from mcap_ros2.writer import Writer as Ros2Writer

from conftest import REALDATA
from dustdata.convert import ConvertError, TopicError
from dustdata.convert.logs import TopicInfo, normalize_msgtype, open_log
from dustdata.convert.mcap import McapLog

T0 = 1_700_000_000_000_000_000
SEP = "=" * 80


def ros2_msgdef(main: str, *deps: tuple[str, str]) -> str:
    return "\n".join([main] + [f"{SEP}\nMSG: {name}\n{text}" for name, text in deps])


TIME = ("builtin_interfaces/Time", "int32 sec\nuint32 nanosec")
HEADER = ("std_msgs/Header", "builtin_interfaces/Time stamp\nstring frame_id")
FLOAT64 = "float64 data"
JOINT_STATE = ros2_msgdef("std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\n"
                          "float64[] effort", HEADER, TIME)
IMAGE = ros2_msgdef("std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\n"
                    "uint32 step\nuint8[] data", HEADER, TIME)
JOINTS = [f"fr3_joint{j}" for j in range(1, 8)]
TOPICS = ["/cmd", "/joint_states", "/camera"]


def joint_state(i: int) -> dict:
    t = T0 + i * 10_000_000
    return {"header": {"stamp": {"sec": t // 10**9, "nanosec": t % 10**9}, "frame_id": "base"},
            "name": JOINTS, "position": [0.1 * j + i / 8 for j in range(7)],
            "velocity": [float(i)] * 7, "effort": [-0.5 * j for j in range(7)]}


def image(i: int) -> dict:
    return {"header": {"stamp": {"sec": 1, "nanosec": i}, "frame_id": "cam"}, "height": 2, "width": 3,
            "encoding": "rgb8", "is_bigendian": 0, "step": 9, "data": bytes((i + k) % 256 for k in range(18))}


def write_ros2(path: Path, n: int = 30, compression=CompressionType.ZSTD, chunk_size: int = 1 << 20,
               metadata: dict | None = None) -> Path:
    """/cmd (Float64), /joint_states (JointState) and /camera (Image, every 3rd tick), in time order."""
    with open(path, "wb") as f:
        w = Ros2Writer(f, compression=compression, chunk_size=chunk_size)
        cmd = w.register_msgdef("std_msgs/msg/Float64", FLOAT64)
        js = w.register_msgdef("sensor_msgs/msg/JointState", JOINT_STATE)
        img = w.register_msgdef("sensor_msgs/msg/Image", IMAGE)
        for name, kv in (metadata or {}).items():
            w.add_metadata(name, kv)
        for i in range(n):
            t = T0 + i * 10_000_000
            w.write_message("/joint_states", js, joint_state(i), log_time=t)
            w.write_message("/cmd", cmd, {"data": i * 1.5 + 0.25}, log_time=t + 1)
            if i % 3 == 0:
                w.write_message("/camera", img, image(i), log_time=t + 2)
        w.finish()
    return path


def expected_ros2(n: int = 30) -> list[tuple[str, int, int]]:
    """(topic, log time, tick) of write_ros2's messages in log-time order."""
    out = []
    for i in range(n):
        t = T0 + i * 10_000_000
        out += [("/joint_states", t, i), ("/cmd", t + 1, i)] + ([("/camera", t + 2, i)] if i % 3 == 0 else [])
    return out


def assert_ros2_values(messages, expected) -> None:
    assert [(m.topic, m.log_time_ns) for m in messages] == [(topic, t) for topic, t, _ in expected]
    for m, (topic, t, i) in zip(messages, expected):
        if topic == "/cmd":
            assert m.msgtype == "std_msgs/Float64" and m.msg.data == i * 1.5 + 0.25
        elif topic == "/joint_states":
            want = joint_state(i)
            assert m.msgtype == "sensor_msgs/JointState"
            assert list(m.msg.name) == JOINTS and list(m.msg.position) == want["position"]
            assert list(m.msg.velocity) == want["velocity"] and list(m.msg.effort) == want["effort"]
            assert (m.msg.header.stamp.sec, m.msg.header.stamp.nanosec) == (t // 10**9, t % 10**9)
            assert m.msg.header.frame_id == "base"
        else:
            want = image(i)
            assert m.msgtype == "sensor_msgs/Image"
            assert (m.msg.height, m.msg.width, m.msg.encoding, m.msg.step) == (2, 3, "rgb8", 9)
            assert bytes(m.msg.data) == want["data"]


def write_json(path: Path, n: int = 20, **writer_options) -> Path:
    """/pose (JSON with a jsonschema) and /event (schemaless JSON) through mcap's own writer."""
    with open(path, "wb") as f:
        w = McapWriter(f, **writer_options)
        w.start()
        schema = w.register_schema("dust.Pose", "jsonschema", b'{"type": "object"}')
        pose = w.register_channel("/pose", "json", schema)
        event = w.register_channel("/event", "json", 0)
        w.add_metadata("episode", {"task": "stack the red cube", "operator": "ann"})
        for i in range(n):
            w.add_message(pose, T0 + i * 1000, json.dumps({"i": i, "xyz": [i, 2 * i, 0.5]}).encode(), T0 + i * 1000)
            if i % 5 == 0:
                w.add_message(event, T0 + i * 1000 + 1, json.dumps({"event": f"e{i}"}).encode(), T0)
        w.finish()
    return path


def expected_json(n: int = 20) -> list[tuple[str, int, dict]]:
    out = []
    for i in range(n):
        out.append(("/pose", T0 + i * 1000, {"i": i, "xyz": [i, 2 * i, 0.5]}))
        if i % 5 == 0:
            out.append(("/event", T0 + i * 1000 + 1, {"event": f"e{i}"}))
    return out


NO_SUMMARY = dict(index_types=IndexType.NONE, repeat_channels=False, repeat_schemas=False, use_statistics=False,
                  use_summary_offsets=False)


def read_all(path: Path, topics=None):
    with McapLog(path) as log:
        messages = list(log.messages(topics if topics is not None else log.topics()))
        return log, messages


def chunk_spans(path: Path) -> list[tuple[int, int, Chunk]]:
    """(start, end, chunk) of every chunk record, found by walking the file's records."""
    spans = []
    with open(path, "rb") as f:
        start = 8
        for record in StreamReader(f, emit_chunks=True).records:
            if isinstance(record, Chunk):
                spans.append((start, f.tell(), record))
            start = f.tell()
    return spans


# -- round trips ---------------------------------------------------------------------------------


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.LZ4, CompressionType.NONE])
@pytest.mark.parametrize("chunk_size", [1 << 20, 600])
def test_ros2_messages_round_trip_exact_values_and_log_times(tmp_path, compression, chunk_size):
    path = write_ros2(tmp_path / "teleop.mcap", compression=compression, chunk_size=chunk_size)
    if chunk_size == 600:
        assert len(chunk_spans(path)) > 5
    log, messages = read_all(path)
    assert log.topics() == {
        "/cmd": TopicInfo("/cmd", "std_msgs/Float64", "cdr", 30),
        "/joint_states": TopicInfo("/joint_states", "sensor_msgs/JointState", "cdr", 30),
        "/camera": TopicInfo("/camera", "sensor_msgs/Image", "cdr", 10),
    }
    assert_ros2_values(messages, expected_ros2())
    assert log.notes == []


def test_only_the_requested_topics_are_decoded(tmp_path):
    path = write_ros2(tmp_path / "teleop.mcap", chunk_size=600)
    _, messages = read_all(path, ["/camera"])
    assert_ros2_values(messages, [e for e in expected_ros2() if e[0] == "/camera"])
    with McapLog(path) as log:  # one topic given as a plain string is that topic, not its characters
        assert [m.log_time_ns for m in log.messages("/camera")] == [m.log_time_ns for m in messages]


@pytest.mark.parametrize("options, note", [
    ({}, None),
    ({"compression": CompressionType.LZ4, "chunk_size": 200}, None),
    ({"use_chunking": False}, "no chunk index: messages read by a linear scan"),
])
def test_json_channels_decode_to_dicts(tmp_path, options, note):
    log, messages = read_all(write_json(tmp_path / "j.mcap", **options))
    topics = log.topics()
    assert (topics["/pose"].msgtype, topics["/pose"].encoding, topics["/pose"].count) == ("dust.Pose", "json", 20)
    assert (topics["/event"].msgtype, topics["/event"].count) == ("", 4)
    assert [(m.topic, m.log_time_ns, m.msg) for m in messages] == expected_json()
    assert log.notes == ([note] if note else [])


def test_ros1_channels_decode_with_ros1_types(tmp_path):
    # mcap_ros1 vendors genpy: its writer takes genpy message classes, made here from msgdefs.
    from mcap_ros1._vendor.genpy import Time
    from mcap_ros1._vendor.genpy.dynamic import generate_dynamic

    types = generate_dynamic("sensor_msgs/JointState", "Header header\nstring[] name\nfloat64[] position\n"
                             "float64[] velocity\nfloat64[] effort\n" + SEP + "\nMSG: std_msgs/Header\n"
                             "uint32 seq\ntime stamp\nstring frame_id\n")
    JointState, Header = types["sensor_msgs/JointState"], types["std_msgs/Header"]
    Float64 = generate_dynamic("std_msgs/Float64", "float64 data\n")["std_msgs/Float64"]
    path = tmp_path / "ros1.mcap"
    with open(path, "wb") as f:
        w = Ros1Writer(f)
        for i in range(5):
            t = T0 + i * 20_000_000
            w.write_message("/joint_states", JointState(header=Header(seq=i, stamp=Time(t // 10**9, t % 10**9)),
                                                        name=JOINTS[:2], position=[i * 0.5, -i * 0.25]), log_time=t)
            w.write_message("/gripper", Float64(data=i / 4), log_time=t + 5)
        w.finish()
    log, messages = read_all(path)
    assert {t: (i.msgtype, i.encoding, i.count) for t, i in log.topics().items()} == {
        "/joint_states": ("sensor_msgs/JointState", "ros1", 5), "/gripper": ("std_msgs/Float64", "ros1", 5)}
    assert [(m.topic, m.log_time_ns) for m in messages] == [
        (topic, T0 + i * 20_000_000 + dt) for i in range(5) for topic, dt in (("/joint_states", 0), ("/gripper", 5))]
    for i, (js, grip) in enumerate(zip(messages[::2], messages[1::2])):
        assert list(js.msg.position) == [i * 0.5, -i * 0.25] and list(js.msg.name) == JOINTS[:2]
        assert js.msg.header.seq == i and js.msg.header.stamp.to_nsec() == js.log_time_ns
        assert grip.msg.data == i / 4


def test_protobuf_channels_decode(tmp_path):
    pytest.importorskip("mcap_protobuf")
    from google.protobuf.timestamp_pb2 import Timestamp
    from mcap_protobuf.writer import Writer as ProtobufWriter

    path = tmp_path / "pb.mcap"
    with open(path, "wb") as f:
        w = ProtobufWriter(f)
        for i in range(3):
            w.write_message("/clock", Timestamp(seconds=100 + i, nanos=7 * i), log_time=T0 + i)
        w.finish()
    log, messages = read_all(path)
    assert (log.topics()["/clock"].msgtype, log.topics()["/clock"].encoding) == ("google.protobuf.Timestamp",
                                                                                 "protobuf")
    assert [(m.log_time_ns, m.msg.seconds, m.msg.nanos) for m in messages] == [(T0 + i, 100 + i, 7 * i)
                                                                                for i in range(3)]


def test_open_log_gives_an_mcap_reader(tmp_path):
    path = write_json(tmp_path / "j.mcap")
    with open_log(path, "mcap") as log:
        assert isinstance(log, McapLog) and log.path == path and set(log.topics()) == {"/pose", "/event"}


# -- metadata ------------------------------------------------------------------------------------


def test_metadata_records_as_name_dot_key_and_plain_key(tmp_path):
    path = write_ros2(tmp_path / "m.mcap", n=3, metadata={
        "robot": {"name": "fr3", "serial": "295341-1"}, "operator": {"name": "ann", "shift": "b"}})
    with McapLog(path) as log:
        assert log.metadata() == {"robot.name": "fr3", "robot.serial": "295341-1", "operator.name": "ann",
                                  "operator.shift": "b", "name": "fr3", "serial": "295341-1", "shift": "b"}


def test_a_later_metadata_record_of_the_same_name_updates_it(tmp_path):
    # rosbag2 writes its "rosbag2" record when a file opens and again, complete, when it closes.
    path = tmp_path / "m.mcap"
    with open(path, "wb") as f:
        w = McapWriter(f)
        w.start()
        w.add_metadata("rosbag2", {"message_count": "0", "version": "8"})
        w.add_metadata("rosbag2", {"message_count": "12"})
        w.finish()
    with McapLog(path) as log:
        assert log.metadata() == {"rosbag2.message_count": "12", "rosbag2.version": "8", "message_count": "12",
                                  "version": "8"}


def test_metadata_without_a_metadata_index_is_found_by_a_scan(tmp_path):
    # mcap's seeking reader finds no metadata when the summary has no metadata index.
    path = write_json(tmp_path / "j.mcap", index_types=IndexType.CHUNK | IndexType.MESSAGE)
    assert list(SeekingReader(open(path, "rb")).iter_metadata()) == []
    with McapLog(path) as log:
        assert log.metadata() == {"episode.task": "stack the red cube", "episode.operator": "ann",
                                  "task": "stack the red cube", "operator": "ann"}
        assert log.notes == ["1 metadata records not indexed in the summary: read by a linear scan"]


# -- files without a usable summary --------------------------------------------------------------


def test_a_file_without_summary_is_read_by_a_linear_scan(tmp_path):
    path = write_json(tmp_path / "j.mcap", **NO_SUMMARY)
    log, messages = read_all(path)
    assert log.notes == ["no summary: read by a linear scan"]
    assert {t: (i.msgtype, i.encoding, i.count) for t, i in log.topics().items()} == {
        "/pose": ("dust.Pose", "json", 20), "/event": ("", "json", 4)}
    assert [(m.topic, m.log_time_ns, m.msg) for m in messages] == expected_json()
    assert log.metadata()["episode.task"] == "stack the red cube"


@pytest.mark.parametrize("cut", ["after the last chunk", "inside the summary"])
def test_a_file_cut_before_its_footer_is_read_whole(tmp_path, cut):
    # A recorder that dies after writing its last chunk leaves no data end, summary or footer.
    path = write_ros2(tmp_path / "teleop.mcap", chunk_size=600)
    data, end = path.read_bytes(), chunk_spans(path)[-1][1]
    summary_start = struct.unpack_from("<Q", data, len(data) - 8 - 29 + 9)[0]  # the footer's first field
    path.write_bytes(data[: end if cut == "after the last chunk" else summary_start + 30])
    log, messages = read_all(path)
    assert_ros2_values(messages, expected_ros2())
    assert log.topics()["/camera"].count == 10
    no_footer = "no summary (no footer: the file is truncated or was not closed): read by a linear scan"
    if cut == "after the last chunk":
        assert log.notes[0] == no_footer and len(log.notes) == 3
        assert all(f"truncated: file ends at byte {end} without a data end record or footer; " in n
                   for n in log.notes[1:])
    else:  # every message was written: nothing is lost
        assert log.notes == [no_footer]


@pytest.mark.parametrize("options, missing", [
    ({"repeat_channels": False}, "summary lacks channel records 1, 2"),
    ({"repeat_schemas": False}, "summary lacks schema records 1"),
    ({"repeat_channels": False, "index_types": IndexType.CHUNK}, "summary lacks channel records 1, 2"),
])
def test_a_summary_without_channels_or_schemas_is_not_trusted(tmp_path, options, missing):
    path = write_json(tmp_path / "j.mcap", **options)
    # The mcap library's seeking reader fails on these valid files (mcap 1.6.0: KeyError).
    with open(path, "rb") as f, pytest.raises(KeyError):
        list(SeekingReader(f).iter_messages(topics=["/pose"]))
    log, messages = read_all(path)
    assert log.notes == [f"{missing}: read by a linear scan"]
    assert [(m.topic, m.log_time_ns, m.msg) for m in messages] == expected_json()
    assert log.topics()["/pose"].count == 20


def test_the_seeking_reader_failing_falls_back_to_a_linear_scan(tmp_path):
    # Without CRCs nothing tells that the chunk index is wrong until the seeking reader trips on it.
    path = write_json(tmp_path / "j.mcap", enable_crcs=False, compression=CompressionType.NONE)
    data = bytearray(path.read_bytes())
    with open(path, "rb") as f:
        index = SeekingReader(f).get_summary().chunk_indexes[0]
    at = data.rindex(struct.pack("<QQQ", index.message_start_time, index.message_end_time, index.chunk_start_offset))
    data[at + 16: at + 24] = struct.pack("<Q", 1)  # the chunk start offset now points into the header
    path.write_bytes(bytes(data))
    log, messages = read_all(path)
    assert [(m.topic, m.log_time_ns, m.msg) for m in messages] == expected_json()
    assert len(log.notes) == 1 and log.notes[0].startswith("seeking reader failed (UnicodeDecodeError")
    assert log.notes[0].endswith("): fell back to a linear scan")


def test_a_summary_with_a_crc_mismatch_is_ignored(tmp_path):
    path = write_json(tmp_path / "j.mcap", compression=CompressionType.NONE)
    data = bytearray(path.read_bytes())
    with open(path, "rb") as f:
        index = SeekingReader(f).get_summary().chunk_indexes[0]
    at = data.rindex(struct.pack("<QQQ", index.message_start_time, index.message_end_time, index.chunk_start_offset))
    data[at + 16: at + 24] = struct.pack("<Q", 1)
    path.write_bytes(bytes(data))
    log, messages = read_all(path)
    assert log.notes == ["summary CRC mismatch: summary ignored: read by a linear scan"]
    assert [(m.topic, m.log_time_ns, m.msg) for m in messages] == expected_json()


def test_messages_out_of_log_time_order_in_the_file_are_noted(tmp_path):
    path = tmp_path / "j.mcap"
    with open(path, "wb") as f:
        w = McapWriter(f, chunk_size=100, **NO_SUMMARY)
        w.start()
        a = w.register_channel("/a", "json", 0)
        for t in (10, 20, 30, 15, 40):  # a late message lands in a later chunk
            w.add_message(a, t, json.dumps(t).encode(), t)
        w.finish()
    log, messages = read_all(path)
    assert [m.log_time_ns for m in messages] == [10, 20, 30, 15, 40]
    assert log.notes[1] == ("messages are not in log-time order in the file (/a at 15 ns follows 30 ns): "
                            "yielded in file order, each chunk sorted")


# -- damaged files -------------------------------------------------------------------------------


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.NONE])
def test_a_truncated_file_gives_its_complete_messages_and_says_so(tmp_path, compression):
    path = write_ros2(tmp_path / "teleop.mcap", compression=compression, chunk_size=600)
    spans = chunk_spans(path)
    start, end, _ = spans[len(spans) // 2]
    last_complete = spans[len(spans) // 2 - 1][2].message_end_time
    path.write_bytes(path.read_bytes()[: (start + end) // 2])
    log, messages = read_all(path)
    want = [e for e in expected_ros2() if e[1] <= last_complete]
    assert 0 < len(want) < len(expected_ros2())
    assert_ros2_values(messages, want)  # nothing from the cut chunk, nothing garbled
    cut = f"truncated: file ends inside a CHUNK record at byte {start} of {(start + end) // 2} (the record is dropped)"
    assert log.notes[0].startswith("no summary (no footer")
    assert f"{cut}; counted the {len(want)} complete messages up to log time " in log.notes[1]
    assert log.notes[2] == (f"{cut}; read {len(want)} messages of /camera, /cmd, /joint_states up to log time "
                            f"{last_complete} ns")
    assert sum(i.count for i in log.topics().values()) == len(want)


@pytest.mark.parametrize("summary", [True, False])
@pytest.mark.parametrize("compression", [CompressionType.NONE, CompressionType.ZSTD, CompressionType.LZ4])
def test_a_chunk_crc_mismatch_is_refused_naming_file_position_and_time(tmp_path, compression, summary):
    path = write_json(tmp_path / "j.mcap", chunk_size=300, compression=compression,
                      **({} if summary else NO_SUMMARY))
    spans = chunk_spans(path)
    start, end, chunk = spans[1]
    data = bytearray(path.read_bytes())
    data[end - 20] ^= 0xFF  # inside the chunk's records (compressed or not)
    path.write_bytes(bytes(data))
    with McapLog(path) as log:
        got = []
        with pytest.raises(ConvertError) as err:
            for m in log.messages(["/pose", "/event"]):
                got.append((m.topic, m.log_time_ns, m.msg))
    message = str(err.value)
    assert str(path) in message and f"chunk at byte {start} " in message and "is corrupt" in message
    assert f"(log time {chunk.message_start_time} ns to {chunk.message_end_time} ns)" in message
    if compression != CompressionType.ZSTD:  # zstd mostly fails to decompress before the CRC is checked
        assert "CRCValidationError: crc validation failed in Chunk" in message
    if summary:  # the seeking reader yields the chunks before it; nothing garbled either way
        assert got == [e for e in expected_json() if e[1] < chunk.message_start_time]


def test_a_file_that_is_not_mcap_is_refused(tmp_path):
    path = tmp_path / "x.mcap"
    path.write_bytes(b"#ROSBAG V2.0\n" + bytes(100))
    with pytest.raises(ConvertError, match="x.mcap: not an MCAP file"):
        McapLog(path)


# -- refusing topics -----------------------------------------------------------------------------


def test_an_unknown_topic_is_refused_naming_it_and_the_file(tmp_path):
    path = write_json(tmp_path / "j.mcap")
    with McapLog(path) as log, pytest.raises(ConvertError) as err:
        log.messages(["/pose", "/wrist_camera"])
    assert str(err.value) == f"{path}: no topic /wrist_camera in the file (it has /event, /pose)"


def test_an_undecodable_encoding_is_refused_only_when_its_topic_is_asked_for(tmp_path):
    path = tmp_path / "m.mcap"
    with open(path, "wb") as f:
        w = McapWriter(f)
        w.start()
        packed = w.register_channel("/packed", "msgpack", 0)
        plain = w.register_channel("/plain", "json", 0)
        w.add_message(packed, 1, b"\x81\xa1a\x01", 1)
        w.add_message(plain, 2, b'{"a": 1}', 2)
        w.finish()
    with McapLog(path) as log:
        why = "cannot decode message encoding 'msgpack' with no schema; this reader decodes cdr, ros1, json"
        assert log.topics()["/packed"].error.startswith(why) and log.topics()["/plain"].error is None
        assert [m.msg for m in log.messages(["/plain"])] == [{"a": 1}]
        with pytest.raises(ConvertError) as err:
            log.messages(["/packed"])
    assert str(err.value).startswith(f"{path}: topic /packed: {why}")


def test_a_message_that_does_not_decode_is_refused_naming_topic_and_time(tmp_path):
    path = tmp_path / "j.mcap"
    with open(path, "wb") as f:
        w = McapWriter(f)
        w.start()
        ch = w.register_channel("/pose", "json", 0)
        w.add_message(ch, T0, b'{"i": 0}', T0)
        w.add_message(ch, T0 + 5, b'{"i": ', T0)
        w.finish()
    with McapLog(path) as log, pytest.raises(TopicError) as err:
        list(log.messages(["/pose"]))
    assert err.value.topic == "/pose"
    assert str(err.value).startswith(f"{path}: topic /pose at {T0 + 5} ns: cannot decode the message: JSONDecodeError")


# -- real rosbag2 files --------------------------------------------------------------------------

BAGS = REALDATA / "rosbag2_test_bags"
REAL_FILES = sorted(BAGS.glob("mcap__*/*.mcap"))


def bag_topics(mcap_path: Path) -> dict[str, tuple[str, int]]:
    """topic -> (type, count over the bag's files) from rosbag2's metadata.yaml beside the file."""
    info = yaml.safe_load((mcap_path.parent / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    return {t["topic_metadata"]["name"]: (t["topic_metadata"]["type"], t["message_count"])
            for t in info["topics_with_message_count"]}


def test_rosbag2_mcap_files_are_all_there():
    assert len(REAL_FILES) == 10  # an empty list would skip the test below, not fail it


@pytest.mark.parametrize("path", REAL_FILES, ids=lambda p: p.parent.name + "/" + p.name)
def test_rosbag2_mcap_files_read_whole(path):
    expected = bag_topics(path)
    with McapLog(path) as log:
        topics = log.topics()
        assert {t: normalize_msgtype(ty) for t, (ty, _) in expected.items()} == {
            t: i.msgtype for t, i in topics.items()}
        if "wbag" not in path.parent.name:  # a split bag's yaml counts cover all of its files
            assert {t: n for t, (_, n) in expected.items()} == {t: i.count for t, i in topics.items()}
        if "wrong_rmw" in path.parent.name:
            # rosbag2's own test of a bag whose serialization format is not one it can read.
            for topic, info in topics.items():
                assert info.error.startswith("cannot decode message encoding 'wrong_format' with schema test_msgs/")
                with pytest.raises(ConvertError) as err:
                    log.messages([topic])
                assert str(err.value) == f"{path}: topic {topic}: {info.error}"
            return
        assert all(info.error is None for info in topics.values())
        messages = list(log.messages(topics))
        assert len(messages) == sum(i.count for i in topics.values())
        times = [m.log_time_ns for m in messages]
        assert times == sorted(times)
        assert log.notes == [] or all("ros2/rosbag2#2365" in n for n in log.notes)


def test_rosbag2_values_decode():
    with McapLog(BAGS / "mcap__talker" / "talker.mcap") as log:
        assert [m.msg.data for m in log.messages(["/topic"])] == [f"Hello, world! {i}" for i in range(10)]
    with McapLog(BAGS / "mcap__bag_with_topics_and_service_events" / "bag_with_topics_and_service_events.mcap") as log:
        events = list(log.messages(["/test_service1/_service_event"]))
        assert "ros2/rosbag2#2365" in log.notes[0]
        # Each call: REQUEST_SENT (0) with its request, then RESPONSE_RECEIVED (3) with its response.
        assert [(e.msg.info.event_type, e.msg.info.sequence_number, len(e.msg.request), len(e.msg.response))
                for e in events] == [(0, 1, 1, 0), (3, 1, 0, 1), (0, 2, 1, 0), (3, 2, 0, 1)]
        for e in events:
            stamp = e.msg.info.stamp.sec * 10**9 + e.msg.info.stamp.nanosec
            assert 0 < e.log_time_ns - stamp < 10**6  # stamped just before rosbag2 received it
        # The record written on close, not the empty one written on open.
        assert "message_count: 10" in log.metadata()["rosbag2.serialized_metadata"]
