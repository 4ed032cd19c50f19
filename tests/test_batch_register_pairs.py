"""`pinnet register-pairs`: T (target-from-source) close to GT for a consecutive pair and a
planted revisit, with and without GICP; bad pair lists fail before any work."""

from __future__ import annotations

import importlib
import json

import numpy as np
import pytest
from typer.testing import CliRunner

from pinnet.cli import app
from pinnet.evaluation import read_pair_results, registration_errors

FIELDS = {"source", "target", "T", "inlier_ratio", "gicp_error", "free_space", "accepted", "describer", "time_ms"}


def _run(seq, pairs, out, *extra):
    return CliRunner().invoke(app, ["register-pairs", str(seq), "--pairs", str(pairs), "--out", str(out),
                                    "--describer", "fpfh", "--quiet", "--threads", "1", *extra])


@pytest.fixture(scope="module")
def pair_file(revisit_sequence, tmp_path_factory):
    path = tmp_path_factory.mktemp("pairs") / "pairs.txt"
    # a consecutive pair (~3.5 m apart), and planted revisit -> its base frame
    path.write_text("# source target\n5 6\n\n30 3\n")
    return path


@pytest.mark.timeout(120)
@pytest.mark.parametrize("gicp", [True, False], ids=["gicp", "no-gicp"])
def test_T_is_close_to_ground_truth(revisit_sequence, pair_file, tmp_path, gicp):
    out = tmp_path / "reg.jsonl"
    res = _run(revisit_sequence.seq, pair_file, out, *([] if gicp else ["--no-gicp"]))
    assert res.exit_code == 0, res.output
    lines = [json.loads(line) for line in out.read_text().splitlines()]
    assert [(d["source"], d["target"]) for d in lines] == [(5, 6), (30, 3)]
    for d in lines:
        assert set(d) == FIELDS
        assert (d["gicp_error"] is None) == (not gicp)
        # right poses of scans in their sensors' frames break (almost) no free space; no GICP, not measured
        assert d["free_space"] is None if not gicp else 0.0 <= d["free_space"] <= 0.15, d
        assert 0.0 <= d["inlier_ratio"] <= 1.0 and d["time_ms"] > 0
    P = revisit_sequence.poses
    for r in read_pair_results(out):
        re, te = registration_errors(r.T, np.linalg.inv(P[r.target]) @ P[r.source])
        # GICP refines to centimetres; the SVD pose on 0.5 m FPFH keypoints is coarser
        assert re[0] < (0.5 if gicp else 3.0) and te[0] < (0.05 if gicp else 0.5), (r.source, r.target, re, te)
        assert r.extra["accepted"] is True


def test_malformed_pair_list_fails_before_any_work(revisit_sequence, tmp_path):
    bad = tmp_path / "pairs.txt"
    out = tmp_path / "reg.jsonl"
    for text, message in (("5 6\n7\n", "line 2"), ("5 6\n1 999\n", "999"), ("\n# nothing\n", "no pairs")):
        bad.write_text(text)
        res = _run(revisit_sequence.seq, bad, out)
        assert res.exit_code == 2 and message in res.output, res.output
        assert not out.exists()


@pytest.mark.timeout(120)
def test_with_gicp_pairs_go_through_register_and_its_upright_step_unless_no_upright(revisit_sequence, pair_file,
                                                                                    tmp_path, monkeypatch):
    from pinnet.registration import cascade as module
    from pinnet.registration import register

    seen = []

    def recorded(source, target, source_cloud, target_cloud, config):
        seen.append(config.upright)
        return register(source, target, source_cloud, target_cloud, config)

    monkeypatch.setattr(module, "register", recorded)
    assert _run(revisit_sequence.seq, pair_file, tmp_path / "reg.jsonl").exit_code == 0
    assert len(seen) == 2 and all(u is not None for u in seen)
    seen.clear()
    assert _run(revisit_sequence.seq, pair_file, tmp_path / "plain.jsonl", "--no-upright").exit_code == 0
    assert seen == [None, None]
    seen.clear()
    assert _run(revisit_sequence.seq, pair_file, tmp_path / "coarse.jsonl", "--no-gicp").exit_code == 0
    assert seen == []       # --no-gicp stops at the clique's SVD pose


def _pairs_config(**kw):
    from pinnet.batch.register_pairs import RegisterPairsConfig

    return RegisterPairsConfig(describer="fpfh", threads=1, **kw)


@pytest.mark.timeout(180)
def test_a_pair_the_first_describer_rejects_is_registered_by_the_fallback_describer(revisit_sequence, tmp_path):
    from pinnet.batch.register_pairs import register_pairs
    from pinnet.registration import VerificationConfig

    out = tmp_path / "reg.jsonl"
    revisits = tmp_path / "revisits.txt"        # the planted revisits: 1 m aside, turned 10 deg
    revisits.write_text("".join(f"{a} {b}\n" for a, b in revisit_sequence.planted.items()))
    # FPFH's registrations all rejected (no inlier ratio reaches 1.01): every pair goes on to PinNet
    summary = register_pairs(revisit_sequence.seq, revisits, out,
                             _pairs_config(fallbacks=("pinnet",), verification=VerificationConfig(min_inlier_ratio=1.01)),
                             progress=False)
    lines = [json.loads(line) for line in out.read_text().splitlines()]
    assert [d["describer"] for d in lines] == ["pinnet", "pinnet"] and all(d["accepted"] for d in lines)
    assert summary.timings_ms["describe pinnet"]["count"] == 4          # each frame once, when a pair needed it
    P = revisit_sequence.poses
    for r in read_pair_results(out):
        re, te = registration_errors(r.T, np.linalg.inv(P[r.target]) @ P[r.source])
        assert re[0] < 0.5 and te[0] < 0.05, (r.source, r.target, re, te)


@pytest.mark.timeout(120)
def test_pairs_the_first_describer_verifies_never_describe_with_the_fallback(revisit_sequence, pair_file, tmp_path):
    from pinnet.batch.register_pairs import register_pairs

    out = tmp_path / "reg.jsonl"
    summary = register_pairs(revisit_sequence.seq, pair_file, out, _pairs_config(fallbacks=("pinnet", "correlative")),
                             progress=False)
    lines = [json.loads(line) for line in out.read_text().splitlines()]
    assert [d["describer"] for d in lines] == ["fpfh", "fpfh"] and all(d["accepted"] for d in lines)
    assert "describe pinnet" not in summary.timings_ms


@pytest.mark.parametrize("kw, message", [(dict(fallbacks=("fpfh",)), "already a stage"),
                                         (dict(fallbacks=("correlative", "correlative")), "already a stage"),
                                         (dict(fallbacks=("pinnet",), gicp=False), "need GICP"),
                                         (dict(fallbacks=("sift",)), "unknown describer")])
def test_a_fallback_that_cannot_work_is_refused_before_any_work(revisit_sequence, pair_file, tmp_path, kw, message):
    from pinnet.batch.register_pairs import register_pairs

    out = tmp_path / "reg.jsonl"
    with pytest.raises(ValueError, match=message):
        register_pairs(revisit_sequence.seq, pair_file, out, _pairs_config(**kw), progress=False)
    assert not out.exists()


@pytest.mark.timeout(120)
def test_time_ms_leaves_out_the_fallback_describers_descriptions(revisit_sequence, pair_file, tmp_path, monkeypatch):
    import time

    module = importlib.import_module("pinnet.batch.register_pairs")   # the module, not the lazy-exported function
    from pinnet.batch.register_pairs import register_pairs
    from pinnet.registration import VerificationConfig

    real = module.make_describer

    def slow(name, *args, **kwargs):        # a fallback describer that takes 0.5 s per frame
        d = real(name, *args, **kwargs)
        describe = d.describe
        d.describe = lambda scan: (time.sleep(0.5), describe(scan))[1]
        return d

    monkeypatch.setattr(module, "make_describer", slow)
    out = tmp_path / "reg.jsonl"
    summary = register_pairs(revisit_sequence.seq, pair_file, out,
                             _pairs_config(fallbacks=("pinnet",), verification=VerificationConfig(min_inlier_ratio=1.01)),
                             progress=False)
    assert summary.timings_ms["describe pinnet"]["median"] >= 500
    assert all(json.loads(line)["time_ms"] < 500 for line in out.read_text().splitlines())


@pytest.mark.parametrize("extra", [["--fallback", "none"], ["--fallback", "fpfh,correlative"],  # fpfh dropped
                                   ["--no-gicp"]])                                              # default dropped
def test_the_cli_fallback_list_is_parsed_and_the_describer_left_out(revisit_sequence, pair_file, tmp_path, extra,
                                                                     monkeypatch):
    module = importlib.import_module("pinnet.batch.register_pairs")   # the module, not the lazy-exported function

    seen = []
    real = module.register_pairs

    def recorded(seq, pairs, out, cfg, **kwargs):
        seen.append(cfg.fallbacks)
        return real(seq, pairs, out, cfg, **kwargs)

    monkeypatch.setattr(module, "register_pairs", recorded)
    res = _run(revisit_sequence.seq, pair_file, tmp_path / "reg.jsonl", *extra)
    assert res.exit_code == 0, res.output
    assert seen == [() if extra[0] != "--fallback" or extra[1] == "none" else ("correlative",)]


@pytest.mark.parametrize("extra, message", [(["--fallback", "sift"], "unknown stage 'sift'"),
                                            (["--fallback", "correlative", "--no-gicp"], "needs GICP")])
def test_a_bad_cli_fallback_list_fails_before_any_work(revisit_sequence, pair_file, tmp_path, extra, message):
    out = tmp_path / "reg.jsonl"
    res = _run(revisit_sequence.seq, pair_file, out, *extra)
    assert res.exit_code == 2 and message in res.output, res.output
    assert not out.exists()


@pytest.mark.timeout(180)
def test_pinnet_frames_made_side_by_side_give_the_lines_of_one_at_a_time(revisit_sequence, tmp_path, one_torch_thread):
    from pinnet.model import PinNet, PinNetConfig

    weights = PinNet.from_config(PinNetConfig.preset("tiny"), seed=0).save(tmp_path / "tiny.pt")
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("5 6\n30 3\n6 7\n31 12\n7 8\n3 4\n")
    lines = {}
    for threads in ("1", "3"):    # 3: three frames described at once, one torch thread each
        out = tmp_path / f"reg{threads}.jsonl"
        res = CliRunner().invoke(app, ["register-pairs", str(revisit_sequence.seq), "--pairs", str(pairs), "--out",
                                       str(out), "--describer", "pinnet", "--weights", str(weights), "--fallback",
                                       "none", "--quiet", "--threads", threads])
        assert res.exit_code == 0, res.output
        lines[threads] = [{k: v for k, v in json.loads(line).items() if k != "time_ms"}
                          for line in out.read_text().splitlines()]
    assert [(d["source"], d["target"]) for d in lines["3"]] == [(5, 6), (30, 3), (6, 7), (31, 12), (7, 8), (3, 4)]
    assert lines["3"] == lines["1"]


@pytest.mark.timeout(120)
def test_the_challenge_runs_the_correlative_search_on_free_space_acceptances_and_keeps_their_right_poses(
        revisit_sequence, pair_file, tmp_path, monkeypatch):
    from dataclasses import replace

    import pinnet.registration.cascade as cascade
    from pinnet.batch.register_pairs import register_pairs
    from pinnet.registration import VerificationConfig

    searched = []

    def correlative_register(*args, **kw):   # the real search, counted with the pose it leaves out
        searched.append(kw.get("other_than"))
        return real(*args, **kw)

    real = cascade.correlative_register
    monkeypatch.setattr(cascade, "correlative_register", correlative_register)
    # FPFH's own checks cannot pass (no count reaches 10**6): each pair is accepted on free space alone
    weak = replace(VerificationConfig.for_describer("fpfh"), min_correspondence_inliers=10**6)
    lines, calls = {}, {}
    for challenge in (False, True):
        out = tmp_path / f"reg{challenge}.jsonl"
        searched.clear()
        register_pairs(revisit_sequence.seq, pair_file, out,
                       _pairs_config(fallbacks=("correlative",), verification=weak, challenge=challenge), progress=False)
        calls[challenge] = len(searched)
        assert all(T is not None for T in searched)   # a challenge searches for poses other than the held one
        lines[challenge] = [{k: v for k, v in json.loads(line).items() if k != "time_ms"}
                            for line in out.read_text().splitlines()]
    assert calls == {False: 0, True: 2}          # challenged: the search ran for each pair
    assert lines[True] == lines[False] and all(d["accepted"] and d["describer"] == "fpfh" for d in lines[True])
    P = revisit_sequence.poses
    for r in read_pair_results(tmp_path / "regTrue.jsonl"):
        re, te = registration_errors(r.T, np.linalg.inv(P[r.target]) @ P[r.source])
        assert re[0] < 0.5 and te[0] < 0.05, (r.source, r.target, re, te)
