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


@app.command("make-pairs", epilog="Example: pinnet make-pairs --split train --worlds 24 --out pairs/train.npz")
def make_pairs(
    out: Path = typer.Option(..., "--out", help="Pair-set file to write (.npz)."),
    split: str = typer.Option("train", "--split", help="train (world seeds 0-99) or validation (100-199)."),
    worlds: int = typer.Option(12, "--worlds", min=1, help="How many worlds of the split to use."),
    first_seed: int = typer.Option(-1, "--first-seed", help="First world seed (default: the split's first)."),
    styles: str = typer.Option("town,campus,industrial", "--styles", help="World styles, cycled over worlds."),
    sensors: str = typer.Option("hdl64,os1-64,vlp16", "--sensors", help="Sensors, cycled over worlds."),
    robots: int = typer.Option(2, "--robots", min=1),
    frames: int = typer.Option(600, "--frames", min=2, help="Frames per robot (every --stride-th is kept)."),
    stride: int = typer.Option(5, "--stride", min=1),
    min_distance: float = typer.Option(0.0, "--min-distance", min=0.0, help="Pairs' sensors at least this far "
                                       "apart (m), e.g. 10 for a set of far pairs."),
    max_distance: float = typer.Option(10.0, "--max-distance", min=0.1, help="Pairs' sensors at most this far "
                                       "apart (m)."),
) -> None:
    """Cast pairs of overlapping scans with ground-truth transforms from simulated worlds
    (compact int16 npz; ~60-100 KB per scan). Evaluation worlds (seeds 200-399) are refused."""
    from pinnet.training.pairs import PairSetConfig, simulated_pair_set
    from pinnet.training.splits import TRAIN_SEEDS, VALIDATION_SEEDS

    seeds_of = {"train": TRAIN_SEEDS, "validation": VALIDATION_SEEDS}
    if split not in seeds_of:
        raise typer.BadParameter("--split must be train or validation: evaluation worlds are never trained on")
    pool = seeds_of[split]
    start = pool.start if first_seed < 0 else first_seed
    seeds = list(range(start, start + worlds))
    if not all(s in pool for s in seeds):
        raise typer.BadParameter(f"seeds {seeds[0]}..{seeds[-1]} leave the {split} range {pool.start}..{pool.stop - 1}")
    if min_distance >= max_distance:
        raise typer.BadParameter(f"--min-distance {min_distance} must be below --max-distance {max_distance}")
    cfg = PairSetConfig(min_pair_distance=min_distance, max_pair_distance=max_distance)
    ps = simulated_pair_set(seeds, styles.split(","), sensors.split(","), cfg, robots=robots,
                            frames=frames, stride=stride)
    ps.save(out)
    print(f"wrote {out}: {ps.num_scans} scans, {len(ps)} pairs from worlds {seeds[0]}..{seeds[-1]} ({split})")


@app.command(epilog="Example: pinnet train --pairs pairs/train.npz --val-pairs pairs/val.npz --out runs/cpu "
                    "--steps 3000   (then, after an interruption: the same command with --resume)")
def train(
    pairs: list[Path] = typer.Option(..., "--pairs", help="Training pair sets (pinnet make-pairs)."),
    out: Path = typer.Option(..., "--out", help="Run folder: checkpoint.pt, train_log.csv, pinnet.pt."),
    val_pairs: list[Path] = typer.Option([], "--val-pairs", help="Validation pair sets."),
    preset: str = typer.Option("cpu", "--preset", help="Network configuration: cpu or paper."),
    steps: int = typer.Option(2000, "--steps", min=1, help="Total optimisation steps (one pair each)."),
    lr: float = typer.Option(5e-5, "--lr", help="Adam learning rate (the paper's 5e-5)."),
    seed: int = typer.Option(0, "--seed"),
    threads: int = typer.Option(2, "--threads", min=1),
    weight_transform: float = typer.Option(0.1, "--weight-transform", min=0.0,
                                           help="Weight of the transformation loss (m^2) after the warm-up."),
    transform_warmup: int = typer.Option(2000, "--transform-warmup", min=0,
                                         help="Steps trained on the circle + Chamfer losses only."),
    lr_decay_every: int = typer.Option(2000, "--lr-decay-every", min=1, help="Halve the rate every N steps."),
    resume: bool = typer.Option(False, "--resume", help="Continue from OUT/checkpoint.pt."),
    init: Path = typer.Option(None, "--init", help="Fine-tune: start from these weights (e.g. a run's best.pt "
                              "or the shipped file) with a fresh optimiser; with --resume the checkpoint wins."),
    scale_augment: str = typer.Option("1,1", "--scale-augment", help="MIN,MAX of a common scene-scale factor "
                                      "applied to both scans of a pair (beyond the paper; 1,1 = off), "
                                      "e.g. 0.5,1.1."),
    self_pairs: float = typer.Option(0.0, "--self-pairs", min=0.0, max=1.0,
                                     help="Share of steps that pair a scan with its own independently "
                                          "augmented copy (beyond the paper; trains yaw invariance)."),
    without: list[str] = typer.Option([], "--without", help="Ablation (paper Table III): train without "
                                      "keypoint-detection (sparse voxel points instead) or plane-embeddings "
                                      "(Euclidean + angular only); repeatable. With --init, the full model's "
                                      "weights are loaded into the parts that remain."),
) -> None:
    """Train PinNet on pairs of overlapping scans with the paper's losses and augmentation.
    Checkpoints every few minutes; --resume continues exactly where it stopped."""
    from pinnet.training.augment import AugmentConfig
    from pinnet.training.trainer import TrainConfig, train as run

    try:
        lo, hi = (float(x) for x in scale_augment.split(","))
        augment = AugmentConfig(scale=(lo, hi))
    except ValueError as exc:
        raise typer.BadParameter(f"--scale-augment {scale_augment!r}: {exc}") from None
    try:
        cfg = TrainConfig(pairs=[str(p) for p in pairs], val_pairs=[str(p) for p in val_pairs], out=str(out),
                          preset=preset, steps=steps, lr=lr, seed=seed, threads=threads,
                          weight_transform=weight_transform, transform_warmup_steps=transform_warmup,
                          lr_decay_every=lr_decay_every, init=None if init is None else str(init),
                          augment=augment, without=tuple(without), self_pair_fraction=self_pairs)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from None
    try:
        summary = run(cfg, resume=resume)
    except (FileNotFoundError, ValueError) as exc:  # a missing pair set, checkpoint or --init file
        raise _batch_failure(exc) from None
    print(json.dumps(summary, indent=1, default=float))


@app.command("fit-codec", epilog="Example: pinnet fit-codec --out pinnet/weights/pinnet-cpu.codec.npz")
def fit_codec(
    out: Path = typer.Option(..., "--out", help="Codec file to write (.npz)."),
    weights: Path = typer.Option(None, "--weights", help="PinNet checkpoint (default: PINNET_WEIGHTS or "
                                 "pinnet/weights/pinnet-cpu.pt)."),
    fit_seeds: str = typer.Option("0-2", "--fit-seeds", help="Training worlds whose scans fit the codebooks."),
    frames: int = typer.Option(600, "--frames", min=1, help="Frames of each world's drive."),
    every: int = typer.Option(3, "--every", min=1, help="Keep every N-th frame."),
    threads: int = typer.Option(2, "--threads", min=1, help="Describer threads."),
) -> None:
    """Fit the wire codec (OPQ + PQ 32 x 8 codebooks, 384 keypoints) that robots and the map
    server share for compact keyframes (~15 KB instead of ~190 KB with fp16 PinNet
    descriptors), on PinNet descriptions of scans of training worlds."""
    import hashlib
    import os

    from pinnet.batch.describers import make_describer
    from pinnet.model import DEFAULT_WEIGHTS
    from pinnet.retrieval.codec_file import codec_id
    from pinnet.training.codec import describe_scans, fit_wire_codec, training_scans
    from pinnet.training.splits import TRAIN_SEEDS, parse_seeds

    seeds = parse_seeds(fit_seeds)
    if not set(seeds) <= set(TRAIN_SEEDS):
        raise typer.BadParameter(f"--fit-seeds must be training worlds ({TRAIN_SEEDS.start}-{TRAIN_SEEDS.stop - 1})")
    weights_path = Path(weights or os.environ.get("PINNET_WEIGHTS") or DEFAULT_WEIGHTS)
    try:
        describer = make_describer("pinnet", None if weights is None else str(weights), threads)
    except Exception as exc:  # noqa: BLE001 - no weights / bad file: one clear line
        raise _batch_failure(exc) from None
    descs = describe_scans(describer, training_scans(seeds, frames, every), "fit scans")
    provenance = {"weights_sha256": hashlib.sha256(weights_path.read_bytes()).hexdigest(), "fit_seeds": seeds,
                  "frames": frames, "every": every, "descriptions": len(descs)}
    codec = fit_wire_codec(descs, out, provenance)
    print(f"wrote {out}: codec {codec_id(codec)} fitted on {len(descs)} descriptions of worlds {fit_seeds}")


# ---- batch tools (pinnet.batch): describe, detect-loops, register-pairs, evaluate ------------

def _batch_failure(exc: Exception) -> typer.Exit:
    """Bad input (a missing file, a malformed line, no weights): one clear line, exit code 2."""
    print(f"error: {exc}", file=sys.stderr)
    return typer.Exit(code=2)


def _single_threaded_blas() -> None:
    # Descriptor matching is many small matmuls: on the shared 2-core machines a multi-threaded
    # OpenBLAS ran them ~20x slower when the cores were busy (bench/registration_speed.py).
    # Only effective before numpy loads (run as `pinnet ...`); otherwise leave the environment be.
    import os

    if "numpy" not in sys.modules:
        for var in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ.setdefault(var, "1")


_DESCRIBER_HELP = "pinnet (trained network; needs weights) or fpfh (handcrafted, always available)."
_WEIGHTS_HELP = "PinNet checkpoint (default: PINNET_WEIGHTS or pinnet/weights/pinnet-cpu.pt)."
_BATCH_THREADS_HELP = ("Describer threads. PinNet describes this many frames at once, one thread each, the next "
                       "ones while a frame is registered (same output, faster than one frame on all threads); "
                       "FPFH one frame on this many threads.")


@app.command(epilog="Example: pinnet describe seq/velodyne/000042.bin --out 42.npz --describer fpfh")
def describe(
    scan: Path = typer.Argument(..., help="Scan file: .bin (KITTI), .pcd or .ply."),
    out: Path = typer.Option(..., "--out", help="Output .npz: keypoints, descriptors, normals, scores "
                                                "(+ covariances)."),
    weights: Path | None = typer.Option(None, "--weights", help=_WEIGHTS_HELP),
    describer: str = typer.Option("pinnet", "--describer", help=_DESCRIBER_HELP),
    threads: int = typer.Option(2, "--threads", min=1, help="Threads for the describer."),
) -> None:
    """Describe one scan file SCAN (.bin, .pcd or .ply): keypoints with local descriptors, saliency
    scores, normals and covariances, written to an .npz. PinNet keeps at most the 384 most salient
    keypoints (PINNET_MAX_KEYPOINTS=off keeps all)."""
    _single_threaded_blas()
    from pinnet.batch.describe import describe_file
    from pinnet.batch.describers import DescriberUnavailable, make_describer
    from pinnet.datasets import DatasetError

    try:
        info = describe_file(scan, out, make_describer(describer, weights, threads))
    except (DescriberUnavailable, DatasetError, ValueError) as exc:
        raise _batch_failure(exc) from None
    print(f"wrote {info['out']}: {info['keypoints']} keypoints x {info['dim']}-d descriptors "
          f"({describer}, {info['describe_ms']} ms)")


@app.command("detect-loops", epilog="Example: pinnet detect-loops sim7/robot0 --out loops.jsonl --describer fpfh; "
                                    "then: pinnet evaluate --loops loops.jsonl --gt sim7/robot0 --plot pr.png")
def detect_loops(
    seq: Path = typer.Argument(..., help="Sequence folder (KITTI layout, or a folder of .bin/.pcd/.ply scans). "
                                         "Its pose file is never read."),
    out: Path = typer.Option(..., "--out", help="JSON Lines output, one line per query frame."),
    exclude: int = typer.Option(50, "--exclude", min=0, help="Frame i searches frames j < i - EXCLUDE."),
    describer: str = typer.Option("pinnet", "--describer", help="pinnet, fpfh or scancontext (baseline)."),
    weights: Path | None = typer.Option(None, "--weights", help=_WEIGHTS_HELP),
    no_register: bool = typer.Option(False, "--no-register", help="Retrieval only: no registration, T null."),
    shortlist: int = typer.Option(16, "--shortlist", min=1, help="Candidates re-ranked by d(P, Q) per query."),
    register_top: int = typer.Option(1, "--register-top", min=1,
                                     help="Register the N best candidates; the match is the verified one with "
                                          "the shortest translation (1: the best by d(P, Q))."),
    loop_radius: float | None = typer.Option(None, "--loop-radius", min=0.0,
                                      help="Report a loop only when a verified registration puts the match "
                                           "within this many metres (e.g. 5, the protocol's revisit radius): "
                                           "the first such of the --register-top candidates; none: no loop."),
    track_loops: int = typer.Option(0, "--track-loops", min=0,
                                    help="When the previous frame reported a verified loop to frame m and no "
                                         "candidate of this one verifies, also register the stored frames "
                                         "m-W..m+W (beyond the paper; 0: off)."),
    track_prior: bool = typer.Option(True, "--track-prior/--no-track-prior",
                                     help="With --track-loops: register those frames by GICP from the pose the "
                                          "previous loop and one odometry step predict first, through the "
                                          "descriptors only when none verifies."),
    wire_codec: str | None = typer.Option(None, "--wire-codec",
                                          help="Pass every description through this wire codec file (pinnet "
                                               "fit-codec; 'default': PINNET_CODEC or the packaged one) first: "
                                               "loops from what a map server holds of compact keyframes."),
    threads: int = typer.Option(2, "--threads", min=1, help=_BATCH_THREADS_HELP),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
) -> None:
    """Loop-closure detection over the sequence folder SEQ (KITTI layout or a folder of scans; its
    pose file is never read): {"query", "match", "distance", "T", "accepted"} per frame; T is
    match-from-query from the engine's registration (GICP-refined, then verified)."""
    _single_threaded_blas()
    from pinnet.batch.describers import DescriberUnavailable
    from pinnet.batch.detect_loops import DetectLoopsConfig, detect_loops as run
    from pinnet.batch.engine import EngineConfig
    from pinnet.datasets import DatasetError

    try:
        cfg = DetectLoopsConfig(describer=describer, weights=None if weights is None else str(weights),
                                threads=threads, wire_codec=wire_codec,
                                engine=EngineConfig(exclude=exclude, k_shortlist=shortlist, register=not no_register,
                                                    register_top=register_top, loop_radius=loop_radius,
                                                    track_loops=track_loops, track_prior=track_prior))
        summary = run(seq, out, cfg, progress=not quiet)
    except (DescriberUnavailable, DatasetError, ValueError) as exc:
        raise _batch_failure(exc) from None
    print(summary.line())


_DEFAULT_FALLBACK = "fpfh,correlative"
_FALLBACK_STAGES = ("pinnet", "fpfh", "correlative")


@app.command("register-pairs", epilog="Example: pinnet register-pairs sim7/robot0 --pairs pairs.txt --out reg.jsonl "
                                      "--describer fpfh --fallback none   (pairs.txt: lines 'i j')")
def register_pairs(
    seq: Path = typer.Argument(..., help="Sequence folder; its pose file is never read."),
    pairs: Path = typer.Option(..., "--pairs", help="Text file, one pair 'i j' (source, target frame) a line."),
    out: Path = typer.Option(..., "--out", help="JSON Lines output, one line per pair."),
    no_gicp: bool = typer.Option(False, "--no-gicp", help="Stop at the SVD pose (no GICP refinement)."),
    no_upright: bool = typer.Option(False, "--no-upright",
                                    help="Without the upright (yaw + translation) hypothesis for pairs the "
                                         "consistency clique cannot pin down: one coarse pose, as before "
                                         "2026-12-24 and in detect-loops."),
    describer: str = typer.Option("pinnet", "--describer", help=_DESCRIBER_HELP),
    fallback: str = typer.Option(_DEFAULT_FALLBACK, "--fallback",
                                 help="Later stages, in order, for the pairs whose registration verification "
                                      "rejects: describers (pinnet, fpfh) and 'correlative' (a search over yaw "
                                      "and translation needing no correspondences), comma-separated, or 'none'. "
                                      "The first pose its own stage's checks accept is kept; the correlative "
                                      "search never verifies a pair (the overlap it would be judged by is what it "
                                      "maximises), so it gives a pair no describer verifies a likelier T but "
                                      "leaves it \"accepted\": false (~0.3 s for each such pair). The --describer "
                                      "is left out of the "
                                      "list. Not with --no-gicp (the checks come after GICP); the default is "
                                      "then dropped."),
    challenge: bool = typer.Option(True, "--challenge/--no-challenge",
                                   help="Register a pair whose pose was accepted on free space alone (too few "
                                        "consistent correspondences) by the correlative search too, and reject "
                                        "it when that finds a different pose that explains the scans better (T "
                                        "is then that pose). --no-challenge: faster, less safe (about half of "
                                        "sparse 16-beam pairs pay the search, ~0.25 s)."),
    weights: Path | None = typer.Option(None, "--weights", help=_WEIGHTS_HELP),
    threads: int = typer.Option(2, "--threads", min=1, help=_BATCH_THREADS_HELP),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
) -> None:
    """Register frame pairs of the sequence folder SEQ (its pose file is never read): {"source",
    "target", "T" (target-from-source), "inlier_ratio", "gicp_error", "free_space" (structure T puts
    where the other scan's beams passed through), "accepted", "describer" (the stage that gave T),
    "time_ms"} per pair."""
    _single_threaded_blas()
    from pinnet.batch.describers import DescriberUnavailable
    from pinnet.batch.register_pairs import RegisterPairsConfig, register_pairs as run
    from pinnet.registration import RegistrationConfig
    from pinnet.datasets import DatasetError

    try:
        cfg = RegisterPairsConfig(describer=describer, weights=None if weights is None else str(weights),
                                  threads=threads, gicp=not no_gicp,
                                  registration=RegistrationConfig(upright=None) if no_upright else RegistrationConfig(),
                                  fallbacks=_fallback_stages(fallback, describer, no_gicp), challenge=challenge)
        summary = run(seq, pairs, out, cfg, progress=not quiet)
    except (DescriberUnavailable, DatasetError, ValueError) as exc:
        raise _batch_failure(exc) from None
    print(summary.line())


def _fallback_stages(text: str, describer: str, no_gicp: bool) -> tuple[str, ...]:
    """--fallback as stage names; the --describer dropped. With --no-gicp the default is
    dropped silently and anything else given is an error (the checks come after GICP)."""
    names = [x.strip() for x in text.split(",") if x.strip()]
    if names == ["none"]:
        return ()
    bad = [x for x in names if x not in _FALLBACK_STAGES]
    if bad:
        raise ValueError(f"--fallback: unknown stage {bad[0]!r}; choose from {', '.join(_FALLBACK_STAGES)} "
                         "(comma-separated) or none")
    if no_gicp:
        if text != _DEFAULT_FALLBACK:
            raise ValueError("--fallback needs GICP (its checks come after GICP): drop --no-gicp or pass "
                             "--fallback none")
        return ()
    return tuple(x for x in names if x != describer)


@app.command(epilog="Examples: pinnet evaluate --loops loops.jsonl --gt sim7/robot0 --plot pr.png --json pr.json; "
                    "pinnet evaluate --pairs reg.jsonl --gt sim7/robot0")
def evaluate(
    gt: Path = typer.Option(..., "--gt", help="Sequence folder with the GT poses (KITTI layout; calib.txt honoured)."),
    loops: list[Path] = typer.Option([], "--loops", help="detect-loops results (repeat to compare methods)."),
    pairs: Path | None = typer.Option(None, "--pairs", help="register-pairs results."),
    exclude: int = typer.Option(50, "--exclude", min=0, help="The exclusion detect-loops ran with."),
    radius: float = typer.Option(5.0, "--radius", help="A loop match is a TP within this many metres."),
    plot: Path | None = typer.Option(None, "--plot", help="PR-curve PNG (loops)."),
    json_out: Path | None = typer.Option(None, "--json", help="Write the metrics as JSON."),
) -> None:
    """Score results against GT: loops -> F1max, AP, PR plot (TP within 5 m); pairs -> RE, TE and
    recall (RE < 5 deg and TE < 2 m), mean RE / TE over the successful pairs."""
    from pinnet.batch.evaluate import evaluate_loops, evaluate_pairs, format_loops, format_pairs, write_json
    from pinnet.datasets import DatasetError

    if bool(loops) == (pairs is not None):
        raise _batch_failure(ValueError("give either --loops or --pairs"))
    if plot is not None and pairs is not None:
        raise _batch_failure(ValueError("--plot draws PR curves: only with --loops"))
    try:
        if loops:
            report = evaluate_loops(loops, gt, exclude=exclude, radius=radius, plot=plot)
            text = format_loops(report)
        else:
            report = evaluate_pairs(pairs, gt)
            text = format_pairs(report)
        if json_out is not None:
            write_json(json_out, report)
    except (DatasetError, ValueError) as exc:
        raise _batch_failure(exc) from None
    print(text)


# Single-shot localisation (pinnet.localization): its commands live beside their package.
from pinnet.localization.cli import BUILD_EPILOG, LOCALIZE_EPILOG, build_map, localize  # noqa: E402

app.command("build-map", epilog=BUILD_EPILOG)(build_map)
app.command("localize", epilog=LOCALIZE_EPILOG)(localize)


def main() -> None:
    try:
        app()
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        sys.exit(130)


if __name__ == "__main__":
    main()
