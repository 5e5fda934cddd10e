"""ROS 2 adapter layer: QoS, message conversion, type lookup, time sync, node helpers.

With icdc_ros/nodes, the only place that imports rclpy (docs/design.md §2). ``sync`` is pure Python.
"""
