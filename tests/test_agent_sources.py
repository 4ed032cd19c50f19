"""Scan sources: kitti:DIR, pcd:DIR and mcap:FILE[#TOPIC] yield (frame_index, stamp, points),
with stamps from times.txt / the messages or index / 10 Hz, and clear errors otherwise."""

from __future__ import annotations

import base64
import json

import numpy as np
import pytest

from agents.sources import SourceError, open_source, parse_source


def test_kitti_source_yields_the_sequence_frames_with_their_times(small_fleet):
    root, _, _ = small_fleet
    source = open_source(f"kitti:{root / 'robot0'}")
    assert len(source) == 8
    frames = list(source.frames(2, 5))
    assert [f.index for f in frames] == [2, 3, 4]
    times = np.loadtxt(root / "robot0" / "times.txt")
    assert [f.stamp for f in frames] == pytest.approx(times[2:5])
    raw = np.fromfile(root / "robot0" / "velodyne" / "000003.bin", np.float32).reshape(-1, 4)
    np.testing.assert_array_equal(frames[1].points, raw)


def test_pcd_folder_is_read_in_numeric_order_with_10hz_stamps_without_times(tmp_path):
    folder = tmp_path / "scans"
    folder.mkdir()
    for i in (0, 1, 2, 9, 10):   # unpadded names: 9 before 10
        np.full((4, 4), i, np.float32).tofile(folder / f"{i}.bin")
    frames = list(open_source(f"pcd:{folder}").frames())
    assert [f.index for f in frames] == [0, 1, 2, 3, 4]
    assert [f.points[0, 0] for f in frames] == [0, 1, 2, 9, 10]
    assert [f.stamp for f in frames] == pytest.approx([0.0, 0.1, 0.2, 0.3, 0.4])
    (folder / "times.txt").write_text("\n".join(str(5.0 + 0.05 * i) for i in range(5)) + "\n")
    assert [f.stamp for f in open_source(f"pcd:{folder}").frames()] == pytest.approx(5.0 + 0.05 * np.arange(5))


def _write_foxglove_mcap(path, clouds, topic="/lidar/points", extra_topic=None):
    import foxglove
    from foxglove.channels import PointCloudChannel
    from foxglove.messages import PackedElementField, PackedElementFieldNumericType as NT
    from foxglove.messages import PointCloud, Pose, Quaternion, Timestamp, Vector3

    ctx = foxglove.Context()
    with foxglove.open_mcap(path, allow_overwrite=True, context=ctx):
        channels = [PointCloudChannel(topic, context=ctx)]
        if extra_topic:
            channels.append(PointCloudChannel(extra_topic, context=ctx))
        fields = [PackedElementField(name=n, offset=4 * k, type=NT.Float32) for k, n in enumerate(["x", "y", "z", "intensity"])]
        for i, pts in enumerate(clouds):
            msg = PointCloud(timestamp=Timestamp(sec=100 + i, nsec=500_000_000), frame_id="lidar",
                             pose=Pose(position=Vector3(x=0, y=0, z=0), orientation=Quaternion(x=0, y=0, z=0, w=1)),
                             point_stride=16, fields=fields, data=np.ascontiguousarray(pts, np.float32).tobytes())
            for ch in channels:
                ch.log(msg, log_time=(100 + i) * 10**9)


def test_mcap_source_reads_foxglove_pointclouds(tmp_path):
    rng = np.random.default_rng(0)
    clouds = [rng.normal(0, 10, (50 + i, 4)).astype(np.float32) for i in range(4)]
    path = tmp_path / "scans.mcap"
    _write_foxglove_mcap(path, clouds)
    source = open_source(f"mcap:{path}")
    assert len(source) == 4
    frames = list(source.frames(1))
    assert [f.index for f in frames] == [1, 2, 3]
    assert [f.stamp for f in frames] == pytest.approx([101.5, 102.5, 103.5])
    for f in frames:
        np.testing.assert_array_equal(f.points, clouds[f.index])


def test_mcap_with_several_pointcloud_topics_needs_a_topic(tmp_path):
    path = tmp_path / "two.mcap"
    _write_foxglove_mcap(path, [np.ones((3, 4), np.float32)], extra_topic="/other")
    with pytest.raises(SourceError, match="several point-cloud topics"):
        open_source(f"mcap:{path}")
    assert len(open_source(f"mcap:{path}#/other")) == 1
    with pytest.raises(SourceError, match="no foxglove.PointCloud channel with topic '/nope'"):
        open_source(f"mcap:{path}#/nope")


def test_mcap_json_pointclouds_with_float64_xyz_and_no_intensity(tmp_path):
    from mcap.writer import Writer

    pts = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, np.nan], [-1.5, 0.25, 7.0]], np.float64)
    msg = {"timestamp": {"sec": 7, "nsec": 0}, "frame_id": "lidar", "point_stride": 24,
           "fields": [{"name": n, "offset": 8 * k, "type": "FLOAT64"} for k, n in enumerate("xyz")],
           "data": base64.b64encode(pts.tobytes()).decode()}
    path = tmp_path / "json.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema(name="foxglove.PointCloud", encoding="jsonschema", data=b"{}")
        cid = w.register_channel(topic="/cloud", message_encoding="json", schema_id=sid)
        w.add_message(channel_id=cid, log_time=1, publish_time=1, data=json.dumps(msg).encode())
        w.finish()
    (frame,) = open_source(f"mcap:{path}").frames()
    assert frame.stamp == 7.0
    np.testing.assert_array_equal(frame.points, [[1, 2, 3, 0], [-1.5, 0.25, 7, 0]])   # NaN point dropped


def test_bad_sources_give_clear_errors(tmp_path, small_fleet):
    root, _, _ = small_fleet
    with pytest.raises(SourceError, match="expected kitti:DIR, pcd:DIR or mcap:FILE"):
        parse_source("velodyne/000000.bin")
    with pytest.raises(SourceError, match="unknown source kind 'rosbag'"):
        parse_source("rosbag:/data/x.bag")
    with pytest.raises(SourceError, match="does not exist"):
        open_source(f"kitti:{tmp_path / 'missing'}")
    with pytest.raises(SourceError, match="for a plain folder of scans use pcd:"):
        open_source(f"kitti:{tmp_path}")
    with pytest.raises(SourceError, match="no scans"):
        open_source(f"pcd:{tmp_path}")
    (tmp_path / "x.mcap").write_bytes(b"not an mcap file at all")
    with pytest.raises(SourceError, match="not a readable MCAP file"):
        open_source(f"mcap:{tmp_path / 'x.mcap'}")
    assert len(open_source(f"pcd:{root / 'robot0' / 'velodyne'}")) == 8   # a KITTI velodyne/ folder is a scan folder
