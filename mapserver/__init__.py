"""Map server: ingest, descriptor database, loop verification, pose graph, MCAP log.

Importing the package has no side effects and imports nothing heavy; the modules are
``mapserver.server`` (MapServer, ServerConfig), ``mapserver.recorder`` (McapRecorder,
LogReader), ``mapserver.graph``, ``mapserver.loops``, ``mapserver.export`` and ``mapserver.cli``.
"""
