"""Map builder: a building model becomes a template database.

IFC (ifcopenshell), OBJ/PLY/GLB/STL (trimesh) or the built-in generated floor
-> floor occupancy -> template positions on an x-y grid -> edge panoramas
ray-cast with Warp -> gradient dilation -> ``maps/<map_id>/``
(:mod:`fleet.mapdb`). The same kernels run on ``cpu`` and ``cuda:N``.

Public API::

    model = load_model("duplex.ifc", storey="Level 1")   # or generate_floor(seed=0)
    occupancy = build_occupancy(model, config.robot, config.occupancy)
    positions = template_positions(occupancy, 0.2)
    renderer = PanoramaRenderer(model, cylinder, camera_height_m=0.75, config=config.map, device="cuda:0")
    templates = renderer.templates(positions[:64])        # (64, H, W) uint8
    main(config, model_path="duplex.ifc", storey="Level 1")  # all of it, to disk
"""

from ._build import cylinder_of, default_map_id, main
from ._floorgen import generate_floor
from ._loaders import list_storeys, load_ifc, load_mesh, load_model, save_model_glb
from ._model import BuildingModel, Element, ModelError
from ._occupancy import build_occupancy, template_positions
from ._render import PanoramaRenderer, RayCaster, render_view_edges
from ._show import show_map

__all__ = [
    "BuildingModel",
    "Element",
    "ModelError",
    "PanoramaRenderer",
    "RayCaster",
    "build_occupancy",
    "cylinder_of",
    "default_map_id",
    "generate_floor",
    "list_storeys",
    "load_ifc",
    "load_mesh",
    "load_model",
    "main",
    "render_view_edges",
    "save_model_glb",
    "show_map",
    "template_positions",
]
