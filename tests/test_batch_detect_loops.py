"""`pinnet detect-loops` (FPFH + the engine) on a short simulated sequence with planted
revisits: it finds them with a correct T, writes the contract's JSON Lines, and never parses
the sequence's pose file (the fixture's poses.txt is garbage)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from pinnet.cli import app
from pinnet.evaluation import read_loop_results, registration_errors

EXCLUDE = 10


@pytest.fixture(scope="module")
def fpfh_loops(revisit_sequence, tmp_path_factory):
    out = tmp_path_factory.mktemp("detect") / "loops.jsonl"
    res = CliRunner().invoke(app, ["detect-loops", str(revisit_sequence.seq), "--out", str(out), "--describer", "fpfh",
                                   "--exclude", str(EXCLUDE), "--quiet", "--threads", "1"])
    assert res.exit_code == 0, res.output
    return out, res.output


@pytest.mark.timeout(120)
def test_planted_revisits_are_found_and_registered(revisit_sequence, fpfh_loops):
    out, _ = fpfh_loops
    by_query = {r.query: r for r in read_loop_results(out)}
    P = revisit_sequence.poses
    for query, base in revisit_sequence.planted.items():
        r = by_query[query]
        # the planted base frame or a neighbour (frames are 3-6 m apart, so a neighbour of the
        # base may lie just beyond the 5 m TP radius yet overlap the query as much)
        assert r.match is not None and abs(r.match - base) <= 1, (query, base, r.match)
        # T is match-from-query
        re, te = registration_errors(r.T, np.linalg.inv(P[r.match]) @ P[query])
        assert re[0] < 1.0 and te[0] < 0.2, (query, r.match, re, te)


def test_every_frame_gets_one_line_in_the_contract_schema(revisit_sequence, fpfh_loops):
    out, _ = fpfh_loops
    lines = [json.loads(line) for line in out.read_text().splitlines()]
    assert [d["query"] for d in lines] == list(range(len(revisit_sequence.poses)))
    for d in lines:
        assert set(d) == {"query", "match", "distance", "T", "accepted"}
        i = d["query"]
        if i <= EXCLUDE:              # nothing searchable yet
            assert d["match"] is None and d["distance"] is None and d["T"] is None and d["accepted"] is None
            continue
        assert isinstance(d["match"], int) and 0 <= d["match"] < i - EXCLUDE
        assert isinstance(d["distance"], float) and d["distance"] >= 0
        assert len(d["T"]) == 16 and d["T"][12:] == [0.0, 0.0, 0.0, 1.0]
        assert isinstance(d["accepted"], bool)
    accepted = [d for d in lines if d["accepted"]]
    assert accepted, "verification accepted nothing"
    # every accepted loop is a real one (within 5 m under GT)
    P = revisit_sequence.poses
    for d in accepted:
        assert np.linalg.norm(P[d["query"], :3, 3] - P[d["match"], :3, 3]) < 6.0, d["query"]


def test_no_register_leaves_T_null_and_scancontext_runs(revisit_sequence, tmp_path):
    runner = CliRunner()
    for extra in (["--describer", "fpfh", "--no-register"], ["--describer", "scancontext"]):
        out = tmp_path / f"{extra[1]}.jsonl"
        res = runner.invoke(app, ["detect-loops", str(revisit_sequence.seq), "--out", str(out), "--exclude",
                                  str(EXCLUDE), "--quiet", *extra])
        assert res.exit_code == 0, res.output
        results = read_loop_results(out)
        assert len(results) == len(revisit_sequence.poses)
        assert all(r.T is None for r in results)
        assert all(r.match is not None for r in results if r.query > EXCLUDE)


@pytest.mark.timeout(120)
def test_pinnet_weights_given_with_weights_run_the_engine(revisit_sequence, tmp_path, one_torch_thread):
    from pinnet.model import PinNet, PinNetConfig

    weights = PinNet.from_config(PinNetConfig.preset("tiny"), seed=0).save(tmp_path / "tiny.pt")
    out = tmp_path / "loops.jsonl"
    res = CliRunner().invoke(app, ["detect-loops", str(revisit_sequence.seq), "--out", str(out), "--weights",
                                   str(weights), "--exclude", str(EXCLUDE), "--no-register", "--quiet",
                                   "--threads", "1"])
    assert res.exit_code == 0, res.output
    results = read_loop_results(out)
    assert [r.query for r in results] == list(range(len(revisit_sequence.poses)))
    for r in results:
        if r.query > EXCLUDE:   # the 32-d descriptors go through the same fitting-free database
            assert r.match is not None and r.match < r.query - EXCLUDE and np.isfinite(r.distance)


@pytest.mark.timeout(180)
def test_pinnet_frames_described_side_by_side_give_the_lines_of_one_at_a_time(revisit_sequence, tmp_path,
                                                                               one_torch_thread):
    from pinnet.model import PinNet, PinNetConfig

    weights = PinNet.from_config(PinNetConfig.preset("tiny"), seed=0).save(tmp_path / "tiny.pt")
    lines = {}
    for threads in ("1", "2"):    # 2: the next frame is described while this one is queried and registered
        out = tmp_path / f"loops{threads}.jsonl"
        res = CliRunner().invoke(app, ["detect-loops", str(revisit_sequence.seq), "--out", str(out), "--weights",
                                       str(weights), "--exclude", str(EXCLUDE), "--quiet", "--threads", threads])
        assert res.exit_code == 0, res.output
        lines[threads] = [json.loads(line) for line in out.read_text().splitlines()]
    assert [d["query"] for d in lines["2"]] == list(range(len(revisit_sequence.poses)))
    assert lines["2"] == lines["1"]
    assert any(d["T"] is not None for d in lines["2"])   # registration ran beside the descriptions


def test_a_corrupt_scan_costs_only_its_own_frame(revisit_sequence, tmp_path):
    # a plain folder of .bin scans (the non-KITTI layout), frame 7 truncated
    folder = tmp_path / "scans"
    folder.mkdir()
    for k in range(16):
        (folder / f"{k:06d}.bin").symlink_to(revisit_sequence.seq / "velodyne" / f"{k:06d}.bin")
    (folder / "000007.bin").unlink()
    (folder / "000007.bin").write_bytes(b"\x00" * 20)
    for method in ("fpfh", "scancontext"):
        out = tmp_path / f"{method}.jsonl"
        res = CliRunner().invoke(app, ["detect-loops", str(folder), "--out", str(out), "--describer", method,
                                       "--exclude", "3", "--no-register", "--quiet"])
        assert res.exit_code == 0, res.output
        assert "frame 7" in res.output and "000007.bin" in res.output
        lines = [json.loads(line) for line in out.read_text().splitlines()]
        assert [d["query"] for d in lines] == list(range(16))
        assert lines[7]["match"] is None and "000007.bin" in lines[7]["error"]
        for d in lines[4:]:
            if d["query"] != 7:
                assert "error" not in d and d["match"] is not None and d["match"] < d["query"] - 3
        assert all(d["match"] != 7 for d in lines)


def test_missing_weights_fail_clearly_before_writing(revisit_sequence, tmp_path):
    out = tmp_path / "loops.jsonl"
    res = CliRunner().invoke(app, ["detect-loops", str(revisit_sequence.seq), "--out", str(out), "--describer",
                                   "pinnet", "--weights", str(tmp_path / "missing.pt"), "--quiet"])
    assert res.exit_code == 2
    assert "--describer fpfh" in res.output and "missing.pt" in res.output
    assert not out.exists() and not (tmp_path / "loops.jsonl.partial").exists()


@pytest.mark.timeout(240)
def test_register_top_takes_the_nearest_verified_candidate(revisit_sequence, fpfh_loops, tmp_path):
    """With --register-top 3 the match is the verified candidate with the shortest registered
    translation, so it is never farther than the top-1 match when that one verified too, and
    every accepted match still has a correct T."""
    top1, _ = fpfh_loops
    out = tmp_path / "top3.jsonl"
    res = CliRunner().invoke(app, ["detect-loops", str(revisit_sequence.seq), "--out", str(out), "--describer",
                                   "fpfh", "--exclude", str(EXCLUDE), "--quiet", "--threads", "1",
                                   "--register-top", "3"])
    assert res.exit_code == 0, res.output

    def lines(path):
        return {d["query"]: d for d in map(json.loads, path.read_text().splitlines())}

    def shift(d):
        return float(np.linalg.norm(np.reshape(d["T"], (4, 4))[:3, 3]))

    one, three = lines(top1), lines(out)
    P = revisit_sequence.poses
    compared = 0
    for q, d1 in one.items():
        d3 = three[q]
        if d1["accepted"]:
            assert d3["accepted"] and shift(d3) <= shift(d1) + 1e-9, q
            compared += 1
        if d3["accepted"]:   # whichever candidate it took, its pose is right
            re, te = registration_errors(np.reshape(d3["T"], (4, 4)), np.linalg.inv(P[d3["match"]]) @ P[q])
            assert re[0] < 2.0 and te[0] < 0.5, (q, d3["match"], re, te)
    assert compared >= len(revisit_sequence.planted)


def test_the_nearest_verified_registration_is_chosen_or_with_a_loop_radius_the_first_verified_within_it():
    from pinnet.batch.detect_loops import choose_registration

    def choose(regs, radius):   # regs: (accepted, translation length), best d(P, Q) first
        return choose_registration([t for _, t in regs], [a for a, _ in regs], radius)

    regs = [(True, 7.0), (False, 0.5), (True, 3.0), (True, 4.0)]
    assert choose(regs, None) == 2
    assert choose([(False, 7.0), (False, 0.5)], None) == 0
    assert choose([(True, 2.0)], None) == 0
    # with a radius: the first (best d(P, Q)) verified one inside it, not the nearest; an
    # unverified one never, and none at all when nothing verified lies inside
    assert choose(regs, 5.0) == 2 and choose(regs, 3.5) == 2 and choose(regs, 8.0) == 0
    assert choose(regs, 2.0) is None
    assert choose([(False, 0.5)], 5.0) is None


def test_a_loop_radius_needs_registration():
    from pinnet.batch.engine import EngineConfig

    with pytest.raises(ValueError, match="loop_radius"):
        EngineConfig(register=False, loop_radius=5.0)
    with pytest.raises(ValueError, match="loop_radius"):
        EngineConfig(loop_radius=0.0)


@pytest.mark.timeout(240)
def test_with_a_loop_radius_only_verified_loops_within_it_are_reported(revisit_sequence, tmp_path):
    out = tmp_path / "radius.jsonl"
    radius = 5.0
    res = CliRunner().invoke(app, ["detect-loops", str(revisit_sequence.seq), "--out", str(out), "--describer",
                                   "fpfh", "--exclude", str(EXCLUDE), "--quiet", "--threads", "1",
                                   "--register-top", "2", "--loop-radius", str(radius)])
    assert res.exit_code == 0, res.output
    lines = {d["query"]: d for d in map(json.loads, out.read_text().splitlines())}
    P = revisit_sequence.poses
    for q, d in lines.items():
        if d["match"] is None:
            assert d["T"] is None and d["accepted"] is None and (q <= EXCLUDE or d["rejected"] in (1, 2))
            continue
        T = np.reshape(d["T"], (4, 4))
        assert d["accepted"] is True and np.linalg.norm(T[:3, 3]) < radius, q
        re, te = registration_errors(T, np.linalg.inv(P[d["match"]]) @ P[q])
        assert re[0] < 2.0 and te[0] < 0.5, (q, d["match"], re, te)
    for query, base in revisit_sequence.planted.items():   # the planted revisits are still found
        assert lines[query]["match"] is not None and abs(lines[query]["match"] - base) <= 1, query
    assert any(d["match"] is None and q > EXCLUDE for q, d in lines.items()), "nothing was left without a loop"


@pytest.mark.timeout(240)
def test_with_a_loop_radius_a_query_whose_registrations_all_fail_reports_no_loop(revisit_sequence, tmp_path,
                                                                                monkeypatch):
    from pinnet.batch.detect_loops import DetectLoopsConfig, detect_loops
    from pinnet.batch.engine import EngineConfig, LoopEngine

    folder = tmp_path / "scans"
    folder.mkdir()
    for k in range(8):
        (folder / f"{k:06d}.bin").symlink_to(revisit_sequence.seq / "velodyne" / f"{k:06d}.bin")

    def unreadable(*_args, **_kwargs):  # the match's scan vanished from the disk mid-run
        raise ValueError("scan gone")

    monkeypatch.setattr(LoopEngine, "register", unreadable)
    for radius in (None, 5.0):
        out = tmp_path / f"r{radius}.jsonl"
        cfg = DetectLoopsConfig(describer="fpfh", threads=1,
                                engine=EngineConfig(exclude=3, register_top=2, loop_radius=radius))
        detect_loops(folder, out, cfg, progress=False)
        lines = [json.loads(line) for line in out.read_text().splitlines()]
        for d in lines[4:]:
            assert d["T"] is None and d["accepted"] is None and "scan gone" in d["error"]
            # without a radius the best candidate by d(P, Q) is still the answer; with one,
            # nothing verified lies within it, so there is no loop
            assert (d["match"] is None) == (radius is not None) and "rejected" not in d
    with pytest.raises(ValueError, match="scancontext"):
        DetectLoopsConfig(describer="scancontext", engine=EngineConfig(loop_radius=5.0))


@pytest.mark.timeout(300)
@pytest.mark.parametrize("prior", [False, True])
def test_loop_tracking_recovers_a_revisit_retrieval_misses_right_after_a_found_one(revisit_sequence, tmp_path,
                                                                                 monkeypatch, prior):
    """Frames 10-12 re-drive frames 2-4; retrieval is made to miss frame 11's revisit. Without
    tracking it reports no loop; with --track-loops the previous query's verified loop (10 -> 2)
    leads to frame 3, registered and verified. A query after one without a loop tracks nothing.
    The same with track_prior (default): whether or not a step between these frames, 3-6 m
    apart, is trusted, frame 11 is found the same."""
    from pinnet.batch.detect_loops import DetectLoopsConfig, detect_loops
    from pinnet.batch.engine import EngineConfig, LoopEngine

    folder = tmp_path / "scans"
    folder.mkdir()
    order = [*range(10), 2, 3, 4]
    for k, src in enumerate(order):
        (folder / f"{k:06d}.bin").symlink_to(revisit_sequence.seq / "velodyne" / f"{src:06d}.bin")
    retrieve = LoopEngine.best_matches
    misses = {11}

    def missing(self, frame, description, top):  # noqa: ANN001, ANN202 - the descriptors rank it too low
        return [] if frame in misses else retrieve(self, frame, description, top)

    monkeypatch.setattr(LoopEngine, "best_matches", missing)
    found = {}
    for track in (0, 1):
        out = tmp_path / f"track{track}.jsonl"
        cfg = DetectLoopsConfig(describer="fpfh", threads=1,
                                engine=EngineConfig(exclude=3, register_top=2, loop_radius=5.0, track_loops=track,
                                                    track_prior=prior))
        detect_loops(folder, out, cfg, progress=False)
        found[track] = {d["query"]: d for d in map(json.loads, out.read_text().splitlines())}
    assert found[0][10]["match"] == 2 and found[0][11]["match"] is None
    assert found[1][10]["match"] == 2 and found[1][11]["match"] == 3 and found[1][11]["accepted"] is True
    assert np.linalg.norm(np.reshape(found[1][11]["T"], (4, 4))[:3, 3]) < 0.05   # the same scan
    assert found[1][12]["match"] == 4
    # the first query after a loop-less one has nothing to follow
    misses.clear()
    misses.update({10, 11})
    out = tmp_path / "chain.jsonl"
    detect_loops(folder, out, DetectLoopsConfig(describer="fpfh", threads=1, engine=EngineConfig(
        exclude=3, register_top=2, loop_radius=5.0, track_loops=1, track_prior=prior)), progress=False)
    chain = {d["query"]: d for d in map(json.loads, out.read_text().splitlines())}
    assert chain[10]["match"] is None and chain[11]["match"] is None and chain[12]["match"] == 4
    with pytest.raises(ValueError, match="track_loops"):
        EngineConfig(register=False, track_loops=1)


class _NoisyDescriptors:
    """A describer whose descriptors for the given frames (in call order) are noise: the
    place is seen, the descriptors do not say so (as across a 180 deg turn, where they match least)."""

    def __init__(self, inner, frames) -> None:  # noqa: ANN001
        self.inner, self.frames, self.calls = inner, set(frames), 0
        self.name, self.dim, self.max_keypoints = inner.name, inner.dim, inner.max_keypoints

    def describe(self, points):  # noqa: ANN001, ANN201
        from dataclasses import replace

        d = self.inner.describe(points)
        frame, self.calls = self.calls, self.calls + 1
        if frame in self.frames:
            noise = np.random.default_rng(frame).normal(size=d.descriptors.shape).astype(np.float32)
            d = replace(d, descriptors=noise / np.linalg.norm(noise, axis=1, keepdims=True))
        return d


@pytest.mark.timeout(240)
def test_prior_tracking_follows_a_revisit_whose_descriptors_no_longer_match(followed_revisit, tmp_path):
    """Query 10 revisits frame 2 and is found (there or one frame off). Queries 11 and 12 (the
    next steps of that revisit) get noise descriptors: neither retrieval nor descriptor
    registration can place them, so descriptor tracking reports nothing. With track_prior the loop is followed by GICP from the
    previous loop's pose and one odometry step: both are reported, verified, with T right under GT."""
    from pinnet.batch.describers import make_describer
    from pinnet.batch.detect_loops import DetectLoopsConfig, detect_loops
    from pinnet.batch.engine import EngineConfig

    P = followed_revisit.poses
    found = {}
    for prior in (False, True):
        out = tmp_path / f"prior{prior}.jsonl"
        engine = EngineConfig(exclude=3, register_top=2, loop_radius=5.0, track_loops=1, track_prior=prior)
        detect_loops(followed_revisit.seq, out, DetectLoopsConfig(describer="fpfh", engine=engine), progress=False,
                     describer=_NoisyDescriptors(make_describer("fpfh", threads=1), {11, 12}))
        found[prior] = {d["query"]: d for d in map(json.loads, out.read_text().splitlines())}
    assert found[False][11]["match"] is None and found[False][12]["match"] is None
    for prior, query in ((False, 10), (True, 10), (True, 11), (True, 12)):
        d = found[prior][query]
        assert d["accepted"] is True and d["match"] in (2, 3, 4, 5), d
        assert d.get("followed", False) == (query > 10), d
        re, te = registration_errors(np.reshape(d["T"], (4, 4)), np.linalg.inv(P[d["match"]]) @ P[query])
        assert re[0] < 1.0 and te[0] < 0.2, (query, d["match"], re, te)


@pytest.mark.timeout(240)
def test_following_predicts_each_window_frames_pose_from_the_loop_and_odometry(followed_revisit):
    """LoopEngine.follow from a loop 10 -> 3: every stored frame near 3 (steps of ~1.2 m) gets a
    prior -- loop pose, query step, stored step composed -- within a few cm of the truth before
    GICP, and GICP lands on it; frame 1, ~17 m from frame 3, gets no trusted step and is left out."""
    from pinnet.batch.describers import make_describer
    from pinnet.batch.engine import EngineConfig, LoopEngine, TrackedLoop
    from pinnet.datasets import load_scan

    P = followed_revisit.poses
    scans = [load_scan(p) for p in sorted((followed_revisit.seq / "velodyne").glob("*.bin"))]
    fpfh = make_describer("fpfh", threads=1)
    engine = LoopEngine(fpfh.dim, fpfh.max_keypoints, EngineConfig(exclude=3, track_loops=2), "fpfh")
    for k in range(8):
        engine.add(k, fpfh.describe(scans[k]))
    loop = TrackedLoop(10, 3, np.linalg.inv(P[3]) @ P[10])
    followed, errors = engine.follow(11, fpfh.describe(scans[11]), loop, 2, scans.__getitem__)
    assert not errors and {c.frame_index for c, _ in followed} == {2, 3, 4, 5}
    for cand, reg in followed:
        truth = np.linalg.inv(P[cand.frame_index]) @ P[11]
        re, te = registration_errors(reg.result.T_coarse, truth)
        assert re[0] < 0.5 and te[0] < 0.1, (cand.frame_index, re, te)        # the prior itself
        re, te = registration_errors(reg.T, truth)
        assert re[0] < 0.5 and te[0] < 0.05 and reg.verdict.accepted and reg.followed, (cand.frame_index, re, te)


def test_with_a_wire_codec_the_engine_sees_what_a_map_server_decodes(town_scan, one_torch_thread):
    # the real path: an agent's compact keyframe, decoded by the map server's codecs
    from agents.describer import compact_keyframe
    from mapserver.wire_codecs import WireCodecs
    from pinnet.batch.describers import make_describer
    from pinnet.retrieval.codec_file import codec_id, default_codec_path, load_codec

    scan = town_scan(5)
    plain = make_describer("pinnet", threads=1)
    wired = make_describer("pinnet", threads=1, wire_codec="default")
    codec, _ = load_codec(default_codec_path())
    keyframe = compact_keyframe(codec.encode(plain.describe(scan)), codec_id(codec), robot="r0", seq=0, stamp=0.0,
                                frame_index=5, odom_pose=np.eye(4), odom_cov=np.eye(6))
    server = WireCodecs().description(keyframe, codec.dim)
    got = wired.describe(scan)
    np.testing.assert_allclose(got.keypoints, server.keypoints, atol=1e-6)
    np.testing.assert_allclose(got.scores, server.scores, atol=1e-6)
    # the server holds the codes' reconstructions in fp16
    np.testing.assert_allclose(got.descriptors, server.descriptors.astype(np.float32), atol=2e-3)
    assert got.normals is None and len(got) == len(server) <= codec.config.max_keypoints
    assert wired.max_keypoints == min(plain.max_keypoints, codec.config.max_keypoints)


@pytest.mark.parametrize("args, says", [
    (["--describer", "fpfh", "--wire-codec", "default"], "256-d"),
    (["--wire-codec", "{tmp}/missing.npz"], "no wire codec at"),
    (["--wire-codec", "{tmp}/bad.npz"], "not a readable keyframe codec"),
    (["--describer", "scancontext", "--wire-codec", "default"], "scancontext has none"),
])
def test_an_unusable_wire_codec_fails_clearly_before_writing(revisit_sequence, tmp_path, args, says):
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    out = tmp_path / "loops.jsonl"
    res = CliRunner().invoke(app, ["detect-loops", str(revisit_sequence.seq), "--out", str(out), "--quiet",
                                   *[a.format(tmp=tmp_path) for a in args]])
    assert res.exit_code == 2, res.output
    assert says in " ".join(res.output.split()), res.output
    assert not out.exists()
