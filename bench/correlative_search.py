"""The correlative search's cost (``pinnet.registration.correlative``): its yaws on one thread
against two, and a challenge's search (which leaves the challenged pose out) against the full one.

    OMP_WAIT_POLICY=PASSIVE .venv/bin/python bench/correlative_search.py [--seeds 160-164] [--sensor vlp16]

Pairs of validation worlds (``--pairs`` loop pairs within ``--radius`` and ``--far`` pairs > 30 m
apart per world, the source turned by a random yaw), each searched alternately (a burst of load
from other tenants hits both alike) (a) with ``CorrelativeConfig(workers=1)`` and (b) with the
default's two threads; then (c) as a challenge of (b)'s pose (``other_than``: the peak there is
not refined, the others are). Prints ms per pair (medians), whether (a) and (b) gave the same
pose bit for bit, and how often (c) landed elsewhere than (b) (where it did not, another peak's
GICP came back to (b)'s pose, or every peak was near it and all were refined). Whether a
challenge's verdicts change is measured where they are
made, on PinNet's acceptances: ``bench/describer_cascade.py`` (its row "the challenge refining
every peak"). About two minutes for the default 50 pairs.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # runnable without installing

from pinnet.progress import progress_bar  # noqa: E402
from pinnet.registration import RegistrationConfig, prepare_cloud, se3_exp  # noqa: E402
from pinnet.registration.cascade import RivalConfig  # noqa: E402
from pinnet.registration.correlative import CorrelativeConfig, correlative_register  # noqa: E402
from pinnet.registration.simulated import simulated_pairs  # noqa: E402
from pinnet.registration.tuning import STYLES  # noqa: E402
from pinnet.training.splits import parse_seeds  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog=__doc__.split("\n\n", 1)[1])
    ap.add_argument("--seeds", default="160-164", help="worlds (validation 100-199)")
    ap.add_argument("--sensor", default="vlp16")
    ap.add_argument("--radius", type=float, default=20.0)
    ap.add_argument("--pairs", type=int, default=6)
    ap.add_argument("--far", type=int, default=4)
    a = ap.parse_args()
    cfg, rival = RegistrationConfig(), RivalConfig()
    rng = np.random.default_rng(0)
    pairs = [p for s in parse_seeds(a.seeds)
             for p in simulated_pairs(s, sensor=a.sensor, style=STYLES[s % len(STYLES)], true_pairs=a.pairs,
                                      false_pairs=a.far, loop_radius=a.radius)]
    ms: dict[str, list[float]] = {"one thread": [], "two threads": [], "challenge": []}
    identical = differs = 0
    bar = progress_bar(len(pairs), "search", "pair")
    for k, p in enumerate(pairs):
        src = p.source.copy()
        R = se3_exp(np.r_[0.0, 0.0, rng.uniform(0.0, 2.0 * np.pi), 0.0, 0.0, 0.0])
        src[:, :3] = src[:, :3] @ R[:3, :3].T
        a_cloud, b_cloud = prepare_cloud(src, cfg.gicp.voxel), prepare_cloud(p.target, cfg.gicp.voxel)
        runs = {}
        for name in (("one thread", "two threads") if k % 2 == 0 else ("two threads", "one thread")):
            t = time.perf_counter()
            search = CorrelativeConfig(workers=1 if name == "one thread" else 2)
            runs[name] = correlative_register(a_cloud, b_cloud, cfg, search)
            ms[name].append(1e3 * (time.perf_counter() - t))
        held = runs["two threads"]
        identical += bool(np.array_equal(runs["one thread"].T, held.T))
        t = time.perf_counter()
        other = correlative_register(a_cloud, b_cloud, cfg, other_than=held.T,
                                     within=(rival.translation, rival.degrees))
        ms["challenge"].append(1e3 * (time.perf_counter() - t))
        differs += not np.array_equal(other.T, held.T)
        bar.update()
    bar.close()
    n = len(pairs)
    print(f"# Correlative search, {a.sensor}, worlds {a.seeds}: {n} pairs\n")
    print("| search | ms per pair (median) | against two threads |")
    print("|---|---|---|")
    base = statistics.median(ms["two threads"])
    for name, xs in ms.items():
        print(f"| {name} | {statistics.median(xs):.0f} | {statistics.median(xs) / base:.2f} |")
    print(f"\nOne thread and two gave the same pose bit for bit for {identical} / {n} pairs; the challenge of the "
          f"search's own pose landed elsewhere for {differs} / {n}.")


if __name__ == "__main__":
    main()
