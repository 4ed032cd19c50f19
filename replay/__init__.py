"""`pinnet-replay`: a whole fleet on one machine, from logs.

The replay is an orchestrator above the two services: it starts one `pinnet-mapserver` and
one `pinnet-agent` per sequence as separate processes, each with its own Zenoh session over
real loopback sockets -- exactly what a deployment runs, only on one host. It imports neither
`agents` nor `mapserver`; like any operator it only sees what they publish (map updates,
accepted loops, robot and server status) and the files they write.

Modules, in the order of a run:

* ``config``     -- ReplayConfig (one typed config, CLI maps onto it);
* ``processes``  -- start, watch and stop the server and agent processes;
* ``watch``      -- the replay's own Zenoh session: latest map update, loops, status, and
                    the rule for "the graph has settled";
* ``assemble``   -- one map-frame pose per input frame from the agents' odometry and the
                    server's optimised keyframe poses;
* ``report``     -- report.json, the printed summary, ATE against ground truth (only with
                    ``--evaluate``) and map.png;
* ``cli``        -- the typer command.
"""
