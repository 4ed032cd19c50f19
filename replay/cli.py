"""`pinnet-replay`: simulate a whole fleet on this machine from recorded sequences."""

from __future__ import annotations

import sys
from pathlib import Path

import typer

app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)

EPILOG = ("Examples:  pinnet-replay --sequences demo_out/robot0 demo_out/robot1 demo_out/robot2 --out replay_out "
          "--evaluate   |   pinnet-replay --sequences runs/* --odometry odometry.txt --out r2   |   "
          "pinnet-replay --mcap replay_out/run.mcap --out rebuilt   |   a second session joining the first: "
          "pinnet-replay --mcap day1/run.mcap --sequences day2/robot0 --session day2 --out both --evaluate   |   "
          "two recorded sessions: pinnet-replay --mcap day1/run.mcap --mcap day2/run.mcap --out both --evaluate")


@app.command(epilog=EPILOG)
def replay(
    out: Path = typer.Option(..., "--out", help="Output folder: poses/<robot>.txt, loops.jsonl, run.mcap, "
                                                "report.json, map.png, logs/."),
    sequences: list[Path] = typer.Option([], "--sequences", help="KITTI-layout sequence folders, one robot each "
                                                                 "(robot id = folder name)."),
    mcap: list[Path] = typer.Option([], "--mcap", help="A recorded run (its run.mcap): rebuilt exactly. With "
                                                       "--sequences, the new robots join it (a second session); "
                                                       "repeated, the later runs are merged into the first. "
                                                       "Sessions are aligned through inter-session loops."),
    session: str | None = typer.Option(None, "--session", help="Name of this session: robot ids become "
                                                               "NAME_<folder>, so they do not collide with the "
                                                               "robots of a recorded session (--mcap)."),
    rate: str = typer.Option("max", "--rate", help="'max', or a factor of the sensor's real rate (1.0 = real time)."),
    odometry: str | None = typer.Option(None, "--odometry", help="Use each sequence's file NAME as that robot's "
                                                                 "odometry instead of KISS-ICP."),
    describer: str = typer.Option("fpfh", "--describer", help="pinnet or fpfh."),
    wire: str = typer.Option("auto", "--wire", help="Keyframe form every agent sends (pinnet-agent --wire): auto, "
                                                    "float16, float32 or compact."),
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

    if wire not in ("auto", "float16", "float32", "compact"):
        raise typer.BadParameter(f"--wire must be auto, float16, float32 or compact, got {wire!r}", param_hint="--wire")
    for s in sequences:
        if not (s / "velodyne").is_dir():
            raise typer.BadParameter(f"{s} is not a KITTI-layout sequence (no velodyne/ folder)", param_hint="--sequences")
    for m in mcap:
        if not m.is_file():
            raise typer.BadParameter(f"{m} does not exist", param_hint="--mcap")
    try:
        cfg = ReplayConfig(out=out, sequences=tuple(sequences), mcap=mcap[0] if mcap else None,
                           merge_mcaps=tuple(mcap[1:]), session=session, rate=rate, odometry=odometry,
                           describer=describer, frames=frames, keyframe_distance=keyframe_distance,
                           evaluate=evaluate, fleet=fleet, timeout_s=timeout,
                           agent_args=("--wire", wire))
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
        app(args=expand_variadic(expand_variadic(sys.argv[1:]), "--mcap"))
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        sys.exit(130)
