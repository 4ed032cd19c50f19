"""The agent's Zenoh session settings and how they become a zenoh.Config (APIS.md §6, §9).

- mode "peer" (default; on one machine every process is a peer on loopback) or "client"
  (robots connecting to the map-server host's router);
- multicast scouting off unless asked for: robots find the server through --connect;
- the lease (3 s) is announced by the side being monitored, so it is set here, on the
  robot: a frozen or cut-off robot's liveliness token then disappears within ~3 s;
- connect retries back off from 0.25 s to at most 2 s, so a restarted server is found
  again within about two seconds;
- user/password authentication for a router with access control (§9);
- ``file``: a Zenoh configuration file applied first (what ``pinnet-fleet-access`` writes per
  robot: mode client, the router's endpoints, this robot's credentials, the fleet's CA for
  TLS); mode, endpoints and user given here override it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

__all__ = ["MODES", "ZenohConfig", "ZenohConfigError", "build_config"]

MODES = ("peer", "client")


class ZenohConfigError(ValueError):
    """Endpoint or mode arguments Zenoh would not accept."""


@dataclass(frozen=True)
class ZenohConfig:
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    mode: str | None = "peer"              # None: the file's mode

    multicast_scouting: bool = False
    user: str | None = None
    password: str | None = None
    lease_ms: int = 3000
    retry_initial_ms: int = 250
    retry_max_ms: int = 2000
    file: Path | None = None

    def validate(self) -> None:
        if self.file is not None and not Path(self.file).is_file():
            raise ZenohConfigError(f"--zenoh-config {self.file}: no such file")
        if self.mode is None and self.file is None:
            raise ZenohConfigError("a Zenoh mode is needed (peer or client) when no --zenoh-config file gives one")
        if self.mode is not None and self.mode not in MODES:
            raise ZenohConfigError(f"--mode {self.mode!r}: expected {' or '.join(MODES)}")
        if self.mode == "client" and not self.connect and self.file is None:
            raise ZenohConfigError("--mode client needs at least one --connect endpoint (the router)")
        if (self.user is None) != (self.password is None):
            raise ZenohConfigError("--user and a password go together")
        for endpoint in (*self.connect, *self.listen):
            proto, sep, addr = endpoint.partition("/")
            if not sep or not proto or not addr:
                raise ZenohConfigError(f"endpoint {endpoint!r}: expected <protocol>/<address>, e.g. tcp/127.0.0.1:7447")


def build_config(cfg: ZenohConfig):
    """A zenoh.Config; ZenohConfigError naming the bad value if Zenoh refuses one."""
    import zenoh

    cfg.validate()
    if cfg.file is not None:
        try:
            c = zenoh.Config.from_file(str(cfg.file))
        except Exception as exc:  # zenoh.ZError: unreadable JSON5, unknown keys
            raise ZenohConfigError(f"--zenoh-config {cfg.file}: {str(exc).split(' at /')[0]}") from None
    else:
        c = zenoh.Config()
    items = [("mode", json.dumps(cfg.mode))] if cfg.mode is not None else []
    items += [("scouting/multicast/enabled", json.dumps(cfg.multicast_scouting)),
             ("transport/link/tx/lease", str(int(cfg.lease_ms))),
             ("connect/retry", json.dumps({"period_init_ms": int(cfg.retry_initial_ms),
                                           "period_max_ms": int(cfg.retry_max_ms), "period_increase_factor": 2}))]
    if cfg.connect:
        items.append(("connect/endpoints", json.dumps(list(cfg.connect))))
    if cfg.listen:
        items.append(("listen/endpoints", json.dumps(list(cfg.listen))))
    if cfg.user is not None:
        items += [("transport/auth/usrpwd/user", json.dumps(cfg.user)),
                  ("transport/auth/usrpwd/password", json.dumps(cfg.password))]
    for key, value in items:
        try:
            c.insert_json5(key, value)
        except Exception as exc:  # zenoh.ZError: a message with Rust source locations
            shown = "<password>" if "password" in key else value
            raise ZenohConfigError(f"zenoh config {key} = {shown}: {str(exc).split(' at /')[0]}") from None
    return c
