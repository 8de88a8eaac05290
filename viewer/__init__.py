"""The viser web viewer: live point clouds, the robot, the predicted action chunk, controls."""
