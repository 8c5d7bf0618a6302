"""model.usdz (usd-core): the textured result as a USD package for AR and Apple pipelines.

A glTF scene keeps its node hierarchy (names, transforms) and its materials: each glTF mesh becomes
one prototype that every node using it references as an instance (stored once), each primitive a
``UsdGeom.Mesh`` bound to a ``UsdPreviewSurface`` material (the generated base colour texture, the
material's metallic and roughness factors). Other inputs give one mesh (an OBJ with one texture per
slot gets a ``GeomSubset`` per slot). Y is up, one unit is one metre, as in glTF. A job with
variants gets a variant set ``texture`` on the root prim, one variant per look, each binding that
look's materials (the geometry is written once; the first look is selected).
"""

from __future__ import annotations

import re
import tempfile
from pathlib import Path

import numpy as np

from engine.io.channels import BASE_COLOR
from engine.io.result import ATLAS, JOB_UV, KEPT, TextureResult, object_name, texture_name
from engine.scratch import scratch_prefix


def _identifier(name: str, used: set[str], fallback: str) -> str:
    base = re.sub(r"[^A-Za-z0-9_]", "_", name or "") or fallback
    if base[0].isdigit():
        base = "_" + base
    out, i = base, 1
    while out in used:
        i += 1
        out = f"{base}_{i}"
    used.add(out)
    return out


class _Writer:
    def __init__(self, stage, tmp: Path, result) -> None:
        from pxr import UsdGeom

        from engine.io.result import texture_files

        self.stage, self.tmp, self.result = stage, tmp, result
        self.files = texture_files(result)
        self.images: list[str] = []
        self.material_names: set[str] = set()
        self.look = 0  # the index of the look being written
        self.deferred: list | None = None  # a job with variants: (prim path, material) to bind in a variant
        UsdGeom.Scope.Define(stage, "/Root/Materials")

    def bind(self, prim, mat) -> None:
        if self.deferred is None:
            _bind(prim, mat)
        else:
            self.deferred.append((prim.GetPath(), mat))

    def texture_file(self, texture, name: str) -> str:
        """The packaged file ``name`` of ``texture`` (a texture several materials share is packaged
        once), anchored to the layer (a bare name is a search path)."""
        from engine.io.png import texture_png

        if name not in self.images:
            (self.tmp / name).write_bytes(texture_png(texture))
            self.images.append(name)
        return f"./{name}"

    def look_files(self, surface) -> dict[str, str]:
        """{channel: packaged file} of the look being written on ``surface``."""
        textures = self.result.looks[self.look].textures[surface]
        return {ch: self.texture_file(t, self.files[(self.look, surface, ch)]) for ch, t in textures.items()}

    def material(
        self,
        name: str,
        *,
        files: dict[str, str] | None = None,
        color=(1.0, 1.0, 1.0),
        metallic=0.0,
        rough=1.0,
    ):
        """A ``UsdPreviewSurface`` material: each channel of ``files`` ({channel: file}) a
        ``UsdUVTexture`` into its input, the other inputs the values given."""
        from pxr import Sdf, UsdShade

        from engine.io.channels import channel

        look = self.result.looks[self.look].name if self.result.named_looks else ""
        name = f"{name}_{look}" if look else name
        path = f"/Root/Materials/{_identifier(name, self.material_names, 'material')}"
        mat = UsdShade.Material.Define(self.stage, path)
        surface = UsdShade.Shader.Define(self.stage, f"{path}/PreviewSurface")
        surface.CreateIdAttr("UsdPreviewSurface")
        values = {"metallic": float(metallic), "roughness": float(rough)}
        files = files or {}
        for input_name, value in values.items():
            if not any(channel(c).usd == input_name for c in files):
                surface.CreateInput(input_name, Sdf.ValueTypeNames.Float).Set(value)
        mat.CreateSurfaceOutput().ConnectToSource(surface.ConnectableAPI(), "surface")
        if not any(channel(c).usd == "diffuseColor" for c in files):
            diffuse = surface.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f)
            diffuse.Set(tuple(float(c) for c in color[:3]))
        if not files:
            return mat
        reader = UsdShade.Shader.Define(self.stage, f"{path}/stReader")
        reader.CreateIdAttr("UsdPrimvarReader_float2")
        reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set("st")
        reader.CreateOutput("result", Sdf.ValueTypeNames.Float2)
        for name_, file in files.items():
            ch = channel(name_)
            words = ch.name.split("_")  # base_color -> baseColor
            tex = UsdShade.Shader.Define(
                self.stage, f"{path}/{words[0]}{''.join(w.title() for w in words[1:])}"
            )
            tex.CreateIdAttr("UsdUVTexture")
            tex.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(file)
            tex.CreateInput("sourceColorSpace", Sdf.ValueTypeNames.Token).Set("sRGB" if ch.srgb else "raw")
            tex.CreateInput("wrapS", Sdf.ValueTypeNames.Token).Set("repeat")
            tex.CreateInput("wrapT", Sdf.ValueTypeNames.Token).Set("repeat")
            tex.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(
                reader.ConnectableAPI(), "result"
            )
            kind, output = (
                (Sdf.ValueTypeNames.Color3f, "rgb") if ch.components == 3 else (Sdf.ValueTypeNames.Float, "r")
            )
            tex.CreateOutput(
                output, Sdf.ValueTypeNames.Float3 if output == "rgb" else Sdf.ValueTypeNames.Float
            )
            surface.CreateInput(ch.usd, kind).ConnectToSource(tex.ConnectableAPI(), output)
        return mat

    def mesh(self, path: str, points: np.ndarray, faces: np.ndarray, uv: np.ndarray | None):
        """A triangle mesh; ``uv`` (V, 2) per vertex, v up (USD's st convention)."""
        from pxr import Sdf, UsdGeom, Vt

        m = UsdGeom.Mesh.Define(self.stage, path)
        pts = np.ascontiguousarray(points, dtype=np.float32)
        m.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(pts))
        m.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(faces), 3, np.int32)))
        m.CreateFaceVertexIndicesAttr(
            Vt.IntArray.FromNumpy(np.ascontiguousarray(faces, np.int32).reshape(-1))
        )
        m.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        m.CreateExtentAttr(Vt.Vec3fArray.FromNumpy(np.stack([pts.min(0), pts.max(0)])))
        if uv is not None:
            st = UsdGeom.PrimvarsAPI(m).CreatePrimvar(
                "st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.vertex
            )
            st.Set(Vt.Vec2fArray.FromNumpy(np.ascontiguousarray(np.nan_to_num(uv), dtype=np.float32)))
        return m


def _bind(prim, mat) -> None:
    from pxr import UsdShade

    UsdShade.MaterialBindingAPI.Apply(prim).Bind(mat)


def usdz_bytes(result: TextureResult) -> bytes:
    """model.usdz of ``result``."""
    from pxr import Usd, UsdGeom, UsdUtils

    with tempfile.TemporaryDirectory(prefix=scratch_prefix("usdz")) as tmp_name:
        tmp = Path(tmp_name)
        stage = Usd.Stage.CreateNew(str(tmp / "model.usdc"))
        UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
        UsdGeom.SetStageMetersPerUnit(stage, 1.0)
        root = UsdGeom.Xform.Define(stage, "/Root")
        stage.SetDefaultPrim(root.GetPrim())
        writer = _Writer(stage, tmp, result)
        write = _scene if result.kind == "scene" else _single
        if not result.named_looks:
            write(writer, result)
        else:
            # every look written over the same prims (the geometry once), its bindings kept, then bound
            # inside its variant of the root's variant set "texture"
            bindings = []
            for j in range(len(result.looks)):
                writer.deferred, writer.look = [], j
                write(writer, result)
                bindings.append(writer.deferred)
            writer.deferred, writer.look = None, 0
            vset = root.GetPrim().GetVariantSets().AddVariantSet(VARIANT_SET)
            for look, bound in zip(result.looks, bindings, strict=True):
                vset.AddVariant(look.name)
                vset.SetVariantSelection(look.name)
                with vset.GetVariantEditContext():
                    for path, mat in bound:
                        _bind(stage.GetPrimAtPath(path), mat)
            vset.SetVariantSelection(result.looks[0].name)
        stage.GetRootLayer().Save()
        out = tmp / "model.usdz"
        if not UsdUtils.CreateNewUsdzPackage(str(tmp / "model.usdc"), str(out)):
            raise RuntimeError("usd-core could not package model.usdz")
        return out.read_bytes()


VARIANT_SET = "texture"


def _single(writer: _Writer, result: TextureResult) -> None:
    from pxr import UsdGeom, UsdShade, Vt

    own_slots = result.kind == "slots"
    geo = result.source if own_slots else result.mesh
    name = _identifier(object_name(geo), {"Materials"}, "mesh")
    m = writer.mesh(f"/Root/{name}", geo.vertices, geo.faces, geo.uv)
    if not own_slots:
        material = geo.materials[0].name if len(geo.materials) == 1 else object_name(geo)
        writer.bind(m.GetPrim(), writer.material(material, files=writer.look_files(JOB_UV)))
        return
    textured = result.looks[writer.look].slots()
    used: set[str] = set()
    for slot, material in enumerate(geo.materials):
        faces = np.flatnonzero(geo.face_material == slot).astype(np.int32)
        if not len(faces):
            continue
        subset = UsdGeom.Subset.Define(
            writer.stage, f"{m.GetPath()}/{_identifier(material.name, used, 'slot')}"
        )
        subset.CreateElementTypeAttr(UsdGeom.Tokens.face)
        subset.CreateFamilyNameAttr(UsdShade.Tokens.materialBind)
        subset.CreateIndicesAttr(Vt.IntArray.FromNumpy(faces))
        files = writer.look_files(slot) if slot in textured else None
        writer.bind(subset.GetPrim(), writer.material(material.name, files=files, color=material.base_color))


def kept_image(result, material: int | None):
    """The image of a material a ``materials`` selection keeps (not chosen), from the mesh as loaded;
    None for a chosen one or one without an image."""
    chosen, source = result.chosen_materials, result.source
    if chosen is None or material is None or material in chosen or source is None:
        return None
    if not 0 <= material < len(source.materials):
        return None
    return source.materials[material].image


def _scene(writer: _Writer, result: TextureResult) -> None:
    from pxr import Gf, Sdf, UsdGeom
    from pygltflib import GLTF2

    from engine.io.scene import TRIANGLES, glb_parts, local_matrix, read_accessor, triangle_list

    scene, plan = result.mesh.scene, result.scene_uv
    json_chunk, blob = glb_parts(scene.source)
    doc = GLTF2.from_json(json_chunk.decode("utf-8"))
    stage = writer.stage

    def factors(m: int | None):
        pbr = doc.materials[m].pbrMetallicRoughness if m is not None else None
        metallic = pbr.metallicFactor if pbr and pbr.metallicFactor is not None else 1.0
        rough = pbr.roughnessFactor if pbr and pbr.roughnessFactor is not None else 1.0
        color = pbr.baseColorFactor if pbr and pbr.baseColorFactor else (1.0, 1.0, 1.0, 1.0)
        return {"metallic": metallic, "rough": rough, "color": color}

    materials: dict[tuple, object] = {}

    def material_for(k: int):
        info, p = scene.primitives[k], plan.primitives[k]
        key = (info.material, p.mode)
        if key not in materials:
            name = (
                scene.material_names.get(info.material, "default") if info.material is not None else "default"
            )
            own = kept_image(result, info.material)
            textures = result.looks[writer.look].textures
            if own is not None:  # a material the selection left as it came in: its own image
                own_file = writer.files.get((KEPT, info.material, BASE_COLOR)) or texture_name(None, name)
                files = {BASE_COLOR: writer.texture_file(own, own_file)}
            elif p.mode == "keep" and info.material in textures:
                files = writer.look_files(info.material)
            elif p.mode == "unwrap" and ATLAS in textures:
                files = writer.look_files(ATLAS)
                name = name if info.material is not None else "meshtex_atlas"
            else:
                files = None
            materials[key] = writer.material(name, files=files, **factors(info.material))
        return materials[key]

    # one prototype per glTF mesh, a class prim so that only its instances are drawn (under the root
    # when a variant set there must switch its bindings)
    top = "/Root/Prototypes" if result.named_looks else "/Prototypes"
    stage.CreateClassPrim(top)
    prototypes: dict[int, str] = {}
    proto_names: set[str] = set()
    for k, info in enumerate(scene.primitives):
        if scene.first_instance(k) is None:
            continue
        if info.mesh not in prototypes:
            name = _identifier(doc.meshes[info.mesh].name or "", proto_names, f"mesh_{info.mesh}")
            prototypes[info.mesh] = f"{top}/{name}"
            UsdGeom.Xform.Define(stage, prototypes[info.mesh])
        prim = doc.meshes[info.mesh].primitives[info.index]
        p = plan.primitives[k]
        pos = read_accessor(doc, blob, prim.attributes.POSITION)
        if p.mode == "unwrap":
            points, faces, uv = pos[p.vertex_map], p.faces, p.uv
        else:
            idx = read_accessor(doc, blob, prim.indices).reshape(-1) if prim.indices is not None else None
            idx = np.arange(len(pos)) if idx is None else idx.astype(np.int64)
            faces = triangle_list(idx, TRIANGLES if prim.mode is None else prim.mode)
            points, uv = pos, None
            if p.mode == "keep":
                uv = read_accessor(doc, blob, getattr(prim.attributes, f"TEXCOORD_{p.texcoord}"))[
                    :, :2
                ].copy()
                uv[:, 1] = 1.0 - uv[:, 1]
        mesh = writer.mesh(f"{prototypes[info.mesh]}/primitive_{info.index}", points, faces, uv)
        writer.bind(mesh.GetPrim(), material_for(k))

    node_names: dict[str, set[str]] = {}

    def add_node(index: int, parent: str, depth: int) -> None:
        node = doc.nodes[index]
        used = node_names.setdefault(parent, {"Materials", "Prototypes"} if parent == "/Root" else set())
        path = f"{parent}/{_identifier(node.name or '', used, f'node_{index}')}"
        xform = UsdGeom.Xform.Define(stage, path)
        ops = xform.GetOrderedXformOps()  # a later look writes the same node again
        (ops[0] if ops else xform.AddTransformOp()).Set(Gf.Matrix4d(local_matrix(node).T.tolist()))
        if node.mesh is not None and node.mesh in prototypes:
            inst = stage.DefinePrim(Sdf.Path(path).AppendChild("geometry"), "Xform")
            inst.GetReferences().AddInternalReference(prototypes[node.mesh])
            inst.SetInstanceable(True)
        if depth < 64:
            for child in node.children or []:
                add_node(int(child), path, depth + 1)

    scene_index = doc.scene if doc.scene is not None else 0
    roots = doc.scenes[scene_index].nodes if doc.scenes else range(len(doc.nodes))
    for n in roots:
        add_node(int(n), "/Root", 0)
