"""Loading building models: real IFC samples, corrupt inputs, meshes and the GLB round trip."""

from __future__ import annotations

import collections
from pathlib import Path

import numpy as np
import pytest
import trimesh

from map_builder._loaders import (
    list_storeys,
    load_ifc,
    load_mesh,
    load_model,
    save_model_glb,
)
from map_builder._model import BuildingModel, Element, ModelError, merge_parts

BIM = Path(__file__).resolve().parents[2] / "shared" / "data" / "bim"
DUPLEX = BIM / "duplex.ifc"
FZK_HAUS = BIM / "AC20-FZK-Haus.ifc"


def _require(path: Path) -> Path:
    pytest.importorskip("ifcopenshell", reason="IFC loading needs the optional ifcopenshell dependency")
    if not path.is_file():
        pytest.skip(f"sample IFC file {path} is not present (see shared/data/bim/SOURCES.md)")
    return path


def _kinds(model: BuildingModel) -> collections.Counter:
    return collections.Counter(element.kind for element in model.elements)


def _element_bounds(model: BuildingModel, kind: str) -> list[np.ndarray]:
    out = []
    for index, element in enumerate(model.elements):
        if element.kind == kind:
            vertices = model.vertices[np.unique(model.faces[model.face_element == index])]
            out.append(np.stack([vertices.min(axis=0), vertices.max(axis=0)]))
    return out


# ------------------------------------------------------------------ real IFC files


@pytest.fixture(scope="module")
def duplex_level1() -> BuildingModel:
    return load_ifc(_require(DUPLEX))


@pytest.fixture(scope="module")
def duplex_level2() -> BuildingModel:
    return load_ifc(_require(DUPLEX), storey=3.1)


@pytest.fixture(scope="module")
def fzk_haus() -> BuildingModel:
    return load_model(_require(FZK_HAUS))


@pytest.mark.slow
def test_duplex_storeys_are_listed_in_metres_lowest_first():
    storeys = list_storeys(_require(DUPLEX))
    names = [name for name, _ in storeys]
    elevations = dict(storeys)
    # The file has a foundation and a roof level besides the two floors.
    assert names == ["T/FDN", "Level 1", "Level 2", "Roof"]
    assert elevations["Level 1"] == pytest.approx(0.0, abs=1e-6)
    assert elevations["Level 2"] == pytest.approx(3.1, abs=1e-6)
    assert elevations["T/FDN"] == pytest.approx(-1.25, abs=1e-6)


@pytest.mark.slow
def test_duplex_ground_floor_has_the_visible_building_elements(duplex_level1):
    model = duplex_level1
    kinds = _kinds(model)
    assert model.storey == "Level 1"
    assert model.floor_z == pytest.approx(0.0, abs=0.05)
    for kind in ("IfcWall", "IfcDoor", "IfcWindow", "IfcSlab"):
        assert kinds[kind] > 0, f"no {kind} in {sorted(kinds)}"
    assert kinds["IfcWall"] + kinds["IfcWallStandardCase"] > 30
    for kind in ("IfcSpace", "IfcOpeningElement", "IfcAnnotation"):
        assert kinds[kind] == 0, f"{kind} volumes must not be rendered"
    # The footings (z -1.55..-1.25) lie wholly below the storey band.
    assert kinds["IfcFooting"] == 0


@pytest.mark.slow
def test_duplex_geometry_is_in_metres_with_valid_element_indices(duplex_level1):
    model = duplex_level1
    lo, hi = model.bounds
    width, depth = sorted(hi[:2] - lo[:2])
    assert 5.0 < width < 30.0 and 5.0 < depth < 30.0, model.summary()
    assert len(model.faces) > 5000
    fe = model.face_element
    assert fe.dtype == np.int32 and fe.shape == (len(model.faces),)
    assert fe.min() >= 0 and fe.max() < len(model.elements)
    # merge_parts drops elements without triangles, so every element owns some.
    assert set(np.unique(fe)) == set(range(len(model.elements)))
    guids = [element.guid for element in model.elements]
    assert all(guids) and len(set(guids)) == len(guids)
    assert model.source == str(DUPLEX) and len(model.source_sha256) == 64
    # Ground-floor doors stand on the floor.
    assert any(abs(b[0, 2]) < 0.05 for b in _element_bounds(model, "IfcDoor"))


@pytest.mark.slow
def test_storey_by_elevation_picks_level_2_and_leaves_ground_floor_doors_out(duplex_level2):
    model = duplex_level2
    assert model.storey == "Level 2"
    assert model.floor_z == pytest.approx(3.1, abs=0.05)
    doors = _element_bounds(model, "IfcDoor")
    assert doors, "Level 2 has doors"
    # Its band starts at 2.6 m, above every ground-floor door (0..2.1 m).
    assert all(b[0, 2] > 3.0 for b in doors), [b[0, 2] for b in doors]


@pytest.mark.slow
def test_unknown_storey_name_lists_the_available_ones():
    with pytest.raises(ModelError) as info:
        load_ifc(_require(DUPLEX), storey="Penthouse")
    assert "Penthouse" in str(info.value) and "Level 1" in str(info.value)
    assert "3.10" in str(info.value)


@pytest.mark.slow
def test_storey_elevation_far_from_every_storey_is_refused():
    with pytest.raises(ModelError, match="Level 2"):
        load_ifc(_require(DUPLEX), storey=12.0)


@pytest.mark.slow
def test_fzk_haus_ground_floor_has_walls_and_doors(fzk_haus):
    model = fzk_haus
    kinds = _kinds(model)
    assert model.storey == "Erdgeschoss"
    assert model.floor_z == pytest.approx(0.0, abs=0.05)
    assert kinds["IfcDoor"] >= 3
    assert sum(n for kind, n in kinds.items() if kind.startswith("IfcWall")) >= 8
    assert kinds["IfcSpace"] == 0 and kinds["IfcOpeningElement"] == 0
    lo, hi = model.bounds
    assert np.all(hi[:2] - lo[:2] > 5.0) and np.all(hi[:2] - lo[:2] < 30.0), model.summary()


@pytest.mark.slow
def test_ifc_model_survives_a_glb_round_trip(duplex_level1, tmp_path):
    target = tmp_path / "duplex.glb"
    save_model_glb(duplex_level1, target)
    back = load_mesh(target)
    assert len(back.faces) == len(duplex_level1.faces)
    assert _kinds(back) == _kinds(duplex_level1)
    # Revit names are full of colons; only the first separates the kind.
    assert sorted(e.name for e in back.elements) == sorted(e.name for e in duplex_level1.elements)
    np.testing.assert_allclose(back.bounds, duplex_level1.bounds, atol=1e-5)  # GLB is float32


# -------------------------------------------------------------- synthetic IFC file


@pytest.fixture(scope="module")
def millimetre_ifc(tmp_path_factory) -> Path:
    """An IFC4 file in millimetres: storeys at 0 and 3 m, a roof storey known only by Elevation."""
    pytest.importorskip("ifcopenshell")
    import ifcopenshell
    import ifcopenshell.api.aggregate
    import ifcopenshell.api.context
    import ifcopenshell.api.geometry
    import ifcopenshell.api.root
    import ifcopenshell.api.spatial
    import ifcopenshell.api.unit

    api = ifcopenshell.api
    ifc = ifcopenshell.file(schema="IFC4")
    project = api.root.create_entity(ifc, ifc_class="IfcProject", name="mm")
    api.unit.assign_unit(ifc, units=[api.unit.add_si_unit(ifc, unit_type="LENGTHUNIT", prefix="MILLI")])
    model_ctx = api.context.add_context(ifc, context_type="Model")
    body = api.context.add_context(
        ifc, context_type="Model", context_identifier="Body", target_view="MODEL_VIEW", parent=model_ctx
    )
    site = api.root.create_entity(ifc, ifc_class="IfcSite", name="site")
    api.aggregate.assign_object(ifc, products=[site], relating_object=project)
    building = api.root.create_entity(ifc, ifc_class="IfcBuilding", name="building")
    api.aggregate.assign_object(ifc, products=[building], relating_object=site)
    for name, z in (("Ground", 0.0), ("Upper", 3.0)):
        storey = api.root.create_entity(ifc, ifc_class="IfcBuildingStorey", name=name)
        api.aggregate.assign_object(ifc, products=[storey], relating_object=building)
        placement = np.eye(4)
        placement[2, 3] = z
        api.geometry.edit_object_placement(ifc, product=storey, matrix=placement)  # takes metres
        storey.Elevation = z * 1000.0
        for kind, length in (("IfcWall", 5.0), ("IfcSpace", 4.0)):
            product = api.root.create_entity(ifc, ifc_class=kind, name=f"{kind} {name}")
            api.geometry.edit_object_placement(ifc, product=product, matrix=placement)
            shape = api.geometry.add_wall_representation(ifc, context=body, length=length, height=2.4, thickness=0.2)
            api.geometry.assign_representation(ifc, product=product, representation=shape)
            if kind == "IfcSpace":  # spaces decompose a storey, other products are contained in it
                api.aggregate.assign_object(ifc, products=[product], relating_object=storey)
            else:
                api.spatial.assign_container(ifc, products=[product], relating_structure=storey)
    roof = api.root.create_entity(ifc, ifc_class="IfcBuildingStorey", name="Roof")
    api.aggregate.assign_object(ifc, products=[roof], relating_object=building)
    roof.ObjectPlacement = None
    roof.Elevation = 6000.0
    path = tmp_path_factory.mktemp("ifc") / "millimetres.ifc"
    ifc.write(str(path))
    assert "5000." in path.read_text(), "the fixture must really store millimetres"
    return path


def test_millimetre_ifc_comes_out_in_metres(millimetre_ifc):
    assert list_storeys(millimetre_ifc) == [("Ground", 0.0), ("Upper", 3.0), ("Roof", 6.0)]
    ground = load_model(millimetre_ifc)
    assert ground.storey == "Ground" and ground.floor_z == 0.0
    # Band -0.5..3.5 m reaches the upper wall's foot (3.0 m); spaces never count.
    assert sorted(e.name for e in ground.elements) == ["IfcWall Ground", "IfcWall Upper"]
    np.testing.assert_allclose(ground.bounds, [[0, 0, 0], [5.0, 0.2, 5.4]], atol=1e-6)


def test_upper_storey_by_name_or_numeric_string(millimetre_ifc):
    for storey in ("upper", " UPPER ", "3", 3.2):
        model = load_ifc(millimetre_ifc, storey=storey)
        assert model.storey == "Upper" and model.floor_z == pytest.approx(3.0)
        # Band 2.5..7.0 m (next storey "Roof" at 6 m) leaves the ground wall (0..2.4 m) out.
        assert [e.name for e in model.elements] == ["IfcWall Upper"]


def test_storey_without_geometry_near_it_is_an_error(millimetre_ifc):
    with pytest.raises(ModelError, match="no geometry near storey 'Roof'"):
        load_ifc(millimetre_ifc, storey="Roof")


# ------------------------------------------------------------------- corrupt input


@pytest.fixture
def corrupt_ifc(tmp_path, request) -> Path:
    path = tmp_path / "broken.ifc"
    if request.param == "truncated":
        data = _require(DUPLEX).read_bytes()
        path.write_bytes(data[: int(len(data) * 0.4)])
    elif request.param == "random":
        path.write_bytes(np.random.default_rng(7).bytes(20_000))
    elif request.param == "empty":
        path.write_bytes(b"")
    elif request.param == "wrong schema":
        data = _require(DUPLEX).read_bytes()
        path.write_bytes(data.replace(b"FILE_SCHEMA(('IFC2X3'))", b"FILE_SCHEMA(('IFC9X9'))"))
    return path


@pytest.mark.parametrize("corrupt_ifc", ["truncated", "random", "empty", "wrong schema"], indirect=True)
def test_corrupt_ifc_is_a_model_error(corrupt_ifc):
    pytest.importorskip("ifcopenshell")
    with pytest.raises(ModelError, match="cannot read IFC file") as info:
        load_model(corrupt_ifc)
    assert str(corrupt_ifc) in str(info.value)


def test_missing_path_directory_and_unknown_suffix(tmp_path):
    missing = tmp_path / "nowhere.ifc"
    with pytest.raises(ModelError, match="no such file") as info:
        load_model(missing)
    assert str(missing) in str(info.value)
    with pytest.raises(ModelError, match="not a file"):
        load_model(tmp_path)
    odd = tmp_path / "points.xyz"
    odd.write_text("0 0 0\n")
    with pytest.raises(ModelError, match=r"unsupported file type '\.xyz'") as info:
        load_model(odd)
    assert ".ifc" in str(info.value) and ".glb" in str(info.value)


def test_empty_and_garbage_meshes_are_model_errors(tmp_path):
    empty = tmp_path / "empty.obj"
    empty.write_text("")
    with pytest.raises(ModelError, match="no triangles"):
        load_model(empty)
    garbage = tmp_path / "garbage.glb"
    garbage.write_bytes(np.random.default_rng(3).bytes(4096))
    with pytest.raises(ModelError, match="cannot read mesh file"):
        load_model(garbage)


def test_bad_options_are_value_errors(tmp_path):
    mesh = tmp_path / "box.ply"
    trimesh.creation.box().export(mesh)
    with pytest.raises(ValueError, match="up must be"):
        load_mesh(mesh, up="x")
    with pytest.raises(ValueError, match="scale"):
        load_mesh(mesh, scale=0.0)


def test_storey_for_a_mesh_is_ignored_with_a_warning(tmp_path, caplog):
    mesh = tmp_path / "box.ply"
    trimesh.creation.box().export(mesh)
    with caplog.at_level("WARNING", logger="map_builder._loaders"):
        model = load_model(mesh, storey="Level 1")
    assert model.storey == "" and len(model.faces) == 12
    assert "storey='Level 1' applies to IFC files only" in caplog.text


# -------------------------------------------------------------------------- meshes


def _box(extents, centre) -> trimesh.Trimesh:
    box = trimesh.creation.box(extents=extents)
    box.apply_translation(centre)
    return box


@pytest.fixture
def two_box_scene() -> trimesh.Scene:
    scene = trimesh.Scene()
    scene.add_geometry(_box([2.0, 0.2, 2.5], [0, 0, 0]), node_name="wall:a", geom_name="wall-geom",
                       transform=trimesh.transformations.translation_matrix([1.0, 0.5, 1.25]))
    scene.add_geometry(_box([0.9, 0.05, 2.0], [3.0, 0.5, 1.0]), node_name="door:b", geom_name="door-geom")
    return scene


def test_glb_from_trimesh_is_converted_from_y_up(two_box_scene, tmp_path):
    path = tmp_path / "scene.glb"
    path.write_bytes(two_box_scene.export(file_type="glb"))
    model = load_model(path)
    assert sorted((e.kind, e.name) for e in model.elements) == [("door", "b"), ("wall", "a")]
    assert len(model.faces) == 24
    lo, hi = two_box_scene.bounds
    # (x, y, z) -> (x, -z, y): the scene's y becomes height.
    expected = np.array([[lo[0], -hi[2], lo[1]], [hi[0], -lo[2], hi[1]]])
    np.testing.assert_allclose(model.bounds, expected, atol=1e-6)
    as_is = load_mesh(path, up="z")
    np.testing.assert_allclose(as_is.bounds, two_box_scene.bounds, atol=1e-6)
    assert as_is.storey == "" and len(as_is.source_sha256) == 64


def test_save_model_glb_round_trip(two_box_scene, tmp_path):
    source = tmp_path / "scene.glb"
    source.write_bytes(two_box_scene.export(file_type="glb"))
    model = load_mesh(source, up="z")
    target = tmp_path / "saved.glb"
    target.write_bytes(b"an older map")
    save_model_glb(model, target)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["saved.glb", "scene.glb"], "a temporary file was left"
    back = load_mesh(target)
    np.testing.assert_allclose(back.bounds, model.bounds, atol=1e-6)
    assert sorted(e.kind for e in back.elements) == sorted(e.kind for e in model.elements)
    assert len(back.faces) == len(model.faces)
    # Per element, not just overall: each element keeps its own triangles.
    for kind in ("wall", "door"):
        np.testing.assert_allclose(_element_bounds(back, kind), _element_bounds(model, kind), atol=1e-6)


def test_save_model_glb_keeps_duplicate_and_hash_names(tmp_path):
    triangle = (np.array([[0, 0, 0], [1, 0, 0], [0, 0, 1.0]]), np.array([[0, 1, 2]]))
    parts = [
        (Element("a", "wall"), *triangle),
        (Element("a", "wall"), triangle[0] + 2, triangle[1]),
        (Element("room#3", "IfcWall"), triangle[0] + 4, triangle[1]),
    ]
    model = merge_parts(parts, source="test")
    path = tmp_path / "names.glb"
    save_model_glb(model, path)
    names = sorted(trimesh.load(path, force="scene").graph.nodes_geometry)
    back = load_mesh(path)
    assert len(set(names)) == 3
    assert sorted((e.kind, e.name) for e in back.elements) == [("IfcWall", "room#3"), ("wall", "a"), ("wall", "a")]


def test_millimetre_obj_and_ply_with_scale(tmp_path):
    room = _box([4000.0, 3000.0, 2500.0], [2000.0, 1500.0, 1250.0])
    ply = tmp_path / "room.ply"
    room.export(ply)
    np.testing.assert_allclose(load_mesh(ply, scale=0.001).bounds, [[0, 0, 0], [4.0, 3.0, 2.5]], atol=1e-9)

    pillar = _box([300.0, 300.0, 2500.0], [1000.0, 1000.0, 1250.0])
    lines = []
    offset = 0
    for label, mesh in (("wall:room", room), ("pillar:p1", pillar)):
        lines.append(f"o {label}")
        lines += [f"v {x} {y} {z}" for x, y, z in mesh.vertices]
        lines += [f"f {a + 1 + offset} {b + 1 + offset} {c + 1 + offset}" for a, b, c in mesh.faces]
        offset += len(mesh.vertices)
    obj = tmp_path / "room.obj"
    obj.write_text("\n".join(lines) + "\n")
    model = load_model(obj, scale=0.001)
    # Objects stay separate elements rather than one merged mesh.
    assert sorted((e.kind, e.name) for e in model.elements) == [("pillar", "p1"), ("wall", "room")]
    np.testing.assert_allclose(model.bounds, [[0, 0, 0], [4.0, 3.0, 2.5]], atol=1e-9)
    np.testing.assert_allclose(_element_bounds(model, "pillar")[0], [[0.85, 0.85, 0], [1.15, 1.15, 2.5]], atol=1e-9)


def test_floor_is_detected_on_top_of_the_floor_slab(tmp_path):
    parts = [
        _box([10, 10, 0.3], [5, 5, 0.15]),  # floor slab, top at z = 0.3
        _box([10, 10, 0.3], [5, 5, 3.15]),  # ceiling slab
        _box([0.2, 10, 2.7], [0.1, 5, 1.65]),
        _box([0.2, 10, 2.7], [9.9, 5, 1.65]),
        _box([10, 0.2, 2.7], [5, 0.1, 1.65]),
        _box([10, 0.2, 2.7], [5, 9.9, 1.65]),
        _box([1, 1, 0.8], [5, 5, 0.7]),  # a table: a smaller upward face at 1.1 m
    ]
    path = tmp_path / "room.stl"
    trimesh.util.concatenate(parts).export(path)
    model = load_model(path)
    assert model.floor_z == pytest.approx(0.3, abs=1e-6)
    assert load_mesh(path, floor_z=0.0).floor_z == 0.0
    # No upward face at all: fall back to the lowest point.
    wall = tmp_path / "wall.ply"
    trimesh.Trimesh([[0, 0, 1.0], [1, 0, 1.0], [0, 0, 3.0]], [[0, 1, 2]]).export(wall)
    assert load_mesh(wall).floor_z == pytest.approx(1.0)
