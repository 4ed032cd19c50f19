"""Row storage for encoded keyframes: fixed-size blocks of padded uint8 arrays.

Row r holds one keyframe: up to ``max_keypoints`` rows of keypoint / descriptor / score
bytes, its header floats and its keypoint count. Blocks of ``block_rows`` rows are allocated
as the store grows, so appending never copies what is stored (a doubling array would, at
100k keyframes x ~10 KB, briefly need 2 GB) and a gather touches only the rows it reads.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pinnet.retrieval.compression import HEADER_FLOATS, EncodedDescription

__all__ = ["RowLayout", "KeyframeStore"]


@dataclass(frozen=True)
class RowLayout:
    max_keypoints: int
    keypoint_bytes: int
    descriptor_bytes: int
    score_bytes: int


_FIELDS = ("keypoints", "descriptors", "scores")


class KeyframeStore:
    def __init__(self, layout: RowLayout, block_rows: int = 4096) -> None:
        self.layout = layout
        self.block_rows = int(block_rows)
        self._blocks: list[dict[str, np.ndarray]] = []
        self._n = 0

    def __len__(self) -> int:
        return self._n

    def _new_block(self) -> dict[str, np.ndarray]:
        lay, b = self.layout, self.block_rows
        return {
            "keypoints": np.zeros((b, lay.max_keypoints, lay.keypoint_bytes), np.uint8),
            "descriptors": np.zeros((b, lay.max_keypoints, lay.descriptor_bytes), np.uint8),
            "scores": np.zeros((b, lay.max_keypoints, lay.score_bytes), np.uint8),
            "header": np.zeros((b, HEADER_FLOATS), np.float32),
            "count": np.zeros(b, np.int32),
        }

    def append(self, enc: EncodedDescription) -> int:
        """Store one keyframe; returns its row."""
        lay = self.layout
        k = len(enc)
        if k > lay.max_keypoints or enc.descriptors.shape[1] != lay.descriptor_bytes \
                or enc.keypoints.shape[1] != lay.keypoint_bytes or enc.scores.shape[1] != lay.score_bytes:
            raise ValueError("encoded keyframe does not match the store layout")
        row = self._n
        if row // self.block_rows == len(self._blocks):
            self._blocks.append(self._new_block())
        blk, off = self._blocks[row // self.block_rows], row % self.block_rows
        for name in _FIELDS:
            blk[name][off, :k] = getattr(enc, name)
            blk[name][off, k:] = 0
        blk["header"][off] = enc.header
        blk["count"][off] = k
        self._n += 1
        return row

    def gather(self, rows: np.ndarray) -> dict[str, np.ndarray]:
        """Fields of several rows stacked: keypoints (C, K, kb), ..., header (C, 8), count (C,)."""
        rows = np.asarray(rows, np.int64)
        if len(rows) and (rows.min() < 0 or rows.max() >= self._n):
            raise IndexError("row out of range")
        out = {name: np.empty((len(rows),) + arr.shape[1:], arr.dtype)
               for name, arr in (self._blocks[0].items() if self._blocks else self._new_block().items())}
        blk_of, off_of = rows // self.block_rows, rows % self.block_rows
        for b in np.unique(blk_of):
            sel = np.flatnonzero(blk_of == b)
            for name, arr in self._blocks[b].items():
                out[name][sel] = arr[off_of[sel]]
        return out

    def encoded(self, row: int) -> EncodedDescription:
        g = self.gather(np.array([row]))
        k = int(g["count"][0])
        return EncodedDescription(g["keypoints"][0, :k], g["descriptors"][0, :k], g["scores"][0, :k],
                                  g["header"][0])

    def compacted(self, keep: np.ndarray) -> "KeyframeStore":
        """A new store holding the rows ``keep`` (in that order)."""
        new = KeyframeStore(self.layout, self.block_rows)
        keep = np.asarray(keep, np.int64)
        for start in range(0, len(keep), self.block_rows):
            g = self.gather(keep[start:start + self.block_rows])
            new._append_rows(g)
        return new

    def _append_rows(self, fields: dict[str, np.ndarray]) -> None:
        """Append many rows at once (as returned by :meth:`gather`)."""
        n = len(fields["count"])
        done = 0
        while done < n:
            row = self._n
            if row // self.block_rows == len(self._blocks):
                self._blocks.append(self._new_block())
            blk, off = self._blocks[row // self.block_rows], row % self.block_rows
            take = min(self.block_rows - off, n - done)
            for name, arr in blk.items():
                arr[off:off + take] = fields[name][done:done + take]
            self._n += take
            done += take

    def append_many(self, fields: dict[str, np.ndarray]) -> None:
        """Bulk append: keypoints (n, K, kb), descriptors (n, K, db), scores (n, K, sb),
        header (n, 8), count (n,); rows past count[i] must be zero."""
        lay = self.layout
        n = len(fields["count"])
        want = {"keypoints": (n, lay.max_keypoints, lay.keypoint_bytes),
                "descriptors": (n, lay.max_keypoints, lay.descriptor_bytes),
                "scores": (n, lay.max_keypoints, lay.score_bytes), "header": (n, HEADER_FLOATS), "count": (n,)}
        for name, shape in want.items():
            if fields[name].shape != shape:
                raise ValueError(f"{name} has shape {fields[name].shape}, expected {shape}")
        if n and (fields["count"].min() < 0 or fields["count"].max() > lay.max_keypoints):
            raise ValueError("keypoint counts out of range")
        self._append_rows(fields)

    def arrays(self) -> dict[str, np.ndarray]:
        """All rows as contiguous arrays (for saving)."""
        return self.gather(np.arange(self._n))

    def nbytes(self) -> int:
        return sum(a.nbytes for blk in self._blocks for a in blk.values())
