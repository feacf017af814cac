"""Simulated fleets and the evaluations that run on them.

Robots with odometry noise and rendered camera images, routes and ground
truth; load tests, accuracy and durability runs (``vgm eval``,
``vgm loadtest``, ``vgm soak``). May import every other package.
(Filled by the matcher and simulator issues.)
"""
