"""When to (re)send unacknowledged keyframes: a window of keyframes in flight, per-keyframe
exponential back-off, and "everything again, now" whenever the server (re)appears.

A keyframe is *in flight* from the moment it is sent until its ack timeout expires; only
`window` keyframes are in flight at once, so a robot reconnecting with thousands of
queued keyframes feeds the server at the pace it acknowledges them instead of flooding its
queue. The timeout after the n-th send is min(initial * 2**n, maximum): a server that is
up but slow is not hammered, and one that lost a message still gets it again. Zenoh puts
are fire-and-forget, so the acks are the only evidence of delivery; resends are safe
because the server dedupes by (robot, seq) and re-acks a duplicate.

Pure bookkeeping (no I/O, no clock of its own), so it is easy to reason about and test.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["ResendConfig", "ResendSchedule"]


@dataclass(frozen=True)
class ResendConfig:
    window: int = 32            # keyframes in flight at once
    initial_timeout: float = 2.0   # s, ack timeout after the first send
    max_timeout: float = 30.0      # s, back-off ceiling

    def validate(self) -> None:
        if self.window < 1 or self.initial_timeout <= 0 or self.max_timeout < self.initial_timeout:
            raise ValueError("resend: window >= 1 and 0 < initial_timeout <= max_timeout are required")


class ResendSchedule:
    def __init__(self, config: ResendConfig = ResendConfig()) -> None:
        config.validate()
        self.config = config
        self._sends: dict[int, int] = {}        # seq -> sends so far
        self._deadline: dict[int, float] = {}   # seq -> when its ack is overdue
        self.total_sends = 0
        self.ever_sent: set[int] = set()

    def due(self, pending: list[int], now: float) -> list[int]:
        """Which of `pending` (oldest first) to send now, keeping at most `window` in flight."""
        in_flight = sum(1 for s in pending if self._deadline.get(s, -1.0) > now)
        room = self.config.window - in_flight
        out = []
        for seq in pending:
            if room <= 0:
                break
            if self._deadline.get(seq, -1.0) <= now:
                out.append(seq)
                room -= 1
        return out

    def sent(self, seq: int, now: float) -> None:
        n = self._sends.get(seq, 0)
        cfg = self.config
        self._deadline[seq] = now + min(cfg.initial_timeout * 2.0**n, cfg.max_timeout)
        self._sends[seq] = n + 1
        self.total_sends += 1
        self.ever_sent.add(seq)

    def acked(self, seq: int) -> None:
        self._sends.pop(seq, None)
        self._deadline.pop(seq, None)

    def reset(self) -> None:
        """The server (re)appeared: every unacknowledged keyframe is due again, back-off reset."""
        self._sends.clear()
        self._deadline.clear()

    def next_deadline(self) -> float | None:
        return min(self._deadline.values(), default=None)

    def resends(self) -> int:
        return self.total_sends - len(self.ever_sent)
