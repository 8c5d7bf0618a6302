"""Fill views: visibility, the greedy pick and its framing, the soft known mask, and the fill stage of a
job (mechanics with ``tiny``, quality with ``oracle``)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from PIL import Image

from engine.backends.oracle import OracleBackend, OracleOptions
from engine.backends.tiny import load_tiny
from engine.costs import fill_cap, stage_work
from engine.geometry.bake import fit_texture
from engine.geometry.cameras import camera_from_direction, make_cameras
from engine.geometry.raster import face_normals, rasterize, rasterize_uv
from engine.io.mesh import load_mesh
from engine.io.samples import (
    FILL_ORANGE,
    box_with_marker_faces,
    procedural_texture,
    torus,
    two_reference_torus,
)
from engine.meshdata import Material, Mesh
from engine.params import TextureParams
from engine.pipeline.context import JobContext
from engine.pipeline.fill_plan import (
    candidate_cameras,
    chart_cells,
    frame_view,
    grid_size,
    measure_visibility,
    plan_fill,
    seen_by,
    soft_mask,
    surface_agreement,
    texel_weights,
)
from engine.pipeline.outputs import write_outputs
from engine.pipeline.texture import texture_mesh
from tests.engine.conftest import fast

# two views leave holes for the fill, which runs as the job's default would have it
FAST = fast(views=2, fill_candidates=24, drop=("fill_views",))


def _box_in_a_box() -> Mesh:
    """A unit cube (its UVs in the atlas's top half) around a hidden smaller cube (the bottom half)."""
    outer = box_with_marker_faces(64)
    verts = np.concatenate([outer.vertices, outer.vertices * 0.4])
    faces = np.concatenate([outer.faces, outer.faces + len(outer.vertices)])
    top, bottom = outer.uv.copy(), outer.uv.copy()
    top[:, 1], bottom[:, 1] = 0.5 + 0.5 * top[:, 1], 0.5 * bottom[:, 1]
    uv = np.concatenate([top, bottom])
    image = procedural_texture(128)
    return Mesh(verts, faces, uv, np.zeros(len(faces), np.int64), (Material("m", image=image),), "t", "boxes")


def test_hidden_surface_is_not_visible_and_the_outside_is(glctx):
    mesh = _box_in_a_box()
    size = 64
    vis = measure_visibility(glctx, mesh, candidate_cameras(32, []), 128, size, 1.0)
    charts = chart_cells(glctx, mesh, size).reshape(size, size)
    visible = vis.visible.reshape(size, size)
    top, bottom = slice(0, size // 2), slice(size // 2, size)  # row 0 is v = 1: the outer cube
    assert int((visible[bottom] & charts[bottom]).sum()) == 0  # the inner cube is never seen
    outer_charts = int(charts[top].sum())
    assert int((visible[top] & charts[top]).sum()) >= 0.95 * outer_charts
    assert not bool((vis.visible & ~chart_cells(glctx, mesh, size)).any())  # gutters never count


def test_greedy_fill_views_see_what_one_front_view_missed(glctx, donut):
    size = grid_size(512, 128)
    front = make_cameras(1, "list", angles=[(0.0, 0.0)])
    gbuf = rasterize(glctx, donut.normalized_vertices(), donut.faces, front, 128, uv=donut.uv)
    seen = seen_by(texel_weights(gbuf, size, 1.0))
    vis = measure_visibility(glctx, donut, candidate_cameras(32, front), 128, size, 1.0)
    before = int((seen & vis.visible).sum()) / vis.count
    plan = plan_fill(glctx, donut, vis, seen, cap=6, target=0.97, resolution=128, power=1.0)
    after = int(plan.seen_after.sum()) / vis.count
    assert before < 0.6 and after >= 0.97 and plan.reason == "target"
    assert len(plan.cameras) <= 6 and all(n > 0 for n in plan.added)
    # the first pick is the candidate whose weight on the unseen texels is the largest
    unseen = vis.visible & ~seen
    gains = vis.weight[:, unseen].float().sum(1)
    best = vis.candidates[int(gains.argmax())]
    assert np.allclose(plan.cameras[0].direction, best.direction)
    # the first pick looks at the back, away from what the front saw
    assert plan.cameras[0].direction[2] < 0
    # nothing picked is wasted and the target stops it: a lower target takes fewer views
    fewer = plan_fill(glctx, donut, vis, seen, cap=6, target=0.8, resolution=128, power=1.0)
    assert len(fewer.cameras) < len(plan.cameras)
    off = plan_fill(glctx, donut, vis, seen, cap=0, target=0.99, resolution=128, power=1.0)
    assert off.cameras == [] and off.reason == "off" and torch.equal(off.seen_after, seen & vis.visible)


def test_a_zoomed_view_frames_the_hole_and_rasterizes_true_positions(glctx, donut):
    size = 64
    unseen = torch.zeros(size * size, dtype=torch.bool)
    unseen.view(size, size)[:8, :8] = True  # a small patch of the atlas
    cam = camera_from_direction((0.3, 0.8, 0.5))
    framed = frame_view(glctx, donut, cam, unseen, 128, size)
    assert framed.framing == "zoom" and framed.half_extent < cam.half_extent
    assert abs(float(np.dot(framed.center, framed.direction))) < 1e-9  # centred in the image plane
    gbuf = rasterize(glctx, donut.normalized_vertices(), donut.faces, [framed], 128, uv=donut.uv)
    # every pixel's unprojected position lies on the plane of the face it shows
    verts = donut.normalized_vertices().astype(np.float64)
    normals = face_normals(verts, donut.faces)
    fid = gbuf.face_id[0][gbuf.mask[0]].numpy()
    pos = gbuf.position[0][gbuf.mask[0]].numpy().astype(np.float64)
    dist = np.abs(((pos - verts[donut.faces[fid, 0]]) * normals[fid]).sum(1))
    assert float(np.percentile(dist, 99)) < 0.02
    # and the hole's texels fill more of its frame than of the full view
    full = rasterize(glctx, donut.normalized_vertices(), donut.faces, [cam], 128, uv=donut.uv)

    def hole_pixels(g):
        from engine.geometry.project import taps

        sel = g.mask[0]
        return int(unseen[taps(g.uv[0][sel], size, "nearest").index[:, 0]].sum())

    assert hole_pixels(gbuf) > 1.5 * hole_pixels(full)


def test_the_soft_mask_stays_on_its_device_and_does_not_fade_at_the_silhouette():
    meta = soft_mask(torch.zeros(2, 16, 16, dtype=torch.bool, device="meta"), radius=8.0)
    assert meta.device.type == "meta" and meta.shape == (2, 1, 16, 16)
    # a mesh covering the left half, all of it known: known right up to its silhouette, 0 off it
    on = torch.zeros(1, 64, 64, dtype=torch.bool)
    on[:, :, :32] = True
    soft = soft_mask(on, radius=4.0, within=on)[0, 0]
    assert bool((soft[:, :32] == 1.0).all()) and bool((soft[:, 32:] == 0.0).all())
    assert float(soft_mask(on, radius=4.0)[0, 0, 10, 31]) < 0.9  # unnormalized, it would fade


def test_the_soft_mask_is_exact_inside_and_outside_and_ramps_across_the_edge():
    hard = torch.zeros(1, 64, 64, dtype=torch.bool)
    hard[:, :, :32] = True
    soft = soft_mask(hard, radius=2.0)[0, 0]
    assert bool((soft[:, :24] == 1.0).all()) and bool((soft[:, 40:] == 0.0).all())
    row = soft[32]
    assert bool((row[:-1] >= row[1:]).all())  # monotone across the edge
    assert 0.3 < float(row[31]) < 1.0 and 0.0 < float(row[32]) < 0.7


def test_fill_views_auto_is_the_view_count_and_draft_turns_it_off():
    assert fill_cap(TextureParams(prompt="x")) == 8  # standard: 8 views
    listed = TextureParams(prompt="x", camera_layout="list", angles=[(0, 0), (180, 0), (90, 30)])
    assert fill_cap(listed) == 3  # the views the layout makes
    assert fill_cap(TextureParams(prompt="x", quality="draft")) == 0
    assert fill_cap(TextureParams(prompt="x", quality="draft", fill_views=3)) == 3
    on = stage_work(TextureParams(prompt="x"))
    assert on["fill"] > 0 and stage_work(TextureParams(prompt="x", fill_views=0))["fill"] == 0
    assert list(on).index("fill") == list(on).index("invert") + 1


@pytest.mark.slow  # about 7 s or more alone: the full tier
def test_a_fill_job_reports_its_stage_views_and_is_deterministic(glctx, tiny, donut, tmp_path):
    events = []
    params = TextureParams(prompt="a donut", seed=3, **FAST)
    a = texture_mesh(
        donut, JobContext(tiny, glctx, params, progress=lambda s, i, n: events.append((s, i, n)))
    )
    stages = list(dict.fromkeys(s for s, _, _ in events))
    assert stages == ["uv", "cameras", "rasterize", "diffuse", "invert", "fill", "bake"]
    fill_events = [(i, n) for s, i, n in events if s == "fill"]
    assert fill_events[-1][0] == fill_events[-1][1] > 1
    assert "fill" in a.timings and a.fill_cameras and a.fill_views.shape[0] == len(a.fill_cameras)
    m = a.metrics
    assert m["visible_coverage_after_fill"] > m["visible_coverage"]
    assert m["coverage"] > m["coverage_before_fill"]
    assert len(m["fill"]["views"]) == len(a.fill_cameras) and all(
        v["texels_added"] > 0 for v in m["fill"]["views"]
    )
    # the fill's batched ops run under the job's memory budget, chunked like the main pass's
    assert {"fill_unet", "fill_decode", "fill_encode"} <= set(m["memory"]["stages"])
    b = texture_mesh(donut, JobContext(tiny, glctx, params))
    assert torch.equal(a.texture, b.texture) and torch.equal(a.fill_views, b.fill_views)
    other = texture_mesh(donut, JobContext(tiny, glctx, TextureParams(prompt="a donut", seed=4, **FAST)))
    assert not torch.equal(a.fill_views, other.fill_views)
    # the manifest lists the fill views; views.png and preview.png show them, framed in orange
    write_outputs(glctx, a, tmp_path, mesh_name="donut.obj", preview_res=64)
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    listed = manifest["fill"]["views"]
    assert len(listed) == len(a.fill_cameras)
    assert {"direction", "framing", "half_extent", "center", "texels_added", "label"} <= set(listed[0])
    assert manifest["visible_coverage_after_fill"] == m["visible_coverage_after_fill"]
    assert "fill" in manifest["seconds"]
    views_png = np.asarray(Image.open(tmp_path / "views.png"))
    n = 2 + len(a.fill_cameras)
    assert views_png.shape[1] == min(8, n) * 128 + (min(8, n) + 1) * 4
    orange = (
        (views_png[..., 0] > 240)
        & (np.abs(views_png[..., 1].astype(int) - 140) < 10)
        & (views_png[..., 2] < 15)
    )
    assert orange.sum() >= len(a.fill_cameras) * 4 * 128  # a frame around every fill view


@pytest.mark.slow  # about 7 s or more alone: the full tier
@pytest.mark.parametrize(("mode", "scheduler"), [("sequential", "ddim"), ("joint", "euler")])
def test_the_fill_runs_sequentially_and_with_other_schedulers(glctx, donut, mode, scheduler):
    params = TextureParams(prompt="a donut", fill_mode=mode, scheduler=scheduler, **FAST)
    backend = load_tiny(seed=0, scheduler=scheduler)
    a = texture_mesh(donut, JobContext(backend, glctx, params))
    assert len(a.fill_cameras) >= 2 and bool(torch.isfinite(a.fill_views).all())
    assert a.metrics["fill"]["mode"] == mode and len(a.metrics["fill"]["latent_texture_sizes"]) == (
        len(a.fill_cameras) if mode == "sequential" else 1
    )
    assert a.metrics["visible_coverage_after_fill"] > a.metrics["visible_coverage"]
    b = texture_mesh(donut, JobContext(load_tiny(seed=0, scheduler=scheduler), glctx, params))
    assert torch.equal(a.texture, b.texture)


def test_scene_materials_are_numbered_as_the_materials_report_numbers_them(shared_meshes):
    from engine.pipeline.selection import face_materials

    mesh = load_mesh(shared_meshes / "milk_truck" / "CesiumMilkTruck.glb")
    mats = face_materials(mesh)
    for m in mesh.scene.materials:
        assert bool((mats[mesh.scene.material_faces(m)] == m).all())
    assert set(np.unique(mats)) <= set(mesh.scene.materials) | {-1}


def test_without_fill_views_the_texture_is_the_bake_of_the_jobs_views_alone(glctx, tiny, donut):
    result = texture_mesh(
        donut, JobContext(tiny, glctx, TextureParams(prompt="a donut", fill_views=0, **FAST))
    )
    assert result.fill_cameras == [] and result.fill_views is None and "fill" not in result.timings
    assert result.metrics["visible_coverage"] is None and result.metrics["fill"]["cap"] == 0
    from engine.geometry.project import view_weights

    target = result.mesh
    gbuf = rasterize(
        glctx,
        target.normalized_vertices(),
        target.faces,
        result.cameras,
        128,
        uv=target.uv,
        face_mask=target.valid_faces(),
    )
    from engine.geometry.raster import rasterize_uv

    w = view_weights(
        gbuf.normal, gbuf.mask, gbuf.view_dirs, power=1.0, view_weight=[c.weight for c in result.cameras]
    )
    charts = rasterize_uv(glctx, target.uv, target.faces[target.valid_faces()], 512).mask
    again = fit_texture(result.views, gbuf.uv, w, 512, chart_mask=charts).texture
    assert torch.equal(result.texture, again)


@pytest.mark.slow  # >= 10 s: the full tier
def test_the_oracle_fill_reproduces_the_reference_where_four_views_cannot(glctx):
    mesh = torus(segments=48, rings=24, texture_size=256)
    base = {
        "prompt": "oracle",
        "steps": 8,
        "resolution": 192,
        "texture_size": 512,
        "invert_steps": 2,
        "invert_texture_size": 192,
        "fill_candidates": 32,
    }
    figures = {}
    for name, views, fill in (("4", 4, 0), ("16", 16, 0), ("4+fill", 4, "auto")):
        params = TextureParams(views=views, fill_views=fill, **base)
        result = texture_mesh(mesh, JobContext(OracleBackend(mesh), glctx, params))
        figures[name] = surface_agreement(
            glctx, result.mesh, result.texture, mesh, directions=32, resolution=192
        )
        if fill:
            # in the pixels it generated (texels the 4 views never saw), a fill view shows the reference
            from engine.geometry.project import taps
            from engine.geometry.render import render_textured

            target = result.mesh
            verts = target.normalized_vertices()
            main = rasterize(glctx, verts, target.faces, result.cameras, 192, uv=target.uv)
            seen = seen_by(texel_weights(main, 192, 1.0))
            fb = rasterize(glctx, verts, target.faces, result.fill_cameras, 192, uv=target.uv)
            new = torch.zeros_like(fb.mask)
            new[fb.mask] = ~seen[taps(fb.uv[fb.mask], 192, "nearest").index[:, 0]]
            ref = render_textured(glctx, mesh, result.fill_cameras, 192, lit=False)
            close = ((result.fill_views - ref).abs().amax(1) <= 0.1) & new
            assert int(new.sum()) > 500 and float(close.sum()) / float(new.sum()) > 0.9
    assert figures["4+fill"] >= figures["16"] - 0.02, figures
    assert figures["4"] < figures["16"] - 0.02, figures


@pytest.mark.slow
def test_the_oracle_fill_on_the_milk_truck_matches_sixteen_views(glctx, shared_meshes):
    mesh = load_mesh(shared_meshes / "milk_truck" / "CesiumMilkTruck.glb")
    base = {"prompt": "oracle", "steps": 4, "resolution": 256, "texture_size": 512, "invert": False}
    figures, materials = {}, {}
    for name, views, fill in (("4", 4, 0), ("16", 16, 0), ("4+fill", 4, "auto")):
        result = texture_mesh(
            mesh, JobContext(OracleBackend(mesh), glctx, TextureParams(views=views, fill_views=fill, **base))
        )
        figures[name] = surface_agreement(glctx, result.mesh, result.texture, mesh)
        materials[name] = {m["name"]: m for m in result.metrics["materials"]}
    print(figures)
    assert figures["4+fill"] >= figures["16"] - 0.02, figures
    assert figures["4"] < figures["16"] - 0.02, figures
    # per material: the fill raised what was seen of each textured one
    for name, entry in materials["4+fill"].items():
        if entry.get("visible_texels"):
            assert entry["visible_coverage_after_fill"] >= entry["visible_coverage"], name


def _near(cells: torch.Tensor, size: int, radius: int) -> torch.Tensor:
    """(G*G,) bool: the cells within ``radius`` cells (Chebyshev) of a True cell of ``cells``."""
    grid = cells.reshape(1, 1, size, size).float()
    return (torch.nn.functional.max_pool2d(grid, 2 * radius + 1, 1, radius) > 0).reshape(-1)


def _hole_texels(glctx, result, resolution: int, radius: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(T, T) bool masks of a fill job's texture: the texels the main views painted more than
    ``radius`` grid cells from any hole, and the hole texels (visible, unseen by the main views) more
    than a cell from the edge of a hole."""
    target, t = result.mesh, result.texture.shape[-1]
    size = grid_size(t, resolution)
    main = rasterize(
        glctx, target.normalized_vertices(), target.faces, result.cameras, resolution, uv=target.uv
    )
    seen = seen_by(texel_weights(main, size, 1.0))
    candidates = candidate_cameras(result.params.fill_candidates, result.cameras)
    visible = measure_visibility(glctx, target, candidates, resolution, size, 1.0).visible
    holes = visible & ~seen
    cells = torch.arange(t) * size // t
    cell_of = (cells[:, None] * size + cells[None, :]).reshape(-1)  # each texel's grid cell
    charts = rasterize_uv(glctx, target.uv, target.faces, t).mask
    far = (seen & ~_near(holes, size, radius))[cell_of].reshape(t, t) & charts
    painted = (holes & ~_near(~holes & chart_cells(glctx, target, size), size, 1))[cell_of].reshape(t, t)
    return far, painted & charts


def test_the_fill_paints_the_holes_and_leaves_what_the_main_views_painted(glctx):
    """Main pass A, fill B (the oracle's later reference): texels the main views painted, more than 4
    grid cells from any hole, are what the job without a fill gives (within 2/255), and the holes the
    fill views see are B."""
    a, b = two_reference_torus()
    base = dict(prompt="oracle", views=4, steps=8, resolution=192, texture_size=512, invert_steps=2)
    base.update(invert_texture_size=192, fill_candidates=32)
    alone = texture_mesh(
        a, JobContext(OracleBackend(a, later_reference=b), glctx, TextureParams(**base, fill_views=0))
    )
    filled = texture_mesh(
        a, JobContext(OracleBackend(a, later_reference=b), glctx, TextureParams(**base, fill_views="auto"))
    )
    assert filled.fill_cameras, "the 4 views leave holes for the fill"
    assert filled.metrics["fill"]["inversion"]["ran"], "the fill ran inside the inversion (the default)"
    far, painted = _hole_texels(glctx, filled, 192, 4)
    diff = (filled.texture - alone.texture).abs().amax(0)
    assert int(far.sum()) > 10_000
    assert float(diff[far].max()) <= 2 / 255, float(diff[far].max())
    want = torch.tensor(FILL_ORANGE, dtype=torch.float32)[:, None] / 255
    assert int(painted.sum()) > 500
    assert float((filled.texture[:, painted] - want).abs().amax(0).mean()) < 0.1


def test_the_fill_inside_the_inversion_closes_its_gap_to_the_main_views(glctx):
    """An oracle whose decoder shifts each view's colours (what GAN inversion repairs): with
    ``fill_invert`` the fill views' latents are fitted against the main views where both paint, and
    the gap there shrinks; without it the fill is decoded as it came out of its diffusion."""
    shape = torus(segments=48, rings=24, texture_size=256)
    ref = shape.with_texture(procedural_texture(256, seed=0), "a")
    base = dict(prompt="oracle", views=4, steps=3, resolution=96, texture_size=512, invert_steps=20)
    base.update(invert_texture_size=96, fill_candidates=16, fill_views=1)
    runs = {}
    for inside in (True, False):
        backend = OracleBackend(ref, OracleOptions(color_shift=0.15, seed=3, perturb="decoder"))
        params = TextureParams(**base, fill_invert=inside)
        runs[inside] = texture_mesh(ref, JobContext(backend, glctx, params)).metrics["fill"]
    assert runs[False]["inversion"] == {"ran": False}
    group = runs[True]["inversion"]["groups"][0]
    assert group["steps_run"] == 10  # half the main inversion's 20
    assert group["gap_after"] < 0.7 * group["gap_before"], group  # measured: 0.106 -> 0.048


def _two_colour_rings():
    shape = torus(segments=48, rings=24, texture_size=64)
    rings = []
    for colour in ((220, 40, 40), (40, 60, 220)):
        image = np.zeros((64, 64, 4), np.uint8)
        image[..., :] = (*colour, 255)
        rings.append(shape.with_texture(image, "flat"))
    return rings


def test_coupled_looks_paint_their_fill_together(glctx):
    """Two looks (a red and a blue oracle reference): with ``variant_alpha`` their fill is one coupled
    MultiDiffusion, so the holes come out nearly alike, as their main pass does; at 0 each look paints
    its holes in its own colour."""
    red, blue = _two_colour_rings()
    looks = [{"name": "red", "prompt": "red"}, {"name": "blue", "prompt": "blue", "seed": 1}]
    base = dict(steps=4, resolution=96, texture_size=512, views=4, invert=False, fill_views=1)
    base.update(fill_candidates=16, latent_texture_size=128, uv="keep")
    gaps = {}
    for alpha in (0.0, 0.97):
        backend = OracleBackend(red, looks={"red": red, "blue": blue})
        params = TextureParams(variants=looks, variant_alpha=alpha, **base)
        result = texture_mesh(red, JobContext(backend, glctx, params))
        assert result.fill_cameras
        _, painted = _hole_texels(glctx, result, 96, 1)
        a, b = result.looks[0].texture(), result.looks[1].texture()
        gaps[alpha] = float((a - b).abs().amax(0)[painted].mean())
        assert result.metrics["fill"]["coupled_looks"] == (2 if alpha else 1)
    assert gaps[0.0] > 0.5, gaps  # red against blue
    assert gaps[0.97] < 0.2 * gaps[0.0], gaps  # measured: 0.71 -> 0.007
