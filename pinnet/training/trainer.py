"""`pinnet train`: contrastive training of PinNet on pairs of overlapping scans.

One pair per step (two forward passes, the paper's three losses), the paper's augmentation,
Adam with step decay, a time-based checkpoint (a session can end at any moment) and
`--resume` that continues exactly where the checkpoint left off. Progress goes to a bar and
to `train_log.csv` (one row per logged step), `train_curves.png` (redrawn at every
checkpoint) and `train_summary.json`.
"""

from __future__ import annotations

import csv
import json
import signal
import sys
import threading
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from .augment import AugmentConfig, augment_pair
from .checkpoint import load_checkpoint, save_checkpoint
from .pairs import PairSet


@dataclass
class TrainConfig:
    pairs: list[str]
    out: str
    val_pairs: list[str] = field(default_factory=list)
    preset: str = "cpu"
    steps: int = 2000
    lr: float = 5e-5                 # the paper's Adam learning rate
    lr_decay: float = 0.5            # multiply the rate by this ...
    lr_decay_every: int = 2000       # ... every this many steps
    grad_clip: float = 10.0
    seed: int = 0
    threads: int = 2
    log_every: int = 10
    val_every: int = 250
    val_size: int = 24               # validation pairs per evaluation (fixed subset)
    checkpoint_every_s: float = 180.0
    # Loss weights. The transformation loss (m^2, hundreds with random descriptors) drowns the
    # circle loss early on (first run, docs/TRAINING.md), and an SVD over random
    # correspondences teaches nothing, so it starts only after a warm-up on the circle and
    # Chamfer terms -- the order GeoTransformer-style training uses (matching first, pose after).
    weight_circle: float = 1.0
    weight_transform: float = 0.1
    weight_chamfer: float = 1.0
    transform_warmup_steps: int = 2000
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    # Beyond the paper: this share of the steps pairs a scan with itself (each copy augmented
    # independently), so only the pose (yaw, roll / pitch, shift), the voxel grid's cut, dropout
    # and jitter differ. The shipped descriptors keep ~79 % of their top-256 matches against a
    # turned copy of a real scan (bench/yaw_invariance.py); self-pairs train that directly.
    self_pair_fraction: float = 0.0
    # Fine-tuning: start from these network weights (a PinNet checkpoint such as best.pt or
    # the shipped file) with a fresh optimiser at step 0; None trains from the seed's init.
    init: str | None = None
    # Ablations of the paper's Table III (ABLATIONS): parts of the network left out.
    without: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        unknown = [w for w in self.without if w not in ABLATIONS]
        if unknown:
            raise ValueError(f"unknown ablation {', '.join(unknown)}; choose from {', '.join(ABLATIONS)}")
        self.without = tuple(sorted(set(self.without)))
        if not 0.0 <= self.self_pair_fraction <= 1.0:
            raise ValueError(f"self_pair_fraction must be in [0, 1], got {self.self_pair_fraction}")


# --without NAME -> the PinNetConfig switch it turns off (paper Table III)
ABLATIONS = {"keypoint-detection": "keypoint_detection", "plane-embeddings": "plane_embeddings"}

LOG_FIELDS = ["step", "elapsed_s", "lr", "loss", "circle", "transform", "chamfer", "num_positives",
              "rotation_error_deg", "translation_error_m", "val_loss", "val_corr_inliers"]
LOGGED_TERMS = LOG_FIELDS[4:10]


SCENE_SETTINGS = ("scene_scale", "scene_extent", "scene_extent_crop", "min_scene_scale")


def _model_and_losses(cfg: TrainConfig, init: str | None = None):
    """The model (from ``init``'s weights when given) and two loss functions: the warm-up one
    (no transformation term) and the full one."""
    from pinnet.model import PinNet, PinNetConfig
    from pinnet.training.losses import LossConfig, pinnet_loss

    switches = {ABLATIONS[w]: False for w in cfg.without}
    start = PinNet.load(Path(init), env=False) if init is not None else None   # errors name the file
    # describe-time scene-scale settings are chosen per weights (bench/scene_scale.py), not part
    # of the preset: a fine-tune keeps its init's (the checkpoint carries them across resumes)
    # and should have them chosen again
    scene = {k: getattr(start.cfg, k) for k in SCENE_SETTINGS} if start is not None else {}
    model = PinNet.from_config(PinNetConfig.preset(cfg.preset).replace(**switches, **scene), seed=cfg.seed)
    if start is not None:
        # every other setting, not only the parameter shapes (voxel, crop, embedding betas), must
        # be the preset's; the thread count is a runtime choice, the ablation switches are ours
        theirs = start.cfg.replace(num_threads=model.cfg.num_threads, **switches).to_dict()
        if theirs != model.cfg.to_dict():
            differ = sorted(k for k in theirs if theirs[k] != model.cfg.to_dict().get(k))
            raise ValueError(f"--init {init}: weights of another configuration than the {cfg.preset!r} preset "
                             f"(differs in {', '.join(differ[:6])})")
        _load_init(model, start.state_dict(), init, bool(cfg.without))
    full = LossConfig(weight_circle=cfg.weight_circle, weight_transform=cfg.weight_transform,
                      weight_chamfer=cfg.weight_chamfer)
    warm = replace(full, weight_transform=0.0)
    return model, (lambda a, b, T: pinnet_loss(a, b, T, warm)), (lambda a, b, T: pinnet_loss(a, b, T, full))


def _check_resume(cfg: TrainConfig, theirs: dict, ckpt_path: Path) -> None:
    """A resume continues the same run: the same ablation, augmentation and self-pair share as
    the checkpoint's (older checkpoints record none of them: they were without all three)."""
    without = tuple(theirs.get("without", ()))
    if without != cfg.without:
        raise ValueError(f"--resume: {ckpt_path} was trained without {list(without) or 'nothing'}, not "
                         f"without {list(cfg.without) or 'nothing'}; resume with the same --without")
    augment = theirs.get("augment")
    if augment is not None and AugmentConfig(**{k: tuple(v) if isinstance(v, list) else v
                                                for k, v in augment.items()}) != cfg.augment:
        raise ValueError(f"--resume: {ckpt_path} was trained with augmentation {augment}, not "
                         f"{asdict(cfg.augment)}; resume with the same settings (e.g. --scale-augment)")
    if float(theirs.get("self_pair_fraction", 0.0)) != cfg.self_pair_fraction:
        raise ValueError(f"--resume: {ckpt_path} was trained with --self-pairs {theirs.get('self_pair_fraction', 0.0)}, "
                         f"not {cfg.self_pair_fraction}; resume with the same setting")


def _load_init(model, state: dict, init: str, ablated: bool) -> None:
    """Load ``init``'s weights into ``model``. An ablated model lacks modules of the full one
    (the keypoint detector, the plane-embedding projections), whose weights are left out, and
    a layer whose input width the ablation changes (the transformer's input projection when
    the voxel features are not as wide as keypoint features) keeps its fresh initialisation;
    without an ablation every parameter must come from ``init``."""
    own = model.state_dict()
    fresh = sorted(k for k in own if k not in state or state[k].shape != own[k].shape)
    if fresh and not ablated:
        raise ValueError(f"--init {init}: no weights of the right shape for {', '.join(fresh[:4])}")
    if fresh:
        print(f"--init {init}: freshly initialised for the ablation: {', '.join(fresh)}", file=sys.stderr)
    model.load_state_dict({k: (own[k] if k in fresh else state[k]) for k in own})


def draw_pair(train_set: PairSet, rng: np.random.Generator, cfg: TrainConfig):
    """One training pair, augmented: a random pair of the set or, for a share
    ``cfg.self_pair_fraction`` of the draws, its source scan against itself. Nothing extra is
    drawn when self-pairs are off, so runs from before the option resume exactly."""
    source, target, T = train_set.pair(int(rng.integers(len(train_set))))
    if cfg.self_pair_fraction > 0.0 and rng.random() < cfg.self_pair_fraction:
        target, T = source, np.eye(4)
    return augment_pair(source, target, T, rng, cfg.augment)


def _forward_pair(model, pair, generator=None):
    a = model(torch.from_numpy(pair.source), viewpoint=torch.from_numpy(pair.source_viewpoint).float(),
              generator=generator)
    b = model(torch.from_numpy(pair.target), viewpoint=torch.from_numpy(pair.target_viewpoint).float(),
              generator=generator)
    return a, b


def correspondence_inlier_ratio(out_src, out_tgt, T: np.ndarray, s: int = 256, radius: float = 1.0) -> float:
    """Of the paper's s correspondences (eq. 3's smallest descriptor distances), the fraction
    that land within `radius` of each other under the true transform: what SVD needs."""
    from pinnet.registration.matching import match_descriptors

    m = match_descriptors(out_src.descriptors.detach().numpy(), out_tgt.descriptors.detach().numpy(), s)
    if len(m.source_idx) == 0:
        return 0.0
    src = out_src.keypoints.detach().numpy()[m.source_idx]
    moved = src @ T[:3, :3].T + T[:3, 3]
    return float((np.linalg.norm(moved - out_tgt.keypoints.detach().numpy()[m.target_idx], axis=1) < radius).mean())


def _validate(model, loss_fn, val: PairSet, cfg: TrainConfig) -> tuple[float, float]:
    rng = np.random.default_rng(12345)  # the same pairs and augmentations every time
    idx = rng.choice(len(val), size=min(cfg.val_size, len(val)), replace=False)
    losses, inl = [], []
    model.eval()
    with torch.no_grad():
        for q in idx:
            # validation keeps the paper's augmentation, so runs with and without scale
            # augmentation compare on the same pairs
            pair = augment_pair(*val.pair(int(q)), rng, replace(cfg.augment, scale=(1.0, 1.0)))
            a, b = _forward_pair(model, pair)
            losses.append(float(loss_fn(a, b, torch.from_numpy(pair.T_target_source).float())["total"]))
            inl.append(correspondence_inlier_ratio(a, b, pair.T_target_source))
    model.train()
    return float(np.mean(losses)), float(np.mean(inl))


def _plot(log_path: Path, png: Path) -> None:
    """Redraw the training curves; a plotting problem never stops a run."""
    try:
        from .plot import plot_training_log

        plot_training_log(log_path, png, title=str(log_path.parent.name))
    except Exception as exc:  # noqa: BLE001 - a figure is never worth a training run
        print(f"warning: cannot draw {png}: {exc}", file=sys.stderr)


def _interrupt(signum, frame):  # noqa: ARG001
    raise KeyboardInterrupt(f"signal {signum}")


def train(cfg: TrainConfig, resume: bool = False, progress: bool = True) -> dict:
    """Run (or resume) training; SIGTERM, like Ctrl-C, stops after writing a checkpoint."""
    if threading.current_thread() is not threading.main_thread():
        return _train(cfg, resume, progress)
    previous = signal.signal(signal.SIGTERM, _interrupt)
    try:
        return _train(cfg, resume, progress)
    finally:
        signal.signal(signal.SIGTERM, previous)


def _train(cfg: TrainConfig, resume: bool, progress: bool) -> dict:
    torch.set_num_threads(cfg.threads)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    ckpt_path = out / "checkpoint.pt"
    train_set = PairSet.concatenate([PairSet.load(Path(p)) for p in cfg.pairs])
    val_set = PairSet.concatenate([PairSet.load(Path(p)) for p in cfg.val_pairs]) if cfg.val_pairs else None
    if len(train_set) == 0:
        raise ValueError("the training pair sets hold no pairs")

    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    # On resume the checkpoint holds the weights: --init is not read again (it may have moved)
    # but stays recorded, from the checkpoint's own config when the resume did not repeat it.
    model, warmup_loss_fn, loss_fn = _model_and_losses(cfg, None if resume else cfg.init)
    model.train()
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=cfg.lr_decay_every, gamma=cfg.lr_decay)
    step, elapsed0 = 0, 0.0
    if resume:
        if not ckpt_path.is_file():
            raise FileNotFoundError(f"--resume: no checkpoint at {ckpt_path}")
        step, extra = load_checkpoint(ckpt_path, model=model, optimizer=opt, scheduler=sched, rng=rng,
                                      check=lambda extra: _check_resume(cfg, extra.get("config", {}), ckpt_path))
        elapsed0 = float(extra.get("elapsed_s", 0.0))
        if extra.get("scene"):      # the init's scene-scale settings, which the preset does not hold
            model.cfg = model.cfg.replace(**extra["scene"])
        if cfg.init is None and extra.get("config", {}).get("init"):
            cfg = replace(cfg, init=extra["config"]["init"])
    (out / "train_config.json").write_text(json.dumps(asdict(cfg), indent=1, default=str))

    log_path = out / "train_log.csv"
    new_log = not log_path.is_file() or not resume
    log_file = log_path.open("w" if new_log else "a", newline="")
    log = csv.DictWriter(log_file, fieldnames=LOG_FIELDS)
    if new_log:
        log.writeheader()
    bar = None
    if progress:
        from pinnet.progress import progress_bar

        bar = progress_bar(cfg.steps, "training", "step", initial=step)
    t0, last_ckpt = time.perf_counter(), time.perf_counter()
    running: dict[str, list[float]] = {}
    last_row: dict = {}

    def elapsed() -> float:
        return elapsed0 + time.perf_counter() - t0

    best_path = out / "best.json"
    best: dict = json.loads(best_path.read_text()) if resume and best_path.is_file() else {}

    def checkpoint() -> None:
        save_checkpoint(ckpt_path, model=model, optimizer=opt, scheduler=sched, step=step, rng=rng,
                        extra={"elapsed_s": elapsed(), "config": asdict(cfg),
                               "scene": {k: getattr(model.cfg, k) for k in SCENE_SETTINGS}})
        log_file.flush()
        _plot(log_path, out / "train_curves.png")

    if cfg.init is not None and step == 0 and val_set is not None:
        # a fine-tune's starting point is the bar best.pt must clear
        v_loss, v_inl = _validate(model, loss_fn, val_set, cfg)
        best.update(step=0, val_corr_inliers=float(v_inl))
        model.save(out / "best.pt", step=0, val_corr_inliers=best["val_corr_inliers"])
        (out / "best.json").write_text(json.dumps(best) + "\n")
        log.writerow({"step": 0, "elapsed_s": 0.0, "lr": sched.get_last_lr()[0], "val_loss": v_loss,
                      "val_corr_inliers": v_inl})
    try:
        while step < cfg.steps:
            pair = draw_pair(train_set, rng, cfg)
            # the random dilation draws from a generator seeded by our numpy stream, so a
            # resumed run repeats exactly what an uninterrupted one would have done
            gen = torch.Generator().manual_seed(int(rng.integers(2**62)))
            a, b = _forward_pair(model, pair, gen)
            step_loss = warmup_loss_fn if step < cfg.transform_warmup_steps else loss_fn
            terms = step_loss(a, b, torch.from_numpy(pair.T_target_source).float())
            opt.zero_grad(set_to_none=True)
            terms["total"].backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            opt.step()
            sched.step()
            step += 1
            for k, v in terms.items():
                running.setdefault(k, []).append(float(v.detach()))
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{float(terms['total']):.3f}")
            if step % cfg.log_every == 0 or step == cfg.steps:
                row = {"step": step, "elapsed_s": round(elapsed(), 1), "lr": sched.get_last_lr()[0],
                       "loss": np.mean(running.get("total", [np.nan]))}
                for k in LOGGED_TERMS:
                    row[k] = np.mean(running[k]) if k in running else ""
                if val_set is not None and (step % cfg.val_every == 0 or step == cfg.steps):
                    row["val_loss"], row["val_corr_inliers"] = _validate(model, loss_fn, val_set, cfg)
                    # the best validated state is kept apart: a later turn for the worse (a loss
                    # term switched on, a too-high rate) must not overwrite it
                    if row["val_corr_inliers"] > best.get("val_corr_inliers", -1.0):
                        best.update(step=step, val_corr_inliers=float(row["val_corr_inliers"]))
                        model.save(out / "best.pt", step=step, val_corr_inliers=best["val_corr_inliers"])
                        (out / "best.json").write_text(json.dumps(best) + "\n")
                log.writerow(row)
                log_file.flush()
                running.clear()
                last_row = row
            if time.perf_counter() - last_ckpt > cfg.checkpoint_every_s:
                checkpoint()
                last_ckpt = time.perf_counter()
    finally:
        if bar is not None:
            bar.close()
        checkpoint()  # also on Ctrl-C: nothing trained is lost
        log_file.close()
        # the weights at the stop too, so a run stopped by hand (how CPU runs end) leaves
        # inference weights next to its checkpoint
        model.save(out / "pinnet.pt", step=step, run=out.name)
    summary = {"steps": step, "wall_s": round(elapsed(), 1), "final": last_row,
               "weights": str(out / "pinnet.pt"), "pairs": len(train_set),
               "val_pairs": len(val_set) if val_set is not None else 0}
    (out / "train_summary.json").write_text(json.dumps(summary, indent=1, default=float))
    return summary
