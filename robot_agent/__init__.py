"""One robot: camera frame to fused pose, and navigation.

Today: camera frame -> edge query (:func:`edge_query`). Next: the 1 Hz request
loop, an EKF with delay compensation (casadi models), A* + DWA navigation and
MCAP logging.
"""

from ._query import Camera, TooFewEdges, edge_image, edge_query, load_camera, pixels2query

__all__ = ["Camera", "TooFewEdges", "edge_image", "edge_query", "load_camera", "pixels2query"]
