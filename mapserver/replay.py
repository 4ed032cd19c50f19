"""`pinnet-replay`: simulated multi-robot replay (not implemented yet; see the fleet-service issue)."""

import sys


def main() -> None:
    print("pinnet-replay: not implemented yet. The replay lands with the fleet-service issue; "
          "`pinnet simulate` already writes the sequences it will replay.", file=sys.stderr)
    sys.exit(2)
