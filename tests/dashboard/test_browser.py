"""The dashboard in a real browser (Debian's Chromium driven by Playwright) against the service in
embedded mode with the ``tiny`` model, started by the fixture."""

from __future__ import annotations

import base64
import io
import json
import os
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from PIL import Image

from engine.io.glb import mesh_glb_bytes
from engine.io.samples import torus
from service.domain.settings import hash_key
from service.testing.harness import service_env, start_api
from tests.conftest import texture_artifacts

pytestmark = pytest.mark.slow
CHROMIUM = "/usr/bin/chromium"
KEY = "dashboard-key-1"
ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--enable-unsafe-swiftshader",
    "--use-angle=swiftshader",
]
FAST = {
    "#f-model": "tiny",
    "#f-steps": "3",
    "#f-views": "4",
    "#f-texture_size": "512",
    "#f-resolution": "128",
    "#f-invert_steps": "2",
}
IGNORED = ("GPU stall", "Failed to load resource")  # driver chatter; failed requests are asserted elsewhere


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    env = service_env(
        None,  # embedded mode: the API and both workers in one process
        f"file://{tmp_path_factory.mktemp('d')}",
        MESHTEX_API_KEYS=f"ui={hash_key(KEY)}",
        MESHTEX_WORKER_HEARTBEAT_S="0.5",
        # one read of a key's uploads at a time: the materials picker's read and the submit's overlap,
        # and the form waits its turn (429 too_many_validations, retried)
        MESHTEX_MAX_VALIDATIONS_PER_KEY="1",
    )
    proc, base = start_api(env, tmp_path_factory.mktemp("log") / "serve.log", ready_path="/readyz")
    yield base
    proc.stop()


@pytest.fixture(scope="module")
def browser():
    if not Path(CHROMIUM).exists():
        if os.environ.get("CI"):
            pytest.fail("chromium is not installed (scripts/bootstrap.sh --dev installs it)")
        pytest.skip("chromium is not installed")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        yield b
        b.close()


@pytest.fixture
def page(browser, server, artifacts):
    context = browser.new_context(viewport={"width": 1280, "height": 900})
    pg = context.new_page()
    pg.errors = []
    pg.on(
        "console",
        lambda m: pg.errors.append(m.text) if m.type == "error" and not m.text.startswith(IGNORED) else None,
    )
    pg.on("pageerror", lambda e: pg.errors.append(str(e)))
    pg.goto(server + "/")
    pg.fill("#api-key", KEY)
    pg.click("#key-form button")
    pg.wait_for_selector("#f-steps")
    yield pg
    context.close()


@pytest.fixture(scope="module")
def mesh_file(tmp_path_factory) -> Path:
    mesh = torus(segments=16, rings=8, texture_size=32)
    path = tmp_path_factory.mktemp("m") / "donut.glb"
    path.write_bytes(mesh_glb_bytes(mesh, mesh.materials[0].image[..., :3]))
    return path


def wait_js(page, expression: str, timeout: float = 60.0) -> None:
    """Poll an expression in the page until it is true (``page.wait_for_function`` compiles its
    predicate with eval, which the dashboard's CSP forbids, as it should)."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        if page.evaluate(f"() => {{ try {{ return !!({expression}); }} catch (e) {{ return false; }} }}"):
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {expression}; page errors: {getattr(page, 'errors', [])}")


def fill_fast(page, mesh_file: Path, prompt: str, **extra) -> None:
    page.set_input_files("#f-file", str(mesh_file))
    page.fill("#f-prompt", prompt)
    for sel, value in {**FAST, **extra}.items():
        if sel == "#f-model":
            page.select_option(sel, value)
        else:
            page.fill(sel, value)


def submitted_job(page) -> str:
    """Submit the form; the dashboard goes to the new job's page: its id."""
    page.click("#submit-button")
    try:
        wait_js(page, "location.hash.startsWith('#/jobs/') && location.hash.length === 43", timeout=90)
    except AssertionError:
        shown = page.eval_on_selector_all(".error", "els => els.map(e => e.textContent).filter(Boolean)")
        raise AssertionError(f"the form stayed, saying {shown}") from None
    return page.evaluate("location.hash.slice(7)")


def test_submit_watch_and_inspect_a_job(page, server, mesh_file, artifacts):
    fill_fast(page, mesh_file, "a glazed donut", **{"#f-steps": "120"})
    boxes = page.eval_on_selector_all("#f-outputs input", "els => els.map(e => [e.value, e.checked])")
    assert boxes == [["glb", True], ["zip", True], ["png", True], ["usdz", False]]
    page.check("#f-outputs input[value=usdz]")
    submitted_job(page)
    # the job's page at once: its input and parameters, then its stages as they pass, no broken image
    page.wait_for_selector("#job-input")
    wait_js(page, "document.querySelector('#job-input').textContent.includes('donut.glb')")
    assert json.loads(page.inner_text("#manifest"))["prompt"] == "a glazed donut"
    page.wait_for_selector("body[data-job-status=running]", timeout=60000)
    wait_js(page, "document.querySelector('#timeline li.running[data-stage=diffuse]')", timeout=120)
    assert page.locator("#preview").is_hidden() and page.locator("#views").is_hidden()
    assert "appears when" in page.inner_text("[data-pending-for='preview.png']")
    page.screenshot(path=str(artifacts / "dashboard_job_running.png"), full_page=True)
    seen = set()
    deadline = time.time() + 180
    while time.time() < deadline:
        bar = page.locator("#job-progress .progress")
        seen.add((bar.get_attribute("data-stage"), int(bar.get_attribute("aria-valuenow"))))
        if page.evaluate("document.body.dataset.jobStatus") == "succeeded":
            break
        time.sleep(0.1)
    assert page.evaluate("document.body.dataset.jobStatus") == "succeeded"
    wait_js(page, "document.querySelector('#job-progress .progress').getAttribute('aria-valuenow') === '100'")
    values = sorted(v for _, v in seen) + [100]
    assert len(set(values)) >= 3  # the bar moved, then reached done
    assert "diffuse" in {s for s, _ in seen} or len(seen) > 3
    page.wait_for_selector("#viewer[data-ready=true]", timeout=60000)
    wait_js(page, "document.querySelector('#preview').naturalWidth > 0")
    shot = Image.open(io.BytesIO(page.locator("#viewer canvas").screenshot()))
    pixels = np.asarray(shot.convert("RGB"), np.float32)
    assert pixels.std() > 5.0, "the 3D viewer drew a blank canvas"
    links = page.locator("a.download")
    names = links.all_inner_texts()
    assert set(names) >= texture_artifacts(("glb", "zip", "png", "usdz"))
    for i in range(links.count()):
        resp = page.request.get(
            server + links.nth(i).get_attribute("href"), headers={"Authorization": f"Bearer {KEY}"}
        )
        assert resp.status == 200, names[i]
    assert "coverage" in page.inner_text("#metrics")
    assert "diffuse" in page.inner_text("#timeline")
    manifest = json.loads(page.inner_text("#manifest"))
    assert manifest["params"]["prompt"] == "a glazed donut"
    page.screenshot(path=str(artifacts / "dashboard_job.png"), full_page=True)
    # the list shows the job with its input's name and its preview
    page.click("a[href='#/']")
    row = page.locator("li.job", has_text="a glazed donut").first
    row.wait_for()
    assert "donut.glb" in row.inner_text() and row.get_attribute("data-status") == "succeeded"
    wait_js(page, "document.querySelector('li.job img.thumb').naturalWidth > 0")
    page.screenshot(path=str(artifacts / "dashboard_list.png"), full_page=True)
    assert page.errors == []


def canvas_pixels(page) -> np.ndarray:
    """The viewer's canvas as it is drawn (the renderer keeps its drawing buffer), as float RGB."""
    url = page.evaluate("document.querySelector('#viewer canvas').toDataURL('image/png')")
    png = base64.b64decode(url.split(",", 1)[1])
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), np.float32)


def test_a_job_with_looks_switches_its_materials_in_the_viewer(page, server, mesh_file, artifacts):
    """Looks typed as NAME=PROMPT lines (no prompt) become params.variants; the job page's viewer lists
    them and, choosing one, draws the model with that look's material (KHR_materials_variants)."""
    fill_fast(page, mesh_file, "")
    page.fill("#f-variants", "wood=a carved oak donut\nWood=a pine donut")  # names are distinct ignoring case
    page.click("#submit-button")
    assert "Line 2" in page.inner_text("[data-error-for=variants]")
    page.fill("#f-variants", "wood=a carved oak donut\n\ngold=a polished gold donut\n")
    job_id = submitted_job(page)
    headers = {"Authorization": f"Bearer {KEY}"}
    page.wait_for_selector("body[data-job-status=succeeded], body[data-job-status=failed]", timeout=240000)
    job = httpx.get(f"{server}/v1/jobs/{job_id}", headers=headers).json()
    assert job["status"] == "succeeded", job.get("error")
    assert job["params"].get("prompt") is None
    assert [(v["name"], v["prompt"]) for v in job["params"]["variants"]] == [
        ("wood", "a carved oak donut"),
        ("gold", "a polished gold donut"),
    ]
    assert [v["name"] for v in job["metrics"]["variants"]] == ["wood", "gold"]

    page.wait_for_selector("#viewer[data-ready=true]", timeout=60000)
    assert page.is_visible("#variant-select")
    options = page.eval_on_selector_all("#variant-select option", "els => els.map(e => e.textContent)")
    assert options == ["wood", "gold"]
    assert page.get_attribute("#viewer", "data-variant") == "wood"
    wood = canvas_pixels(page)
    assert wood.std() > 5.0, "the 3D viewer drew a blank canvas"
    page.locator("#viewer canvas").screenshot(path=str(artifacts / "dashboard_variant_wood.png"))

    page.select_option("#variant-select", label="gold")
    page.wait_for_selector("#viewer[data-variant=gold]", timeout=30000)
    gold = canvas_pixels(page)
    page.locator("#viewer canvas").screenshot(path=str(artifacts / "dashboard_variant_gold.png"))
    changed = np.abs(gold - wood).max(axis=2) > 8  # pixels whose colour moved visibly
    assert gold.shape == wood.shape and changed.mean() > 0.01, f"{changed.mean():.4f} of the pixels changed"

    page.select_option("#variant-select", label="wood")
    page.wait_for_selector("#viewer[data-variant=wood]", timeout=30000)
    back = canvas_pixels(page)
    assert np.abs(back - wood).mean() < 0.5, "switching back did not draw the first look again"
    page.screenshot(path=str(artifacts / "dashboard_variants.png"), full_page=True)
    assert page.errors == []


def test_bad_upload_shows_the_api_error_next_to_the_file_field(page, tmp_path):
    junk = tmp_path / "notes.obj"
    junk.write_bytes(b"\x00\x01 this is not a mesh" * 20)
    page.set_input_files("#f-file", str(junk))
    page.fill("#f-prompt", "x")
    page.click("#submit-button")
    file_error = page.locator("[data-error-for=file]")
    file_error.wait_for()
    wait_js(page, "document.querySelector('[data-error-for=file]').textContent.length > 0")
    assert "not a mesh" in file_error.inner_text() and "unsupported_media_type" in file_error.inner_text()
    assert page.inner_text("[data-error-for=prompt]") == ""
    assert page.errors == []


def test_the_quality_preset_is_a_choice_and_preset_fields_start_empty(page, server, mesh_file):
    options = page.eval_on_selector_all("#f-quality option", "els => els.map(e => e.value)")
    assert options == ["", "draft", "standard", "high"]  # "" = the server's default
    assert page.input_value("#f-latent_texture_size") == ""
    assert page.get_attribute("#f-latent_texture_size", "placeholder") == "preset"
    assert "draft 128" in page.inner_text("label[for=f-latent_texture_size] ~ small")
    fill_fast(page, mesh_file, "a preset donut")
    page.select_option("#f-quality", "high")
    job_id = submitted_job(page)
    headers = {"Authorization": f"Bearer {KEY}"}
    params = httpx.get(f"{server}/v1/jobs/{job_id}", headers=headers).json()["params"]
    # the choice is sent; a field left empty is not, so the preset fills it
    assert params["quality"] == "high" and params["steps"] == 3 and params["latent_texture_size"] is None
    assert page.errors == []


def test_bad_parameter_error_lands_next_to_its_field(page, mesh_file):
    fill_fast(page, mesh_file, "x", **{"#f-guidance_scale": "99"})
    page.click("#submit-button")
    wait_js(page, "document.querySelector('[data-error-for=guidance_scale]').textContent.length > 0")
    assert "50" in page.inner_text("[data-error-for=guidance_scale]")
    assert page.errors == []


def test_cancel_a_running_job_from_its_page(page, mesh_file):
    fill_fast(page, mesh_file, "a slow donut", **{"#f-steps": "200"})
    submitted_job(page)
    page.wait_for_selector("body[data-job-status=running]", timeout=60000)
    page.click("#cancel")
    page.wait_for_selector("body[data-job-status=canceled]", timeout=60000)
    assert page.inner_text("#job-status") == "canceled"
    # deleted from its page, the job's address says it is gone, with no live buttons
    job_url = page.url
    page.once("dialog", lambda d: d.accept())
    page.click("#delete")
    page.wait_for_selector("#jobs")
    page.goto(job_url)
    page.wait_for_selector("#job-gone")
    assert "no longer exists" in page.inner_text("#job-gone")
    assert page.locator("#cancel").count() == 0 and page.locator("#delete").count() == 0
    assert page.errors == []


def test_materials_from_the_file_an_exact_seed_and_the_servers_warning(page, server, tmp_path, artifacts):
    """The form lists the chosen file's own materials (POST /v1/inspect) and sends the ticked ones;
    a seed beyond 2^53 goes exactly; a texture far finer than the views shows the server's warning."""
    from tests.engine.scenes import write_scene_glb

    scene = write_scene_glb(tmp_path / "car.glb")
    hint = page.inner_text("label[for=f-seed] ~ small")
    assert "9223372036854775807" in hint and "9223372036854776000" not in hint
    assert "letters, digits, _ or -" in page.inner_text("#variants-hint")
    fill_fast(page, scene, "a red car", **{"#f-texture_size": "4096", "#f-seed": "9223372036854775807"})
    page.wait_for_selector("#materials-field:not([hidden])")
    names = page.eval_on_selector_all("#materials-choices input", "els => els.map(e => e.value)")
    assert names == ["paint", "rubber"]
    page.check("#materials-choices input[value=paint]")
    job_id = submitted_job(page)
    page.wait_for_selector("#job-warnings li[data-code=texture_size_beyond_views]")
    assert "texture_size 4096" in page.inner_text("#job-warnings")
    page.screenshot(path=str(artifacts / "dashboard_job_warning.png"), full_page=True)
    headers = {"Authorization": f"Bearer {KEY}"}
    job = httpx.get(f"{server}/v1/jobs/{job_id}", headers=headers)
    assert job.json()["params"]["materials"] == ["paint"]
    assert '"seed":9223372036854775807' in job.text.replace(" ", "")  # exact, not rounded to a double
    httpx.post(f"{server}/v1/jobs/{job_id}/cancel", headers=headers)  # its 4096 bake is not the point here
    assert page.errors == []


def test_concept_art_for_a_view_goes_with_the_job_and_comes_back_beside_the_result(
    page, server, tmp_path, glctx, artifacts
):
    """An image chosen for the front view is sent as a reference part; the job's page shows it beside
    the result seen from the front, with its fitted overlap."""
    from engine.io.samples import concept_art as render
    from engine.io.samples import cup

    shape = cup(segments=24)
    mesh = tmp_path / "cup.glb"
    mesh.write_bytes(mesh_glb_bytes(shape, shape.materials[0].image[..., :3]))
    (tmp_path / "front.png").write_bytes(render(glctx, shape, (0, 0)))
    fill_fast(page, mesh, "a glazed cup")
    page.set_input_files("#reference-inputs input[data-view=front]", str(tmp_path / "front.png"))
    job_id = submitted_job(page)
    page.wait_for_selector("#references-panel:not([hidden])")
    wait_js(page, "document.body.dataset.jobStatus === 'succeeded'", timeout=180)
    page.wait_for_selector("#references:not([hidden])", timeout=60000)
    wait_js(page, "document.querySelector('#reference-fit').textContent.includes('overlap')")
    assert page.inner_text("#reference-fit").startswith("front")
    page.screenshot(path=str(artifacts / "dashboard_references.png"), full_page=True)
    job = httpx.get(f"{server}/v1/jobs/{job_id}", headers={"Authorization": f"Bearer {KEY}"}).json()
    assert job["params"]["references"] == [{"view": "front", "image": "front-front.png", "look": None}]
    assert "references.png" in job["artifacts"] and job["metrics"]["references"][0]["iou"] > 0.95
    assert page.errors == []


def test_without_a_key_the_page_says_so(browser, server):
    context = browser.new_context()
    pg = context.new_page()
    pg.goto(server + "/")
    pg.wait_for_selector("#notice:not([hidden])")
    assert "API key" in pg.inner_text("#notice")
    context.close()


def test_phone_width_and_keyboard(browser, server, artifacts):
    context = browser.new_context(viewport={"width": 390, "height": 844}, is_mobile=True)
    pg = context.new_page()
    pg.goto(server + "/")
    pg.fill("#api-key", KEY)
    pg.keyboard.press("Enter")
    pg.wait_for_selector("#f-steps")
    overflow = pg.evaluate("document.scrollingElement.scrollWidth - window.innerWidth")
    assert overflow <= 1, f"{overflow}px of horizontal overflow at phone width"
    reached = False
    for _ in range(60):
        pg.keyboard.press("Tab")
        if pg.evaluate("document.activeElement && document.activeElement.id") == "submit-button":
            reached = True
            break
    assert reached, "the submit button is not reachable with the keyboard"
    pg.screenshot(path=str(artifacts / "dashboard_phone.png"), full_page=True)
    context.close()


def test_docs_renders_every_operation_from_this_origin(browser, server, artifacts):
    """/docs is Swagger UI from the package: under the self-only CSP it renders the spec's operations,
    with no request to another origin and no CSP refusal in the console."""
    context = browser.new_context(viewport={"width": 1280, "height": 900})
    pg = context.new_page()
    errors: list[str] = []
    elsewhere: list[str] = []
    pg.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    pg.on("pageerror", lambda e: errors.append(str(e)))
    pg.on("response", lambda r: errors.append(f"{r.status} {r.url}") if r.status >= 400 else None)
    pg.on(
        "request",
        lambda r: None if r.url.startswith((server + "/", "data:", "blob:")) else elsewhere.append(r.url),
    )
    pg.goto(server + "/docs")
    pg.wait_for_selector('.opblock-post .opblock-summary-path[data-path="/v1/jobs"]')
    spec = httpx.get(f"{server}/openapi.json").json()
    wanted = sum(len(ops) for ops in spec["paths"].values())
    assert pg.locator(".opblock").count() == wanted
    assert "POST" in pg.inner_text(".opblock-post .opblock-summary")
    pg.screenshot(path=str(artifacts / "docs.png"))
    assert elsewhere == [] and errors == [], (elsewhere, errors)
    context.close()


def test_swagger_ui_try_it_out_submits_a_job(browser, server, mesh_file, artifacts):
    """/docs' "Try it out" on POST /v1/jobs sends params as a JSON file part (named blob): the server
    takes it and answers 202."""
    context = browser.new_context(viewport={"width": 1280, "height": 1600})
    pg = context.new_page()
    pg.goto(server + "/docs")
    pg.click("button.authorize")
    field = pg.locator(".auth-container").filter(has_text="bearer").locator("input").first
    field.fill(KEY)
    pg.locator(".auth-container").filter(has_text="bearer").locator("button.authorize").first.click()
    pg.click("button.close-modal")
    op = pg.locator(".opblock-post").filter(has=pg.locator('.opblock-summary-path[data-path="/v1/jobs"]'))
    op.locator(".opblock-summary").click()
    op.locator("button.try-out__btn").click()
    params = {"prompt": "a donut from the docs", "model": "tiny", "steps": 2, "views": 2, "resolution": 128}
    params.update(texture_size=512, invert_steps=1, fill_views=0)
    op.locator('tr[data-property-name="params"] textarea').fill(json.dumps(params))
    op.locator('tr[data-property-name="file"] input[type=file]').set_input_files(str(mesh_file))
    with pg.expect_response(lambda r: r.url.endswith("/v1/jobs") and r.request.method == "POST") as sent:
        op.locator("button.execute").click()
    resp = sent.value
    pg.screenshot(path=str(artifacts / "docs_try_it_out.png"), full_page=True)
    assert resp.status == 202, resp.text()
    assert resp.json()["params"]["prompt"] == "a donut from the docs"
    context.close()
