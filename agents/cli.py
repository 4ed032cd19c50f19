"""`pinnet-agent` (also `python -m agents`): run one robot agent. Heavy imports happen after
argument parsing, so `--help` answers at once."""

from __future__ import annotations

import logging
import os
import signal
import sys
import threading
from pathlib import Path

import typer

EPILOG = (
    "Example: pinnet-agent --fleet f1 --robot robot0 --source kitti:sim7/robot0 "
    "--connect tcp/127.0.0.1:7447 --describer fpfh --rate max --outbox run/outbox/robot0 "
    "--trajectory-out run/traj --exit-after-idle 5"
)

app = typer.Typer(add_completion=False, rich_markup_mode=None)


def _parse_frames(text: str | None) -> tuple[int | None, int | None]:
    if text is None:
        return None, None
    a, sep, b = text.partition(":")
    if not sep:
        raise typer.BadParameter(f"{text!r}: expected A:B (either side may be empty, e.g. 100: or :500)",
                                 param_hint="--frames")
    try:
        return (int(a) if a.strip() else None), (int(b) if b.strip() else None)
    except ValueError:
        raise typer.BadParameter(f"{text!r}: A and B must be integers", param_hint="--frames") from None


def _parse_rate(text: str) -> float | None:
    if text.strip().lower() == "max":
        return None
    try:
        rate = float(text)
    except ValueError:
        raise typer.BadParameter(f"{text!r}: a positive number (1.0 = real time) or 'max'",
                                 param_hint="--rate") from None
    if not rate > 0:
        raise typer.BadParameter(f"{text!r}: must be > 0 (or 'max')", param_hint="--rate")
    return rate


@app.command(epilog=EPILOG)
def run(
    fleet: str = typer.Option(..., "--fleet", help="Fleet id (keys pinnet/<fleet>/...)."),
    robot: str = typer.Option(..., "--robot", help="This robot's id (it writes only under pinnet/<fleet>/<robot>/)."),
    source: str = typer.Option(..., "--source", help="kitti:DIR (KITTI layout), pcd:DIR (folder of .bin/.pcd/.ply) "
                                                     "or mcap:FILE[#TOPIC] (foxglove.PointCloud channel)."),
    connect: list[str] = typer.Option([], "--connect", help="Zenoh endpoint to connect to, e.g. "
                                                            "tcp/127.0.0.1:7447 (repeatable)."),
    listen: list[str] = typer.Option([], "--listen", help="Zenoh endpoint to listen on (repeatable)."),
    mode: str | None = typer.Option(None, "--mode", help="Zenoh mode: peer or client (client: through a router). "
                                    "Default: the --zenoh-config file's, else peer."),
    zenoh_file: Path | None = typer.Option(None, "--zenoh-config", help="Zenoh configuration file applied first, "
                                           "e.g. the robots/<robot>.json5 that pinnet-fleet-access writes "
                                           "(router endpoints, credentials, the fleet's TLS CA)."),
    multicast_scouting: bool = typer.Option(False, "--multicast-scouting",
                                            help="Also discover peers by UDP multicast (off by default)."),
    user: str | None = typer.Option(None, "--user", help="Zenoh user name (router with access control); the "
                                                         "password comes from $PINNET_ZENOH_PASSWORD."),
    odometry: Path | None = typer.Option(None, "--odometry", help="KITTI pose file (camera frame, one line per "
                                                                  "frame of the source) instead of KISS-ICP."),
    describer: str = typer.Option("fpfh", "--describer", help="fpfh (the default, as pinnet-mapserver's) or "
                                                              "pinnet (the packaged weights; start the map "
                                                              "server with --describer pinnet too)."),
    weights: Path | None = typer.Option(None, "--weights", help="PinNet checkpoint (default: $PINNET_WEIGHTS or "
                                                                "the packaged one)."),
    max_keypoints: int | None = typer.Option(None, "--max-keypoints", min=1,
                                             help="Keypoints per keyframe, by saliency (default 1000 fpfh, 384 pinnet)."),
    float32_descriptors: bool = typer.Option(False, "--float32-descriptors", help="Same as --wire float32."),
    wire: str = typer.Option("auto", "--wire", help="Keyframe form on the wire: auto (compact for pinnet when the "
                             "wire codec was fitted for its weights, else float16), float16, float32, or compact "
                             "(pinnet: int16 keypoints, uint8 scores, descriptor codes of the shared codec, ~15 KB "
                             "instead of ~190 KB; the map server needs the same codec)."),
    codec: Path | None = typer.Option(None, "--codec", help="Wire codec for compact keyframes (default: "
                                                            "$PINNET_CODEC or the packaged pinnet-cpu.codec.npz)."),
    rate: str = typer.Option("1.0", "--rate", help="Playback speed relative to the scans' stamps, or 'max'."),
    outbox: Path | None = typer.Option(None, "--outbox", help="Outbox folder (default "
                                                              "~/.local/state/pinnet-agent/<fleet>/<robot>). "
                                                              "An outbox with keyframes is resumed."),
    frames: str | None = typer.Option(None, "--frames", help="A:B, the source frames [A, B) to process."),
    trajectory_out: Path | None = typer.Option(None, "--trajectory-out",
                                               help="Write DIR/<robot>/odometry.txt, frames.txt, keyframes.txt, "
                                                    "agent.json."),
    exit_after_idle: float | None = typer.Option(None, "--exit-after-idle", min=0.0,
                                                 help="Exit this many seconds after every keyframe is "
                                                      "acknowledged (default: stay until SIGTERM/SIGINT)."),
    keyframe_distance: float = typer.Option(1.5, "--keyframe-distance", min=0.0,
                                            help="New keyframe after moving this far (m)."),
    keyframe_rotation: float = typer.Option(15.0, "--keyframe-rotation", min=0.0,
                                            help="... or turning this much (deg)."),
    kiss_voxel: float = typer.Option(1.0, "--kiss-voxel", min=0.05, help="KISS-ICP voxel size (m)."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar; warnings only."),
) -> None:
    """Run a robot agent: scans -> odometry (KISS-ICP or --odometry) -> keyframes with on-robot
    descriptors -> published over Zenoh, kept in an on-disk outbox until the map server
    acknowledges them; serves dense scans on request and reports its pose in the shared map."""
    rate_value = _parse_rate(rate)
    if wire not in ("auto", "float16", "float32", "compact"):
        raise typer.BadParameter(f"--wire must be auto, float16, float32 or compact, got {wire!r}", param_hint="--wire")
    if float32_descriptors:   # the older spelling of --wire float32
        if wire not in ("auto", "float32"):
            raise typer.BadParameter(f"--float32-descriptors contradicts --wire {wire}", param_hint="--wire")
        wire = "float32"
    frame_range = _parse_frames(frames)
    if not connect and not listen and not multicast_scouting:
        raise typer.BadParameter("give the map server's endpoint, e.g. --connect tcp/127.0.0.1:7447 "
                                 "(or --listen / --multicast-scouting)", param_hint="--connect")
    password = os.environ.get("PINNET_ZENOH_PASSWORD") if user else None
    if user and password is None:
        raise typer.BadParameter("--user needs the password in $PINNET_ZENOH_PASSWORD", param_hint="--user")

    logging.basicConfig(level=logging.WARNING if quiet else logging.INFO, stream=sys.stderr,
                        format="%(asctime)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    from .agent import Agent, AgentConfig
    from .describer import DescriberConfig
    from .keyframes import KeyframeConfig
    from .odometry import OdometryConfig
    from .zenoh_session import ZenohConfig

    config = AgentConfig(
        fleet=fleet, robot=robot, source=source,
        zenoh=ZenohConfig(tuple(connect), tuple(listen), mode or (None if zenoh_file else "peer"), multicast_scouting,
                          user, password, file=zenoh_file),
        odometry_file=odometry,
        describer=DescriberConfig(describer, max_keypoints, wire, weights, codec),
        rate=rate_value, outbox=outbox, frames=frame_range, trajectory_out=trajectory_out,
        exit_after_idle=exit_after_idle, progress=not quiet,
        keyframes=KeyframeConfig(keyframe_distance, keyframe_rotation),
        odometry=OdometryConfig(voxel_size=kiss_voxel),
    )
    try:
        agent = Agent(config)
    except (ValueError, RuntimeError, OSError) as exc:
        # SourceError, OdometryError, DescriberError, ZenohConfigError, ProtocolError are
        # ValueErrors, OutboxError a RuntimeError: all are bad arguments, reported as such.
        typer.echo(f"pinnet-agent: error: {exc}", err=True)
        raise typer.Exit(2) from None

    import zenoh

    zenoh.init_log_from_env_or("error")
    stop = threading.Event()

    def on_signal(signum, _frame) -> None:
        if stop.is_set():  # a second signal: leave now (the outbox is consistent at any instant)
            os._exit(128 + signum)
        stop.set()

    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, on_signal)
    result = agent.run(stop)
    state = "all acknowledged" if result.all_acked else f"{len(agent.outbox.pending())} unacknowledged (kept in the outbox)"
    logging.getLogger("agents").warning(
        "robot %s: %d frames, %d keyframes this run (seq %d..), %s", robot, result.frames, result.keyframes,
        result.first_seq, state)


def main() -> None:
    app(prog_name="pinnet-agent")


if __name__ == "__main__":
    main()
