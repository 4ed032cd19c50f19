"""`pinnet-replay`: simulate a whole fleet on this machine from recorded sequences."""

from __future__ import annotations

import sys
from pathlib import Path

import typer

app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)

EPILOG = ("Examples:  pinnet-replay --sequences demo_out/robot0 demo_out/robot1 demo_out/robot2 --out replay_out "
          "--evaluate   |   pinnet-replay --sequences runs/* --odometry odometry.txt --out r2   |   "
          "pinnet-replay --mcap replay_out/run.mcap --out rebuilt")


@app.command(epilog=EPILOG)
def replay(
    out: Path = typer.Option(..., "--out", help="Output folder: poses/<robot>.txt, loops.jsonl, run.mcap, "
                                                "report.json, map.png, logs/."),
    sequences: list[Path] = typer.Option([], "--sequences", help="KITTI-layout sequence folders, one robot each "
                                                                 "(robot id = folder name)."),
    mcap: Path | None = typer.Option(None, "--mcap", help="Rebuild a recorded run instead of streaming scans."),
    rate: str = typer.Option("max", "--rate", help="'max', or a factor of the sensor's real rate (1.0 = real time)."),
    odometry: str | None = typer.Option(None, "--odometry", help="Use each sequence's file NAME as that robot's "
                                                                 "odometry instead of KISS-ICP."),
    describer: str = typer.Option("fpfh", "--describer", help="pinnet or fpfh."),
    frames: str | None = typer.Option(None, "--frames", help="Replay frames A:B of every sequence."),
    keyframe_distance: float = typer.Option(3.0, "--keyframe-distance", min=0.1,
                                            help="Keyframe spacing (m) given to every agent."),
    evaluate: bool = typer.Option(False, "--evaluate", help="Afterwards, compare with each sequence's poses.txt "
                                                            "(never read during the run)."),
    fleet: str = typer.Option("replay", "--fleet"),
    timeout: float = typer.Option(3600.0, "--timeout", help="Seconds before giving up on the graph settling."),
) -> None:
    """Start one map server and one agent per sequence (separate processes, real Zenoh sessions on
    loopback), stream the scans, wait for the pose graph to settle, and write the merged result."""
    from replay.config import ReplayConfig
    from replay.processes import ReplayError
    from replay.run import run_replay

    for s in sequences:
        if not (s / "velodyne").is_dir():
            raise typer.BadParameter(f"{s} is not a KITTI-layout sequence (no velodyne/ folder)", param_hint="--sequences")
    if mcap is not None and not mcap.is_file():
        raise typer.BadParameter(f"{mcap} does not exist", param_hint="--mcap")
    try:
        cfg = ReplayConfig(out=out, sequences=tuple(sequences), mcap=mcap, rate=rate, odometry=odometry,
                           describer=describer, frames=frames, keyframe_distance=keyframe_distance,
                           evaluate=evaluate, fleet=fleet, timeout_s=timeout)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    try:
        run_replay(cfg)
    except ReplayError as exc:
        print(f"pinnet-replay: {exc}", file=sys.stderr)
        raise typer.Exit(1) from exc


def expand_variadic(argv: list[str], option: str = "--sequences") -> list[str]:
    """`--sequences A B C` (the documented form) -> `--sequences A --sequences B --sequences C`,
    which is what typer parses; the list ends at the next token starting with '-'."""
    out, i = [], 0
    while i < len(argv):
        out.append(argv[i])
        if argv[i] == option:
            i += 1
            first = True
            while i < len(argv) and not argv[i].startswith("-"):
                if not first:
                    out.append(option)
                out.append(argv[i])
                first, i = False, i + 1
            continue
        i += 1
    return out


def main() -> None:
    try:
        app(args=expand_variadic(sys.argv[1:]))
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        sys.exit(130)
