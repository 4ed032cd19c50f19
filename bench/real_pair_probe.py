"""How far is a PinNet checkpoint from the real-pair acceptance? (issue: PinNet descriptors)

    .venv/bin/python bench/real_pair_probe.py --checkpoint runs/cpu-b/checkpoint.pt   # a training checkpoint
    .venv/bin/python bench/real_pair_probe.py --weights pinnet/weights/pinnet-cpu.pt    # shipped weights
    .venv/bin/python bench/real_pair_probe.py --untrained                               # the baseline
    .venv/bin/python bench/real_pair_probe.py --weights pinnet/weights/pinnet-cpu.pt --as-given   # no yaw, no shift

The real 32-beam pair in tests/data/small_gicp_pair (a sensor never trained on): the source
is rotated by a random yaw (0-360 deg) and shifted by up to 5 m in the plane, both scans are
described, the top-256 descriptor correspondences (eq. 3's s smallest distances) go into a
plain SVD -- no outlier rejection, no GICP -- and the pose is compared with the reference.
Beside it, the engine's coarse step (mutual matches + consistency clique + SVD, still before
any GICP). The acceptance asks for 0.5 m / 3 deg; this prints every trial and the fraction
within it.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

os.environ.setdefault("OMP_NUM_THREADS", "1")
REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pinnet.datasets import load_scan  # noqa: E402
from pinnet.evaluation import registration_errors  # noqa: E402
from pinnet.registration import RegistrationConfig, coarse_align  # noqa: E402
from pinnet.registration.kabsch import kabsch  # noqa: E402
from pinnet.registration.matching import match_descriptors  # noqa: E402


def load_net(a: argparse.Namespace):
    import torch

    from pinnet.model import PinNet

    if a.weights:
        return PinNet.load(a.weights), "weights"
    from pinnet.model import PinNetConfig

    cfg = PinNetConfig.preset(a.preset).with_env()   # PINNET_SCENE_SCALE=off: without scale normalisation
    if a.untrained:
        return PinNet.from_config(cfg, seed=0).eval(), "untrained"
    state = torch.load(a.checkpoint, map_location="cpu", weights_only=False)
    net = PinNet.from_config(cfg)
    net.load_state_dict(state["model"])
    return net.eval(), f"training step {state['step']}"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--checkpoint", help="a `pinnet train` checkpoint.pt")
    g.add_argument("--weights", help="a PinNet.save() weights file")
    g.add_argument("--untrained", action="store_true", help="a freshly initialised network (the baseline)")
    p.add_argument("--preset", default="cpu")
    p.add_argument("--pair", default=str(REPO / "tests" / "data" / "small_gicp_pair"))
    p.add_argument("--trials", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--as-given", action="store_true",
                   help="one trial with the source as it is (no yaw, no shift): the issue's literal setting")
    a = p.parse_args()
    if a.as_given:
        a.trials = 1
    import torch

    net, what = load_net(a)
    pair = Path(a.pair)
    src, tgt = load_scan(pair / "source.ply")[:, :3], load_scan(pair / "target.ply")[:, :3]
    T_ref = np.loadtxt(pair / "T_target_source.txt").reshape(4, 4)
    with torch.no_grad():
        b = net.describe(tgt)
    rng = np.random.default_rng(a.seed)
    ways = {"top-256 + plain SVD": 0, "mutual + clique + SVD (the engine's coarse step)": 0}
    errors: dict[str, list] = {k: [] for k in ways}
    for trial in range(a.trials):
        yaw = 0.0 if a.as_given else rng.uniform(0, 2 * np.pi)
        G = np.eye(4)
        G[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
        G[:2, 3] = 0.0 if a.as_given else rng.uniform(-5, 5, 2)
        with torch.no_grad():
            d = net.describe(src @ G[:3, :3].T + G[:3, 3])
        m = match_descriptors(d.descriptors, b.descriptors, 256, "topk")
        poses = {"top-256 + plain SVD": kabsch(d.keypoints[m.source_idx].astype(np.float64),
                                               b.keypoints[m.target_idx].astype(np.float64)),
                 "mutual + clique + SVD (the engine's coarse step)": coarse_align(d, b, RegistrationConfig()).T}
        line = []
        for name, T in poses.items():
            re, te = registration_errors(T, T_ref @ np.linalg.inv(G))
            ways[name] += bool(te[0] <= 0.5 and re[0] <= 3.0)
            errors[name].append((te[0], re[0]))
            line.append(f"{name.split(' ')[0]} TE {te[0]:.2f} m RE {re[0]:.1f} deg")
        print(f"trial {trial}: " + "; ".join(line) + f" ({len(d)} / {len(b)} keypoints)")
    for name, ok in ways.items():
        te_med, re_med = np.median(np.array(errors[name]), axis=0)
        print(f"{what}, {name}: {ok} / {a.trials} within 0.5 m / 3 deg; median TE {te_med:.2f} m, RE {re_med:.1f} deg")


if __name__ == "__main__":
    main()
