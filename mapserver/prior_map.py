"""The map server's prior map: a descriptor map (``pinnet build-map``) whose frame becomes the
map frame, the Localizer that places keyframes in it, and the ``map/localize`` service.

    prior = PriorMap.load(Path("map.npz"), PriorMapConfig(), describer="fpfh", dim=33)
    result = prior.localize(points)      # (N, 3) keyframe-frame dense scan -> LocalizationResult
    reply = result_json(result)          # {"T": [16] | null, "inlier_ratio", "candidates"}

Both the server's worker (placing arriving robots) and the localisation thread (answering
queries) use the one Localizer; it is not thread-safe (lazy caches), so calls are serialised
by a lock. A query waits at most for one localisation of the worker and vice versa.
"""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["PriorMapConfig", "PriorMap", "LocalizeService", "result_json"]

log = logging.getLogger("mapserver.prior_map")


@dataclass(frozen=True)
class PriorMapConfig:
    path: Path
    #: A robot not yet placed is localised at its first keyframe, then at most every this many
    #: of its keyframes until it is placed (by an accepted localisation or a loop to a placed
    #: robot): one localisation costs seconds of the worker's time.
    retry_every: int = 5
    #: Sigmas (rad, m) of the anchor an accepted localisation adds (a prior factor in the map
    #: frame). The Localizer's GICP is centimetre-accurate on a good match; these leave room
    #: for the map's own error, so odometry and loops still shape the trajectory.
    anchor_sigmas: tuple[float, float] = (0.005, 0.05)
    #: Localisation queries waiting (beyond the one in progress); more are answered "busy".
    queue_size: int = 2
    localization: Any = None                 # pinnet.localization.LocalizationConfig; None: its defaults
    weights: Path | None = None              # PinNet checkpoint of a pinnet-built map (its recorded SHA-256)

    def __post_init__(self) -> None:
        if self.retry_every < 1 or self.queue_size < 0:
            raise ValueError("retry_every must be >= 1 and queue_size >= 0")
        if not min(self.anchor_sigmas) > 0:
            raise ValueError("anchor_sigmas must be > 0")

    @property
    def anchor_information(self) -> np.ndarray:
        r, t = self.anchor_sigmas
        return np.diag([r ** -2] * 3 + [t ** -2] * 3)


class PriorMap:
    """A loaded descriptor map and its Localizer (see the module docstring)."""

    def __init__(self, config: PriorMapConfig, dmap: Any, localizer: Any) -> None:
        self.config = config
        self.map = dmap
        self.localizer = localizer
        self._lock = threading.Lock()

    @classmethod
    def load(cls, config: PriorMapConfig, describer: str | None, dim: int) -> PriorMap:
        """Load and check the map: ValueError (clear, for the operator) when the file is not a
        descriptor map or was built with another describer than the server's."""
        from pinnet.localization import DescriberUnavailable, DescriptorMap, LocalizationConfig, Localizer

        path = Path(config.path)
        if not path.is_file():
            raise FileNotFoundError(f"--prior-map {path}: no such file (build one with pinnet build-map)")
        try:
            dmap = DescriptorMap.load(path)
        except ValueError as exc:  # DescriptorMapFormatError is a ValueError
            raise ValueError(f"--prior-map {path}: not a descriptor map ({exc})") from None
        name = dmap.describer.name
        if describer is not None and name != describer:
            raise ValueError(f"--prior-map {path} was built with the {name} describer, this server uses "
                             f"--describer {describer}: rebuild the map (pinnet build-map --describer "
                             f"{describer}) or serve with --describer {name}")
        if dmap.dim != dim:
            raise ValueError(f"--prior-map {path} holds {dmap.dim}-d descriptors, this server's describer "
                             f"has {dim}: rebuild the map with the robots' describer")
        try:
            localizer = Localizer(dmap, config.localization or LocalizationConfig(), weights=config.weights)
        except DescriberUnavailable as exc:
            raise ValueError(f"--prior-map {path}: {exc}") from None
        return cls(config, dmap, localizer)

    def localize(self, points: np.ndarray) -> Any:
        """LocalizationResult of one dense scan (keyframe frame); T is map-from-keyframe."""
        with self._lock:
            return self.localizer.localize(np.asarray(points, dtype=np.float32))

    def summary(self) -> dict:
        return {"path": str(self.config.path), "windows": len(self.map), "describer": self.map.describer.name}


def result_json(result: Any) -> dict:
    """The map/localize reply of a LocalizationResult."""
    T = None if result.T is None else [float(x) for x in np.asarray(result.T, dtype=np.float64).reshape(-1)]
    ratio = float(result.inlier_ratio)
    return {"T": T, "inlier_ratio": ratio if np.isfinite(ratio) else None,
            "candidates": [c.to_json() for c in result.candidates]}


@dataclass
class _Job:
    query: Any
    data: bytes


class LocalizeService:
    """Answers map/localize queries on its own thread, from a bounded queue.

    ``submit`` (the Zenoh callback) only decodes nothing and never blocks: the query goes into
    the queue, or is answered ``busy`` at once when the queue is full. The thread decodes the
    LocalizeRequest, localises and replies; a payload that is not a valid LocalizeRequest gets
    an error reply and is reported through ``on_reject(key, reason, error, data)`` (the
    server counts it in rejected_messages)."""

    def __init__(self, prior: PriorMap, key: str, on_reject: Callable[[str, str, str, bytes], None]) -> None:
        self.prior, self.key, self.on_reject = prior, key, on_reject
        self._queue: queue.Queue[_Job | None] = queue.Queue(maxsize=max(prior.config.queue_size, 0) + 1)
        self._thread = threading.Thread(target=self._run, name="mapserver-localize", daemon=True)
        self.answered = self.busy = self.failed = 0
        self._stopped = False
        self._thread.start()

    def submit(self, query: Any) -> None:
        try:
            payload = query.payload
            data = b"" if payload is None else payload.to_bytes()
            try:
                self._queue.put_nowait(_Job(query, data))
            except queue.Full:
                self.busy += 1
                self._reply(query, {"error": "busy: localisation queue full, try again later", "reason": "busy"})
        except Exception:  # a callback must never raise into Zenoh
            log.exception("could not take a localisation query")

    def _reply(self, query: Any, body: dict) -> None:
        import json

        try:
            query.reply(self.key, json.dumps(body, allow_nan=False).encode())
        except Exception:
            log.exception("could not answer a localisation query")

    def _run(self) -> None:
        import protocol
        from mapserver.server import reject_reason

        while True:
            job = self._queue.get()
            if job is None:
                return
            try:
                try:
                    msg = protocol.decode(job.data, expected_kind="LocalizeRequest")
                except protocol.ProtocolError as exc:
                    reason = reject_reason(exc)
                    self.on_reject(self.key, reason, str(exc), job.data)
                    self._reply(job.query, {"error": f"not a LocalizeRequest: {exc}"[:500], "reason": reason})
                    continue
                try:
                    result = self.prior.localize(msg.points)
                except Exception as exc:  # the localiser refused the scan: an error reply, not a crash
                    self.failed += 1
                    self._reply(job.query, {"error": f"localisation failed: {type(exc).__name__}: {exc}"[:500],
                                            "reason": "localize_error"})
                    continue
                self.answered += 1
                self._reply(job.query, result_json(result))
            finally:
                job.query = None   # drop the query: that finalises it for the asker

    def stop(self) -> None:
        if self._stopped:
            return
        self._stopped = True
        while True:  # answer what is still queued, then end the thread
            try:
                job = self._queue.get_nowait()
            except queue.Empty:
                break
            if job is not None:
                self._reply(job.query, {"error": "the map server is shutting down", "reason": "stopping"})
        try:
            self._queue.put(None, timeout=30)
        except queue.Full:
            return
        self._thread.join(timeout=30)

    def stats(self) -> dict:
        return {"answered": self.answered, "busy": self.busy, "failed": self.failed, "queued": self._queue.qsize()}

