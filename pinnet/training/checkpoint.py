"""Training checkpoints: everything needed to resume bit-for-bit (model, optimiser, schedule,
step, random generators), written atomically so a session killed mid-write loses nothing."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

FORMAT = "pinnet-train-checkpoint/1"


def save_checkpoint(path: Path, *, model: torch.nn.Module, optimizer: torch.optim.Optimizer,
                    scheduler: Any, step: int, rng: np.random.Generator, extra: dict) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {
        "format": FORMAT, "step": step, "model": model.state_dict(), "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict(), "numpy_rng": rng.bit_generator.state,
        "torch_rng": torch.get_rng_state(), "extra": extra,
    }
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)  # atomic on POSIX: a reader sees the old or the new file, never half


def load_checkpoint(path: Path, *, model: torch.nn.Module, optimizer: torch.optim.Optimizer,
                    scheduler: Any, rng: np.random.Generator,
                    check: Callable[[dict], None] | None = None) -> tuple[int, dict]:
    """Restore a run's state; ``check`` sees the checkpoint's ``extra`` first (and may raise),
    so a run of another kind is refused with its reason, not with a state-dict mismatch."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # torch raises several types for a damaged file
        raise ValueError(f"{path}: cannot read checkpoint ({exc})") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise ValueError(f"{path}: not a PinNet training checkpoint")
    if check is not None:
        check(state.get("extra", {}))
    model.load_state_dict(state["model"])
    optimizer.load_state_dict(state["optimizer"])
    scheduler.load_state_dict(state["scheduler"])
    rng.bit_generator.state = state["numpy_rng"]
    torch.set_rng_state(state["torch_rng"])
    return int(state["step"]), state.get("extra", {})
