"""`build-map` / `localize` from the command line: argument errors are clear, and `localize`
writes one JSON line per scan in the documented schema, reading no pose file."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from pinnet.localization.cli import app

runner = CliRunner()


def test_build_map_needs_exactly_one_map_source(tmp_path):
    r = runner.invoke(app, ["build-map", "--out", str(tmp_path / "m.npz")])
    assert r.exit_code != 0 and "exactly one of --sequence" in r.output
    r = runner.invoke(app, ["build-map", "--out", str(tmp_path / "m.npz"), "--sequence", str(tmp_path),
                            "--cloud", str(tmp_path / "x.ply")])
    assert r.exit_code != 0 and "exactly one of --sequence" in r.output


def test_pinnet_describer_without_weights_says_what_to_do(tmp_path, monkeypatch):
    monkeypatch.setenv("PINNET_WEIGHTS", str(tmp_path / "no_such_weights.pt"))
    r = runner.invoke(app, ["build-map", "--out", str(tmp_path / "m.npz"), "--cloud", str(tmp_path / "x.ply"),
                            "--describer", "pinnet"])
    assert r.exit_code != 0
    assert "no PinNet weights" in r.output and "--describer fpfh" in r.output


def test_bad_map_file_is_a_clear_error(tmp_path):
    (tmp_path / "scans").mkdir()
    np.zeros((200, 4), np.float32).tofile(tmp_path / "scans" / "000000.bin")
    (tmp_path / "broken.npz").write_bytes(b"PK\x03\x04 garbage")
    r = runner.invoke(app, ["localize", "--map", str(tmp_path / "broken.npz"), "--scans", str(tmp_path / "scans"),
                            "--out", str(tmp_path / "out.jsonl"), "--quiet"])
    assert r.exit_code == 2
    assert "broken.npz" in r.output and "not a readable descriptor map" in r.output
    assert not (tmp_path / "out.jsonl").exists()


@pytest.mark.timeout(180)
def test_localize_writes_one_line_per_scan_in_the_schema(localization_area, tmp_path):
    folder = tmp_path / "queries"
    folder.mkdir()
    scans = [localization_area.queries[0][0], localization_area.outside[0]]
    for i, scan in enumerate(scans):
        scan.astype(np.float32).tofile(folder / f"{i:06d}.bin")
    (folder / "000002.bin").write_bytes(b"\x00" * 10)              # corrupt: not a multiple of 16 bytes
    (folder / "poses.txt").write_text("ground truth must never be read\n")
    out = tmp_path / "poses.jsonl"
    r = runner.invoke(app, ["localize", "--map", str(localization_area.map_path), "--scans", str(folder),
                            "--out", str(out), "--quiet"])
    assert r.exit_code == 0, r.output
    lines = [json.loads(line) for line in out.read_text().splitlines()]
    assert [d["scan"] for d in lines] == [0, 1, 2]
    for d in lines:
        assert set(d) >= {"scan", "T", "inlier_ratio", "candidates"}
        assert d["T"] is None or (len(d["T"]) == 16 and all(isinstance(v, float) for v in d["T"]))
        assert 0.0 <= d["inlier_ratio"] <= 1.0
        for c in d["candidates"]:
            assert set(c) >= {"window", "viewpoint", "distance", "correspondences", "inlier_ratio"}
    inside, outside, corrupt = lines
    assert inside["T"] is not None and len(inside["candidates"]) >= 1
    T = np.array(inside["T"]).reshape(4, 4)
    assert np.linalg.norm(T[:3, 3] - localization_area.queries[0][1][:3, 3]) < 0.3
    assert outside["T"] is None
    assert corrupt["T"] is None and "16" in corrupt["error"]
    assert json.loads(r.output.strip().splitlines()[-1])["localized"] == 1
