"""Several looks in one job: the geometry once, Alg. 1's coupling of the looks, every output format
with every look (glTF KHR_materials_variants, a USD variant set, one MTL and one PNG per look), and
``materials``, which textures only the parts asked for and keeps the others as they went in."""

from __future__ import annotations

import dataclasses
import io
import json
import zipfile

import numpy as np
import pytest
import torch
from PIL import Image

from engine.backends.oracle import OracleBackend, OracleOptions
from engine.errors import MaterialSelectionError, ParamError
from engine.io.mesh import load_mesh
from engine.io.png import texture_image
from engine.io.samples import torus
from engine.io.scene import glb_parts
from engine.meshdata import Material
from engine.params import TextureParams
from engine.pipeline.context import JobContext
from engine.pipeline.outputs import write_outputs
from engine.pipeline.texture import texture_mesh
from tests.engine.conftest import fast
from tests.engine.gltf import validate_glb
from tests.engine.meshfiles import write_two_slot_obj
from tests.engine.scenes import write_scene_glb

FAST = fast()
LOOKS = [
    {"name": "wood", "prompt": "a wooden ring", "seed": 3},
    {"name": "metal", "prompt": "a brushed metal ring", "seed": 4},
    {"name": "jade", "prompt": "a jade ring"},
]


@pytest.fixture(scope="module")
def ring():
    return torus(segments=32, rings=16, texture_size=64)


def _doc(path):
    json_chunk, blob = glb_parts(path.read_bytes())
    return json.loads(json_chunk), blob


def _image_bytes(doc: dict, blob: bytes, texture: int) -> bytes:
    view = doc["bufferViews"][doc["images"][doc["textures"][texture]["source"]]["bufferView"]]
    start = view.get("byteOffset", 0)
    return blob[start : start + view["byteLength"]]


def _resolved(doc: dict, blob: bytes, value, key: str = ""):
    """``value`` (a material's JSON) with every texture info's index replaced by its image's bytes."""
    if isinstance(value, dict):
        if key.endswith("Texture") and "index" in value:
            return {**value, "index": _image_bytes(doc, blob, value["index"])}
        return {k: _resolved(doc, blob, v, k) for k, v in value.items()}
    return value


def _accessor_data(doc: dict, blob: bytes, accessor: int) -> bytes:
    from pygltflib import GLTF2

    from engine.io.scene import read_accessor

    return read_accessor(GLTF2.from_json(json.dumps(doc)), blob, accessor, raw=True).tobytes()


def _pixels(png: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))


def _variant_materials(doc: dict) -> list[dict[int, int]]:
    """Per variant, {(mesh, primitive) index: material} from the primitives' mappings."""
    names = [v["name"] for v in doc["extensions"]["KHR_materials_variants"]["variants"]]
    out: list[dict] = [{} for _ in names]
    for m, mesh in enumerate(doc["meshes"]):
        for p, prim in enumerate(mesh["primitives"]):
            for mapping in (
                (prim.get("extensions") or {}).get("KHR_materials_variants", {}).get("mappings", [])
            ):
                for v in mapping["variants"]:
                    out[v][(m, p)] = mapping["material"]
    return out


@pytest.mark.slow  # >= 10 s: the full tier
def test_independent_looks_are_their_own_jobs_bit_for_bit(glctx, tiny, ring):
    params = TextureParams(prompt="a glazed ring", seed=5, variants=LOOKS[:2], **FAST)
    assert [look.name for look in params.look_specs()] == ["default", "wood", "metal"]
    result = texture_mesh(ring, JobContext(tiny, glctx, params))
    assert [v.name for v in result.looks] == ["default", "wood", "metal"]
    for look in result.looks:
        alone = TextureParams(prompt=look.prompt, seed=look.seed, **FAST)
        single = texture_mesh(ring, JobContext(tiny, glctx, alone))
        assert torch.equal(look.texture(), single.texture), look.name
        assert torch.equal(look.views, single.views), look.name
    # the first look is the result's own texture; the looks differ from one another
    assert torch.equal(result.texture, result.looks[0].texture())
    assert not torch.equal(result.looks[1].texture(), result.looks[2].texture())
    # the geometry stages ran once: their timings are one run's, and metrics list every look
    entries = result.metrics["variants"]
    assert [e["name"] for e in entries] == ["default", "wood", "metal"]
    assert all(0.0 < e["coverage"] <= 1.0 for e in entries)


@pytest.mark.slow  # >= 10 s: the full tier
def test_every_format_holds_every_look(glctx, tiny, ring, tmp_path):
    params = TextureParams(variants=LOOKS, outputs=("glb", "zip", "png", "usdz"), **FAST)
    result = texture_mesh(ring, JobContext(tiny, glctx, params))
    manifest = write_outputs(glctx, result, tmp_path, mesh_name="ring")
    names = [look["name"] for look in LOOKS]
    assert [f"texture_{n}.png" for n in names] == [
        a for a in manifest["artifacts"] if a.startswith("texture_")
    ]
    # glb: the variants in order, each primitive mapped to its own material and image per variant
    validate_glb(tmp_path / "model.glb")
    doc, blob = _doc(tmp_path / "model.glb")
    assert [v["name"] for v in doc["extensions"]["KHR_materials_variants"]["variants"]] == names
    assert "KHR_materials_variants" in doc["extensionsUsed"]
    per_variant = _variant_materials(doc)
    prims = {(m, p) for m, mesh in enumerate(doc["meshes"]) for p in range(len(mesh["primitives"]))}
    images = []
    for mapping in per_variant:
        assert set(mapping) == prims
        material = doc["materials"][mapping[(0, 0)]]
        images.append(_image_bytes(doc, blob, material["pbrMetallicRoughness"]["baseColorTexture"]["index"]))
    assert per_variant[0][(0, 0)] == doc["meshes"][0]["primitives"][0]["material"]  # the default look
    assert len(set(images)) == len(names)
    assert len(doc["accessors"]) == 3  # positions, uvs, indices: the geometry once
    for name, png in zip(names, images, strict=True):  # the png of each look is its glb image
        assert np.array_equal(_pixels((tmp_path / f"texture_{name}.png").read_bytes()), _pixels(png))
    # zip: one MTL per look, each naming its own PNG
    with zipfile.ZipFile(tmp_path / "model.zip") as zf:
        files = set(zf.namelist())
        for name in names:
            mtl = zf.read(f"model_{name}.mtl").decode()
            assert f"map_Kd texture_{name}.png" in mtl and f"texture_{name}.png" in files
    # usdz: a variant set on the root switches the bindings, and USD's validators pass
    pxr = pytest.importorskip("pxr")
    from pxr import Usd, UsdShade, UsdValidation

    assert pxr
    stage = Usd.Stage.Open(str(tmp_path / "model.usdz"))
    registry = UsdValidation.ValidationRegistry()
    errors = UsdValidation.ValidationContext(registry.GetOrLoadAllValidators()).Validate(stage)
    assert [e.GetMessage() for e in errors] == []
    vset = stage.GetDefaultPrim().GetVariantSets().GetVariantSet("texture")
    assert sorted(vset.GetVariantNames()) == sorted(names) and vset.GetVariantSelection() == names[0]
    mesh_prim = next(p for p in stage.Traverse() if p.GetTypeName() == "Mesh")
    files = []
    for name in names:
        vset.SetVariantSelection(name)
        material, _ = UsdShade.MaterialBindingAPI(mesh_prim).ComputeBoundMaterial()
        shader = stage.GetPrimAtPath(material.GetPath().AppendChild("baseColor"))
        files.append(shader.GetAttribute("inputs:file").Get().path)
    assert len(set(files)) == len(names)


@pytest.mark.slow  # >= 10 s: the full tier
def test_a_scene_with_variants_maps_each_primitive_and_keeps_the_rest(glctx, tiny, tmp_path):
    path = write_scene_glb(tmp_path / "scene.glb")
    params = TextureParams(prompt="a red toy", variants=LOOKS[:1], outputs=("glb", "usdz"), **FAST)
    result = texture_mesh(load_mesh(path), JobContext(tiny, glctx, params))
    write_outputs(glctx, result, tmp_path / "out", mesh_name="scene.glb")
    validate_glb(tmp_path / "out" / "model.glb", input=path)
    doc, blob = _doc(tmp_path / "out" / "model.glb")
    source_doc, source_blob = _doc(path)
    # every primitive's geometry is the input's, and nothing the input had is left unused (validated)
    for mesh, source_mesh in zip(doc["meshes"], source_doc["meshes"], strict=True):
        for prim, source_prim in zip(mesh["primitives"], source_mesh["primitives"], strict=True):
            assert prim["attributes"].keys() == source_prim["attributes"].keys()
            for name, accessor in prim["attributes"].items():
                before = _accessor_data(source_doc, source_blob, source_prim["attributes"][name])
                assert _accessor_data(doc, blob, accessor) == before
    per_variant = _variant_materials(doc)
    for (m, p), default in per_variant[0].items():
        prim = doc["meshes"][m]["primitives"][p]
        assert default == prim["material"]
        other = doc["materials"][per_variant[1][(m, p)]]
        # the copy differs from the default only in its name and base colour image
        base = dict(doc["materials"][default])
        assert {k: v for k, v in other.items() if k not in ("name", "pbrMetallicRoughness")} == {
            k: v for k, v in base.items() if k not in ("name", "pbrMetallicRoughness")
        }
        assert (
            other["pbrMetallicRoughness"]["baseColorTexture"]
            != base["pbrMetallicRoughness"]["baseColorTexture"]
        )
    assert len(doc["meshes"]) == len(source_doc["meshes"]) and len(doc["nodes"]) == len(source_doc["nodes"])


@pytest.mark.slow  # >= 10 s: the full tier
def test_materials_textures_only_the_chosen_parts(glctx, tiny, tmp_path):
    path = write_scene_glb(tmp_path / "scene.glb")
    mesh = load_mesh(path)
    params = TextureParams(prompt="a red toy", materials=["paint"], outputs=("glb",), **FAST)
    result = texture_mesh(mesh, JobContext(tiny, glctx, params))
    assert sorted(result.looks[0].slots()) == [0] and result.chosen_materials == {0}
    write_outputs(glctx, result, tmp_path / "out")
    validate_glb(tmp_path / "out" / "model.glb", input=path)
    doc, blob = _doc(tmp_path / "out" / "model.glb")
    source_doc, source_blob = _doc(path)
    # rubber: every value and image as it was
    assert _resolved(doc, blob, doc["materials"][1]) == _resolved(
        source_doc, source_blob, source_doc["materials"][1]
    )
    assert doc["materials"][0] != source_doc["materials"][0]  # paint got its new texture
    for prim in (p for m in doc["meshes"] for p in m["primitives"] if p.get("material") == 1):
        assert prim in [p for m in source_doc["meshes"] for p in m["primitives"]]
    # an index selects the same; a name the file lacks is refused with the file's names
    _kept_parts_look_the_same_in_every_output(glctx, result, mesh, tmp_path / "all")
    by_index = TextureParams(prompt="a red toy", materials=[0], outputs=("glb",), **FAST)
    assert texture_mesh(mesh, JobContext(tiny, glctx, by_index)).chosen_materials == {0}
    with pytest.raises(MaterialSelectionError, match=r"'paint'.*'rubber'") as info:
        texture_mesh(mesh, JobContext(tiny, glctx, TextureParams(prompt="x", materials=["chrome"], **FAST)))
    assert info.value.code == "unknown_material" and info.value.choices == [(0, "paint"), (1, "rubber")]


def _kept_parts_look_the_same_in_every_output(glctx, result, source, out):
    """The zip, the USDZ and the previews of a ``materials`` job on a scene: the kept material (rubber)
    with its own image, the chosen one (paint) with the new texture, each under its own name."""
    from PIL import Image

    from engine.geometry.cameras import make_cameras
    from engine.geometry.raster import rasterize
    from engine.geometry.render import render_textured
    from engine.pipeline.outputs import render_result

    result = dataclasses.replace(result, params=result.params.model_copy(update={"outputs": ("zip", "usdz")}))
    write_outputs(glctx, result, out)
    rubber = source.materials[1].image[..., :3]
    with zipfile.ZipFile(out / "model.zip") as zf:
        obj, mtl = zf.read("model.obj").decode(), zf.read("model.mtl").decode()
        assert "usemtl paint" in obj and "usemtl rubber" in obj
        blocks = {b.split("\n")[0]: b for b in mtl.split("\n\n")}
        assert "map_Kd texture.png" in blocks["newmtl paint"]
        assert "map_Kd texture_rubber.png" in blocks["newmtl rubber"]
        kept = np.asarray(Image.open(io.BytesIO(zf.read("texture_rubber.png"))).convert("RGB"))
        assert np.array_equal(kept, rubber)
    with zipfile.ZipFile(out / "model.usdz") as zf:
        assert "texture_rubber.png" in zf.namelist()
        kept = np.asarray(Image.open(io.BytesIO(zf.read("texture_rubber.png"))).convert("RGB"))
        assert np.array_equal(kept, rubber)
    cams = make_cameras(4, "sphere")
    shown = render_result(glctx, result, cams, 96)
    own = render_textured(glctx, source, cams, 96)
    new = render_textured(glctx, result.mesh, cams, 96, texture=result.texture)
    mesh = result.mesh
    faces = rasterize(glctx, mesh.normalized_vertices(), mesh.faces, cams, 96).face_id
    on_rubber = (faces >= 0) & torch.from_numpy(mesh.face_material == 1)[faces.clamp_min(0)]
    assert int(on_rubber.sum()) > 100
    pick = on_rubber[:, None].expand_as(shown)
    assert torch.equal(shown[pick], own[pick])  # the wheels in their own material, not the atlas
    assert float((new[pick] - own[pick]).abs().mean()) > 0.02  # which would have looked different
    on_paint = (faces >= 0) & ~on_rubber
    assert torch.equal(shown[on_paint[:, None].expand_as(shown)], new[on_paint[:, None].expand_as(shown)])


@pytest.mark.slow  # >= 10 s: the full tier
def test_materials_on_an_obj_keeps_the_other_slots_file_for_file(glctx, tiny, tmp_path):
    obj = write_two_slot_obj(tmp_path)
    mesh = load_mesh(obj)
    source = (tmp_path / "parts.mtl").read_text()
    paint_block = source[source.index("newmtl paint") : source.index("newmtl rubber")].strip().split("\n")
    for chosen, kept in ((["paint"], "rubber"), (["rubber"], "paint")):
        params = TextureParams(
            prompt="red", materials=chosen, variants=LOOKS[:1], outputs=("zip", "glb"), uv="keep", **FAST
        )
        result = texture_mesh(mesh, JobContext(tiny, glctx, params))
        assert sorted(result.looks[0].slots()) == [0 if chosen == ["paint"] else 1]
        out = tmp_path / f"out_{kept}"
        write_outputs(glctx, result, out)
        with zipfile.ZipFile(out / "model.zip") as zf:
            for mtl in ("model.mtl", "model_wood.mtl"):
                text = zf.read(mtl).decode()
                block = text[text.index(f"newmtl {kept}") :].split("\n\n")[0].strip().split("\n")
                if kept == "rubber":
                    assert block == ["newmtl rubber", "Kd 0.1 0.1 0.1", "d 0.9", "illum 2"]
                else:  # paint keeps its own lines, map_Kd and all, and its files come along
                    assert block == paint_block
            assert zf.read("normal.png") == (tmp_path / "normal.png").read_bytes()
            if kept == "paint":
                assert zf.read("paint.png") == (tmp_path / "paint.png").read_bytes()
        # the GLB shows the same scene: the chosen slot the job's texture, the kept one as it came in
        glb = (out / "model.glb").read_bytes()
        validate_glb(out / "model.glb")
        doc = json.loads(glb_parts(glb)[0])
        materials = {m["name"]: m["pbrMetallicRoughness"] for m in doc["materials"]}
        textured = "paint" if kept == "rubber" else "rubber"
        assert set(materials) == {kept, f"{textured} (default)", f"{textured} (wood)"}
        assert doc["nodes"][0]["name"] == "body"
        looks = [v["name"] for v in doc["extensions"]["KHR_materials_variants"]["variants"]]
        assert looks == ["default", "wood"]
        images = [_glb_image(glb, doc, i) for i in range(len(doc["images"]))]
        new = images[materials[f"{textured} (default)"]["baseColorTexture"]["index"]]
        slot = 0 if textured == "paint" else 1
        assert np.array_equal(new, texture_image(result.looks[0].texture(slot)))
        if kept == "paint":  # its own image, at its own UVs
            own = images[materials["paint"]["baseColorTexture"]["index"]]
            assert np.array_equal(own, np.asarray(Image.open(tmp_path / "paint.png").convert("RGB")))
        else:  # no image of its own: its colour
            assert "baseColorTexture" not in materials["rubber"]
            assert materials["rubber"]["baseColorFactor"][:3] == pytest.approx([0.1] * 3, abs=0.01)
    # without the slots' own UVs the other parts cannot be kept: a clear refusal, before any work
    with pytest.raises(MaterialSelectionError) as info:
        texture_mesh(
            mesh, JobContext(tiny, glctx, TextureParams(prompt="x", materials=["paint"], uv="unwrap", **FAST))
        )
    assert info.value.code == "materials_need_uvs"


def _glb_image(glb: bytes, doc: dict, i: int) -> np.ndarray:
    view = doc["bufferViews"][doc["images"][i]["bufferView"]]
    blob = glb_parts(glb)[1][view.get("byteOffset", 0) : view.get("byteOffset", 0) + view["byteLength"]]
    return np.asarray(Image.open(io.BytesIO(blob)).convert("RGB"))


def test_bad_variants_are_refused_with_the_field_named():
    with pytest.raises(ParamError, match="distinct"):
        TextureParams(variants=[{"name": "a", "prompt": "x"}, {"name": "A", "prompt": "y"}])
    with pytest.raises(ParamError, match="prompt or variants"):
        TextureParams()
    with pytest.raises(ParamError, match="variants"):
        TextureParams(variants=[{"name": f"v{i}", "prompt": "x"} for i in range(17)])
    for bad in ("../etc", "v1.0", "_x", "a b"):  # file names and USD variant names: letters, digits, _ -
        with pytest.raises(ParamError, match="name"):
            TextureParams(variants=[{"name": bad, "prompt": "x"}])
    with pytest.raises(ParamError, match="materials"):
        TextureParams(prompt="x", materials=[True])  # not material 1
    with pytest.raises(ParamError, match="materials"):
        TextureParams(prompt="x", materials=[])
    assert TextureParams(variants=["wood=a wooden crate"]).look_specs()[0].prompt == "a wooden crate"
    # the ETA plans every look's model work and the geometry once
    from engine.costs import stage_work

    one, three = stage_work(TextureParams(prompt="x")), stage_work(TextureParams(variants=LOOKS))
    assert three["diffuse"] == 3 * one["diffuse"] and three["uv"] == one["uv"]


def _checker_ring(a: tuple[int, int, int], b: tuple[int, int, int]):
    base = torus(segments=48, rings=24, texture_size=64)
    y, x = np.mgrid[0:256, 0:256]
    cells = ((x // 32 + y // 32) % 2).astype(bool)[..., None]
    image = np.where(cells, np.array((*a, 255), np.uint8), np.array((*b, 255), np.uint8)).astype(np.uint8)
    return dataclasses.replace(base, materials=(Material("checker", image=image),))


def edge_agreement(a: torch.Tensor, b: torch.Tensor) -> float:
    """Pearson correlation of two textures' edge maps (|d luminance| along u plus along v): 1 when
    their edges lie at the same texels, whatever their colours."""

    def edges(t: torch.Tensor) -> torch.Tensor:
        lum = t.mean(0)
        return ((lum[:, 1:] - lum[:, :-1]).abs()[:-1] + (lum[1:] - lum[:-1]).abs()[:, :-1]).flatten()

    return float(torch.corrcoef(torch.stack([edges(a), edges(b)]))[0, 1])


@pytest.mark.slow
def test_coupled_looks_line_their_edges_up_with_the_oracle(glctx):
    # two references: one checker in two colourings; each view's target is offset by up to 4 pixels,
    # differently for each look, so independent looks put their edges in different places
    red, blue = _checker_ring((220, 40, 40), (240, 240, 240)), _checker_ring((40, 60, 220), (240, 220, 40))
    looks = [{"name": "red", "prompt": "red"}, {"name": "blue", "prompt": "blue", "seed": 1}]
    params = dict(steps=8, resolution=128, texture_size=512, views=6, invert=False, fill_views=0)
    figures = {}
    for alpha in (0.0, 0.3):
        backend = OracleBackend(red, OracleOptions(offset_px=4, seed=1), looks={"red": red, "blue": blue})
        p = TextureParams(variants=looks, variant_alpha=alpha, latent_texture_size=128, uv="keep", **params)
        result = texture_mesh(red, JobContext(backend, glctx, p))
        a, b = result.looks[0].texture(), result.looks[1].texture()
        colour = float((a.mean((1, 2)) - b.mean((1, 2))).abs().sum())
        figures[alpha] = (edge_agreement(a, b), colour)
    (edges0, colour0), (edges3, colour3) = figures[0.0], figures[0.3]
    assert edges3 > edges0 + 0.15, figures  # measured: 0.41 -> 0.71
    assert colour3 > 0.4 * colour0, figures  # the looks keep their own colours (0.39 -> 0.21)
