"""`pinnet describe`: a tiny randomly initialised PinNet passed with --weights writes the named
arrays with consistent shapes; FPFH works without weights; missing weights fail clearly."""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from pinnet.cli import app


@pytest.fixture(scope="module")
def scan_file(town_scan, tmp_path_factory):
    path = tmp_path_factory.mktemp("describe") / "000000.bin"
    town_scan(5).astype(np.float32).tofile(path)
    return path


@pytest.fixture(scope="module")
def tiny_weights(tmp_path_factory):
    from pinnet.model import PinNet, PinNetConfig

    return PinNet.from_config(PinNetConfig.preset("tiny"), seed=0).save(tmp_path_factory.mktemp("w") / "tiny.pt")


def _arrays(path):
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


@pytest.mark.timeout(120)
def test_tiny_model_writes_consistent_arrays(scan_file, tiny_weights, tmp_path, one_torch_thread):
    out = tmp_path / "d.npz"
    res = CliRunner().invoke(app, ["describe", str(scan_file), "--out", str(out), "--weights", str(tiny_weights),
                                   "--threads", "1"])
    assert res.exit_code == 0, res.output
    a = _arrays(out)
    assert set(a) == {"keypoints", "descriptors", "normals", "scores", "covariances"}
    k = len(a["keypoints"])
    assert k > 10
    assert a["keypoints"].shape == (k, 3) and a["descriptors"].shape == (k, 32)   # tiny preset: 32-d
    assert a["normals"].shape == (k, 3) and a["scores"].shape == (k,) and a["covariances"].shape == (k, 3, 3)
    assert all(v.dtype == np.float32 and np.isfinite(v).all() for v in a.values())
    np.testing.assert_allclose(np.linalg.norm(a["descriptors"], axis=1), 1.0, atol=1e-4)
    assert f"{k} keypoints x 32-d" in res.output


def test_fpfh_needs_no_weights(scan_file, tmp_path):
    out = tmp_path / "f.npz"
    res = CliRunner().invoke(app, ["describe", str(scan_file), "--out", str(out), "--describer", "fpfh"])
    assert res.exit_code == 0, res.output
    a = _arrays(out)
    assert a["descriptors"].shape == (len(a["keypoints"]), 33) and a["covariances"].shape[1:] == (3, 3)


def test_missing_weights_exit_nonzero_with_a_clear_message(scan_file, tmp_path):
    out = tmp_path / "d.npz"
    res = CliRunner().invoke(app, ["describe", str(scan_file), "--out", str(out), "--weights",
                                   str(tmp_path / "nope.pt")])
    assert res.exit_code != 0
    assert "nope.pt" in res.output and "--describer fpfh" in res.output and "--weights" in res.output
    assert not out.exists()


def test_unreadable_scan_fails_clearly(tmp_path):
    bad = tmp_path / "broken.bin"
    bad.write_bytes(b"\x00" * 10)        # not a multiple of 16 bytes
    res = CliRunner().invoke(app, ["describe", str(bad), "--out", str(tmp_path / "x.npz"), "--describer", "fpfh"])
    assert res.exit_code == 2 and "broken.bin" in res.output and "multiple of 16" in res.output
