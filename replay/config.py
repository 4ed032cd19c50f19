"""The replay's one typed config."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path


@dataclass(frozen=True)
class ReplayConfig:
    out: Path
    sequences: tuple[Path, ...] = ()
    mcap: Path | None = None               # rebuild a recorded run instead of streaming scans
    fleet: str = "replay"
    rate: str = "max"                      # "max" or a factor of the sensor's real rate, e.g. "1.0"
    describer: str = "fpfh"
    odometry: str | None = None            # file NAME inside each sequence used as its odometry
    evaluate: bool = False                 # read each sequence's poses.txt for ATE (never used by the run)
    frames: str | None = None              # "A:B" slice of every sequence
    # Keyframe spacing given to every agent. One server worker verifies every keyframe of the
    # whole fleet (~0.5-1 s each on 2 shared cores), so the replay spaces them 3 m apart (the
    # agent's own default, 1.5 m, suits a server with its own machine); 64-beam scans overlap
    # far more than that.
    keyframe_distance: float = 3.0
    settle_s: float = 4.0                  # graph unchanged this long after the last keyframe -> done
    timeout_s: float = 3600.0              # give up (with what is there) after this long
    port: int | None = None                # server's loopback port; None: a free one
    agent_args: tuple[str, ...] = field(default_factory=tuple)   # extra flags for every agent
    server_args: tuple[str, ...] = field(default_factory=tuple)  # extra flags for the server

    def __post_init__(self) -> None:
        if bool(self.sequences) == (self.mcap is not None):
            raise ValueError("give either sequences or an MCAP file to replay")
        if self.rate != "max":
            try:
                ok = float(self.rate) > 0
            except ValueError:
                ok = False
            if not ok:
                raise ValueError(f"--rate must be 'max' or a positive factor, got {self.rate!r}")

    @property
    def robots(self) -> list[str]:
        """Robot ids: the sequence folder names (so poses/<folder>.txt)."""
        return [Path(s).resolve().name for s in self.sequences]
