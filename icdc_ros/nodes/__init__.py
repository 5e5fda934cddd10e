"""ROS 2 nodes (thin adapters over the library; each module has ``main()`` for ``ros2 run``)."""
