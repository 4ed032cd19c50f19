"""`pinnet-mapserver` (also ``python -m mapserver``): the central fleet map server.

Runs until SIGTERM or SIGINT, then shuts down cleanly: finishes queued work, optimises the
graph, writes the exports to --out and closes the MCAP log. A second signal exits at once;
everything acknowledged is in the log anyway, and --resume continues from it.
"""

from __future__ import annotations

import logging
import os
import signal
import sys
import threading
import time
from pathlib import Path

import typer

app = typer.Typer(add_completion=False, rich_markup_mode=None,
                  help="PinNet Fleet map server: ingests robot keyframes over Zenoh, closes loops, "
                       "optimises one pose graph, records everything to MCAP.")

EPILOG = ("Example: pinnet-mapserver --fleet f1 --listen tcp/127.0.0.1:7447 --record run.mcap --out out/  "
          "(after a crash: the same command with --resume run.mcap; in a known area: --prior-map map.npz)")


@app.command(epilog=EPILOG)
def serve(
    fleet: str = typer.Option(..., "--fleet", help="Fleet id: the server handles pinnet/<fleet>/**."),
    record: Path = typer.Option(..., "--record", help="MCAP log to write (every received sample, the server's "
                                                       "outputs and decisions). Must not exist unless it is also "
                                                       "--resume or --overwrite is given."),
    listen: list[str] = typer.Option([], "--listen",
                                     help="Zenoh endpoint to listen on (repeatable; default "
                                          "tcp/127.0.0.1:7447 in peer/router mode, none as a client)."),
    connect: list[str] = typer.Option([], "--connect", help="Zenoh endpoint to connect to (repeatable)."),
    mode: str = typer.Option(None, "--mode", help="Zenoh session mode: peer, router or client (default: the "
                             "--zenoh-config file's, else peer)."),
    zenoh_file: Path = typer.Option(None, "--zenoh-config", help="Zenoh configuration file applied first, e.g. the "
                                    "router.json5 of pinnet-fleet-access (credentials, access control, TLS keys); "
                                    "--mode/--listen/--connect/--zenoh override it."),
    multicast: bool = typer.Option(False, "--multicast-scouting", help="Enable Zenoh multicast scouting "
                                                                       "(off: explicit endpoints only)."),
    out: Path = typer.Option(None, "--out", help="Exports at shutdown: poses/<robot>_keyframes.txt, loops.jsonl, "
                                                 "map.ply, map.png, report.json."),
    resume: Path = typer.Option(None, "--resume", help="Rebuild the state from this log first (it may be "
                                                       "the --record file: it is then rewritten in place)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --record file."),
    merge_logs: list[Path] = typer.Option([], "--merge-log", help="Another session's log (repeatable): after "
                                          "--resume, its keyframes and dense scans are taken in as if its robots "
                                          "sent them now and aligned with this map through loops. Robot names "
                                          "must not collide."),
    prior_map: Path = typer.Option(None, "--prior-map", help="Descriptor map (pinnet build-map) whose frame "
                                   "becomes the map frame: arriving robots are localised in it, and "
                                   "pinnet/<fleet>/map/localize answers single keyframes. Built with the "
                                   "robots' --describer."),
    localize_every: int = typer.Option(5, "--localize-every", min=1, help="With --prior-map: retry a robot "
                                       "not yet placed every this many of its keyframes."),
    archive_scans: bool = typer.Option(False, "--archive-scans", help="Fetch and log every keyframe's dense "
                                       "scan (not only loop candidates'), so later sessions can be aligned "
                                       "with this log after its robots have gone."),
    describer: str = typer.Option("fpfh", "--describer", help="Describer the robots use: fpfh (33-d) or pinnet."),
    describer_dim: int = typer.Option(None, "--describer-dim", min=1,
                                      help="Descriptor dimension (default: the describer's, 33 / 256)."),
    codecs: list[Path] = typer.Option([], "--codec", help="Wire codec file (pinnet fit-codec) of robots that send "
                                      "compact keyframes (repeatable; the packaged pinnet-cpu.codec.npz is always "
                                      "known)."),
    exclude: int = typer.Option(50, "--exclude", min=0, help="Same-robot loops only with keyframes more than "
                                                              "this many keyframes back."),
    scan_timeout: float = typer.Option(2.0, "--scan-timeout", min=0.01, help="Seconds to wait for a dense scan."),
    fsync: str = typer.Option("durable", "--fsync", help="durable (before acks), always or never."),
    compression: str = typer.Option("lz4", "--compression", help="MCAP chunk compression: none, lz4 or zstd."),
    status_every: float = typer.Option(10.0, "--status-every", help="Seconds between status lines on stderr "
                                                                     "(0: none)."),
    log_level: str = typer.Option("INFO", "--log-level", help="DEBUG, INFO, WARNING or ERROR."),
    zenoh_settings: list[str] = typer.Option([], "--zenoh", help="Extra Zenoh setting KEY=JSON5 (repeatable), e.g. "
                                             "'transport/auth/usrpwd/dictionary_file=\"users.txt\"' or "
                                             "'transport/link/tls/listen_certificate=\"server.pem\"'."),
) -> None:
    """Serve the fleet's map until SIGTERM / SIGINT."""
    logging.basicConfig(level=getattr(logging, log_level.upper(), logging.INFO), stream=sys.stderr,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    from mapserver.loops import LoopConfig
    from mapserver.prior_map import PriorMapConfig
    from mapserver.recorder import RecorderConfig
    from mapserver.server import MapServer, ServerConfig, ZenohConfig

    if zenoh_file is not None and not zenoh_file.is_file():
        raise typer.BadParameter(f"--zenoh-config {zenoh_file}: no such file")
    if mode is None and zenoh_file is None:
        mode = "peer"
    if mode is not None and mode not in ("peer", "router", "client"):
        raise typer.BadParameter(f"--mode must be peer, router or client, got {mode!r}")
    if not listen and mode not in ("client", None):
        listen = ["tcp/127.0.0.1:7447"]
    extra = []
    for item in zenoh_settings:
        key, sep, value = item.partition("=")
        if not sep or not key.strip() or not value.strip():
            raise typer.BadParameter(f"--zenoh takes KEY=JSON5, got {item!r}")
        extra.append((key.strip(), value.strip()))
    try:
        loops = LoopConfig.for_describer(describer, describer_dim, exclude=exclude)
        config = ServerConfig(fleet=fleet, record=record, out=out, resume=resume, overwrite=overwrite,
                              merge_logs=tuple(merge_logs), archive_scans=archive_scans,
                              prior_map=None if prior_map is None else PriorMapConfig(prior_map, localize_every),
                              describer=describer, codecs=tuple(codecs),
                              zenoh=ZenohConfig(mode=mode, listen=tuple(listen), connect=tuple(connect),  # type: ignore[arg-type]
                                                multicast_scouting=multicast, extra=tuple(extra), file=zenoh_file),
                              scan_timeout_s=scan_timeout, loops=loops,
                              recorder=RecorderConfig(fsync=fsync, compression=compression),  # type: ignore[arg-type]
                              progress=True)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from None

    stop = threading.Event()

    def on_signal(signum: int, frame: object) -> None:
        if stop.is_set():
            print(f"signal {signum} again: exiting now (the log holds everything acknowledged)", file=sys.stderr)
            os._exit(1)
        print(f"signal {signum}: shutting down cleanly", file=sys.stderr)
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        server = MapServer(config)      # loads the --codec files: a bad one is reported here
        server.start()
    except (FileExistsError, FileNotFoundError, ValueError) as exc:
        print(f"pinnet-mapserver: {exc}", file=sys.stderr)
        raise typer.Exit(2) from None
    except Exception as exc:  # e.g. Zenoh cannot listen on the endpoint (port in use)
        print(f"pinnet-mapserver: could not start: {type(exc).__name__}: {exc}", file=sys.stderr)
        raise typer.Exit(2) from None
    listening = ", ".join(listen)
    print(f"pinnet-mapserver: fleet {fleet}, {mode} on {listening}, logging to {record}"
          + (f", resumed {server.resume_report.summary()}" if server.resume_report else ""), file=sys.stderr)
    try:
        last = time.monotonic()
        while not stop.wait(0.2):
            if status_every > 0 and time.monotonic() - last >= status_every:
                last = time.monotonic()
                print(status_line(server.status()), file=sys.stderr)
    finally:
        server.stop()
        for s, handler in previous.items():
            signal.signal(s, handler)
    print(status_line(server.status()), file=sys.stderr)
    if out is not None:
        print(f"exports in {out}", file=sys.stderr)


def status_line(status: dict) -> str:
    """One line of counters for the operator's terminal."""
    parts = []
    for name, r in status.get("robots", {}).items():
        parts.append(f"{name}: {r['keyframes']} kf ({r['acked']} acked), {r['verified']}/{r['candidates']} loops"
                     f"{', merged' if r['merged'] else ''}")
    rejected = sum(status.get("rejected_messages", {}).values())
    return (f"[status] {'; '.join(parts) or 'no robots yet'} | loops {status.get('loops', 0)}, "
            f"queue {status.get('queue', 0)}, rejected {rejected}")


def main() -> None:
    try:
        app()
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        sys.exit(130)


if __name__ == "__main__":
    main()
