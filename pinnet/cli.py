"""`pinnet` command line: one sub-command per job. Heavy imports happen inside each
command so that `pinnet --help` answers instantly."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import typer

app = typer.Typer(add_completion=False, no_args_is_help=True, rich_markup_mode=None,
                  help="PinNet: learned LiDAR descriptors, loop closure and a LiDAR world simulator.")


@app.command(epilog="Example: pinnet simulate --robots 3 --frames 300 --sensor os1-64 --world-seed 7 --out sim7")
def simulate(
    out: Path = typer.Option(..., "--out", help="Output folder: one KITTI-layout sequence per robot."),
    world_seed: int = typer.Option(0, "--world-seed", help="World seed: same seed, same world and drives."),
    style: str = typer.Option("town", "--style", help="World style: town, campus or industrial."),
    robots: int = typer.Option(3, "--robots", min=1, help="Number of robots driving in the world."),
    frames: int = typer.Option(300, "--frames", min=2, help="Scans per robot (10 Hz)."),
    sensor: str = typer.Option("os1-64", "--sensor",
                               help="hdl64, os1-64, hdl32, vlp16 or livox-mid360."),
    odometry_drift: float = typer.Option(0.0, "--odometry-drift",
                                         help="Also write odometry.txt per robot, drifting by about this "
                                              "fraction of distance (e.g. 0.01)."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
) -> None:
    """Simulate robots driving a procedural world with a LiDAR: writes OUT/<robot>/ (velodyne/*.bin,
    poses.txt, times.txt, calib.txt), OUT/world.json, OUT/world.png and OUT/summary.json."""
    from pinnet.simulator import SimulationConfig, simulate as run

    cfg = SimulationConfig(world_seed=world_seed, style=style, robots=robots, frames=frames, sensor=sensor,
                           odometry_drift=odometry_drift)
    try:
        cfg.validate()
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from None
    summary = run(cfg, out, progress=not quiet)
    _print_summary(summary)


def _print_summary(summary: dict) -> None:
    lines = [f"wrote {summary['out']}: {summary['style']} world seed {summary['world_seed']}, sensor {summary['sensor']}"]
    for name, r in summary["robots"].items():
        rv = r["revisits"]
        extra = ""
        if "odometry_drift_percent_per_100m" in r:
            extra = f", odometry drift {r['odometry_drift_percent_per_100m']:.2f} %/100 m"
        lines.append(f"  {name}: {r['frames']} frames, {r['length_m']:.0f} m, revisits {rv['queries_with_revisit']} "
                     f"(opposite direction {rv['opposite_direction']}){extra}")
    ov = {k: v for k, v in summary["inter_robot_overlap_frames"].items() if v}
    lines.append(f"  inter-robot overlap frames (within 5 m): {json.dumps(ov) if ov else 'none'}")
    lines.append(f"  {summary['points_per_scan_mean']} points/scan, scan time median {summary['scan_time_ms']['median']} ms "
                 f"(p90 {summary['scan_time_ms']['p90']} ms), wall {summary['wall_s']} s")
    print("\n".join(lines))


@app.command(epilog="Example: pinnet demo --out demo_out")
def demo(
    out: Path = typer.Option(Path("demo_out"), "--out", help="Output folder."),
    world_seed: int = typer.Option(2024, "--world-seed", help="World seed of the demo world."),
    frames: int = typer.Option(600, "--frames", help="Scans per robot."),
) -> None:
    """The main job of `make demo`: simulate a 3-robot world and write the sequences, a top-down
    picture and a short summary. (The fleet replay joins it when the fleet service lands.)"""
    from pinnet.simulator import SimulationConfig, simulate as run

    cfg = SimulationConfig(world_seed=world_seed, style="town", robots=3, frames=frames, sensor="os1-64",
                           odometry_drift=0.01)
    summary = run(cfg, out, progress=True)
    _print_summary(summary)
    print(f"  picture: {Path(out) / 'world.png'}   summary: {Path(out) / 'summary.json'}")


def main() -> None:
    try:
        app()
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        sys.exit(130)


if __name__ == "__main__":
    main()
