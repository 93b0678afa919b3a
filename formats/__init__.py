"""Log readers and writers: CARMEN, ROS 1 bags, ROS 2 bags, MCAP."""
