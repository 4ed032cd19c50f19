"""Speed, shortlist recall and memory of the descriptor database; distortion of compression.

    .venv/bin/python bench/retrieval_speed.py [--sizes 1000,100000] [--queries 100] [--no-distortion] [--no-hnsw]

Data: :mod:`pinnet.retrieval.synthetic` (256-d, 512 keypoints per scan, clustered words with
Zipf frequencies). ``--planted`` (200) places are stored through ``DescriptorDatabase.add``
(the full path: saliency cap, OPQ + PQ encoding, key from fp32) and queried with another view
of the same place. The other keyframes are distractors built in the compressed domain, so
100k of them fit the time budget: each of their 384 rows is the PQ code of a random landmark
from a bank of 32k encoded landmarks (word + place spread, the world's own model), with random
uint8 saliency; keypoints are zero bytes (retrieval never reads them). Like the rows of a real
scan, half of the bank's landmarks carry observation noise (their PQ errors are then
distributed like the planted keyframes', which the error correction is sensitive to). Their keys are the
database's own key function, pooled through a sparse matrix over the bank (pooling is linear;
the script checks it equals ``DescriptorDatabase._keys_of`` on a few rows).

Memory: the store keeps 384 x (33 + 6 + 1) bytes per keyframe (1.5 GB at 100k); at full
size (512 x 256 fp32 descriptors + fp32 keypoints) it would be 53 GB.

Timings are medians (p90 in brackets) over the planted queries, measured in this one process
on a shared 2-core machine: compare rows with each other, not with other runs.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import scipy.sparse

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # runnable without PYTHONPATH

from pinnet.retrieval.compression import CompressionConfig, KeyframeCodec  # noqa: E402
from pinnet.retrieval.database import DatabaseConfig, DescriptorDatabase  # noqa: E402
from pinnet.retrieval.distortion import distortion_report  # noqa: E402
from pinnet.retrieval.global_key import saliency_weights  # noqa: E402
from pinnet.retrieval.index import IndexConfig, KeyIndex  # noqa: E402
from pinnet.retrieval.synthetic import SyntheticConfig, SyntheticWorld  # noqa: E402
from pinnet.retrieval.threads import compute_threads  # noqa: E402

PLANT0, TRAIN0 = 1_000_000, 2_000_000
ROBOTS = ["r0", "r1", "r2", "r3"]
ROBOT_P = [0.7, 0.1, 0.1, 0.1]  # r0 owns most frames: "other robots only" keeps ~30 %


def ms(xs: list[float]) -> str:
    xs = sorted(xs)
    return f"{1e3 * statistics.median(xs):.2f} ({1e3 * xs[int(0.9 * (len(xs) - 1))]:.2f})"


def rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


class DistractorBank:
    """Encoded landmarks that distractor keyframes are assembled from."""

    def __init__(self, world: SyntheticWorld, db: DescriptorDatabase, size: int = 32_768) -> None:
        self.codes = db.codec.encode_descriptors(world.random_landmarks(size, seed=1))
        self.coded, _ = db.codec.decode_coded(self.codes)   # (B, d') reconstructions, coded space
        self.db = db
        if db.config.compression.scores != "uint8":
            raise SystemExit("the distractor builder writes uint8 scores")

    def fields(self, n: int, rng: np.random.Generator) -> tuple[dict[str, np.ndarray], np.ndarray]:
        lay = self.db._store.layout
        k = lay.max_keypoints
        idx = rng.integers(0, len(self.codes), size=(n, k))
        scores = rng.integers(0, 256, size=(n, k, 1), dtype=np.uint8)
        header = np.zeros((n, 8), np.float32)
        header[:, 7] = 1 / 255  # uint8 score step; offset 0
        fields = {"keypoints": np.zeros((n, k, lay.keypoint_bytes), np.uint8), "descriptors": self.codes[idx],
                  "scores": scores, "header": header, "count": np.full(n, k, np.int32)}
        # the database's key function: weighted mean in the coded space -> un-project -> whiten
        cfg = self.db.config.global_key
        w = saliency_weights(scores[..., 0] / 255, np.ones((n, k), bool), cfg)
        rows = np.repeat(np.arange(n), k)
        mat = scipy.sparse.csr_matrix((w.ravel(), (rows, idx.ravel())), shape=(n, len(self.codes)))
        pooled = (mat @ self.coded) / w.sum(1, keepdims=True)
        keys = self.db.key_model.keys_from_pooled(self.db.codec.unproject(pooled))
        return fields, keys


def build(world: SyntheticWorld, template: DescriptorDatabase, n_total: int, planted: int,
          rng: np.random.Generator, chunk: int = 10_000) -> tuple[DescriptorDatabase, dict[str, float]]:
    db = DescriptorDatabase(template.dim, template.config, template.codec, template.key_model)
    bank = DistractorBank(world, db)
    n_distract = n_total - planted
    t_add, t_bulk, next_id = [], 0.0, 0
    per_chunk = max(1, planted * chunk // max(n_distract, 1))
    plant_iter = iter(range(planted))
    frame = {r: 0 for r in ROBOTS}
    done = 0
    while done < n_distract or next_id < planted:
        n = min(chunk, n_distract - done)
        if n > 0:
            robots = list(rng.choice(ROBOTS, size=n, p=ROBOT_P))
            frames = []
            for r in robots:
                frames.append(frame[r])
                frame[r] += 1
            fields, keys = bank.fields(n, rng)
            if done == 0:  # the bench's pooling shortcut is the database's own key function
                np.testing.assert_allclose(keys[:4], db._keys_of({k: v[:4] for k, v in fields.items()}), atol=2e-4)
            t0 = time.perf_counter()
            db.add_encoded_batch(np.arange(PLANT0 * 10 + done, PLANT0 * 10 + done + n), robots, np.array(frames),
                                 fields, keys)
            t_bulk += time.perf_counter() - t0
            done += n
        for _ in range(per_chunk if done < n_distract else planted):
            p = next(plant_iter, None)
            if p is None:
                break
            scan = world.scan(PLANT0 + p, 0)
            r = ROBOTS[p % len(ROBOTS)]
            t0 = time.perf_counter()
            db.add(p, r, frame[r], scan)
            t_add.append(time.perf_counter() - t0)
            frame[r] += 1
            next_id = p + 1
    return db, {"bulk_s": t_bulk, "add_ms": 1e3 * statistics.median(t_add) if t_add else float("nan")}


RECALL_AT = (1, 4, 8, 16, 32, 64)


def key_ranks(db: DescriptorDatabase, queries: list) -> np.ndarray:
    """Rank of each planted match in the ANN shortlist (len(RECALL_AT) max -> 10**9 if absent)."""
    everything = lambda rows: np.ones(len(rows), bool)  # noqa: E731
    ranks = []
    with compute_threads(db.config.query_threads):
        for p, q in enumerate(queries):
            rows, _ = db._index.search(db.key_model.key(db.codec.cap(q)), max(RECALL_AT), everything)
            ids = db._meta.key_id[rows].tolist()
            ranks.append(ids.index(p) if p in ids else 10**9)
    return np.array(ranks)


def measure_queries(db: DescriptorDatabase, queries: list, k_shortlist: int) -> dict[str, object]:
    for q in queries[:3]:
        db.query(q)  # warm-up
    total, parts, top1, in_list = [], {"key": [], "shortlist": [], "rerank": []}, 0, 0
    ranks = key_ranks(db, queries)
    for p, q in enumerate(queries):
        tm: dict[str, float] = {}
        t0 = time.perf_counter()
        res = db.query(q, top=1, timings=tm)
        total.append(time.perf_counter() - t0)
        for k in parts:
            parts[k].append(tm[k])
        top1 += bool(res) and res[0].key_id == p
        in_list += p in {c.key_id for c in db.query(q, top=k_shortlist, k_shortlist=k_shortlist)}
    n = len(queries)
    return {"total": total, **parts, "top1": top1 / n, "recall": in_list / n,
            "recall_at": {k: float((ranks < k).mean()) for k in RECALL_AT}}


def filter_table(db: DescriptorDatabase, queries: list, k: int) -> list[str]:
    """ANN stage only: over-fetch-and-filter against faiss IDSelectorBitmap, per filter."""
    lines = ["| filter | eligible | overfetch ms | selector ms | same shortlist |", "|---|---|---|---|---|"]
    big_frame = 10**9
    keys = [db.key_model.key(db.codec.cap(q)) for q in queries]
    for name, robot, frame, other in [("none", None, None, False), ("window 50, robot r0", "r0", big_frame, False),
                                      ("other robots only (r0)", "r0", None, True)]:
        elig, elig_all, _ = db._eligibility(robot, frame, db.config.exclude_window, other)
        frac = float(elig_all().mean())
        times, same = {"overfetch": [], "selector": []}, 0
        with compute_threads(db.config.query_threads):
            for key in keys:
                got = {}
                for mode in times:
                    t0 = time.perf_counter()
                    rows, _ = db._index.search(key, k, elig, elig_all, mode=mode)
                    times[mode].append(time.perf_counter() - t0)
                    got[mode] = set(rows.tolist())
                same += len(got["overfetch"] & got["selector"]) / max(len(got["selector"]), 1)
        lines.append(f"| {name} | {frac:.2f} | {ms(times['overfetch'])} | {ms(times['selector'])} | "
                     f"{same / len(keys):.2f} |")
    return lines


def index_kinds(db: DescriptorDatabase, queries: list, k: int, hnsw: bool) -> list[str]:
    """The same keys in each index kind: search time, recall of the planted match, build."""
    keys = db._index.keys()
    qkeys = [db.key_model.key(db.codec.cap(q)) for q in queries]
    planted = [db._rows[p] for p in range(len(queries))]
    everything = lambda rows: np.ones(len(rows), bool)  # noqa: E731
    kinds = [("IndexFlatL2 (fp32)", IndexConfig(flat="fp32", hnsw_min_rows=10**12), [None]),
             ("IndexScalarQuantizer 8-bit (default)", IndexConfig(hnsw_min_rows=10**12), [None])]
    if hnsw:
        kinds.append((f"IndexHNSWFlat M={db.config.index.hnsw_m} efC={db.config.index.ef_construction}",
                      IndexConfig(hnsw_min_rows=0), [64, 256, 1024]))
    lines = [f"| key index, {len(keys):,} keys | efSearch | search ms, median (p90) | planted in top {k} | build |",
             "|---|---|---|---|---|"]
    for name, cfg, efs in kinds:
        index = KeyIndex(keys.shape[1], cfg)
        t0 = time.perf_counter()
        index.add(keys)
        t_build = time.perf_counter() - t0
        for ef in efs:
            if ef is not None:
                index.config = replace(cfg, ef_search=ef)
            times, hits = [], 0
            with compute_threads(db.config.query_threads):
                for key, row in zip(qkeys, planted):
                    t0 = time.perf_counter()
                    rows, _ = index.search(key, k, everything)
                    times.append(time.perf_counter() - t0)
                    hits += row in rows
            lines.append(f"| {name} | {ef or '-'} | {ms(times)} | {hits / len(qkeys):.2f} | {t_build:.1f} s |")
    return lines


def distortion_lines(world: SyntheticWorld, default: KeyframeCodec) -> list[str]:
    state, cfg = default.state(), default.config
    variants = {
        "384 x int8_vector": CompressionConfig(384, "int8_vector"),
        "64 x int8_vector": CompressionConfig(64, "int8_vector"),
        "384 x PQ 32x8, no rotation": CompressionConfig(384, "pq", pq_rotation="none"),
        "384 x OPQ 32x8, no error byte": KeyframeCodec(replace(cfg, error_correction=False), default.dim, **state),
        "256 x OPQ 32x8 + error byte": KeyframeCodec(replace(cfg, max_keypoints=256), default.dim, **state),
        "384 x OPQ 32x8 + error byte (default)": default,
    }
    ref, rows = distortion_report(world, variants, stored=40, revisits=20, new_places=20, fit_scans=40)
    lines = ["| setting | bytes / keyframe | Spearman d | top-1 = fp32 | synthetic F1max | vs fp32 |",
             "|---|---|---|---|---|---|"]
    for r in [ref, *rows]:
        lines.append(f"| {r.name} | {r.bytes_per_keyframe:,} | {r.spearman:.3f} | {r.top1_agree:.2f} | "
                     f"{r.f1max:.3f} | {r.f1max_delta:+.3f} |")
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1000,100000")
    ap.add_argument("--queries", type=int, default=100)
    ap.add_argument("--planted", type=int, default=200)
    ap.add_argument("--training", type=int, default=800, help="training keyframes for the codec + whitening")
    ap.add_argument("--no-distortion", action="store_true")
    ap.add_argument("--no-hnsw", action="store_true", help="skip building HNSW over the largest size")
    ap.add_argument("--error-weight", type=float, default=DatabaseConfig.error_correction_weight)
    args = ap.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]
    t_start = time.perf_counter()
    rng = np.random.default_rng(0)
    world = SyntheticWorld(SyntheticConfig())
    # OPQ with 5 iterations on 12k descriptors instead of the default 25 on 65k, to keep the
    # bench short (relative PQ error measured 0.37 at 10 iterations, 0.33 at 50): the tables
    # slightly understate the default codec
    config = DatabaseConfig(compression=CompressionConfig(opq_iterations=5), error_correction_weight=args.error_weight)

    print(f"# retrieval bench: {world.config.dim}-d, {world.config.keypoints} keypoints per scan, "
          f"cap {config.compression.max_keypoints}, s={config.s}, k_shortlist={config.k_shortlist}", file=sys.stderr)
    t0 = time.perf_counter()
    training = [world.scan(TRAIN0 + p, 0) for p in range(args.training)]
    t_gen = time.perf_counter() - t0
    t0 = time.perf_counter()
    with compute_threads(1):  # faiss k-means: 39 s on one OpenMP thread, 60 s on two (shared cores)
        template = DescriptorDatabase.fitted(world.config.dim, training, config, codec_sample=12_000)
    codec = template.codec
    t_fit = time.perf_counter() - t0
    print(f"training scans {t_gen:.1f} s, fit codec + whitening {t_fit:.1f} s", file=sys.stderr)

    queries = [world.scan(PLANT0 + p, 1) for p in range(args.queries)]
    rows, extra = [], []
    for n in sizes:
        t0 = time.perf_counter()
        db, bt = build(world, template, n, min(args.planted, n), rng)
        t_build = time.perf_counter() - t0
        q = measure_queries(db, queries, config.k_shortlist)
        mem = db.nbytes()
        rows.append((n, db.index_kind, q, t_build, bt, mem))
        print(f"N={n:,}: built in {t_build:.1f} s, queried; peak RSS {rss_gb():.2f} GB", file=sys.stderr)
        if n == max(sizes):
            extra += ["", *filter_table(db, queries[:50], config.k_shortlist)]
            extra += ["", *index_kinds(db, queries, config.k_shortlist, not args.no_hnsw)]
        del db

    print(f"\n## Query against N stored keyframes (ms, median (p90) over {args.queries} queries)\n")
    print("| N | index | query total | key | shortlist (ANN + filter) | re-rank | top-1 correct | "
          f"planted in shortlist (k={config.k_shortlist}) | build | add() per keyframe | store | key index |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for n, kind, q, t_build, bt, mem in rows:
        print(f"| {n:,} | {kind} | {ms(q['total'])} | {ms(q['key'])} | {ms(q['shortlist'])} | {ms(q['rerank'])} | "
              f"{q['top1']:.2f} | {q['recall']:.2f} | {t_build:.1f} s (bulk {bt['bulk_s']:.1f} s) | "
              f"{bt['add_ms']:.1f} ms | {mem['store'] / 2**20:.0f} MiB | {mem['index'] / 2**20:.0f} MiB |")
    print(f"\n| N | key recall@{'/'.join(map(str, RECALL_AT))} (planted match in the ANN shortlist) |")
    print("|---|---|")
    for n, kind, q, *_ in rows:
        print(f"| {n:,} | {' / '.join(f'{v:.2f}' for v in q['recall_at'].values())} |")
    if len(rows) >= 2:
        small, big = rows[0][2], rows[-1][2]
        ratio = statistics.median(big["total"]) / statistics.median(small["total"])
        ann = statistics.median(big["shortlist"]) / statistics.median(small["shortlist"])
        print(f"\nquery time ratio N={rows[-1][0]:,} / N={rows[0][0]:,}: {ratio:.2f}x (ANN stage alone {ann:.2f}x)")
    print("\n".join(extra))
    print(f"\nfit (codec on 12k descriptors + key whitening on {args.training} keyframes): {t_fit:.1f} s; "
          f"peak RSS {rss_gb():.2f} GB")
    if not args.no_distortion:
        print("\n## Compression: bytes per keyframe and distortion of d(P, Q) against fp32 with all 512 keypoints\n")
        print("(40 stored scans, 20 revisit + 20 new-place queries; codecs fitted on scans of other places)\n")
        print("\n".join(distortion_lines(world, codec)))
    print(f"\ntotal {time.perf_counter() - t_start:.0f} s", file=sys.stderr)


if __name__ == "__main__":
    main()
