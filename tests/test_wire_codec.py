"""The fleet's wire codec: the codec file, compact keyframes built on a robot, and a live map
server that decodes them (or refuses codes of a codec it does not hold)."""

from __future__ import annotations

import time
import zipfile

import numpy as np
import pytest

import protocol
from protocol import examples
from mapserver.wire_codecs import UnknownCodec, WireCodecs
from pinnet.description import Description
from pinnet.retrieval.codec_file import CodecFileError, codec_id, load_codec, save_codec
from pinnet.retrieval.compression import CompressionConfig, KeyframeCodec

from conftest import FakeRobot, query_map_status, wait_for_server

pytestmark = pytest.mark.timeout(180)


@pytest.fixture(scope="module")
def small_codec(tmp_path_factory):
    """A codec of the default scheme fitted on random unit vectors (fast), saved to a file."""
    rng = np.random.default_rng(0)
    x = rng.normal(size=(4096, 256)).astype(np.float32)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    codec = KeyframeCodec.fit(CompressionConfig(opq_iterations=3), x)
    path = tmp_path_factory.mktemp("codec") / "codec.npz"
    save_codec(codec, path, {"what": "test"})
    return codec, path


def random_description(rng, k=300):
    d = rng.normal(size=(k, 256)).astype(np.float32)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return Description(rng.uniform(-60, 60, (k, 3)).astype(np.float32), d, rng.uniform(0, 1, k).astype(np.float32))


def test_codec_file_round_trips_with_the_same_id_and_codes(small_codec):
    codec, path = small_codec
    back, meta = load_codec(path)
    assert meta["id"] == codec_id(codec) == codec_id(back) and meta["provenance"] == {"what": "test"}
    x = random_description(np.random.default_rng(1)).descriptors
    np.testing.assert_array_equal(back.encode_descriptors(x), codec.encode_descriptors(x))


def test_codecs_fitted_differently_get_different_ids(small_codec):
    codec, _ = small_codec
    other = KeyframeCodec(codec.config, codec.dim, mean=codec.mean, projection=codec.projection,
                          pq_centroids=codec.pq_centroids * 1.001)
    assert codec_id(other) != codec_id(codec)


def test_damaged_or_foreign_codec_files_are_refused_by_name(small_codec, tmp_path):
    _, path = small_codec
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    (tmp_path / "flipped.npz").write_bytes(bytes(raw))
    with pytest.raises(CodecFileError, match="flipped.npz"):
        load_codec(tmp_path / "flipped.npz")
    np.savez(tmp_path / "other.npz", magic=np.array("something else"))
    with pytest.raises(CodecFileError, match="not a keyframe codec"):
        load_codec(tmp_path / "other.npz")
    with zipfile.ZipFile(path) as z:   # codebooks swapped under an intact id: the id check catches it
        members = {n: z.read(n) for n in z.namelist()}
    with zipfile.ZipFile(tmp_path / "swapped.npz", "w") as z:
        for name, data in members.items():
            if name == "codec/pq_centroids.npy":
                arr = np.load(path)["codec/pq_centroids"] * 1.01
                import io

                buf = io.BytesIO()
                np.save(buf, arr)
                data = buf.getvalue()
            z.writestr(name, data)
    with pytest.raises(CodecFileError, match="do not match the recorded id"):
        load_codec(tmp_path / "swapped.npz")


def compact_keyframe(codec, description, robot="r1", seq=0, codec_name=None):
    from agents.describer import compact_keyframe as build

    return build(codec.encode(description), codec_name or codec_id(codec), robot=robot, seq=seq, stamp=1.0 + seq,
                 frame_index=seq, odom_pose=np.eye(4), odom_cov=np.eye(6) * 1e-3)


def test_server_side_decoding_gives_the_codecs_reconstructions(small_codec):
    codec, path = small_codec
    d = random_description(np.random.default_rng(2), k=500)
    kf = protocol.decode(protocol.encode(compact_keyframe(codec, d)))
    got = WireCodecs([path], packaged=False).description(kf, 256)
    capped = codec.cap(d)
    assert len(got) == 384
    assert np.abs(got.keypoints - capped.keypoints).max() < 0.002          # int16 over 120 m: ~1 mm
    # exactly the codec's own decoding (the protocol de-quantises keypoints and scores itself)
    ref = codec.decode(codec.encode(d))
    np.testing.assert_array_equal(got.keypoints, ref.keypoints)
    np.testing.assert_array_equal(got.scores, ref.scores)
    np.testing.assert_array_equal(got.descriptors, ref.descriptors.astype(np.float16))
    with pytest.raises(UnknownCodec, match="not one this server holds"):
        WireCodecs([], packaged=False).description(kf, 256)
    with pytest.raises(UnknownCodec, match="codes 256-d descriptors, this server expects 33"):
        WireCodecs([path], packaged=False).description(kf, 33)


def test_real_compact_keyframes_fit_16_kb_and_still_register(town_scan, town_drive):
    from agents.describer import DescriberConfig, KeyframeBuilder
    from pinnet.evaluation import registration_errors
    from pinnet.registration import coarse_align

    full_b, compact_b = (KeyframeBuilder(DescriberConfig("pinnet", descriptor_dtype=t)) for t in ("float32", "compact"))
    frames = (5, 12)
    full = [full_b.build("r1", i, f, f / 10, town_scan(f), np.eye(4), np.eye(6) * 1e-3)[0] for i, f in enumerate(frames)]
    wires = [protocol.encode(compact_b.build("r1", i, f, f / 10, town_scan(f), np.eye(4), np.eye(6) * 1e-3)[0])
             for i, f in enumerate(frames)]
    assert max(map(len, wires)) <= 16_000 < min(len(protocol.encode(k)) for k in full) / 4
    codecs = WireCodecs()
    got = [codecs.description(protocol.decode(w), 256) for w in wires]
    # Same keypoints (same saliency cap), and each reconstruction's nearest original descriptor
    # is mostly its own (measured 0.76 on this VLP-16 scan; chance is 1 / K).
    assert len(got[0]) == full[0].num_keypoints and np.abs(got[0].keypoints - full[0].keypoints).max() < 0.01
    own = ((got[0].descriptors.astype(np.float32) @ full[0].descriptors.T).argmax(1) == np.arange(len(got[0]))).mean()
    assert own > 0.6, own
    # What the server does with them: the engine's coarse pose between the two keyframes.
    T_gt = np.linalg.inv(town_drive[frames[1]]) @ town_drive[frames[0]]
    rel = lambda d: Description(d.keypoints, d.descriptors.astype(np.float32), d.scores)  # noqa: E731
    re, te = registration_errors(coarse_align(rel(got[0]), rel(got[1])).T[None], T_gt[None])
    assert re[0] < 3.0 and te[0] < 0.5, (re, te)


def test_live_server_admits_compact_keyframes_and_refuses_unknown_codecs(small_codec, mapserver_factory):
    from mapserver.loops import LoopConfig

    codec, path = small_codec
    server = mapserver_factory("f1", loops=LoopConfig.for_describer("pinnet"), describer="pinnet", codecs=(path,))
    robot = FakeRobot("f1", "r1", connect=[server.endpoint])
    try:
        wait_for_server(robot.session, "f1")
        rng = np.random.default_rng(3)
        stranger = compact_keyframe(codec, random_description(rng), seq=0, codec_name="pq32x8e-000000000000")
        robot.put("pinnet/f1/r1/keyframe/0", protocol.encode(stranger))
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            status = query_map_status(robot.session, "f1", timeout=2.0)
            if status and status["rejected_messages"].get("unknown_codec"):
                break
            time.sleep(0.1)
        assert status["rejected_messages"] == {"unknown_codec": 1}, status["rejected_messages"]
        for seq in range(2):
            assert robot.send_until_acked(compact_keyframe(codec, random_description(rng), seq=seq))
        assert server.wait_idle(30)
        assert server.status()["robots"]["r1"]["keyframes"] == 2
    finally:
        robot.close()


def test_a_keyframe_without_keypoints_still_travels_compact(small_codec):
    codec, path = small_codec
    empty = Description(np.zeros((0, 3), np.float32), np.zeros((0, 256), np.float32), np.zeros(0, np.float32))
    kf = protocol.decode(protocol.encode(compact_keyframe(codec, empty)))
    assert kf.num_keypoints == 0 and len(WireCodecs([path], packaged=False).description(kf, 256)) == 0


def test_int8_keyframes_reach_the_loop_closer_de_scaled():
    kf = examples.example_keyframe(descriptor_dtype="int8", descriptor_dim=33)
    got = WireCodecs([], packaged=False).description(kf, 33)
    np.testing.assert_allclose(got.descriptors, kf.float_descriptors())


def test_fit_codec_refuses_evaluation_worlds_and_compact_needs_pinnet(tmp_path):
    from typer.testing import CliRunner

    from agents.describer import DescriberConfig, DescriberError, KeyframeBuilder
    from pinnet.cli import app

    res = CliRunner().invoke(app, ["fit-codec", "--out", str(tmp_path / "c.npz"), "--fit-seeds", "200-201"])
    assert res.exit_code == 2 and "training worlds" in res.output and not (tmp_path / "c.npz").exists()
    with pytest.raises(DescriberError, match="need --describer pinnet"):
        KeyframeBuilder(DescriberConfig("fpfh", descriptor_dtype="compact"))
    with pytest.raises(DescriberError, match="no codec file"):
        KeyframeBuilder(DescriberConfig("pinnet", descriptor_dtype="compact", codec=tmp_path / "missing.npz"))


def test_auto_wire_is_compact_only_for_the_weights_the_codec_was_fitted_for(small_codec, tmp_path):
    import shutil

    from agents.describer import DescriberConfig, KeyframeBuilder
    from pinnet.model import DEFAULT_WEIGHTS

    assert KeyframeBuilder(DescriberConfig("pinnet")).config.descriptor_dtype == "compact"   # the packaged pair
    assert KeyframeBuilder(DescriberConfig("fpfh")).config.descriptor_dtype == "float16"
    # Other weights (a byte-identical copy is the same weights) with a codec fitted for nothing in particular:
    _, path = small_codec
    copy = tmp_path / "w.pt"
    shutil.copy(DEFAULT_WEIGHTS, copy)
    assert KeyframeBuilder(DescriberConfig("pinnet", weights=copy)).config.descriptor_dtype == "compact"
    assert KeyframeBuilder(DescriberConfig("pinnet", codec=path)).config.descriptor_dtype == "float16"
    # Weights the packaged codec was not fitted for (an untrained tiny network): float16.
    from pinnet.model import PinNet, PinNetConfig

    other = tmp_path / "other.pt"
    PinNet.from_config(PinNetConfig.preset("tiny"), seed=1).save(other)
    assert KeyframeBuilder(DescriberConfig("pinnet", weights=other)).config.descriptor_dtype == "float16"
    # More keypoints than the codec carries: float16 rather than silently dropping them.
    assert KeyframeBuilder(DescriberConfig("pinnet", max_keypoints=500)).config.descriptor_dtype == "float16"


def test_agent_and_replay_refuse_an_unknown_wire_form():
    from typer.testing import CliRunner

    from agents.cli import app as agent_app
    from replay.cli import app as replay_app

    res = CliRunner().invoke(agent_app, ["--fleet", "f1", "--robot", "r1", "--source", "kitti:/x", "--connect",
                                         "tcp/127.0.0.1:7447", "--wire", "float8"])
    assert res.exit_code == 2 and "--wire must be auto, float16, float32 or compact" in res.output
    res = CliRunner().invoke(agent_app, ["--fleet", "f1", "--robot", "r1", "--source", "kitti:/x", "--connect",
                                         "tcp/127.0.0.1:7447", "--wire", "compact", "--float32-descriptors"])
    assert res.exit_code == 2 and "contradicts --wire compact" in res.output
    res = CliRunner().invoke(replay_app, ["--sequences", "/nonexistent", "--out", "/tmp/x", "--wire", "float8"])
    assert res.exit_code == 2 and "--wire must be" in res.output
