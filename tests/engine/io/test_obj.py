"""OBJ in and out with its structure: objects, groups and usemtl slots in file order, each slot's own
texture in its own UVs, and the MTL's other maps and values carried into the OBJ zip."""

from __future__ import annotations

import io
import json
import zipfile

import numpy as np
import pytest
from PIL import Image

from engine.errors import MeshError
from engine.io.mesh import load_mesh
from engine.io.obj import parse_mtl_blocks
from engine.io.scene import glb_parts
from engine.params import TextureParams
from engine.pipeline.context import JobContext
from engine.pipeline.outputs import write_outputs
from engine.pipeline.texture import texture_mesh
from tests.engine.conftest import fast
from tests.engine.meshfiles import write_two_slot_obj

FAST = fast(views=6)


@pytest.fixture
def two_slot_obj(tmp_path):
    return write_two_slot_obj(tmp_path)


def test_an_obj_loads_with_its_objects_groups_and_slots_in_file_order(two_slot_obj):
    mesh = load_mesh(two_slot_obj)
    assert [m.name for m in mesh.materials] == ["paint", "rubber"]
    assert mesh.obj.objects == ("body", "wheel") and mesh.obj.groups == ("shell", "rim")
    half = mesh.num_faces // 2
    assert (mesh.face_material[:half] == 0).all() and (mesh.face_material[half:] == 1).all()
    assert (mesh.obj.face_object[half:] == 1).all() and mesh.materials[0].image is not None
    assert "normal.png" in mesh.obj.files


def test_a_bad_obj_line_is_a_parse_error(tmp_path):
    (tmp_path / "bad.obj").write_text("v 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    with pytest.raises(MeshError) as err:
        load_mesh(tmp_path / "bad.obj")
    assert err.value.code == "parse_error" and "line 1" in str(err.value)
    (tmp_path / "far.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n")
    with pytest.raises(MeshError, match="vertex 9"):
        load_mesh(tmp_path / "far.obj")


def _zip(path):
    with zipfile.ZipFile(path) as zf:
        return {name: zf.read(name) for name in zf.namelist()}


def _reload(files, tmp_path):
    out = tmp_path / "reloaded"
    out.mkdir()
    for name, data in files.items():
        (out / name).write_bytes(data)
    return load_mesh(out / "model.obj")


@pytest.mark.slow  # about 7 s or more alone: the full tier
@pytest.mark.parametrize("uv", ["keep", "unwrap"])
def test_the_obj_zip_keeps_objects_groups_slots_and_the_mtls_other_maps(
    tiny, glctx, two_slot_obj, tmp_path, uv
):
    mesh = load_mesh(two_slot_obj)
    params = TextureParams(prompt="a toy", uv=uv, outputs=("glb", "zip", "png", "usdz"), **FAST)
    result = texture_mesh(mesh, JobContext(tiny, glctx, params))
    write_outputs(glctx, result, tmp_path / "out", mesh_name="parts.obj")
    files = _zip(tmp_path / "out" / "model.zip")
    again = _reload(files, tmp_path)
    assert again.obj.objects == mesh.obj.objects and again.obj.groups == mesh.obj.groups
    assert [m.name for m in again.materials] == ["paint", "rubber"]
    np.testing.assert_array_equal(again.face_material, mesh.face_material)
    np.testing.assert_array_equal(again.obj.face_group, mesh.obj.face_group)
    np.testing.assert_allclose(again.vertices[again.faces], mesh.vertices[mesh.faces], atol=1e-6)
    assert again.has_complete_uv
    blocks = parse_mtl_blocks(files["model.mtl"].decode())
    assert "map_Bump -bm 0.7 normal.png" in blocks["paint"] and "Ns 40" in blocks["paint"]
    assert "d 0.9" in blocks["rubber"] and "illum 2" in blocks["rubber"]
    assert files["normal.png"] == (two_slot_obj.parent / "normal.png").read_bytes()
    maps = {name: [ln.split()[-1] for ln in b if ln.startswith("map_Kd")] for name, b in blocks.items()}
    if uv == "keep":  # each slot its own texture, in its own (overlapping) 0..1 layout
        assert maps == {"paint": ["texture_paint.png"], "rubber": ["texture_rubber.png"]}
        np.testing.assert_allclose(again.uv[again.faces], mesh.uv[mesh.faces], atol=1e-6)
        assert set(result.looks[0].slots()) == {0, 1}
        assert {m["name"]: m["texture"] for m in result.metrics["materials"]} == {
            "paint": "own",
            "rubber": "own",
        }
    else:  # one atlas for all slots
        assert maps == {"paint": ["texture.png"], "rubber": ["texture.png"]}
    for textures in maps.values():
        image = Image.open(io.BytesIO(files[textures[0]]))
        assert image.size == (512, 512)
    if uv == "keep":  # model.usdz: one subset per slot, each bound to its own texture
        pxr = pytest.importorskip("pxr")
        from pxr import Usd, UsdGeom, UsdShade

        stage = Usd.Stage.Open(str(tmp_path / "out" / "model.usdz"))
        (prim,) = [p for p in stage.Traverse() if p.GetTypeName() == "Mesh"]
        subsets = UsdGeom.Subset.GetAllGeomSubsets(UsdGeom.Imageable(prim))
        assert [s.GetPrim().GetName() for s in subsets] == ["paint", "rubber"] and pxr
        counts = [len(s.GetIndicesAttr().Get()) for s in subsets]
        assert counts == [int((mesh.face_material == k).sum()) for k in (0, 1)]
        bound = [UsdShade.MaterialBindingAPI(s.GetPrim()).ComputeBoundMaterial()[0] for s in subsets]
        assert [m.GetPrim().GetName() for m in bound] == ["paint", "rubber"]
        # one name per texture in every format: the zip's maps, the GLB's images, the USDZ's files
        in_usdz = {n for n in _zip(tmp_path / "out" / "model.usdz") if n.endswith(".png")}
        doc = json.loads(glb_parts((tmp_path / "out" / "model.glb").read_bytes())[0])
        assert {i["name"] for i in doc["images"]} == in_usdz == {"texture_paint.png", "texture_rubber.png"}


CASES = {
    "v/vt": "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nvt 0 0\nvt 1 0\nvt 0 1\nf 1/1 2/2 3/3\nf 2/2 4/1 3/3\n",
    "v//vn with names": (
        "mtllib a.mtl\no first\ng one\nusemtl red\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 1\nvn 0 0 1\n"
        "f 1//1 2//1 3//1\nusemtl blue\ng two\nf 2//1 4//1 3//1\no second\no third\nusemtl red\n"
        "f 1//1 2//1 4//1\n"
    ),
    "faces before names": "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\ng later\nusemtl m\nf 3 2 1\n",
    "v/vt/vn, colours, 3-value vt": (
        "v 0 0 0 1 0 0\nv 1 0 0 0 1 0\nv 0 1 0 0 0 1\nvt 0 0 0\nvt 1 0 0\nvt 0 1 0\nvn 0 0 1\n"
        "f 1/1/1 2/2/1 3/3/1\n"
    ),
    "quads": "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 0 0 1\nf 1 2 3 4\nf 1 2 5\n",
    "relative indices": "v 0 0 0\nv 1 0 0\nv 0 1 0\nf -3 -2 -1\n",
    "mixed forms": "v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/1 2/1 3/1\nf 1 2 3\n",
    "tabs": "v\t0 0 0\nv 1 0 0\nv 0 1 0\nf\t1 2 3\n",
}


def _same(a, b) -> bool:
    arrays = ("positions", "texcoords", "corners", "face_object", "face_group", "face_slot")
    names = ("objects", "groups", "slots", "mtllibs")
    return all(np.array_equal(getattr(a, k), getattr(b, k)) for k in arrays) and all(
        getattr(a, k) == getattr(b, k) for k in names
    )


@pytest.mark.parametrize("case", sorted(CASES))
def test_the_fast_obj_reader_matches_the_reference_reader(case):
    from engine.io.obj import parse_obj, parse_obj_plain

    fast, plain = parse_obj(CASES[case]), parse_obj_plain(CASES[case])
    assert _same(fast, plain) and len(plain.corners) > 0


def test_the_fast_obj_reader_matches_the_reference_on_the_shared_meshes(shared_meshes):
    from engine.io.obj import parse_obj, parse_obj_plain

    for path in sorted(shared_meshes.rglob("*.obj")):
        text = path.read_text(errors="replace")
        assert _same(parse_obj(text), parse_obj_plain(text)), path.name


def _count_by_lines(data: bytes) -> int:
    """As the reader sees them: the decoded text's splitlines(), each line stripped."""
    text = data.decode("utf-8", errors="replace")
    return sum(1 for line in text.splitlines() if line.strip()[:2] in ("f ", "f\t"))


@pytest.mark.parametrize("block", [1, 2, 3, 7, 64, 1 << 20])
def test_face_statements_are_counted_in_the_bytes_as_a_line_reader_counts_them(tmp_path, block):
    from engine.io.obj import count_face_statements

    data = (
        b"f 1 2 3\nv 0 0 0\r\nf 1 2 3 4\r\n  f 1 2 3\n\tf\t1 2 3\n# f 1 2 3\nusemtl f \nfoo\nvf 1\n"
        + b"f 3 2 1\n" * 50
        + b"f 1 2 3\rf 1 2 3\rv 1 1 1\r"  # old Mac line ends
        + b"f 1 2 3\x0cf 1 2 3\x0bf 1 2 3\x1cf 1 2 3\n"
        + "f 1 2 3\u2028f 1 2 3\x85f 1 2 3\u2029\u00a0f 1 2 3\n".encode()
        + b"g x\nf 1 2 3"  # the last line without its newline
    )
    path = tmp_path / "m.obj"
    path.write_bytes(data)
    assert count_face_statements(path, block=block) == _count_by_lines(data) == 65


def test_an_obj_over_the_face_limit_is_refused_before_it_is_parsed(tmp_path, monkeypatch):
    import engine.io.obj as obj
    from engine.meshdata import MeshLimits

    path = tmp_path / "flood.obj"
    path.write_bytes(b"v 0 0 0\nv 1 0 0\nv 0 1 0\n" + b"f 1 2 3\n" * 2_000)
    monkeypatch.setattr(obj, "parse_obj", lambda text: pytest.fail("parsed before the face count"))
    with pytest.raises(MeshError) as exc:
        load_mesh(path, limits=MeshLimits(max_faces=1_000))
    assert exc.value.code == "too_many_faces" and "1000" in exc.value.message


def test_a_line_without_an_end_costs_one_pass(tmp_path):
    import time

    from engine.io.obj import count_face_statements

    path = tmp_path / "long.obj"
    path.write_bytes(b"f 1 2 3\n" + b"x" * (16 << 20) + b"\nf 1 2 3\n")
    start = time.perf_counter()
    assert count_face_statements(path) == 2
    assert time.perf_counter() - start < 5  # not quadratic in the line: 16 blocks of one line


def test_a_backslash_continues_an_obj_line(tmp_path):
    path = tmp_path / "cont.obj"
    path.write_bytes(b"v 0 0 \\\n 0\nv 1 0 0\nv 0 1 0\r\nv 1 1 0\nf 1 2 \\\r\n3\nf 2 4 3\n")
    mesh = load_mesh(path)
    assert mesh.num_faces == 2 and len(mesh.vertices) == 4


def test_slots_naming_one_map_kd_decode_it_once(tmp_path, monkeypatch):
    import engine.meshdata as md
    from engine.meshdata import MeshLimits

    calls = []
    real = md.as_rgba
    monkeypatch.setattr(md, "as_rgba", lambda im: calls.append(type(im).__name__) or real(im))
    rng = np.random.default_rng(0)
    Image.fromarray(rng.integers(0, 255, (64, 64, 3), dtype=np.uint8)).save(tmp_path / "tex.png")
    mtl = "".join(f"newmtl m{i}\nKd 1 1 1\nmap_Kd tex.png\n" for i in range(24))
    (tmp_path / "m.mtl").write_text(mtl)
    lines = ["mtllib m.mtl", "v 0 0 0", "v 1 0 0", "v 0 1 0", "vt 0 0", "vt 1 0", "vt 0 1"]
    lines += [f"usemtl m{i}\nf 1/1 2/2 3/3" for i in range(24)]
    (tmp_path / "m.obj").write_text("\n".join(lines) + "\n")
    mesh = load_mesh(tmp_path / "m.obj", limits=MeshLimits(max_total_image_pixels=64 * 64))
    assert sum(m.image is not None for m in mesh.materials) == 24
    assert sum(name != "ndarray" for name in calls) == 1  # one decode, and 24 slots within one image's cap


def test_faces_naming_texture_vertices_the_file_lacks_read_without_uvs(tiny, glctx, tmp_path):
    """A tolerant reader: no vt lines at all, yet f 1/1/1 ... -> the geometry without UVs, and a note
    in the manifest; an index past vt lines that do exist stays a parse_error."""
    path = tmp_path / "novt.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nvn 0 0 1\nf 1/1/1 2/2/1 3/3/1\n")
    mesh = load_mesh(path)
    assert mesh.num_faces == 1 and mesh.uv is None
    assert "no vt lines" in mesh.obj.notes[0]
    bad = tmp_path / "badvt.obj"
    bad.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/1 2/2 3/3\n")
    with pytest.raises(MeshError) as exc:
        load_mesh(bad)
    assert exc.value.code == "parse_error"
    params = TextureParams(prompt="x", steps=1, resolution=64, texture_size=512, views=2, invert_steps=1)
    result = texture_mesh(mesh, JobContext(tiny, glctx, params))
    out = write_outputs(glctx, result, tmp_path / "out", mesh_name="novt")
    assert out["input_notes"] == list(mesh.obj.notes)
