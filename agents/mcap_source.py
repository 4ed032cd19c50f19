"""mcap:FILE[#TOPIC]: scans from foxglove.PointCloud messages of one MCAP channel.

The channel is picked by topic, or is the only point-cloud channel in the file. Frames are
its messages in log-time order (frame_index = position); the stamp is the message's own
timestamp, else its log time. No ROS: only foxglove.PointCloud (protobuf or json encoded),
which is what foxglove-sdk tools (ours included) write.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from .pointcloud_wire import decode_pointcloud
from .sources import Frame, SourceError, SourceSpec

POINTCLOUD_SCHEMA = "foxglove.PointCloud"
ENCODINGS = ("protobuf", "json")


class McapSource:
    def __init__(self, spec: SourceSpec) -> None:
        self.spec = spec
        self.calib = np.eye(4)
        if not spec.path.is_file():
            raise SourceError(f"{spec}: not a file")
        channels = self._pointcloud_channels(spec.path)
        if spec.topic is not None:
            chosen = [c for c in channels if c[0] == spec.topic]
            if not chosen:
                raise SourceError(f"{spec}: no {POINTCLOUD_SCHEMA} channel with topic {spec.topic!r} "
                                  f"(point-cloud topics: {', '.join(sorted(c[0] for c in channels)) or 'none'})")
        elif len(channels) != 1:
            if not channels:
                raise SourceError(f"{spec}: no {POINTCLOUD_SCHEMA} channel ({'/'.join(ENCODINGS)} encoded) in this file")
            raise SourceError(f"{spec}: several point-cloud topics ({', '.join(sorted(c[0] for c in channels))}); "
                              f"name one: mcap:{spec.path}#TOPIC")
        else:
            chosen = channels
        self.topic, self.encoding, self._count = chosen[0]

    def _pointcloud_channels(self, path: Path) -> list[tuple[str, str, int]]:
        """(topic, encoding, message count) of every foxglove.PointCloud channel."""
        from mcap.reader import make_reader

        try:
            with open(path, "rb") as f:
                reader = make_reader(f)
                summary = reader.get_summary()
                if summary is None:  # an unfinished file: no summary section, so count by reading
                    counts: dict[int, int] = {}
                    schemas, chans = {}, {}
                    for schema, channel, _ in reader.iter_messages(log_time_order=False):
                        counts[channel.id] = counts.get(channel.id, 0) + 1
                        chans[channel.id] = channel
                        if schema is not None:
                            schemas[schema.id] = schema
                else:
                    schemas, chans = summary.schemas, summary.channels
                    counts = dict(summary.statistics.channel_message_counts) if summary.statistics else {}
        except SourceError:
            raise
        except Exception as exc:  # the mcap library raises several types for a broken file
            raise SourceError(f"{self.spec}: not a readable MCAP file ({type(exc).__name__}: {exc})") from None
        out = []
        for cid, channel in chans.items():
            schema = schemas.get(channel.schema_id)
            if schema is not None and schema.name == POINTCLOUD_SCHEMA and channel.message_encoding in ENCODINGS:
                out.append((channel.topic, channel.message_encoding, int(counts.get(cid, 0))))
        return out

    def __len__(self) -> int:
        return self._count

    def frames(self, start: int = 0, stop: int | None = None) -> Iterator[Frame]:
        from mcap.reader import make_reader

        stop = len(self) if stop is None else min(stop, len(self))
        with open(self.spec.path, "rb") as f:
            for index, (_, _, message) in enumerate(make_reader(f).iter_messages(topics=[self.topic])):
                if index >= stop:
                    return
                if index < start:
                    continue
                try:
                    stamp, points = decode_pointcloud(message.data, self.encoding)
                except ValueError as exc:
                    raise SourceError(f"{self.spec}: message {index} on {self.topic}: {exc}") from None
                if stamp is None or stamp <= 0:
                    stamp = message.log_time * 1e-9
                yield Frame(index, max(float(stamp), 0.0), points)
