"""Files in the formats pfd reads and writes: PCD captures, depth images and replay folders, ROS map_server maps."""
