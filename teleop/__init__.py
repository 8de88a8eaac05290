"""Teleoperation: the Quest 2 (oculus_reader), browser teleop, scripted experts, the collection session."""
