"""`pinnet-mapserver`: the central merge server (not implemented yet; see the fleet-service issue)."""

import sys


def main() -> None:
    print("pinnet-mapserver: not implemented yet. The map server lands with the fleet-service "
          "issue.", file=sys.stderr)
    sys.exit(2)
