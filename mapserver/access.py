"""Who may say what on the fleet's Zenoh router: credentials, an access-control list and TLS
certificates generated from one fleet file.

    pinnet-fleet-access fleet.toml --out secrets/            # users.txt, router.json5, robots/*.json5
    pinnet-fleet-access fleet.toml --out secrets/ --tls      # + a CA and the router's certificate

The fleet file (TOML) names the fleet, where the router listens, where robots dial, and the
robots; see ``docs/RELIABILITY.md`` for a full example::

    fleet = "f1"
    listen = ["tls/0.0.0.0:7447"]           # the router's endpoints (map-server host)
    connect = ["tls/mapserver.lan:7447"]    # what the robots dial
    tls_hosts = ["mapserver.lan"]           # names / IPs the router's certificate is valid for
    [[robots]]
    name = "robot0"                         # user defaults to the robot's name

Outputs, all plain Zenoh configuration (``zenohd -c router.json5`` reads the same file):

- ``users.txt``: ``user:password`` lines for the router (mode 0600). Passwords are random and
  kept when the command is run again (add a robot without re-provisioning the others);
  ``--rotate`` makes new ones.
- ``router.json5``: mode router, listen endpoints, the server's own credentials, the users
  file, TLS keys and the ACL below. ``pinnet-mapserver --zenoh-config router.json5`` uses it.
- ``robots/<robot>.json5``: a client configuration with that robot's credentials and the CA
  (mode 0600), for ``pinnet-agent --zenoh-config robots/<robot>.json5``.

The ACL (Zenoh ``access_control``, APIS.md §9) denies by default. Each robot's user may
publish under ``pinnet/<fleet>/<robot>/**`` only (keyframes, status, liveliness, scan
replies), receive its own acks and scan requests, and subscribe to ``pinnet/<fleet>/map/**``
(map updates, loops) and query the map's status / localisation. It cannot publish under
another robot's prefix nor read another robot's keyframes. The server's user may do
everything under ``pinnet/<fleet>/**`` (it matters only when the server is itself a client of
a separate router: a session inside the router process is not subject to the ACL). The server
still checks that a keyframe's body names the robot of its key.
"""

from __future__ import annotations

import base64
import json
import os
import re
import secrets
import subprocess
import tomllib
from dataclasses import dataclass
from pathlib import Path

from protocol import check_fleet_id, check_robot_id
from protocol.keys import map_wildcard, robot_wildcard

__all__ = ["AccessError", "FleetFile", "RobotEntry", "acl", "load_fleet_file", "make_tls", "provision"]

# the Zenoh 1.x message kinds an ACL rule can name
_ALL_MESSAGES = ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                 "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"]
_USER = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")


class AccessError(ValueError):
    """A fleet file or an output folder we cannot work with; the message says what to fix."""


@dataclass(frozen=True)
class RobotEntry:
    name: str
    user: str


@dataclass(frozen=True)
class FleetFile:
    fleet: str
    robots: tuple[RobotEntry, ...]
    listen: tuple[str, ...] = ("tcp/0.0.0.0:7447",)
    connect: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    server_user: str = "mapserver"
    tls_hosts: tuple[str, ...] = ("localhost", "127.0.0.1")
    tls_days: int = 825                     # what browsers and most TLS stacks still accept


def _strings(value: object, what: str) -> tuple[str, ...]:
    if isinstance(value, str):
        value = [value]
    if not isinstance(value, list) or not value or not all(isinstance(v, str) and v for v in value):
        raise AccessError(f"{what} must be a non-empty list of strings, got {value!r}")
    return tuple(value)


def _user(value: object, what: str) -> str:
    if not isinstance(value, str) or not _USER.match(value):
        raise AccessError(f"{what} {value!r}: 1-64 characters of A-Z a-z 0-9 _ . -")
    return value


def load_fleet_file(path: Path) -> FleetFile:
    """Parse and check a fleet file; AccessError says which entry is wrong."""
    try:
        data = tomllib.loads(Path(path).read_text())
    except OSError as exc:
        raise AccessError(f"cannot read the fleet file {path}: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise AccessError(f"{path} is not valid TOML: {exc}") from None
    known = {"fleet", "robots", "listen", "connect", "server_user", "tls_hosts", "tls_days"}
    unknown = sorted(set(data) - known)
    if unknown:
        raise AccessError(f"{path}: unknown key(s) {', '.join(unknown)} (known: {', '.join(sorted(known))})")
    try:
        fleet = check_fleet_id(data.get("fleet"), "fleet")
    except Exception as exc:  # ProtocolError: the id rules
        raise AccessError(f"{path}: {exc}") from None
    robots_raw = data.get("robots")
    if not isinstance(robots_raw, list) or not robots_raw:
        raise AccessError(f"{path}: needs at least one [[robots]] entry with a name")
    robots: list[RobotEntry] = []
    for i, entry in enumerate(robots_raw):
        if not isinstance(entry, dict) or "name" not in entry:
            raise AccessError(f"{path}: robots[{i}] needs a name")
        try:
            name = check_robot_id(entry["name"], f"robots[{i}].name")
        except Exception as exc:
            raise AccessError(f"{path}: {exc}") from None
        robots.append(RobotEntry(name, _user(entry.get("user", name), f"robots[{i}].user")))
    server_user = _user(data.get("server_user", "mapserver"), "server_user")
    for what, values in (("robot name", [r.name for r in robots]), ("user", [r.user for r in robots] + [server_user])):
        dup = sorted({v for v in values if values.count(v) > 1})
        if dup:
            raise AccessError(f"{path}: duplicate {what}(s): {', '.join(dup)}")
    days = data.get("tls_days", 825)
    if not isinstance(days, int) or days < 1:
        raise AccessError(f"{path}: tls_days must be a positive integer")
    return FleetFile(fleet, tuple(robots), _strings(data.get("listen", ["tcp/0.0.0.0:7447"]), "listen"),
                     _strings(data.get("connect", ["tcp/127.0.0.1:7447"]), "connect"), server_user,
                     _strings(data.get("tls_hosts", ["localhost", "127.0.0.1"]), "tls_hosts"), days)


def acl(fleet: FleetFile) -> dict:
    """The router's ``access_control`` section (Zenoh 1.x schema): deny unless a rule allows.

    Flows are seen from the router: ``ingress`` is what a robot sends in, ``egress`` what the
    router delivers to it. Declarations must be allowed both ways, or a robot's publisher
    never learns that the server subscribes (and waits for it forever)."""
    f = fleet.fleet
    rules, policies, subjects = [], [], []
    map_keys = [map_wildcard(f)]
    for r in fleet.robots:
        own = [robot_wildcard(f, r.name)]
        rid = f"robot_{r.name}"
        rules += [
            {"id": f"{rid}_writes_own", "permission": "allow", "flows": ["ingress"],
             "messages": ["put", "delete", "declare_queryable", "reply", "liveliness_token", "declare_subscriber"],
             "key_exprs": own},
            {"id": f"{rid}_hears_own", "permission": "allow", "flows": ["egress"],
             "messages": ["put", "query"], "key_exprs": own},
            {"id": f"{rid}_reads_map", "permission": "allow", "flows": ["ingress", "egress"],
             "messages": ["declare_subscriber", "put", "query", "reply", "declare_queryable"],
             "key_exprs": map_keys},
        ]
        subjects.append({"id": rid, "usernames": [r.user]})
        policies.append({"id": rid, "rules": [f"{rid}_writes_own", f"{rid}_hears_own", f"{rid}_reads_map",
                                                  "declarations_to_robots"],
                         "subjects": [rid]})
    # declarations (not data) flow to every robot: the server subscribes with wildcards such
    # as pinnet/<fleet>/*/keyframe/*, which no robot's own prefix includes, and a robot's
    # publisher only sends once it has heard of a matching subscriber
    rules.append({"id": "declarations_to_robots", "permission": "allow", "flows": ["egress"],
                  "messages": ["declare_subscriber", "declare_queryable", "declare_liveliness_subscriber"],
                  "key_exprs": [f"pinnet/{f}/**"]})
    rules.append({"id": "server_all", "permission": "allow", "flows": ["ingress", "egress"],
                  "messages": list(_ALL_MESSAGES), "key_exprs": [f"pinnet/{f}/**"]})
    subjects.append({"id": "server", "usernames": [fleet.server_user]})
    policies.append({"id": "server", "rules": ["server_all"], "subjects": ["server"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


# ---- files -------------------------------------------------------------------------------


def _write_private(path: Path, text: str) -> None:
    """Create with mode 0600 before writing: a password must never be world-readable, not even
    for a moment."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(text)
    os.chmod(path, 0o600)


def read_users(path: Path) -> dict[str, str]:
    users: dict[str, str] = {}
    if path.exists():
        for line in path.read_text().splitlines():
            user, sep, password = line.strip().partition(":")
            if sep and user:
                users[user] = password
    return users


def make_tls(out: Path, hosts: tuple[str, ...], days: int = 825) -> dict[str, Path]:
    """A private CA and the router's certificate signed by it, with the openssl command line
    tool (the same commands docs/RELIABILITY.md gives). Existing files are kept."""
    tls = out / "tls"
    paths = {"ca": tls / "ca.pem", "ca_key": tls / "ca.key", "cert": tls / "router.pem", "key": tls / "router.key"}
    if all(p.exists() for p in paths.values()):
        return paths
    tls.mkdir(parents=True, exist_ok=True)
    san = ",".join(f"IP:{h}" if re.fullmatch(r"[0-9.]+|[0-9a-fA-F:]+:[0-9a-fA-F:]*", h) else f"DNS:{h}" for h in hosts)
    csr = tls / "router.csr"
    ext = tls / "router.ext"
    ext.write_text(f"subjectAltName={san}\nbasicConstraints=CA:FALSE\nkeyUsage=digitalSignature,keyEncipherment\n"
                   "extendedKeyUsage=serverAuth\n")
    steps = [
        ["openssl", "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
         "-keyout", paths["ca_key"], "-out", paths["ca"], "-days", str(days), "-subj", "/CN=pinnet fleet CA"],
        ["openssl", "req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
         "-keyout", paths["key"], "-out", csr, "-subj", f"/CN={hosts[0]}"],
        ["openssl", "x509", "-req", "-in", csr, "-CA", paths["ca"], "-CAkey", paths["ca_key"], "-CAcreateserial",
         "-out", paths["cert"], "-days", str(days), "-extfile", ext],
    ]
    for cmd in steps:
        try:
            subprocess.run([str(c) for c in cmd], check=True, capture_output=True, text=True)
        except FileNotFoundError:
            raise AccessError("--tls needs the openssl command (Debian: apt install openssl)") from None
        except subprocess.CalledProcessError as exc:
            raise AccessError(f"openssl failed: {' '.join(map(str, cmd[:3]))}...: {exc.stderr.strip()}") from None
    csr.unlink(missing_ok=True)
    ext.unlink(missing_ok=True)
    for key in (paths["ca_key"], paths["key"]):
        os.chmod(key, 0o600)
    return paths


@dataclass(frozen=True)
class Provisioned:
    users: Path
    router: Path
    robots: dict[str, Path]
    tls: dict[str, Path] | None


def provision(fleet: FleetFile, out: Path, tls: bool = False, rotate: bool = False) -> Provisioned:
    """Write users.txt, router.json5 and robots/<robot>.json5 (and TLS files) under `out`."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise AccessError(f"--out {out} exists and is not a folder")
    if not out.exists():
        out.mkdir(parents=True, mode=0o700)     # a folder of secrets: private from the start
    users_path = out / "users.txt"
    old = {} if rotate else read_users(users_path)
    wanted = [fleet.server_user] + [r.user for r in fleet.robots]
    passwords = {u: old.get(u) or secrets.token_urlsafe(24) for u in wanted}
    # the users file is for the router, which only checks the robots (and a remote server)
    _write_private(users_path, "".join(f"{u}:{passwords[u]}\n" for u in wanted))
    tls_paths = make_tls(out, fleet.tls_hosts, fleet.tls_days) if tls else None

    def b64(p: Path) -> str:   # certificates travel inside the configs: one file per robot to copy
        return base64.b64encode(p.read_bytes()).decode()

    router: dict = {
        "mode": "router",
        "listen": {"endpoints": list(fleet.listen)},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"auth": {"usrpwd": {"user": fleet.server_user, "password": passwords[fleet.server_user],
                                          # Zenoh resolves a relative path against its working directory, not this file
                                          "dictionary_file": str(users_path.resolve())}}},
        "access_control": acl(fleet),
    }
    if tls_paths:
        router["transport"]["link"] = {"tls": {"listen_certificate_base64": b64(tls_paths["cert"]),
                                               "listen_private_key_base64": b64(tls_paths["key"])}}
    router_path = out / "router.json5"
    _write_private(router_path, "// generated by pinnet-fleet-access (holds secrets: keep it mode 0600)\n"
                   + json.dumps(router, indent=2) + "\n")
    robots: dict[str, Path] = {}
    for r in fleet.robots:
        client: dict = {"mode": "client", "connect": {"endpoints": list(fleet.connect)},
                        "scouting": {"multicast": {"enabled": False}},
                        "transport": {"auth": {"usrpwd": {"user": r.user, "password": passwords[r.user]}}}}
        if tls_paths:
            client["transport"]["link"] = {"tls": {"root_ca_certificate_base64": b64(tls_paths["ca"])}}
        robots[r.name] = out / "robots" / f"{r.name}.json5"
        _write_private(robots[r.name], f"// robot {r.name} of fleet {fleet.fleet}; generated by pinnet-fleet-access\n"
                       + json.dumps(client, indent=2) + "\n")
    return Provisioned(users_path, router_path, robots, tls_paths)
