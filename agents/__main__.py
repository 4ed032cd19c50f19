"""`python -m agents` = `pinnet-agent`."""

from agents.cli import main

main()
