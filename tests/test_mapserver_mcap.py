"""The map server's MCAP log: opens with mcap's own reader, holds every received sample raw
(one channel per kind and robot) plus the outputs and Foxglove-schema views; a truncated,
unfinished or partly corrupt file is recovered up to the damage, never fatal."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from mcap.reader import make_reader

import protocol
from mapserver.recorder import JOURNAL_TOPIC, LogReader, McapRecorder, RecorderConfig, read_json
from mapserver.server import MapServer, ServerConfig, ZenohConfig

from conftest import free_tcp_endpoint

pytestmark = pytest.mark.timeout(120)

FOXGLOVE_TOPICS = {
    "/map/r1/keyframes": "foxglove.PointCloud", "/map/r2/keyframes": "foxglove.PointCloud",
    "/map/cloud": "foxglove.PointCloud", "/map/r1/trajectory": "foxglove.PosesInFrame",
    "/map/r2/trajectory": "foxglove.PosesInFrame", "/map/graph": "foxglove.SceneUpdate",
    "/tf": "foxglove.FrameTransforms",
}
RAW_TOPICS = {"/pinnet/r1/keyframe", "/pinnet/r2/keyframe", "/pinnet/r1/scan", "/pinnet/r2/scan", "/pinnet/r1/ack",
              "/pinnet/r2/ack", "/pinnet/map/update", "/pinnet/map/loops"}


def test_the_log_opens_with_mcaps_reader_with_raw_and_foxglove_channels(fleet_run):
    with open(fleet_run.record, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        channels = {c.topic: c for c in summary.channels.values()}
        counts = {summary.channels[cid].topic: n for cid, n in summary.statistics.channel_message_counts.items()}
        assert set(channels) >= RAW_TOPICS | set(FOXGLOVE_TOPICS) | {JOURNAL_TOPIC}
        for topic, schema_name in FOXGLOVE_TOPICS.items():
            schema = summary.schemas[channels[topic].schema_id]
            assert (schema.name, schema.encoding, channels[topic].message_encoding) == \
                (schema_name, "protobuf", "protobuf")
            assert len(schema.data) > 100     # the protobuf FileDescriptorSet Foxglove decodes with
        for topic in RAW_TOPICS:
            assert channels[topic].message_encoding == "msgpack"
        meta = channels["/pinnet/r2/keyframe"].metadata
        assert meta["key"] == "pinnet/f1/r2/keyframe/{seq}" and meta["robot"] == "r2" and meta["kind"] == "Keyframe"
        journal_schema = summary.schemas[channels[JOURNAL_TOPIC].schema_id]
        assert (channels[JOURNAL_TOPIC].message_encoding, journal_schema.encoding) == ("json", "jsonschema")
        assert counts["/pinnet/r1/keyframe"] == counts["/pinnet/r2/keyframe"] == 6
        assert counts["/pinnet/map/loops"] == len(fleet_run.loop_pairs)
        # Received samples are stored byte for byte, in arrival order, with the seq as MCAP sequence.
        for robot in ("r1", "r2"):
            logged = [(m.sequence, m.data) for _, _, m in reader.iter_messages(topics=[f"/pinnet/{robot}/keyframe"])]
            assert logged == [(kf.seq, protocol.encode(kf)) for kf in fleet_run.data["keyframes"][robot]]
        _, _, cloud = next(reader.iter_messages(topics=["/map/cloud"]))
        assert len(cloud.data) > 12 * 1000    # the merged map: thousands of float32 xyz points


def test_our_reader_sees_the_same_messages_in_file_order(fleet_run):
    reader = LogReader(fleet_run.record)
    ours = [(m.topic, m.log_time, m.data) for m in reader]
    assert reader.report.complete and not reader.report.truncated and reader.report.dropped_bytes == 0
    with open(fleet_run.record, "rb") as f:
        theirs = [(c.topic, m.log_time, m.data) for _, c, m in make_reader(f).iter_messages(log_time_order=True)]
    assert ours == theirs                      # log times increase with file order
    ops = [read_json(m)["op"] for m in LogReader(fleet_run.record) if m.topic == JOURNAL_TOPIC]
    assert ops.count("kf") == 12 and ops.count("loop") == len(fleet_run.loop_pairs) and ops[-1] == "opt"


@pytest.mark.parametrize("fraction", [0.35, 0.7, 0.97])
def test_a_truncated_log_is_recovered_up_to_the_damage_and_resumable(fleet_run, tmp_path, fraction):
    full = [(m.topic, m.data) for m in LogReader(fleet_run.record)]
    cut = tmp_path / "cut.mcap"
    data = fleet_run.record.read_bytes()
    cut.write_bytes(data[: int(len(data) * fraction)])
    reader = LogReader(cut)
    part = [(m.topic, m.data) for m in reader]
    assert 0 < len(part) < len(full) and part == full[: len(part)]   # a clean prefix, nothing invented
    assert not reader.report.complete and reader.report.good_bytes <= len(data) * fraction
    # A server resumes from it: the recovered keyframes are acknowledged state, nothing fails.
    kf_samples = sum(1 for t, _ in part if t.endswith("/keyframe"))
    kf_ops = sum(1 for t, d in part if t == JOURNAL_TOPIC and b'"op":"kf"' in d)
    server = MapServer(ServerConfig(fleet="f1", record=tmp_path / "resumed.mcap", resume=cut,
                                    zenoh=ZenohConfig(listen=(free_tcp_endpoint(),)), scan_timeout_s=0.2,
                                    scan_attempts=1))
    server.start()
    try:
        assert server.resume_report is not None and not server.resume_report.complete
        assert server.wait_idle(30)
        robots = server.status()["robots"]
        assert sum(r["acked"] for r in robots.values()) == kf_samples
        assert sum(r["keyframes"] for r in robots.values()) >= kf_ops
    finally:
        server.stop()
    assert LogReader(tmp_path / "resumed.mcap").report is not None


def test_a_killed_writer_leaves_every_committed_message_readable(tmp_path):
    path = tmp_path / "killed.mcap"
    rec = McapRecorder(path, RecorderConfig(chunk_size=1 << 20))
    for i in range(20):
        rec.write("/t", bytes([i]) * 100, sequence=i)
        if i % 5 == 4:
            rec.commit()
    rec.write("/t", b"never committed")
    snapshot = tmp_path / "snapshot.mcap"
    shutil.copyfile(path, snapshot)          # what a kill -9 now would leave on disk
    reader = LogReader(snapshot)
    assert [m.sequence for m in reader] == list(range(20))
    assert not reader.report.complete and not reader.report.truncated
    rec.close()
    assert len(list(LogReader(path))) == 21 and LogReader(path).report is not None


def test_a_corrupt_chunk_is_skipped_and_the_rest_recovered(tmp_path):
    path = tmp_path / "corrupt.mcap"
    rec = McapRecorder(path, RecorderConfig(compression="none"))
    payloads = [np.full(1000, i, np.uint8).tobytes() for i in range(6)]
    for p in payloads:
        rec.write("/t", p)
        rec.commit()           # one chunk per message
    rec.close()
    data = bytearray(path.read_bytes())
    at = data.find(payloads[2])
    data[at + 500] ^= 0xFF     # damage the third chunk's content (its CRC no longer matches)
    path.write_bytes(bytes(data))
    reader = LogReader(path)
    got = [m.data for m in reader]
    assert got == payloads[:2] + payloads[3:]
    assert reader.report.corrupt_chunks == 1 and reader.report.complete


def test_sigterm_shuts_down_cleanly_with_a_finished_log_and_exports(tmp_path):
    import json
    import os
    import signal
    import subprocess
    import sys
    from pathlib import Path

    from protocol.examples import example_keyframe

    from conftest import FakeRobot, wait_for_server

    endpoint = free_tcp_endpoint()
    record, out = tmp_path / "run.mcap", tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "mapserver", "--fleet", "f1", "--listen", endpoint, "--record",
                             str(record), "--out", str(out), "--status-every", "0"],
                            cwd=Path(__file__).resolve().parents[1], env=dict(os.environ),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    robot = FakeRobot("f1", "r1", connect=[endpoint])
    try:
        wait_for_server(robot.session, "f1", timeout=90)
        for seq in range(2):
            assert robot.send_until_acked(example_keyframe("r1", seq, num_keypoints=16, descriptor_dim=33, seed=seq))
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        robot.close()
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err.decode()[-2000:]
    reader = LogReader(record)
    assert sum(1 for m in reader if m.topic == "/pinnet/r1/keyframe") == 2
    assert reader.report.complete and reader.report.dropped_bytes == 0      # summary and footer written
    with open(record, "rb") as f:
        assert make_reader(f).get_summary().statistics.message_count == reader.report.messages
    report = json.loads((out / "report.json").read_text())
    assert report["status"]["robots"]["r1"]["keyframes"] == 2
    assert len((out / "poses" / "r1_keyframes.txt").read_text().splitlines()) == 2
    assert b"shutting down cleanly" in err
