"""prowam_data: logs to LeRobot datasets, kinematics and weak labels."""

__version__ = "0.1.0"
