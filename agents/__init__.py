"""Robot agent: scan source -> odometry -> keyframes -> descriptors -> Zenoh publish.

One module per job: ``sources`` (kitti / pcd / mcap scans), ``odometry`` (KISS-ICP or a pose
file, and the odometry covariance model), ``keyframes`` (selection), ``describer`` (Keyframe
+ dense scan from one scan), ``outbox`` (bounded on-disk store until acknowledged),
``resend`` (window and back-off), ``mapframe`` (pose in the shared map), ``zenoh_session``
and ``service`` (the Zenoh side), ``trajectory`` (``--trajectory-out``), ``agent``
(``Agent``, ``AgentConfig``) and ``cli`` (``pinnet-agent``). Importing this package imports
none of them.
"""
