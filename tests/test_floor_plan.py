"""Where "inside" comes from on real exports: rooms (IfcSpace), floors, cover; the floor a model lacks."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fleet.config import load_config
from fleet.mapdb import Occupancy, open_map
from map_builder import (
    Element,
    ModelError,
    PanoramaRenderer,
    Space,
    build_floor_plan,
    complete_model,
    generate_floor,
    load_model,
    read_ifc,
    save_model_glb,
    template_positions,
)
from map_builder._build import cylinder_of
from map_builder._occupancy import missing_floor_patch
from test_build_cli import vgm

CONFIG = load_config()


def plan_of(model, **kwargs):
    return build_floor_plan(model, CONFIG.robot, CONFIG.occupancy, **kwargs)


@pytest.fixture(scope="module")
def duplex(bim_dir):
    return read_ifc(bim_dir / "duplex.ifc")


@pytest.fixture(scope="module")
def duplex_without_slabs(bim_dir, tmp_path_factory):
    """duplex.ifc with every IfcSlab removed, as architectural exports leave slabs to the structural model."""
    import ifcopenshell
    import ifcopenshell.api

    ifc = ifcopenshell.open(str(bim_dir / "duplex.ifc"))
    slabs = ifc.by_type("IfcSlab")
    assert len(slabs) > 10
    for slab in slabs:
        ifcopenshell.api.run("root.remove_product", ifc, product=slab)
    path = tmp_path_factory.mktemp("slabless") / "duplex-no-slabs.ifc"
    ifc.write(str(path))
    return read_ifc(path)


@pytest.mark.slow
@pytest.mark.parametrize("storey", ["Level 1", "Level 2"])
def test_duplex_without_slabs_maps_like_the_whole_model(duplex, duplex_without_slabs, storey):
    whole = plan_of(duplex.storey_model(storey))
    bare_model = duplex_without_slabs.storey_model(storey)
    bare = plan_of(bare_model)
    assert whole.inside_from == bare.inside_from == "spaces"
    assert bare.areas_m2["floor"] < 0.5 * whole.areas_m2["floor"]  # the slabs are really gone
    assert bare.occupancy.drivable_area_m2 == pytest.approx(whole.occupancy.drivable_area_m2, rel=0.10)
    # The renderer gets the floor the export lacks: the templates' lower half shows the edges of
    # the whole model (the floor-wall junction) and no others (the storey below seen through a
    # missing floor).
    assert whole.areas_m2["missing_floor"] == 0.0
    assert bare.areas_m2["missing_floor"] > 50.0
    completed = complete_model(bare_model, bare)
    assert completed.elements[-1].kind == "IfcSlab" and len(completed.faces) > len(bare_model.faces)
    config = load_config("test-small")
    positions = template_positions(whole.occupancy, 0.8)
    low = slice(config.camera.height // 2, None)

    def render(model):
        renderer = PanoramaRenderer(model, cylinder_of(config), camera_height_m=0.75, config=config.map)
        return renderer.edges(positions)[:, low] > 0, renderer.templates(positions)[:, low] > 0

    whole_edges, whole_near = render(duplex.storey_model(storey))
    spurious = {}
    for name, model in (("completed", completed), ("bare", bare_model)):
        edges, near = render(model)
        assert near[whole_edges].mean() >= 0.95  # the whole model's edges are in these templates
        spurious[name] = 1.0 - whole_near[edges].mean()  # these templates' edges where the whole has none
    # Without the added floor the camera sees what lies below it (footings, the storey below).
    assert spurious["completed"] <= 0.01 < 0.03 < spurious["bare"], spurious


@pytest.mark.slow
def test_revit_structural_export_maps_its_slab(bim_dir, tmp_path):
    """No rooms (its one IfcSpace is named after a beam and lies in the air), no roof: the slab is the floor."""
    from shapely import Polygon, union_all

    building = read_ifc(bim_dir / "revit-example.ifc")
    assert len(building.spaces) == 1 and building.storey_spaces(0.0) == ()
    model = building.storey_model("Level 1")
    plan = plan_of(model)
    assert plan.inside_from == "floor"

    # Independent of the grid: the slab's upward faces, less the robot's radius from its edge and
    # from every obstacle's footprint (whole triangles of what stands in the robot's height).
    tris = model.vertices[model.faces]
    kinds = np.array([el.kind for el in model.elements])[model.face_element]
    normal = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    up = normal[:, 2] / np.maximum(np.linalg.norm(normal, axis=1), 1e-12) > 0.9
    slab_top = (kinds == "IfcSlab") & up & (np.abs(tris[..., 2] - model.floor_z).max(axis=1) < 0.05)
    slab = union_all([Polygon(t[:, :2]) for t in tris[slab_top]])
    assert 150 < slab.area < 190  # SOURCES.md: about 171 m²
    zmin, zmax = tris[..., 2].min(axis=1), tris[..., 2].max(axis=1)
    standing = (zmax > model.floor_z + 0.05) & (zmin < model.floor_z + CONFIG.robot.height_m)
    obstacles = union_all([Polygon(t[:, :2]).buffer(1e-3) for t in tris[standing]])
    r = CONFIG.robot.radius_m
    free = slab.buffer(-r).difference(obstacles.buffer(r))
    largest = max(getattr(free, "geoms", [free]), key=lambda p: p.area)
    assert plan.occupancy.drivable_area_m2 == pytest.approx(largest.area, rel=0.20)

    out = tmp_path / "revit"
    run = vgm("-q", "-c", "test-small", "map", "build", "--model", str(bim_dir / "revit-example.ifc"),
              "--storey", "Level 1", "--grid", "0.8", "--out", str(out), "--no-progress", check=False)
    assert run.returncode == 0, run.stderr
    meta = open_map(out).meta
    assert meta["floor_plan"]["inside_from"] == "floor"


def test_mesh_without_floor_triangles_maps_by_its_cover(tmp_path):
    """The built-in floor with its floor removed, as GLB: inside is what ceilings cover and walls enclose."""
    floor = generate_floor(seed=0)
    save_model_glb(floor, tmp_path / "with-floor.glb")
    save_model_glb(floor.without_kinds(["floor"]), tmp_path / "no-floor.glb")
    whole = plan_of(load_model(tmp_path / "with-floor.glb"))
    bare_model = load_model(tmp_path / "no-floor.glb")
    assert bare_model.floor_z == pytest.approx(0.0, abs=1e-6)  # the walls' foot, not a desk top
    bare = plan_of(bare_model)
    assert (whole.inside_from, bare.inside_from) == ("floor", "cover")
    assert bare.occupancy.drivable_area_m2 == pytest.approx(whole.occupancy.drivable_area_m2, rel=0.05)
    # The added floor covers the free floor: its rectangles' area is the mask's, facing up, at z = 0.
    vertices, faces = missing_floor_patch(bare, bare_model.floor_z)
    tri = vertices[faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert (cross[:, 2] > 0).all() and np.allclose(tri[..., 2], 0.0)
    res = bare.occupancy.resolution_m
    assert 0.5 * cross[:, 2].sum() == pytest.approx(bare.missing_floor.sum() * res * res, rel=1e-9)
    assert bare.areas_m2["missing_floor"] > 0.9 * bare.areas_m2["free"]


def test_gallery_void_and_stairwell_are_obstacles(bim_dir):
    """FZK-Haus's roof storey: its one room includes the void over the living room below, where no
    floor is modelled though the rest of the storey has one: a drop, kept as an obstacle."""
    plan = plan_of(read_ifc(bim_dir / "AC20-FZK-Haus.ifc").storey_model("Dachgeschoss"))
    assert plan.inside_from == "spaces"
    assert plan.areas_m2["holes"] > 5.0 and plan.areas_m2["missing_floor"] == 0.0
    assert plan.occupancy.code_at([[9.5, 2.0]])[0] == Occupancy.OBSTACLE  # over the living room
    assert plan.occupancy.code_at([[4.0, 6.0]])[0] == Occupancy.DRIVABLE  # the gallery floor
    # Duplex Level 2: the stair up from Level 1 ends in a well; its footprint is no floor.
    duplex = plan_of(read_ifc(bim_dir / "duplex.ifc").storey_model("Level 2"))
    stair = [s for s in read_ifc(bim_dir / "duplex.ifc").spaces if s.long_name == "Stair"][0]
    centre = stair.footprint.reshape(-1, 2).mean(axis=0)
    assert duplex.occupancy.code_at([centre])[0] in (Occupancy.OBSTACLE, Occupancy.OUTSIDE)


def test_implausible_rooms_are_refused_with_their_reason(box_room):
    def space(name, x0, y0, x1, y1, z0, z1):
        square = np.array([[[x0, y0], [x1, y0], [x1, y1]], [[x0, y0], [x1, y1], [x0, y1]]], float)
        return Space(name=name, long_name="", footprint=square, z_min=z0, z_max=z1)

    from dataclasses import replace

    beam = space("HEB 200 beam", 2.0, 2.0, 2.2, 4.0, 0.0, 0.2)
    closet = space("shaft", 5.0, 5.0, 5.3, 5.3, 0.0, 2.8)
    # Rooms end at the partition's faces (x = 9.94 and 10.06); the door joins them.
    office = space("office", 0.0, 0.0, 9.94, 6.0, 0.0, 3.0)
    side = space("side", 10.06, 0.0, 14.0, 6.0, 0.0, 3.0)
    plan = plan_of(replace(box_room, spaces=(beam, closet, office, side)))
    verdicts = {v.space.name: v for v in plan.spaces}
    assert "lower than the robot" in verdicts["HEB 200 beam"].reason
    assert "smaller than" in verdicts["shaft"].reason
    assert verdicts["office"].used and verdicts["side"].used and plan.inside_from == "spaces"
    assert plan.occupancy.code_at([[12.0, 3.0]])[0] == Occupancy.DRIVABLE
    assert plan.occupancy.code_at([[10.0, 3.0]])[0] == Occupancy.DRIVABLE  # the doorway
    assert plan.occupancy.code_at([[10.0, 1.0]])[0] == Occupancy.OBSTACLE  # the partition, inside
    # Without the side room's IfcSpace the model does not say it is a room.
    office_only = plan_of(replace(box_room, spaces=(office,)))
    assert office_only.occupancy.code_at([[12.0, 3.0]])[0] == Occupancy.OUTSIDE
    # A room far smaller than the floor is not the storey's statement of its rooms: the floor wins.
    alone = plan_of(replace(box_room, spaces=(space("desk", 6.0, 4.0, 8.0, 5.0, 0.0, 3.0),)))
    assert alone.inside_from == "floor" and not alone.spaces[0].used
    assert "far smaller" in alone.spaces[0].reason


def test_storey_with_nothing_to_stand_on_says_why(box_room):
    walls_only = box_room.without_kinds(["floor", "ceiling"])
    with pytest.raises(ModelError, match="no rooms found") as error:
        plan_of(walls_only)
    assert "no floor surface" in str(error.value) and "covers it" in str(error.value)
    # Everything blocked: a crate filling the rooms.
    crate = box_room.with_element(Element("crate", "IfcFurnishingElement"),
                                  np.array([[-1, -1, 0.1], [15, -1, 0.1], [15, 7, 0.1], [-1, 7, 0.1]], float),
                                  np.array([[0, 1, 2], [0, 2, 3]]))
    with pytest.raises(ModelError, match=r"everything inside is blocked.*\(furnishingelement 9\d"):
        plan_of(crate)


def test_excluded_kinds_leave_the_templates_but_not_the_occupancy(box_room):
    config = load_config("test-small")
    plan = plan_of(box_room)
    positions = np.array([[5.5, 4.0], [8.0, 2.0]])
    assert plan.occupancy.code_at([[7.0, 4.5]])[0] == Occupancy.OBSTACLE  # the desk

    def templates(model):
        return PanoramaRenderer(model, cylinder_of(config), camera_height_m=0.75, config=config.map).templates(positions)

    with_desk = templates(box_room)
    without = templates(box_room.without_kinds(["Furniture"]))  # compared without case and "Ifc"
    desk_gone = templates(box_room.without_kinds(["furniture", "pillar"]))
    assert (with_desk != without).any() and (without != desk_gone).any()
    assert len(box_room.without_kinds(["IfcFurniture"]).elements) == len(box_room.elements) - 1


@pytest.mark.slow
def test_every_storey_with_rooms_of_every_shared_model(bim_dir):
    """Drivable area against IfcSpace area, for every storey with rooms of every model in shared/."""
    rows = []
    for path in sorted(bim_dir.glob("*.ifc")):
        building = read_ifc(path)
        for name, z in building.storeys:
            if not building.storey_spaces(z):
                continue
            try:
                plan = plan_of(building.storey_model(name))
            except ModelError as error:
                rows.append((path.name, name, None, None, str(error)))
                continue
            rows.append((path.name, name, plan.areas_m2["spaces"], plan.occupancy.drivable_area_m2, plan.inside_from))
    print(json.dumps(rows, indent=1))
    mapped = [r for r in rows if r[3] is not None]
    assert {(r[0], r[1]) for r in mapped} >= {
        ("duplex.ifc", "Level 1"), ("duplex.ifc", "Level 2"),
        ("AC20-FZK-Haus.ifc", "Erdgeschoss"), ("AC20-FZK-Haus.ifc", "Dachgeschoss"),
    }
    for model, storey, rooms, drivable, source in mapped:
        assert source == "spaces"
        # One connected region of the rooms, less furniture and the robot's clearance: never
        # more than the rooms, and not a sliver of them.
        assert 0.15 * rooms < drivable < rooms, (model, storey, rooms, drivable)
    # The one storey with a room that is not mapped is the duplex's roof, whose "Roof" space
    # stands on the roof slab.
    assert [(r[0], r[1]) for r in rows if r[3] is None] == [("duplex.ifc", "Roof")]


@pytest.mark.slow
def test_storey_all_builds_each_storey_with_rooms_and_says_what_it_skipped(bim_dir, tmp_path):
    run = vgm("-c", "test-small", "map", "build", "--model", str(bim_dir / "duplex.ifc"), "--storey", "all",
              "--grid", "0.8", "--out", str(tmp_path), "--no-progress", check=False)
    assert run.returncode == 0, run.stderr
    assert "storey 'T/FDN': skipped: no rooms" in run.stdout
    assert "storey 'Roof': skipped: everything inside is blocked" in run.stdout
    built = sorted(p.name for p in tmp_path.iterdir() if not p.name.startswith("."))
    assert built == ["duplex-level-1-g0.8", "duplex-level-2-g0.8"]
    db = open_map(tmp_path / "duplex-level-2-g0.8", verify=True)
    plan = db.meta["floor_plan"]
    assert plan["inside_from"] == "spaces"
    assert [s["name"] for s in plan["spaces"] if s["used"]] and all(s["outline"] for s in plan["spaces"])
    assert [s["name"] for s in db.meta["model"]["storeys"]] == ["T/FDN", "Level 1", "Level 2", "Roof"]
    info = vgm("map", "info", str(tmp_path / "duplex-level-2-g0.8"), check=False)
    assert info.returncode == 0 and "inside     from the storey's IfcSpace footprints" in info.stdout
    assert "IfcSpace   10 of 10 taken as rooms" in info.stdout
    show = vgm("map", "show", str(tmp_path / "duplex-level-2-g0.8"), "--out", str(tmp_path / "l2.png"), check=False)
    assert show.returncode == 0, show.stderr
    import matplotlib.image

    picture = matplotlib.image.imread(tmp_path / "l2.png")
    # The IfcSpace outlines are drawn in green (#2ca02c) over the plan.
    green = (np.abs(picture[..., 0] - 0x2C / 255) < 0.05) & (np.abs(picture[..., 1] - 0xA0 / 255) < 0.05)
    assert green.sum() > 500
    # A mesh has one storey.
    mesh = vgm("map", "build", "--model", str(tmp_path / "duplex-level-2-g0.8" / "model.glb"), "--storey", "all",
               check=False)
    assert mesh.returncode != 0 and "needs an IFC model" in mesh.stderr
