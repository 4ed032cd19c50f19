"""Map server: ingest, descriptor database, loop verification, pose graph, MCAP log."""
