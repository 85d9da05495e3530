"""RosbagLog: bags from rosbags' writers round-trip; real recorders' bags read or are refused clearly."""
from __future__ import annotations

import shutil
import sqlite3
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import yaml
from rosbags import rosbag1, rosbag2
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin
from rosbags.typesys import Stores, get_typestore

from conftest import REALDATA
from dustdata.convert import ConvertError
from dustdata.convert.logs import TopicInfo, open_log
from dustdata.convert.rosbag import RosbagLog

T0 = 1_700_000_000 * 10**9
TYPES = {"/joint_states": "sensor_msgs/msg/JointState", "/gripper": "std_msgs/msg/Float64",
         "/camera/image": "sensor_msgs/msg/Image"}
# Log times of each topic: interleaved, and written below in an order that is not time order.
TIMES = {"/joint_states": [T0 + i * 10_000_000 for i in range(6)],
         "/gripper": [T0 + 5_000_000 + i * 20_000_000 for i in range(3)],
         "/camera/image": [T0 + 1_000_000 + i * 30_000_000 for i in range(2)]}
QOS = Qos(QosHistory.KEEP_LAST, 10, QosReliability.RELIABLE, QosDurability.VOLATILE, QosTime(0, 0),
          QosTime(0, 0), QosLiveliness.AUTOMATIC, QosTime(0, 0), False)


def _sample(ts, topic: str, i: int, ros1: bool):
    T = ts.types
    t = TIMES[topic][i]
    stamp = T["builtin_interfaces/msg/Time"](sec=t // 10**9, nanosec=t % 10**9)
    header = (T["std_msgs/msg/Header"](seq=i, stamp=stamp, frame_id="base") if ros1
              else T["std_msgs/msg/Header"](stamp=stamp, frame_id="base"))
    if topic == "/joint_states":
        return T["sensor_msgs/msg/JointState"](
            header=header, name=["j1", "j2"], position=np.array([0.1 * i, -0.2 * i]),
            velocity=np.array([1.0, 2.0]), effort=np.array([], dtype=np.float64))
    if topic == "/gripper":
        return T["std_msgs/msg/Float64"](data=0.25 * i)
    pixels = np.arange(18, dtype=np.uint8) + 10 * i
    return T["sensor_msgs/msg/Image"](header=header, height=2, width=3, encoding="rgb8",
                                      is_bigendian=0, step=9, data=pixels)


def _writes(skip=()):
    """(topic, index) in writing order: topic by topic, newest first, so not in time order."""
    return [(topic, i) for topic in TYPES if topic not in skip
            for i in reversed(range(len(TIMES[topic])))]


def _check_messages(log, ros1: bool, topics=tuple(TYPES)):
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    got = list(log.messages(topics))
    want = sorted((TIMES[tp][i], tp, i) for tp in topics for i in range(len(TIMES[tp])))
    assert [(m.log_time_ns, m.topic) for m in got] == [(t, tp) for t, tp, _ in want]
    for m, (t, topic, i) in zip(got, want):
        ref = _sample(ts, topic, i, ros1)
        assert m.msgtype == TYPES[topic].replace("/msg/", "/")
        if topic == "/joint_states":
            assert list(m.msg.name) == ["j1", "j2"]
            np.testing.assert_array_equal(m.msg.position, ref.position)
            assert (m.msg.header.stamp.sec, m.msg.header.stamp.nanosec) == divmod(t, 10**9)
        elif topic == "/gripper":
            assert m.msg.data == ref.data
        else:
            assert (m.msg.height, m.msg.width, m.msg.encoding) == (2, 3, "rgb8")
            np.testing.assert_array_equal(m.msg.data, ref.data)


def write_ros1(path: Path, compression=None) -> Path:
    ts = get_typestore(Stores.ROS1_NOETIC)
    w = rosbag1.Writer(path)
    if compression:
        w.set_compression(compression)  # before opening
    with w:
        conns = {tp: w.add_connection(tp, TYPES[tp], typestore=ts) for tp in TYPES}
        for topic, i in _writes():
            w.write(conns[topic], TIMES[topic][i],
                    ts.serialize_ros1(_sample(ts, topic, i, True), TYPES[topic]))
    return path


def write_ros2(path: Path, storage=StoragePlugin.SQLITE3, version=9, compression=None,
               skip=(), custom=None) -> Path:
    ts = get_typestore(Stores.ROS2_HUMBLE)
    w = rosbag2.Writer(path, version=version, storage_plugin=storage)
    if compression:
        w.set_compression(compression, CompressionFormat.ZSTD)  # before opening
    with w:
        for key, value in (custom or {}).items():
            w.set_custom_data(key, value)
        conns = {tp: w.add_connection(tp, TYPES[tp], typestore=ts, offered_qos_profiles=[QOS])
                 for tp in TYPES}
        for topic, i in _writes(skip):
            w.write(conns[topic], TIMES[topic][i],
                    ts.serialize_cdr(_sample(ts, topic, i, False), TYPES[topic]))
    return path


def test_ros1_bag_round_trips(tmp_path):
    bag = write_ros1(tmp_path / "teleop.bag")
    with open_log(bag, "rosbag") as log:
        assert log.topics() == {
            "/joint_states": TopicInfo("/joint_states", "sensor_msgs/JointState", "ros1", 6),
            "/gripper": TopicInfo("/gripper", "std_msgs/Float64", "ros1", 3),
            "/camera/image": TopicInfo("/camera/image", "sensor_msgs/Image", "ros1", 2)}
        assert log.metadata() == {"start_time_ns": str(T0), "duration_ns": str(50_000_000)}
        assert log.notes == []
        _check_messages(log, ros1=True)
        _check_messages(log, ros1=True, topics=["/gripper"])


@pytest.mark.parametrize("fmt", [rosbag1.Writer.CompressionFormat.BZ2,
                                 rosbag1.Writer.CompressionFormat.LZ4], ids=["bz2", "lz4"])
def test_ros1_compressed_bag_round_trips(tmp_path, fmt):
    with RosbagLog(write_ros1(tmp_path / "c.bag", fmt)) as log:
        _check_messages(log, ros1=True)


@pytest.mark.parametrize("storage", [StoragePlugin.SQLITE3, StoragePlugin.MCAP], ids=["sqlite3", "mcap"])
@pytest.mark.parametrize("version", [8, 9], ids=["v8", "v9"])
def test_ros2_bag_round_trips(tmp_path, storage, version):
    bag = write_ros2(tmp_path / "teleop", storage, version, custom={"operator": "ana"})
    with RosbagLog(bag) as log:
        assert log.topics() == {
            "/joint_states": TopicInfo("/joint_states", "sensor_msgs/JointState", "cdr", 6),
            "/gripper": TopicInfo("/gripper", "std_msgs/Float64", "cdr", 3),
            "/camera/image": TopicInfo("/camera/image", "sensor_msgs/Image", "cdr", 2)}
        assert log.metadata() == {"operator": "ana", "ros_distro": "rosbags",
                                  "start_time_ns": str(T0), "duration_ns": str(50_000_000)}
        assert log.notes == []
        _check_messages(log, ros1=False)
        _check_messages(log, ros1=False, topics=["/joint_states", "/camera/image"])


@pytest.mark.parametrize("storage", [StoragePlugin.SQLITE3, StoragePlugin.MCAP], ids=["sqlite3", "mcap"])
@pytest.mark.parametrize("mode", [CompressionMode.MESSAGE, CompressionMode.FILE], ids=["message", "file"])
def test_ros2_compressed_bag_round_trips(tmp_path, storage, mode):
    with RosbagLog(write_ros2(tmp_path / "c", storage, compression=mode)) as log:
        _check_messages(log, ros1=False)


def test_ros2_bag_split_over_files_reads_in_time_order(tmp_path):
    # rosbags' writer does not split; two of its bags, one file each, become one bag whose
    # files overlap in time, as the files of a bag rosbag2 split while recording can.
    a = write_ros2(tmp_path / "part_a", skip=["/gripper", "/camera/image"])
    b = write_ros2(tmp_path / "part_b", skip=["/joint_states"])
    meta_a, meta_b = (yaml.safe_load((p / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
                      for p in (a, b))
    shutil.move(b / "part_b.db3", a / "part_b.db3")
    meta_a["relative_file_paths"] += meta_b["relative_file_paths"]
    meta_a["files"] += meta_b["files"]
    meta_a["message_count"] += meta_b["message_count"]
    counts = {t["topic_metadata"]["name"]: t for t in meta_a["topics_with_message_count"]}
    for t in meta_b["topics_with_message_count"]:
        counts[t["topic_metadata"]["name"]]["message_count"] += t["message_count"]
    (a / "metadata.yaml").write_text(yaml.safe_dump({"rosbag2_bagfile_information": meta_a}))
    with RosbagLog(a) as log:
        assert {k: v.count for k, v in log.topics().items()} == {"/joint_states": 6, "/gripper": 3,
                                                                "/camera/image": 2}
        _check_messages(log, ros1=False)


def test_types_the_bag_does_not_define_come_from_the_default_typestore(tmp_path):
    bag = write_ros2(tmp_path / "partial")
    db = sqlite3.connect(bag / "partial.db3")  # drop one type's stored definition, on purpose
    db.execute("DELETE FROM message_definitions WHERE topic_type = 'std_msgs/msg/Float64'")
    db.commit()
    db.close()
    with RosbagLog(bag) as log:
        assert log.notes == ["no usable message definitions in the bag for std_msgs/msg/Float64: "
                             "types from ROS2_HUMBLE"]
        _check_messages(log, ros1=False)
    with RosbagLog(bag, default_typestore="EMPTY") as log:
        assert "types in neither the bag nor EMPTY: std_msgs/msg/Float64" in log.notes
        _check_messages(log, ros1=False, topics=["/joint_states"])
        with pytest.raises(ConvertError, match=r"partial: topic /gripper: no usable definition "
                                               r"of std_msgs/msg/Float64 in the bag or in typestore EMPTY"):
            log.messages(["/gripper"])


def test_unknown_typestore_is_refused_listing_the_valid_ones(tmp_path):
    with pytest.raises(ConvertError, match=r"unknown typestore 'ROS2_ROLLING'; valid: .*ROS1_NOETIC.*"
                                           r"ROS2_HUMBLE.*ROS2_JAZZY"):
        RosbagLog(write_ros2(tmp_path / "b"), default_typestore="ROS2_ROLLING")


def test_missing_topic_is_refused_naming_the_bag_and_its_topics(tmp_path):
    bag = write_ros1(tmp_path / "t.bag")
    with RosbagLog(bag) as log, pytest.raises(
            ConvertError, match=r"t\.bag: no topic '/wrist_cam' in the bag \(topics: /camera/image, "
                                r"/gripper, /joint_states\)"):
        log.messages(["/gripper", "/wrist_cam"])


def test_what_is_not_a_bag_is_refused(tmp_path):
    (tmp_path / "notes.txt").write_text("hello")
    (tmp_path / "fake.bag").write_text("not a bag at all\n")
    (tmp_path / "folder").mkdir()
    cases = {tmp_path / "notes.txt": r"notes\.txt: not a rosbag \(expected a ROS 1 \.bag file",
             tmp_path / "fake.bag": r"fake\.bag: cannot read the bag: File magic is invalid",
             tmp_path / "folder": r"folder: not a ROS 2 bag folder \(no metadata\.yaml\)",
             tmp_path / "gone.bag": r"gone\.bag: no such file or folder"}
    for path, message in cases.items():
        with pytest.raises(ConvertError, match=message):
            RosbagLog(path)


def test_corrupt_bags_are_refused_naming_the_file(tmp_path):
    bag = write_ros1(tmp_path / "cut.bag")  # cut before the index at the end, on purpose
    bag.write_bytes(bag.read_bytes()[:-200])
    with pytest.raises(ConvertError, match=r"cut\.bag: cannot read the bag: Bag index looks damaged"):
        RosbagLog(bag)
    folder = write_ros2(tmp_path / "junk")
    (folder / "junk.db3").write_bytes(b"\x00garbage" * 512)
    with pytest.raises(ConvertError, match=r"junk: cannot read the bag: Cannot open database"):
        RosbagLog(folder)
    folder = write_ros2(tmp_path / "cutmcap", StoragePlugin.MCAP)
    data = (folder / "cutmcap.mcap").read_bytes()
    (folder / "cutmcap.mcap").write_bytes(data[: len(data) // 2])
    with pytest.raises(ConvertError, match=r"cutmcap: cannot read the bag: File end magic is invalid"):
        RosbagLog(folder)


def test_bag_damaged_inside_a_chunk_is_refused_while_reading(tmp_path):
    bag = write_ros1(tmp_path / "chunk.bag", rosbag1.Writer.CompressionFormat.BZ2)
    data = bytearray(bag.read_bytes())
    start = data.index(b"BZh9")  # the chunk's bz2 stream; its index stays intact
    data[start + 40:start + 56] = b"\xff" * 16
    bag.write_bytes(bytes(data))
    with RosbagLog(bag) as log, pytest.raises(
            ConvertError, match=r"chunk\.bag: corrupt bag: OSError: Invalid data stream"):
        list(log.messages(log.topics()))


def test_message_that_does_not_match_its_type_is_refused_with_topic_and_time(tmp_path):
    ts = get_typestore(Stores.ROS2_HUMBLE)
    with rosbag2.Writer(tmp_path / "mixed", version=9) as w:
        conn = w.add_connection("/gripper", "std_msgs/msg/Float64", typestore=ts)
        w.write(conn, T0, ts.serialize_cdr(ts.types["std_msgs/msg/Float64"](data=1.0), "std_msgs/msg/Float64"))
        text = ts.types["std_msgs/msg/String"](data="a string, not a float")
        w.write(conn, T0 + 7, ts.serialize_cdr(text, "std_msgs/msg/String"))  # wrong type, on purpose
    with RosbagLog(tmp_path / "mixed") as log:
        messages = log.messages(["/gripper"])
        assert next(messages).msg.data == 1.0
        with pytest.raises(ConvertError, match=rf"mixed: topic /gripper at {T0 + 7} ns: cannot decode "
                                               r"std_msgs/msg/Float64"):
            next(messages)


# The real files other tools wrote (tests/data/README.md).
ROS1 = REALDATA / "rosbag1_rosbagjs"
ROS2 = REALDATA / "rosbag2_test_bags"


def _read_all(path: Path):
    with RosbagLog(path) as log:
        topics, messages = log.topics(), list(log.messages(log.topics()))
    times = [m.log_time_ns for m in messages]
    assert times == sorted(times)
    return topics, messages


def test_real_ros1_example_bags_agree_across_compressions():
    per_bag = {name: _read_all(ROS1 / name) for name in ("example.bag", "example-bz2.bag",
                                                          "example-lz4.bag")}
    sequences = set()
    for topics, messages in per_bag.values():
        assert len(messages) == sum(t.count for t in topics.values()) == 8647
        assert Counter(m.topic for m in messages) == {k: t.count for k, t in topics.items()}
        assert {t.encoding for t in topics.values()} == {"ros1"}
        sequences.add(tuple((m.topic, m.log_time_ns) for m in messages))
    assert len(sequences) == 1
    _, messages = per_bag["example.bag"]
    assert (messages[-1].log_time_ns - messages[0].log_time_ns) / 1e9 == pytest.approx(21.7, abs=0.05)
    pose = next(m for m in messages if m.topic == "/turtle1/pose")
    assert pose.msgtype == "turtlesim/Pose" and isinstance(pose.msg.x, float)


def test_real_ros1_unsorted_chunks_come_in_time_order():
    topics, messages = _read_all(ROS1 / "example-unsorted-chunks.bag")
    assert topics == {"foo": TopicInfo("foo", "std_msgs/String", "ros1", 3)}
    assert [(m.log_time_ns, m.msg.data) for m in messages] == [
        (1_000_000_000, "1"), (2_000_000_000, "2"), (3_000_000_000, "3")]


def test_real_ros1_bag_without_messages():
    with RosbagLog(ROS1 / "no-messages.bag") as log:
        assert (log.topics(), log.metadata(), list(log.messages([]))) == ({}, {}, [])


@pytest.mark.parametrize("name, total", [
    ("mcap__talker", 20), ("mcap__cdr_test", 7), ("sqlite3__cdr_test", 7), ("mcap__convert_a", 150),
    ("mcap__wbag", 6074), ("sqlite3__wbag", 6074)])
def test_real_ros2_bags_decode_every_message(name, total):
    topics, messages = _read_all(ROS2 / name)
    assert len(messages) == sum(t.count for t in topics.values()) == total
    assert Counter(m.topic for m in messages) == {k: t.count for k, t in topics.items() if t.count}


def test_real_ros2_talker_values():
    _, messages = _read_all(ROS2 / "mcap__talker")
    said = [m.msg.data for m in messages if m.topic == "/topic"]
    assert said == [f"Hello, world! {i}" for i in range(10)]
    assert [m.msg.msg for m in messages if m.topic == "/rosout"] == [f"Publishing: '{s}'" for s in said]


def test_real_ros2_split_bag_metadata_comes_from_its_files():
    # Its metadata.yaml gives the last file's start and duration (2623, 411); the files span 1000..2998.
    with RosbagLog(ROS2 / "sqlite3__wbag") as log:
        assert log.metadata() == {"start_time_ns": "1000", "duration_ns": "1998"}
        assert log.notes == ["no message definitions in the bag: types from ROS2_HUMBLE"]


def test_real_ros2_sqlite_talker_refuses_the_topic_its_stored_definition_does_not_fit():
    # Its message_definitions table holds placeholders ("uint8 level" for rcl_interfaces/msg/Log).
    with RosbagLog(ROS2 / "sqlite3__talker") as log:
        assert {k: t.count for k, t in log.topics().items()} == {"/topic": 10, "/rosout": 10,
                                                                "/parameter_events": 0}
        assert len(list(log.messages(["/topic"]))) == 10
        with pytest.raises(ConvertError, match=r"sqlite3__talker: topic /rosout at 1585866235112\d+ ns: "
                                               r"cannot decode rcl_interfaces/msg/Log"):
            list(log.messages(["/rosout"]))


def test_real_ros2_sqlite_bag_without_definitions_of_test_msgs():
    with RosbagLog(ROS2 / "sqlite3__convert_a") as log:
        assert {k: t.count for k, t in log.topics().items()} == {"a_empty": 100, "b_basictypes": 50}
        assert log.notes[0] == "no message definitions in the bag: types from ROS2_HUMBLE"
        with pytest.raises(ConvertError, match=r"topic a_empty: no usable definition of "
                                               r"test_msgs/msg/Empty in the bag or in typestore ROS2_HUMBLE"):
            log.messages(["a_empty"])


@pytest.mark.parametrize("name", ["mcap__bag_with_topics_and_service_events",
                                  "sqlite3__bag_with_topics_and_service_events"])
def test_real_ros2_bag_with_service_events(name):
    # The mcap file stores the service's .srv text as the event type's definition, the sqlite3
    # file none; neither is in a typestore, so only the service-event topics are refused.
    with RosbagLog(ROS2 / name) as log:
        topics = log.topics()
        assert sum(t.count for t in topics.values()) == 10
        assert topics["/test_service1/_service_event"].msgtype == "test_msgs/srv/BasicTypes_Event"
        assert "types in neither the bag nor ROS2_HUMBLE: test_msgs/srv/BasicTypes_Event" in log.notes
        if name.startswith("mcap"):
            assert any("ros2/rosbag2#2365" in note for note in log.notes)
        strings = list(log.messages(["/test_topic1", "/test_topic2", "/events/write_split"]))
        assert [m.topic for m in strings] == ["/test_topic1", "/test_topic2"]
        assert strings[0].msg.string_value_default1 == "Hello world!"
        with pytest.raises(ConvertError, match=r"topic /test_service1/_service_event: no usable "
                                               r"definition of test_msgs/srv/BasicTypes_Event"):
            log.messages(["/test_service1/_service_event"])


def test_real_ros2_empty_sqlite_bag_with_wal_files():
    with RosbagLog(ROS2 / "sqlite3__empty_bag") as log:
        assert {k: t.count for k, t in log.topics().items()} == {"/parameter_events": 0, "/rosout": 0}
        assert list(log.messages(log.topics())) == []
        assert log.metadata() == {}


@pytest.mark.parametrize("name", ["mcap__wrong_rmw_test", "sqlite3__wrong_rmw_test"])
def test_real_ros2_bag_with_a_serialization_format_other_than_cdr_is_refused(name):
    with pytest.raises(ConvertError, match=rf"{name}: serialization format {{'wrong_format'}} is "
                                           r"not cdr; only CDR-serialized ROS 2 bags can be read"):
        RosbagLog(ROS2 / name)
