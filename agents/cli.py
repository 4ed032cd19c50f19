"""`pinnet-agent`: the robot-side process (not implemented yet; see the fleet-service issue)."""

import sys


def main() -> None:
    print("pinnet-agent: not implemented yet. The robot agent lands with the fleet-service "
          "issue; until then use `pinnet simulate` to make sequences.", file=sys.stderr)
    sys.exit(2)
