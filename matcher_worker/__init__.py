"""Scores edge queries against a map's panorama templates.

Warp kernels that score a batch of queries against templates at every yaw
shift (narrowed or global search), and the worker process that serves them on
a Zenoh queryable. Depends on numpy, warp and zenoh only, so it runs on a bare
GPU machine. (Filled by the matcher and worker issues.)
"""
