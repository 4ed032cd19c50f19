"""Start, watch and stop the fleet's processes (one server, one agent per sequence).

Each is a child process with its own Zenoh session, as on real machines; stdout/stderr go
to OUT/logs/<name>.log so a failure can be read afterwards (and is quoted in the error).
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path


class ReplayError(RuntimeError):
    """A process of the replay failed; the message names it and quotes its log."""


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class Child:
    name: str
    proc: subprocess.Popen
    log: Path

    def tail(self, lines: int = 15) -> str:
        try:
            text = self.log.read_text(errors="replace").replace("\r", "\n").splitlines()
        except OSError:
            return ""
        return "\n".join(f"    {line}" for line in text[-lines:])

    def check_alive(self) -> None:
        code = self.proc.poll()
        if code is not None and code != 0:
            raise ReplayError(f"{self.name} exited with code {code}; last lines of {self.log}:\n{self.tail()}")


def start(name: str, module: str, args: list[str], log_dir: Path, niceness: int = 0) -> Child:
    log_dir.mkdir(parents=True, exist_ok=True)
    log = log_dir / f"{name}.log"
    env = dict(os.environ)
    # Several processes share 2 cores: one compute thread each unless the user says otherwise.
    env.setdefault("OMP_NUM_THREADS", "1")
    env.setdefault("OPENBLAS_NUM_THREADS", "1")  # 2 BLAS threads on busy cores: 8x slower matmuls
    env.setdefault("PYTHONUNBUFFERED", "1")
    with log.open("wb") as f:
        proc = subprocess.Popen([sys.executable, "-m", module, *args], stdout=f, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, env=env,
                                preexec_fn=(lambda: os.nice(niceness)) if niceness else None)
    return Child(name, proc, log)


def stop(children: list[Child], timeout_s: float = 60.0) -> dict[str, int | None]:
    """SIGTERM every child (they shut down cleanly: the server writes its exports), then wait;
    SIGKILL whatever is still there after `timeout_s`. Returns the exit codes."""
    for c in children:
        if c.proc.poll() is None:
            c.proc.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + timeout_s
    for c in children:
        try:
            c.proc.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            c.proc.kill()
            c.proc.wait()
    return {c.name: c.proc.returncode for c in children}
