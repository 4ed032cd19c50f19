"""``python -m mapserver``: the same as the ``pinnet-mapserver`` command."""

from mapserver.cli import main

if __name__ == "__main__":
    main()
