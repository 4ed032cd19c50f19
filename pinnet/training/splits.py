"""World-seed ranges: training, validation (threshold tuning) and held-out evaluation are
disjoint by seed, so nothing is ever tuned or trained on a world it is judged on."""

from __future__ import annotations

TRAIN_SEEDS = range(0, 100)
VALIDATION_SEEDS = range(100, 200)
EVALUATION_SEEDS = range(200, 300)
# Sensors never used for training, kept for generalisation checks.
HELD_OUT_SENSORS = ("hdl32", "livox-mid360")


def split_of(world_seed: int) -> str:
    for name, seeds in (("train", TRAIN_SEEDS), ("validation", VALIDATION_SEEDS), ("evaluation", EVALUATION_SEEDS)):
        if world_seed in seeds:
            return name
    return "other"
