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

import importlib

# Public name -> private module. Imported on first use, so that `import map_builder._render`
# on a bare GPU machine (numpy, warp, trimesh) does not pull in OpenCV, matplotlib or tqdm.
_EXPORTS = {
    "BuildingModel": "_model",
    "Element": "_model",
    "ModelError": "_model",
    "PanoramaRenderer": "_render",
    "RayCaster": "_render",
    "render_view_edges": "_render",
    "build_occupancy": "_occupancy",
    "template_positions": "_occupancy",
    "generate_floor": "_floorgen",
    "list_storeys": "_loaders",
    "load_ifc": "_loaders",
    "load_mesh": "_loaders",
    "load_model": "_loaders",
    "save_model_glb": "_loaders",
    "cylinder_of": "_build",
    "default_map_id": "_build",
    "main": "_build",
    "show_map": "_show",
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
