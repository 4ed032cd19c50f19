"""The replay's one typed config."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path


@dataclass(frozen=True)
class ReplayConfig:
    out: Path
    sequences: tuple[Path, ...] = ()
    mcap: Path | None = None               # a recorded run: rebuilt exactly (server --resume)
    # Further recorded sessions (server --merge-log): their keyframes are re-processed into the
    # map of `mcap`, so the sessions are aligned through inter-session loops.
    merge_mcaps: tuple[Path, ...] = ()
    # Prefix of this run's robot ids ("<session>_<folder>"), so that robots of a new session
    # do not collide with those of the recorded one (same folder names, e.g. robot0).
    session: str | None = None
    # The server logs every keyframe's dense scan (server --archive-scans): a later session
    # can then verify loops against this run's keyframes after its agents have gone.
    archive_scans: bool = True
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
        if not self.sequences and self.mcap is None:
            raise ValueError("give sequences, an MCAP file to replay, or both (a new session joining a recorded one)")
        if self.merge_mcaps and self.mcap is None:
            raise ValueError("merge_mcaps need a first MCAP (mcap) to merge into")
        if self.session is not None:
            import protocol

            try:
                protocol.check_robot_id(f"{self.session}_x", "session")
            except protocol.ProtocolError as exc:
                raise ValueError(f"--session {self.session!r}: use characters from [A-Za-z0-9_-]") from exc
        names = self.robots
        if len(set(names)) != len(names):
            raise ValueError(f"two sequences would be the same robot ({', '.join(names)}): use distinct folder names")
        if self.rate != "max":
            try:
                ok = float(self.rate) > 0
            except ValueError:
                ok = False
            if not ok:
                raise ValueError(f"--rate must be 'max' or a positive factor, got {self.rate!r}")

    @property
    def robots(self) -> list[str]:
        """Robot ids: the sequence folder names (so poses/<folder>.txt), prefixed with
        "<session>_" when a session name is given."""
        prefix = f"{self.session}_" if self.session else ""
        return [prefix + Path(s).resolve().name for s in self.sequences]

    @property
    def recorded(self) -> tuple[Path, ...]:
        """Every recorded session given (mcap first, then merge_mcaps)."""
        return (() if self.mcap is None else (self.mcap,)) + tuple(self.merge_mcaps)

    @property
    def multi_session(self) -> bool:
        return len(self.recorded) + bool(self.sequences) > 1
