"""Simulated fleets and the evaluations that run on them.

Today: a simulated camera (:class:`SimCamera`, shaded frames of a model ray-cast
with Warp) and ``vgm eval`` (:func:`evaluate`, the paper's Section IV on
rendered queries). Next: robots with odometry noise, routes and ground truth,
load tests and durability runs (``vgm loadtest``, ``vgm soak``). May import
every other package.
"""

from ._camera import SimCamera, reference_camera_matrix
from ._dataset import write_dataset
from ._eval import localize
from ._eval import main as evaluate

__all__ = ["SimCamera", "evaluate", "localize", "reference_camera_matrix", "write_dataset"]
