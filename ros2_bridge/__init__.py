"""The ROS 2 bridge: the fleet as ROS 2 topics over Zenoh, and runs as rosbag2 directories.

- ``wire``: the pure wire format (topic names, rmw_zenoh and zenoh-bridge-ros2dds key
  expressions, RIHS01 type hashes, CDR, the rmw_zenoh attachment, liveliness tokens);
- ``convert``: our messages (``fleetlib.msgs``) to ROS 2 messages and back (pure);
- ``node``: ``fleet ros2``, the thin Zenoh shell;
- ``bag``: ``fleet export ros2bag``.

No ROS installation is needed: types, CDR and hashes come from ``rosbags`` (docs/ros2.md).
"""
