"""Loading, flattening and validating meshes: every format, bundles, limits, unsafe paths."""

from __future__ import annotations

import io
import zipfile

import numpy as np
import pytest
import trimesh
from PIL import Image

from engine.errors import MeshError, UnsafePathError
from engine.io.mesh import load_mesh, sniff_format
from engine.io.samples import torus
from engine.meshdata import Mesh, MeshLimits
from tests.engine.meshfiles import glb_with, write_format, write_obj_bundle, zip_folder


@pytest.fixture(scope="module")
def small_torus() -> Mesh:
    return torus(segments=16, rings=8, texture_size=64)


def test_obj_with_mtl_and_texture_keeps_geometry_uv_and_pixels(tmp_path, small_torus):
    path = write_obj_bundle(small_torus, tmp_path / "obj")
    mesh = load_mesh(path)
    assert mesh.source_format == "obj"
    assert mesh.num_faces == small_torus.num_faces
    # vertex order and coordinates are the file's own
    np.testing.assert_allclose(mesh.vertices, small_torus.vertices, atol=1e-6)
    np.testing.assert_array_equal(mesh.faces, small_torus.faces)
    np.testing.assert_allclose(mesh.uv, small_torus.uv, atol=1e-6)
    assert mesh.textured
    np.testing.assert_array_equal(mesh.materials[0].image, small_torus.materials[0].image)


def test_zip_bundle_loads_the_obj_inside(tmp_path, small_torus):
    folder = tmp_path / "bundle"
    write_obj_bundle(small_torus, folder / "sub", texture_name="textures_skin.png")
    bundle = zip_folder(folder, tmp_path / "bundle.zip")
    mesh = load_mesh(bundle)
    assert mesh.num_faces == small_torus.num_faces and mesh.textured


@pytest.mark.parametrize("suffix", ["glb", "ply", "stl", "off"])
def test_other_formats_load_with_the_same_surface(tmp_path, small_torus, suffix):
    path = write_format(small_torus, tmp_path / f"m.{suffix}")
    mesh = load_mesh(path)
    assert mesh.num_faces == small_torus.num_faces
    np.testing.assert_allclose(mesh.face_areas().sum(), small_torus.face_areas().sum(), rtol=1e-5)
    if suffix == "glb":
        assert mesh.textured and mesh.has_complete_uv


def test_gltf_json_with_external_buffer(tmp_path, small_torus):
    from tests.engine.meshfiles import trimesh_of

    files = trimesh_of(small_torus).export(file_type="gltf")
    for name, data in files.items():
        (tmp_path / name).write_bytes(data)
    mesh = load_mesh(tmp_path / "model.gltf")
    assert mesh.num_faces == small_torus.num_faces and mesh.textured


def test_a_lone_uploaded_file_reads_nothing_beside_it(tmp_path, small_torus):
    """An upload's folder is not its own: a lone .gltf naming a file there (a secret, another
    upload) must not read it, nor say anything about it; a bundle's members still name one another."""
    from tests.engine.meshfiles import trimesh_of

    files = trimesh_of(small_torus).export(file_type="gltf")
    for name, data in files.items():
        (tmp_path / name).write_bytes(data)
    (tmp_path / "secret.bin").write_bytes(b"s3cr3t-key-0123456789abc")
    upload = MeshLimits(side_files=False)
    with pytest.raises(MeshError) as info:  # its own buffer beside it: not in the upload either
        load_mesh(tmp_path / "model.gltf", limits=upload)
    assert info.value.code == "parse_error" and "not in the upload" in str(info.value)
    import json

    doc = json.loads(files["model.gltf"])
    doc["buffers"][0]["uri"] = "secret.bin"
    (tmp_path / "probe.gltf").write_text(json.dumps(doc))
    with pytest.raises(MeshError) as info:
        load_mesh(tmp_path / "probe.gltf", limits=upload)
    assert "24" not in str(info.value) and "holds" not in str(info.value)  # nothing of its size
    # an OBJ's mtllib beside it is not read either: the default material, no error
    (tmp_path / "m.obj").write_text("mtllib secret.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nusemtl x\nf 1 2 3\n")
    (tmp_path / "secret.mtl").write_text("newmtl x\nKd 0.1 0.9 0.1\n")
    assert load_mesh(tmp_path / "m.obj", limits=upload).materials[0].base_color[1] != pytest.approx(
        0.9, abs=0.01
    )
    assert load_mesh(tmp_path / "m.obj").materials[0].base_color[1] == pytest.approx(0.9, abs=0.01)
    # the same .gltf with its buffer in a bundle: read
    bundle = tmp_path / "b.zip"
    with zipfile.ZipFile(bundle, "w") as zf:
        for name, data in files.items():
            zf.writestr(name, data)
    assert load_mesh(bundle, limits=upload).num_faces == small_torus.num_faces


def test_scene_is_flattened_with_node_transforms_and_instances(tmp_path):
    wheel = trimesh.creation.cylinder(radius=0.3, height=0.1, sections=12)
    body = trimesh.creation.box((2.0, 0.5, 1.0))
    scene = trimesh.Scene()
    scene.add_geometry(body, geom_name="body")
    for i, x in enumerate((-0.8, 0.8)):
        transform = trimesh.transformations.translation_matrix((x, -0.3, 0.5))
        scene.add_geometry(wheel, geom_name="wheel", node_name=f"wheel_{i}", transform=transform)
    path = tmp_path / "car.glb"
    path.write_bytes(scene.export(file_type="glb"))
    mesh = load_mesh(path)
    assert mesh.num_faces == len(body.faces) + 2 * len(wheel.faces)  # the reused wheel appears twice
    xs = mesh.vertices[:, 0]
    assert xs.min() == pytest.approx(-1.1, abs=1e-5) and xs.max() == pytest.approx(1.1, abs=1e-5)
    # the cylinder axis is z: wheels reach z = 0.5 + 0.05 and y = -0.3 - 0.3
    assert mesh.vertices[:, 2].max() == pytest.approx(0.55, abs=1e-5)
    assert mesh.vertices[:, 1].min() == pytest.approx(-0.6, abs=1e-5)


def test_normalized_copy_is_centered_with_unit_radius(small_torus):
    shifted = Mesh(
        small_torus.vertices * 7.0 + [10.0, -3.0, 2.0],
        small_torus.faces,
        small_torus.uv,
        small_torus.face_material,
        small_torus.materials,
    )
    v = shifted.normalized_vertices()
    np.testing.assert_allclose(0.5 * (v.min(0) + v.max(0)), 0.0, atol=1e-6)
    assert np.linalg.norm(v, axis=1).max() == pytest.approx(1.0, abs=1e-6)


def _obj(text: str, tmp_path, name="m.obj"):
    path = tmp_path / name
    path.write_text(text)
    return path


TRI = "v 0 0 0\nv 1 0 0\nv 0 1 0\n"


@pytest.mark.parametrize(
    ("content", "code"),
    [
        (b"", "no_faces"),
        (b"\x00\x01\x02 definitely not a mesh" * 10, "unknown_format"),
        (
            b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
            b"end_header\n0 0 0\n1 1 1\n",
            "no_faces",
        ),
        ((TRI.replace("v 1 0 0", "v nan 0 0") + "f 1 2 3\n").encode(), "non_finite"),
        (b"v 0 0 0\nv 1 1 1\nv 2 2 2\nf 1 2 3\n", "zero_area"),
        (b"glTF\x02\x00\x00\x00\xff\xff\x00\x00truncated", "parse_error"),
        (b"PK\x03\x04 not really a zip", "parse_error"),
    ],
)
def test_invalid_files_get_stable_codes(tmp_path, content, code):
    path = tmp_path / "upload.bin"
    path.write_bytes(content)
    with pytest.raises(MeshError) as err:
        load_mesh(path)
    assert err.value.code == code, err.value.message


def test_face_and_size_limits(tmp_path, small_torus):
    path = write_format(small_torus, tmp_path / "m.ply")
    with pytest.raises(MeshError) as err:
        load_mesh(path, limits=MeshLimits(max_faces=small_torus.num_faces - 1))
    assert err.value.code == "too_many_faces"
    with pytest.raises(MeshError) as err:
        load_mesh(path, limits=MeshLimits(max_bytes=100))
    assert err.value.code == "file_too_large"


def test_degenerate_faces_are_kept_but_flagged(tmp_path):
    path = _obj(TRI + "v 2 2 0\nf 1 2 3\nf 1 1 2\nf 2 3 3\n", tmp_path)
    mesh = load_mesh(path)
    assert mesh.num_faces == 3
    np.testing.assert_array_equal(mesh.valid_faces(), [True, False, False])


@pytest.mark.parametrize(
    "mtl_line",
    ["map_Kd ../../etc/passwd", "map_Kd /etc/passwd", "map_Kd ..\\..\\secret.png"],
)
def test_texture_paths_outside_the_bundle_are_refused(tmp_path, mtl_line):
    folder = tmp_path / "upload"
    folder.mkdir()
    secret = tmp_path / "secret.png"
    Image.new("RGB", (4, 4), (255, 0, 0)).save(secret)
    (folder / "m.mtl").write_text(f"newmtl a\n{mtl_line}\n")
    (folder / "m.obj").write_text(
        "mtllib m.mtl\n" + TRI + "vt 0 0\nvt 1 0\nvt 0 1\nusemtl a\nf 1/1 2/2 3/3\n"
    )
    with pytest.raises(UnsafePathError) as err:
        load_mesh(folder / "m.obj")
    assert err.value.code == "unsafe_path"


def test_mtllib_outside_the_bundle_is_refused(tmp_path):
    (tmp_path / "evil.mtl").write_text("newmtl a\nKd 1 0 0\n")
    folder = tmp_path / "upload"
    folder.mkdir()
    (folder / "m.obj").write_text("mtllib ../evil.mtl\n" + TRI + "usemtl a\nf 1 2 3\n")
    with pytest.raises(UnsafePathError):
        load_mesh(folder / "m.obj")


def test_gltf_uri_outside_the_bundle_is_refused(tmp_path, small_torus):
    import json

    from tests.engine.meshfiles import trimesh_of

    files = trimesh_of(small_torus).export(file_type="gltf")
    doc = json.loads(files["model.gltf"])
    doc["buffers"][0]["uri"] = "../../outside.bin"
    folder = tmp_path / "g"
    folder.mkdir()
    (folder / "model.gltf").write_text(json.dumps(doc))
    with pytest.raises(UnsafePathError):
        load_mesh(folder / "model.gltf")


@pytest.mark.parametrize("member", ["../evil.obj", "/abs/evil.obj", "a/../../evil.obj"])
def test_zip_members_leaving_the_bundle_are_refused(tmp_path, member):
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.writestr(member, TRI + "f 1 2 3\n")
    path = tmp_path / "b.zip"
    path.write_bytes(buf.getvalue())
    with pytest.raises(UnsafePathError):
        load_mesh(path)
    assert not (tmp_path / "evil.obj").exists()


def test_zip_with_two_meshes_or_none(tmp_path):
    for names, code in ((["a.obj", "b.obj"], "ambiguous_bundle"), (["readme.txt"], "no_mesh")):
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w") as zf:
            for name in names:
                zf.writestr(name, TRI + "f 1 2 3\n")
        path = tmp_path / f"{code}.zip"
        path.write_bytes(buf.getvalue())
        with pytest.raises(MeshError) as err:
            load_mesh(path)
        assert err.value.code == code


def test_sniffing_trusts_content_over_extension(tmp_path, small_torus):
    path = write_format(small_torus, tmp_path / "m.glb")
    renamed = path.rename(tmp_path / "m.obj")
    assert load_mesh(renamed).source_format == "glb"
    assert sniff_format(b"OFF\n3 1 0\n", 10) == "off"
    assert sniff_format(b"solid x\n facet normal 0 0 1\n", 30) == "stl"


@pytest.mark.slow
def test_shared_meshes_load(shared_meshes):
    expect = {
        "spot/spot_triangulated.obj": (5856, True, False),
        "blub/blub_triangulated.obj": (14208, True, False),
        "face/face.obj": (39380, True, True),
        "sneaker/sneaker.glb": (21927, True, True),
        "milk_truck/CesiumMilkTruck.glb": (3624, False, True),
        "teapot/teapot.obj": (6320, False, False),
    }
    for rel, (faces, complete_uv, textured) in expect.items():
        mesh = load_mesh(shared_meshes / rel)
        assert mesh.num_faces == faces, rel
        assert mesh.has_complete_uv == complete_uv, rel
        assert mesh.textured == textured, rel


def test_obj_corners_get_the_uv_their_face_names(tmp_path):
    # vt indices differ from v indices: every face corner must keep its own texture coordinate
    text = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\n"
    text += "vt 0.9 0.9\nvt 0.1 0.9\nvt 0.1 0.1\nvt 0.9 0.1\nvt 0.5 0.5\n"
    text += "f 1/3 2/4 3/1\nf 1/5 3/1 4/2\n"
    mesh = load_mesh(_obj(text, tmp_path))
    corner_uv = mesh.uv[mesh.faces]
    np.testing.assert_allclose(corner_uv[0], [[0.1, 0.1], [0.9, 0.1], [0.9, 0.9]])
    np.testing.assert_allclose(corner_uv[1], [[0.5, 0.5], [0.9, 0.9], [0.1, 0.9]])
    np.testing.assert_allclose(mesh.vertices[mesh.faces[1]], [[0, 0, 0], [1, 1, 0], [0, 1, 0]])


@pytest.mark.slow
def test_shared_obj_uvs_do_not_overlap(glctx, shared_meshes):
    from engine.geometry.uv import uv_quality

    for rel in ("spot/spot_triangulated.obj", "blub/blub_triangulated.obj"):
        mesh = load_mesh(shared_meshes / rel)
        _, overlap = uv_quality(glctx, mesh.uv, mesh.faces)
        assert overlap < 0.01, rel


@pytest.mark.parametrize(
    "extension", ["KHR_draco_mesh_compression", "EXT_meshopt_compression", "KHR_mesh_quantization"]
)
def test_a_required_extension_the_loader_cannot_read_is_refused_by_name(tmp_path, small_torus, extension):
    path = tmp_path / "compressed.glb"
    doc = {"extensionsUsed": [extension], "extensionsRequired": [extension]}
    path.write_bytes(glb_with(doc, small_torus))
    with pytest.raises(MeshError) as err:
        load_mesh(path)
    assert err.value.code == "unsupported_extension" and extension in err.value.message


def test_required_material_extensions_and_used_unknown_ones_still_load(tmp_path, small_torus):
    path = tmp_path / "unlit.glb"
    ext = {"extensionsUsed": ["KHR_materials_unlit", "VENDOR_x"]}
    ext["extensionsRequired"] = ["KHR_materials_unlit"]
    path.write_bytes(glb_with(ext, small_torus))
    assert load_mesh(path).num_faces == small_torus.num_faces


def test_a_zip_that_declares_more_than_the_limit_is_refused_before_inflating(tmp_path, monkeypatch):
    import zipfile

    from engine.errors import MeshError
    from engine.meshdata import MeshLimits

    path = tmp_path / "bomb.zip"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("a.obj", b"v 0 0 0\n" * 200_000)  # 1.6 MB that deflates to a few KB
    assert path.stat().st_size < 64_000
    monkeypatch.setattr(zipfile.ZipFile, "open", lambda *a, **k: pytest.fail("a member was inflated"))
    with pytest.raises(MeshError) as exc:
        load_mesh(path, limits=MeshLimits(max_bytes=1_000_000))  # a bundle unpacks to the upload limit
    assert exc.value.code == "file_too_large" and "declares" in exc.value.message


@pytest.mark.parametrize(
    "content",
    [
        b"",
        b"  \n\t\n",
        b"# exported by a tool\no empty\ng nothing\n",  # an OBJ with no geometry
        b"solid empty\nendsolid empty\n",  # an ASCII STL with no facets
        b"\x00" * 80 + (0).to_bytes(4, "little"),  # a binary STL of 0 triangles
        b"ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\n"
        b"end_header\n",
    ],
)
def test_every_empty_or_faceless_file_gets_the_same_code(tmp_path, content):
    path = tmp_path / "upload.bin"
    path.write_bytes(content)
    with pytest.raises(MeshError) as err:
        load_mesh(path)
    assert err.value.code == "no_faces", err.value.message


def test_a_gltf_is_sniffed_whatever_its_key_order_and_spacing():
    from engine.io.mesh import sniff_format

    late_asset = b'{\n  "accessors" : [' + b" " * 5000 + b'],\n  "asset" : {"version": "2.0"}}'
    assert sniff_format(late_asset[:4096], len(late_asset)) == "gltf"
    assert sniff_format(b'{"scenes":[],"asset":{"version":"2.0"}}', 40) == "gltf"
    assert sniff_format(b'{"name": "not a gltf"}', 22) is None


def test_a_ply_texture_file_is_held_to_the_pixel_cap_before_it_is_decoded(tmp_path):
    ply = (
        "ply\nformat ascii 1.0\ncomment TextureFile tex.png\nelement vertex 3\nproperty float x\n"
        "property float y\nproperty float z\nproperty float texture_u\nproperty float texture_v\n"
        "element face 1\nproperty list uchar int vertex_indices\nend_header\n"
        "0 0 0 0 0\n1 0 0 1 0\n0 1 0 0 1\n3 0 1 2\n"
    )
    png = io.BytesIO()
    Image.new("RGB", (40, 40), (200, 10, 10)).save(png, format="PNG")
    bundle = tmp_path / "p.zip"
    with zipfile.ZipFile(bundle, "w") as zf:
        zf.writestr("m.ply", ply)
        zf.writestr("tex.png", png.getvalue())
    with pytest.raises(MeshError) as info:
        load_mesh(bundle, limits=MeshLimits(max_image_pixels=1000))
    assert info.value.code == "image_too_large" and "40 x 40" in str(info.value)
    assert load_mesh(bundle, limits=MeshLimits(max_image_pixels=1000, textures=False)).num_faces == 1
    assert load_mesh(bundle).num_faces == 1


def test_a_file_with_more_materials_than_the_cap_is_refused_before_the_bake(tmp_path):
    from tests.engine.scenes import write_scene_glb

    lines = ["v 0 0 0", "v 1 0 0", "v 0 1 0"] + [f"usemtl m{i}\nf 1 2 3" for i in range(300)]
    obj = tmp_path / "many.obj"
    obj.write_text("\n".join(lines) + "\n")
    with pytest.raises(MeshError) as info:
        load_mesh(obj, limits=MeshLimits())
    assert info.value.code == "too_many_materials" and "300" in str(info.value)
    assert load_mesh(obj, limits=MeshLimits(max_materials=300)).num_faces == 300
    scene = write_scene_glb(tmp_path / "scene.glb")  # two materials
    with pytest.raises(MeshError) as info:
        load_mesh(scene, limits=MeshLimits(max_materials=1))
    assert info.value.code == "too_many_materials"


def test_a_surface_of_stacked_faces_is_refused_at_load(tmp_path):
    from engine.io.mesh import surface_layers

    lines = ["v 0 0 0", "v 1 0 0", "v 0 1 0"] + ["f 1 2 3"] * 5000
    path = tmp_path / "stack.obj"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(MeshError) as info:
        load_mesh(path)
    assert info.value.code == "too_much_overdraw"
    sphere = trimesh.creation.icosphere(subdivisions=3)
    path = tmp_path / "sphere.stl"
    path.write_bytes(sphere.export(file_type="stl"))
    assert surface_layers(load_mesh(path)) == pytest.approx(1.0, abs=0.02)  # a sphere: once


def test_arrays_inside_a_gltfs_entries_are_counted_before_the_document_is_built(tmp_path):
    from service.testing.hostile_corpus import glb_of, triangle_doc

    doc, blob = triangle_doc(animations=[{"channels": [{"sampler": 0}] * 20_000, "samplers": []}])
    path = tmp_path / "anim.glb"
    path.write_bytes(glb_of(doc, blob))
    with pytest.raises(MeshError) as info:
        load_mesh(path)
    assert info.value.code == "too_many_parts" and "channels" in str(info.value)
