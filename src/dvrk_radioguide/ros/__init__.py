"""The ROS 1 edge of dvrk_radioguide: nodes, topics, parameters and time live here only."""
