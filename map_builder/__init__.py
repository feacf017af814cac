"""Map builder: a building model becomes a template database.

IFC (ifcopenshell), OBJ/PLY/GLB/STL (trimesh) or the built-in generated floor
-> floor plan (inside from the model's rooms, floors or cover; obstacles) -> the
floor the model lacks -> template positions on an x-y grid -> edge panoramas
ray-cast with Warp -> gradient dilation -> ``maps/<map_id>/``
(:mod:`fleet.mapdb`). The same kernels run on ``cpu`` and ``cuda:N``.

Public API::

    model = load_model("duplex.ifc", storey="Level 1")   # or generate_floor(seed=0)
    plan = build_floor_plan(model, config.robot, config.occupancy)   # where "inside" came from, areas
    positions = template_positions(plan.occupancy, 0.2)
    model = complete_model(model, plan)                   # a floor where the model has none
    renderer = PanoramaRenderer(model, cylinder, camera_height_m=0.75, config=config.map, device="cuda:0")
    templates = renderer.templates(positions[:64])        # (64, H, W) uint8
    main(config, model_path="duplex.ifc", storey="Level 1")  # all of it, to disk
    build_all_storeys(config, model_path="duplex.ifc")       # one map per storey with rooms
"""

import importlib

# Public name -> private module. Imported on first use, so that `import map_builder._render`
# on a bare GPU machine (numpy, warp, trimesh) does not pull in OpenCV, matplotlib or tqdm.
_EXPORTS = {
    "BuildingModel": "_model",
    "Element": "_model",
    "ModelError": "_model",
    "Space": "_model",
    "normalised_kind": "_model",
    "separate_coincident_faces": "_model",
    "FloorPlan": "_occupancy",
    "build_floor_plan": "_occupancy",
    "PanoramaRenderer": "_render",
    "RayCaster": "_render",
    "render_view_edges": "_render",
    "view_rays": "_render",
    "build_occupancy": "_occupancy",
    "template_positions": "_occupancy",
    "generate_floor": "_floorgen",
    "IfcBuilding": "_loaders",
    "list_storeys": "_loaders",
    "read_ifc": "_loaders",
    "load_ifc": "_loaders",
    "load_mesh": "_loaders",
    "load_model": "_loaders",
    "save_model_glb": "_loaders",
    "StoreyBuilds": "_build",
    "build_all_storeys": "_build",
    "build_map": "_build",
    "complete_model": "_build",
    "cylinder_of": "_build",
    "default_map_id": "_build",
    "main": "_build",
    "show_map": "_show",
    "OCCUPANCY_COLOURS": "_show",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return __all__
