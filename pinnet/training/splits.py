"""World-seed ranges: training, validation (threshold tuning) and held-out evaluation are
disjoint by seed, so nothing is ever tuned or trained on a world it is judged on."""

from __future__ import annotations

TRAIN_SEEDS = range(0, 100)
VALIDATION_SEEDS = range(100, 200)
# Extended from 200-299 on 2026-12-25, when every one of those had been used once for a
# held-out measurement; 300-399 had never been used for anything (training, tuning, demos).
EVALUATION_SEEDS = range(200, 400)
# Sensors never used for training, kept for generalisation checks.
HELD_OUT_SENSORS = ("hdl32", "livox-mid360")


def split_of(world_seed: int) -> str:
    for name, seeds in (("train", TRAIN_SEEDS), ("validation", VALIDATION_SEEDS), ("evaluation", EVALUATION_SEEDS)):
        if world_seed in seeds:
            return name
    return "other"


def parse_seeds(text: str) -> list[int]:
    """World seeds from a command-line list of numbers and inclusive ranges: "200-203,250"."""
    out: list[int] = []
    for part in text.split(","):
        a, _, b = part.strip().partition("-")
        try:
            out += list(range(int(a), int(b or a) + 1))
        except ValueError:
            raise ValueError(f"seeds {text!r}: expected numbers and ranges such as 200-203,250") from None
    return out
