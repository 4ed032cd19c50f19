"""`pinnet train`: checkpoints resume to exactly the state an uninterrupted run reaches, and
the run leaves its log, summary and loadable weights."""

import csv

import pytest
import torch

from pinnet.training.pairs import PairSetConfig, simulated_pair_set
from pinnet.training.trainer import TrainConfig, train


@pytest.fixture(scope="module")
def pairs_file(tmp_path_factory):
    ps = simulated_pair_set([3], ["town"], ["vlp16"], PairSetConfig(pairs_per_scan=2), robots=1, frames=60,
                            stride=10, progress=False)
    path = tmp_path_factory.mktemp("pairs") / "train.npz"
    ps.save(path)
    return path


def _cfg(pairs_file, out, steps):
    return TrainConfig(pairs=[str(pairs_file)], val_pairs=[str(pairs_file)], out=str(out), preset="tiny",
                       steps=steps, log_every=1, val_every=2, val_size=2, lr=1e-3)


def test_resumed_training_reaches_the_same_weights_as_an_uninterrupted_run(pairs_file, tmp_path):
    train(_cfg(pairs_file, tmp_path / "straight", 4), progress=False)
    train(_cfg(pairs_file, tmp_path / "resumed", 2), progress=False)
    train(_cfg(pairs_file, tmp_path / "resumed", 4), resume=True, progress=False)
    a = torch.load(tmp_path / "straight" / "checkpoint.pt", weights_only=False)["model"]
    b = torch.load(tmp_path / "resumed" / "checkpoint.pt", weights_only=False)["model"]
    assert a.keys() == b.keys()
    for k in a:
        assert torch.allclose(a[k].float(), b[k].float(), atol=1e-6), k
    rows = list(csv.DictReader((tmp_path / "resumed" / "train_log.csv").open()))
    assert [int(r["step"]) for r in rows] == [1, 2, 3, 4]
    assert rows[-1]["val_loss"] != ""


def test_training_writes_weights_that_load_for_inference(pairs_file, tmp_path):
    from pinnet.model import PinNet

    summary = train(_cfg(pairs_file, tmp_path / "run", 1), progress=False)
    model = PinNet.load(summary["weights"])
    assert model.cfg.descriptor_dim == 32
    png = tmp_path / "run" / "train_curves.png"     # the curves a person looks at
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_run_stopped_by_hand_leaves_the_weights_at_the_stop(pairs_file, tmp_path, monkeypatch):
    from pinnet.model import PinNet
    from pinnet.training import trainer

    real, calls = trainer.augment_pair, []

    def ctrl_c_on_the_third_call(*args, **kwargs):   # two training steps, then mid-validation
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt    # what Ctrl-C, or SIGTERM through the trainer's handler, raises
        return real(*args, **kwargs)

    monkeypatch.setattr(trainer, "augment_pair", ctrl_c_on_the_third_call)
    with pytest.raises(KeyboardInterrupt):
        train(_cfg(pairs_file, tmp_path / "run", 10), progress=False)
    stopped = torch.load(tmp_path / "run" / "pinnet.pt", weights_only=True)
    ckpt = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)
    assert 0 < stopped["meta"]["step"] == ckpt["step"] < 10
    assert all(torch.equal(stopped["state_dict"][k], ckpt["model"][k]) for k in ckpt["model"])
    assert PinNet.load(tmp_path / "run" / "pinnet.pt").cfg.descriptor_dim == 32


def test_the_best_validated_weights_are_kept_apart_and_survive_a_resume(pairs_file, tmp_path):
    import json

    from pinnet.model import PinNet

    train(_cfg(pairs_file, tmp_path / "run", 4), progress=False)
    rows = [r for r in csv.DictReader((tmp_path / "run" / "train_log.csv").open()) if r["val_corr_inliers"]]
    best = json.loads((tmp_path / "run" / "best.json").read_text())
    scores = [float(r["val_corr_inliers"]) for r in rows]
    assert best["val_corr_inliers"] == pytest.approx(max(scores))
    assert best["step"] == int(rows[scores.index(max(scores))]["step"])
    assert PinNet.load(tmp_path / "run" / "best.pt").cfg.descriptor_dim == 32
    train(_cfg(pairs_file, tmp_path / "run", 6), resume=True, progress=False)
    again = json.loads((tmp_path / "run" / "best.json").read_text())
    assert again["val_corr_inliers"] >= best["val_corr_inliers"]   # a resume never forgets the best


def test_resume_without_a_checkpoint_says_so(pairs_file, tmp_path):
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        train(_cfg(pairs_file, tmp_path / "none", 2), resume=True, progress=False)


def test_validation_inlier_ratio_counts_correspondences_that_the_true_pose_aligns():
    from types import SimpleNamespace

    import numpy as np

    from pinnet.training.trainer import correspondence_inlier_ratio

    rng = np.random.default_rng(0)
    desc = torch.nn.functional.normalize(torch.randn(300, 32), dim=1)
    kp = torch.from_numpy(rng.uniform(-20, 20, (300, 3)).astype(np.float32))
    T = np.eye(4)
    T[:3, 3] = [2.0, -1.0, 0.5]
    src = SimpleNamespace(descriptors=desc, keypoints=kp)
    moved = SimpleNamespace(descriptors=desc, keypoints=kp + torch.tensor([2.0, -1.0, 0.5]))
    assert correspondence_inlier_ratio(src, moved, T, s=100) == 1.0
    scrambled = SimpleNamespace(descriptors=desc[torch.randperm(300)], keypoints=moved.keypoints)
    assert correspondence_inlier_ratio(src, scrambled, T, s=100) < 0.1


def test_fine_tuning_starts_from_the_given_weights_and_refuses_another_architecture(pairs_file, tmp_path):
    import dataclasses

    from pinnet.model import PinNet

    first = train(_cfg(pairs_file, tmp_path / "first", 2), progress=False)
    tuned = dataclasses.replace(_cfg(pairs_file, tmp_path / "tuned", 1), init=first["weights"], lr=1e-12)
    # with a vanishing rate one step barely moves the weights: they are the given ones, not a fresh init
    after = PinNet.load(train(tuned, progress=False)["weights"]).state_dict()
    start = PinNet.load(first["weights"]).state_dict()
    fresh = PinNet.load(train(_cfg(pairs_file, tmp_path / "fresh", 1), progress=False)["weights"]).state_dict()
    key = next(k for k in start if start[k].dtype.is_floating_point and start[k].numel() > 8)
    assert torch.allclose(after[key], start[key], atol=1e-6) and not torch.allclose(fresh[key], start[key], atol=1e-6)
    other = dataclasses.replace(_cfg(pairs_file, tmp_path / "other", 1), preset="cpu", init=first["weights"])
    with pytest.raises(ValueError, match="another configuration than the 'cpu' preset"):
        train(other, progress=False)
    # The starting point is validated first (the bar best.pt must clear), and a resume needs
    # the checkpoint only: the --init file may be gone, and stays recorded.
    import json
    import shutil

    assert json.loads((tmp_path / "tuned" / "best.json").read_text())["step"] in (0, 1)
    moved = tmp_path / "init.pt"
    shutil.copy(first["weights"], moved)
    run = dataclasses.replace(_cfg(pairs_file, tmp_path / "resumable", 1), init=str(moved))
    train(run, progress=False)
    moved.unlink()
    train(dataclasses.replace(run, steps=2, init=None), resume=True, progress=False)
    assert json.loads((tmp_path / "resumable" / "train_config.json").read_text())["init"] == str(moved)


def test_a_resume_keeps_the_runs_augmentation_and_env_overrides_do_not_break_fine_tuning(pairs_file, tmp_path,
                                                                                        monkeypatch):
    import dataclasses

    from pinnet.training.augment import AugmentConfig

    scaled = dataclasses.replace(_cfg(pairs_file, tmp_path / "scaled", 1), augment=AugmentConfig(scale=(0.6, 1.1)))
    first = train(scaled, progress=False)
    with pytest.raises(ValueError, match="augmentation"):   # forgetting --scale-augment on resume
        train(dataclasses.replace(scaled, steps=2, augment=AugmentConfig()), resume=True, progress=False)
    train(dataclasses.replace(scaled, steps=2), resume=True, progress=False)
    # a checkpoint of a run older than scale augmentation (no "scale" recorded) resumes as "off"
    train(_cfg(pairs_file, tmp_path / "old", 1), progress=False)
    ckpt = tmp_path / "old" / "checkpoint.pt"
    state = torch.load(ckpt, weights_only=False)
    del state["extra"]["config"]["augment"]["scale"]
    torch.save(state, ckpt)
    assert train(_cfg(pairs_file, tmp_path / "old", 2), resume=True, progress=False)["steps"] == 2
    # describe-time overrides in the environment are not "another configuration" for --init
    monkeypatch.setenv("PINNET_SCENE_SCALE", "off")
    monkeypatch.setenv("PINNET_CROP", "10")
    train(dataclasses.replace(_cfg(pairs_file, tmp_path / "tuned", 1), init=first["weights"]), progress=False)


def test_fine_tuning_weights_with_their_own_scene_extent_keeps_it(pairs_file, tmp_path):
    """The shipped checkpoint carries the scene extent chosen for it (bench/scene_scale.py),
    not the preset's: --init must accept it and the fine-tune starts from it."""
    import dataclasses

    from pinnet.model import PinNet

    first = train(_cfg(pairs_file, tmp_path / "first", 1), progress=False)
    net = PinNet.load(first["weights"], env=False)
    chosen = PinNet(net.cfg.replace(scene_extent=net.cfg.scene_extent + 4.1))
    chosen.load_state_dict(net.state_dict())
    chosen.save(tmp_path / "chosen.pt")
    tuned = train(dataclasses.replace(_cfg(pairs_file, tmp_path / "tuned", 1), init=str(tmp_path / "chosen.pt")),
                  progress=False)
    assert PinNet.load(tuned["weights"], env=False).cfg.scene_extent == pytest.approx(net.cfg.scene_extent + 4.1)
    # and across a resume, which rebuilds the network from the preset without reading --init
    resumed = train(_cfg(pairs_file, tmp_path / "tuned", 2), resume=True, progress=False)
    assert PinNet.load(resumed["weights"], env=False).cfg.scene_extent == pytest.approx(net.cfg.scene_extent + 4.1)


def test_an_ablation_trains_without_its_module_from_the_full_models_weights_and_resumes_only_as_itself(
        pairs_file, tmp_path):
    import dataclasses

    from pinnet.model import PinNet

    full = train(_cfg(pairs_file, tmp_path / "full", 1), progress=False)
    start = PinNet.load(full["weights"]).state_dict()
    for without, gone in (("keypoint-detection", "detector."), ("plane-embeddings", None)):
        run = dataclasses.replace(_cfg(pairs_file, tmp_path / without, 1), init=full["weights"], lr=1e-12,
                                  without=(without,))
        net = PinNet.load(train(run, progress=False)["weights"])
        switch = {"keypoint-detection": net.cfg.keypoint_detection, "plane-embeddings": net.cfg.plane_embeddings}
        assert switch[without] is False and all(v for k, v in switch.items() if k != without)
        own = net.state_dict()
        assert set(own) < set(start)              # a module of the full model is left out ...
        if gone:
            assert any(k.startswith(gone) for k in start) and not any(k.startswith(gone) for k in own)
        # ... and what remains starts from the full model's weights (a vanishing rate: unmoved)
        same = [k for k in own if own[k].shape == start[k].shape and own[k].dtype.is_floating_point]
        assert len(same) > len(own) // 2
        assert all(torch.allclose(own[k], start[k], atol=1e-6) for k in same)
        out = net.describe(torch.rand(3000, 3).numpy() * 20)
        assert out.descriptors.shape[1] == net.cfg.descriptor_dim
        with pytest.raises(ValueError, match="--without"):   # forgetting --without on resume
            train(dataclasses.replace(run, steps=2, without=()), resume=True, progress=False)
    with pytest.raises(ValueError, match="unknown ablation"):
        TrainConfig(pairs=[], out=str(tmp_path / "x"), without=("saliency",))


def test_self_pairs_pair_a_scan_with_its_own_copy_and_cost_nothing_when_off(pairs_file, tmp_path):
    """With --self-pairs 1 every drawn pair is one scan against itself under independent
    augmentations, so the ground truth maps one copy onto the other to within the jitter;
    with the option off the draws are exactly the paper's pairs (the same random stream)."""
    import numpy as np
    from scipy.spatial import cKDTree

    from pinnet.training.augment import augment_pair
    from pinnet.training.pairs import PairSet
    from pinnet.training.trainer import draw_pair

    pairs = PairSet.load(pairs_file)
    off = _cfg(pairs_file, tmp_path, 1)
    a, b = np.random.default_rng(5), np.random.default_rng(5)
    drawn = draw_pair(pairs, a, off)
    paper = augment_pair(*pairs.pair(int(b.integers(len(pairs)))), b, off.augment)
    assert np.array_equal(drawn.source, paper.source) and np.array_equal(drawn.T_target_source, paper.T_target_source)
    assert a.random() == b.random()

    def gap(pair) -> float:
        moved = pair.source[:, :3] @ pair.T_target_source[:3, :3].T + pair.T_target_source[:3, 3]
        return float(np.median(cKDTree(pair.target[:, :3]).query(moved)[0]))

    rng = np.random.default_rng(0)
    selfish = TrainConfig(**{**off.__dict__, "self_pair_fraction": 1.0})
    assert all(gap(draw_pair(pairs, rng, selfish)) < 0.05 for _ in range(3))
    assert np.median([gap(draw_pair(pairs, rng, off)) for _ in range(6)]) > 0.05
    with pytest.raises(ValueError, match="self_pair_fraction"):
        TrainConfig(**{**off.__dict__, "self_pair_fraction": 1.5})
    # a resume continues the same run: forgetting --self-pairs is refused, not silently mixed
    import dataclasses

    some = dataclasses.replace(_cfg(pairs_file, tmp_path / "selfish", 1), self_pair_fraction=0.5)
    train(some, progress=False)
    with pytest.raises(ValueError, match="self-pairs"):
        train(dataclasses.replace(some, steps=2, self_pair_fraction=0.0), resume=True, progress=False)
    assert train(dataclasses.replace(some, steps=2), resume=True, progress=False)["steps"] == 2
