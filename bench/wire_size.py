"""Bytes per keyframe on the wire against place-recognition F1max (issue: loop-closure engine).

    .venv/bin/python bench/wire_size.py --weights W [--work DIR] [--out wire.json]

PinNet describes the held-out sequences of ``bench/place_recognition.py`` (the same seeds,
chosen by the same rule, the same cache) once; each compression setting then runs the
place-recognition protocol through a :class:`~pinnet.retrieval.DescriptorDatabase` configured
with it: frame i is stored after it queried frames j < i - 50, top-1 by d(P, Q) after the
global-key shortlist, TP when the match lies within 5 m, F1max / AP from the exact PR curve
(``pinnet.evaluation``). The reference is float32 descriptors with every keypoint; the
settings cap keypoints by saliency and quantise (``pinnet.retrieval.compression``).

Codebooks (PQ / OPQ, int8 scales) and the key whitening (the same for every row, so rows
differ only in what the wire carries) are fitted on descriptions of scans
from *training* worlds (seeds 0-99, ``--fit-seeds``), never on the evaluated sequences, as
they would be shipped with the weights.

``--codec`` adds a row for the fleet's wire codec file (default: the packaged
pinnet-cpu.codec.npz, fitted by ``pinnet fit-codec`` the same way on the same worlds), so the
file robots actually use is measured, not only a codec fitted like it.

Bytes are the keyframe's descriptor payload as the codec counts it (keypoints, descriptors,
scores and their headers), without the message envelope (robot, pose, covariance: ~0.5 KB).
"""

from __future__ import annotations

import argparse
import hashlib
import os
import sys
import tempfile
import time
from pathlib import Path

if __name__ == "__main__":
    for _var in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # runnable without installing

from place_recognition import EXCLUDE, pick_sequences, simulated  # noqa: E402

from pinnet.batch.describers import make_describer  # noqa: E402
from pinnet.batch.evaluate import evaluate_loops, write_json  # noqa: E402
from pinnet.batch.jsonl import JsonLinesWriter  # noqa: E402
from pinnet.batch.scans import open_scans  # noqa: E402
from pinnet.description import Description  # noqa: E402
from pinnet.retrieval import DatabaseConfig, DescriptorDatabase  # noqa: E402
from pinnet.retrieval.codec_file import codec_id, default_codec_path, load_codec  # noqa: E402
from pinnet.retrieval.compression import CompressionConfig  # noqa: E402
from pinnet.retrieval.global_key import GlobalKeyConfig  # noqa: E402
from pinnet.retrieval.index import IndexConfig  # noqa: E402
from pinnet.training.codec import describe_scans, training_scans  # noqa: E402
from pinnet.training.splits import TRAIN_SEEDS, parse_seeds  # noqa: E402

ALL_KEYPOINTS = 4096  # the database's row width for "no cap" (PinNet gives a few hundred)
FP32 = dict(keypoints="fp32", scores="fp32", error_correction=False)


def settings() -> dict[str, CompressionConfig]:
    """The reference, then the candidates from large to small; "default" is the shipped one."""
    return {
        "fp32, all keypoints (reference)": CompressionConfig(max_keypoints=ALL_KEYPOINTS, descriptors="fp32", **FP32),
        "fp16, 384 keypoints (engine today)": CompressionConfig(384, "fp16", error_correction=False,
                                                                keypoints="fp32", scores="fp16"),
        "fp32, 384 keypoints (the cap alone)": CompressionConfig(384, "fp32", **FP32),
        "int8 per vector, 384 keypoints": CompressionConfig(384, "int8_vector", error_correction=False),
        "int8 per vector, 256 keypoints": CompressionConfig(256, "int8_vector", error_correction=False),
        "OPQ 32x8 + error byte, 384 keypoints (default)": CompressionConfig(),
        "OPQ 64x8 + error byte, 192 keypoints": CompressionConfig(192, pq_subquantizers=64),
        "OPQ 32x8 + error byte, 256 keypoints": CompressionConfig(256),
    }


def database_config(compression: CompressionConfig) -> DatabaseConfig:
    """Every setting shortlists with the same (whitened, fitted) global key, so the rows
    differ only in what the wire carries."""
    return DatabaseConfig(exclude_window=EXCLUDE, compression=compression,
                          global_key=GlobalKeyConfig(whiten=True), index=IndexConfig(flat="fp32"),
                          rerank_precision="float32")


def cached_descriptions(path: Path, make) -> list[Description]:  # noqa: ANN001
    """Descriptions from ``path`` (npz) or made and written there."""
    if path.is_file():
        z = np.load(path)
        n = int(z["count"])
        return [Description(z[f"k{i}"], z[f"d{i}"], z[f"s{i}"]) for i in range(n)]
    descs = make()
    arrays = {"count": np.array(len(descs))}
    for i, d in enumerate(descs):
        arrays.update({f"k{i}": d.keypoints, f"d{i}": d.descriptors, f"s{i}": d.scores})
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, **arrays)
    return descs


def run_setting(descs: list[Description], db: DescriptorDatabase, out: Path) -> None:
    with JsonLinesWriter(out) as w:
        for i, d in enumerate(descs):
            found = db.query(d, robot="seq", frame_index=i, top=1) if len(db) else []
            c = found[0] if found else None
            w.write({"query": i, "match": None if c is None else c.frame_index,
                     "distance": None if c is None else float(c.distance), "T": None, "accepted": None})
            if len(d):
                db.add(i, "seq", i, d)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", default=None, help="PinNet checkpoint (default: PinNet.load()'s)")
    ap.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "pinnet-bench-place-recognition",
                    help="cache shared with bench/place_recognition.py")
    ap.add_argument("--out", type=Path, default=None, help="write the results as JSON")
    ap.add_argument("--sequences", type=int, default=2)
    ap.add_argument("--frames", type=int, default=600)
    ap.add_argument("--fit-seeds", default="0-2", help="training worlds whose scans fit the codebooks")
    ap.add_argument("--fit-frames", type=int, default=600)
    ap.add_argument("--fit-every", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2, help="describer threads")
    ap.add_argument("--codec", default="default", help="also measure this wire codec file (pinnet fit-codec; "
                    "'default': the packaged one when it exists, 'none': skip)")
    ap.add_argument("--only-codec", action="store_true", help="measure only the reference and the --codec row "
                    "(the other rows are deterministic given their fitted codebooks)")
    args = ap.parse_args()
    shipped = None
    if args.codec != "none":
        path = default_codec_path() if args.codec == "default" else Path(args.codec)
        if path.is_file():
            shipped, _ = load_codec(path)
        elif args.codec != "default":
            raise SystemExit(f"--codec {path}: no such file")
    if args.only_codec and shipped is None:
        raise SystemExit("--only-codec needs a codec file (--codec)")
    fit_seeds = parse_seeds(args.fit_seeds)
    if not set(fit_seeds) <= set(TRAIN_SEEDS):
        raise SystemExit(f"--fit-seeds must be training worlds ({min(TRAIN_SEEDS)}-{max(TRAIN_SEEDS)})")
    t_start = time.perf_counter()
    describer = make_describer("pinnet", args.weights, args.threads)
    from pinnet.model import DEFAULT_WEIGHTS

    weights_path = Path(args.weights or os.environ.get("PINNET_WEIGHTS") or DEFAULT_WEIGHTS)
    cache = args.work / f"descriptions-{hashlib.sha1(weights_path.read_bytes()).hexdigest()[:10]}"

    fit = cached_descriptions(cache / f"fit-{args.fit_seeds}-{args.fit_frames}-{args.fit_every}.npz",
                              lambda: describe_scans(describer, training_scans(fit_seeds, args.fit_frames,
                                                                             args.fit_every), "fit scans"))
    print(f"# Wire size against F1max ({len(fit)} training-world descriptions fit the codebooks; "
          f"weights {args.weights or 'default'})\n")
    report = {"fit_seeds": fit_seeds, "fit_descriptions": len(fit), "sequences": []}
    for spec in pick_sequences(args.sequences, args.frames, 100):
        seq = simulated(args.work, spec)
        scans = open_scans(seq)
        name = f"seed{spec['seed']}-{spec['style']}-{spec['sensor']}-{spec['frames']}"
        descs = cached_descriptions(cache / f"{name}.npz", lambda: describe_scans(describer, scans, name))
        counts = np.array([len(d) for d in descs])
        res_dir = args.work / f"wire-{name}"
        res_dir.mkdir(parents=True, exist_ok=True)
        files, names, rows = [], [], []
        table = dict(settings())
        if args.only_codec:
            table = dict(list(table.items())[:1])   # the reference, for the difference
        if shipped is not None:
            table[f"shipped wire codec {codec_id(shipped)}"] = shipped.config
        for label, comp in table.items():
            cfg = database_config(comp)
            db = DescriptorDatabase.fitted(256, fit, cfg)
            # the fleet's file with the same key model as the rows above (the codec fitted just
            # now only serves to fit that key model; cheap next to the 600 queries)
            if label.startswith("shipped wire codec"):
                db = DescriptorDatabase(256, cfg, shipped, db.key_model)
            out = res_dir / f"setting{len(files)}.jsonl"
            run_setting(descs, db, out)
            files.append(out)
            names.append(label)
            rows.append({"setting": label, "config": comp.to_dict(),
                         "bytes_per_keyframe": float(np.mean([comp.bytes_per_keyframe(256, int(c)) for c in counts]))})
        ev = evaluate_loops(files, seq, exclude=EXCLUDE, names=names, plot=res_dir / "pr.png",
                            title=f"{name}: compression settings")
        ref = ev["methods"][names[0]]
        print(f"## seed {spec['seed']} {spec['sensor']} ({len(descs)} frames, keypoints median "
              f"{int(np.median(counts))}, max {counts.max()})\n")
        print("| setting | bytes / keyframe (mean) | F1max | AP | F1max - reference |")
        print("|---|---|---|---|---|")
        for r in rows:
            m = ev["methods"][r["setting"]]
            r.update(f1max=m["f1max"], ap=m["ap"], delta_f1max=m["f1max"] - ref["f1max"])
            print(f"| {r['setting']} | {r['bytes_per_keyframe']:,.0f} | {m['f1max']:.3f} | {m['ap']:.3f} | "
                  f"{r['delta_f1max']:+.3f} |", flush=True)
        print()
        report["sequences"].append({**spec, "rows": rows, "pr_plot": ev["plot"]})
    report["wall_s"] = round(time.perf_counter() - t_start, 1)
    print(f"(wall {report['wall_s']:.0f} s)")
    if args.out is not None:
        write_json(args.out, report)
        print(f"wrote {args.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
