"""Robot agent: scan source -> odometry -> keyframes -> descriptors -> Zenoh publish."""
