"""One robot: camera frame to fused pose, and navigation.

Camera -> edge query, the 1 Hz request loop, an EKF with delay compensation
(casadi models), A* + DWA navigation and MCAP logging. (Filled by the robot
agent issue.)
"""
