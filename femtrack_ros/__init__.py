"""femtrack_ros: the rclpy layer (nodes, topics, bags) on top of femtrack_core."""
