"""``beltarm view``: the arm in Foxglove (a live WebSocket server, the same channels into MCAP) and
``/joint_states`` for ROS 2 over rmw_zenoh, as a zenoh client of a running beltarmd.

- :mod:`beltarmd.viewer.server`: :class:`~beltarmd.viewer.server.Viewer`, the Foxglove server;
- :mod:`beltarmd.viewer.channels`: the state record and ``status`` as channel messages;
- :mod:`beltarmd.viewer.ros2`: ``sensor_msgs/msg/JointState`` in CDR on rmw_zenoh's key and tokens;
- :mod:`beltarmd.viewer.layout`: the shipped layout (``config/foxglove-layout.json``).

The manual: ``docs/viewer.md``.
"""
