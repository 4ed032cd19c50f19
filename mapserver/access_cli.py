"""``pinnet-fleet-access``: credentials, ACL and TLS files for a fleet's router, from a fleet file."""

from __future__ import annotations

import sys
from pathlib import Path

import typer

from .access import AccessError, load_fleet_file, provision

EPILOG = ("Example: pinnet-fleet-access fleet.toml --out secrets --tls, then on the map-server host "
          "pinnet-mapserver --fleet f1 --zenoh-config secrets/router.json5 --record run.mcap, and on robot0 "
          "pinnet-agent --fleet f1 --robot robot0 --zenoh-config robot0.json5 --source kitti:/data/seq "
          "(copy secrets/robots/robot0.json5 to the robot: it holds its password and the CA).")

app = typer.Typer(add_completion=False, rich_markup_mode=None,
                  help="Write users.txt, router.json5 (access control: each robot may write only under "
                       "pinnet/<fleet>/<robot>/** and read map/**) and robots/<robot>.json5 from a fleet file.")


@app.command(epilog=EPILOG)
def access(
    fleet_file: Path = typer.Argument(..., help="TOML: fleet, listen, connect, tls_hosts, [[robots]] name/user."),
    out: Path = typer.Option(..., "--out", help="Folder for the generated files (secrets: keep it private)."),
    tls: bool = typer.Option(False, "--tls", help="Also make a CA and the router's certificate (needs openssl); "
                                                  "use tls/... endpoints in the fleet file."),
    rotate: bool = typer.Option(False, "--rotate", help="New passwords for everyone (default: keep existing ones)."),
) -> None:
    """Provision a fleet's router and robots."""
    try:
        fleet = load_fleet_file(fleet_file)
        if tls and not all(e.startswith("tls/") for e in (*fleet.listen, *fleet.connect)):
            raise AccessError("--tls: every listen and connect endpoint in the fleet file must be tls/HOST:PORT")
        if not tls and any(e.startswith("tls/") for e in (*fleet.listen, *fleet.connect)):
            raise AccessError("the fleet file has tls/ endpoints: add --tls to make the certificates")
        done = provision(fleet, out, tls=tls, rotate=rotate)
    except AccessError as exc:
        typer.echo(f"pinnet-fleet-access: error: {exc}", err=True)
        raise typer.Exit(2) from None
    typer.echo(f"router: {done.router}\nusers:  {done.users}", err=True)
    for robot, path in done.robots.items():
        typer.echo(f"robot {robot}: {path}", err=True)
    if done.tls:
        typer.echo(f"CA:     {done.tls['ca']} (its key {done.tls['ca_key']} signs new router certificates: keep it offline)",
                   err=True)


def main() -> None:
    try:
        app()
    except KeyboardInterrupt:
        sys.exit(130)
