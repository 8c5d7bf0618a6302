// meshtex dashboard: uses only the public /v1 API (and /openapi.json for the parameter bounds).
import { STAGES, TERMINAL, state, $, el, authHeaders, ApiError, api, explain, notice, fmtSeconds, age, duration, progressBar, blobUrl, followEvents, jobLabel } from "./common.js";
import { renderJob } from "./job.js";

const FORM_PARAMS = ["model", "quality", "seed", "views", "fill_views", "camera_layout", "guidance_scale", "steps", "sh_order", "alpha",
  "resolution", "invert_steps",
  "latent_texture_size", "texture_size", "uv", "outputs", "variant_alpha"];
const VARIANT_NAME = /^[A-Za-z0-9][A-Za-z0-9_-]{0,63}$/;

// ---------------------------------------------------------------------------------------------------
// home: submit form and jobs list

async function loadSchema() {
  if (state.schema) return state.schema;
  const resp = await fetch("/openapi.json");
  state.schema = (await resp.json()).components.schemas;
  return state.schema;
}

// a parameter whose unset value (null) means "from the quality preset" or "the server's default"
function presetHint(prop) {
  const m = /\(([^)]*)\)/.exec(prop.description || "");
  return m ? `preset: ${m[1]}` : "server default";
}

function paramField(name, prop) {
  const id = `f-${name}`;
  const label = name.replace(/_/g, " ");
  if (prop.type === "array" && prop.items && prop.items.enum) {  // a set of choices: one checkbox each
    const boxes = prop.items.enum.map((opt) => el("label", { class: "choice" },
      el("input", { type: "checkbox", name, value: opt, ...((prop.default || []).includes(opt) ? { checked: "" } : {}) }),
      ` ${opt}`));
    return el("div", { class: "field", id }, el("span", { class: "label" }, label), el("div", {}, ...boxes),
      el("small", { class: "hint" }, `default ${(prop.default || []).join(", ")}`),
      el("p", { class: "error", "data-error-for": name }));
  }
  const kinds = prop.anyOf || [];
  const options = prop.enum || kinds.flatMap((a) => a.enum || (a.const !== undefined ? [a.const] : []));
  const nullable = kinds.some((a) => a.type === "null");
  const num = kinds.find((a) => a.type === "integer" || a.type === "number") || {};
  let input;
  let hint = nullable ? presetHint(prop) : `default ${prop.default}`;
  if (prop.enum || (prop.type === "integer" && options.length) || (options.length && !num.type)) {
    input = el("select", { id, name });
    if (nullable) input.append(el("option", { value: "" }, "server default"));
    for (const opt of prop.enum || options) input.append(el("option", { value: String(opt) }, String(opt)));
    input.value = prop.default === null ? "" : String(prop.default);
  } else if (nullable && num.type && !options.length) {
    const step = num.type === "integer" ? "1" : "any";
    input = el("input", { id, name, type: "number", step, value: "", placeholder: "preset",
      min: num.minimum, max: num.maximum });
    hint += `; ${num.minimum}–${num.maximum}`;
    input.dataset.kind = num.type;
  } else if (prop.anyOf) {
    input = el("input", { id, name, value: prop.default === null ? "" : String(prop.default),
      inputmode: "numeric", placeholder: nullable ? "preset" : "" });
    hint += `; "auto" or ${num.minimum}–${num.maximum}`;
  } else {
    const step = prop.type === "integer" ? "1" : "any";
    input = el("input", { id, name, type: "number", step, value: String(prop.default),
      min: prop.minimum, max: prop.maximum });
    if (prop.minimum !== undefined) hint += `; ${prop.minimum}–${bound(prop.maximum)}`;
    if (prop.maximum > Number.MAX_SAFE_INTEGER) {  // a number input would round such values: digits
      input = el("input", { id, name, value: String(prop.default), inputmode: "numeric", pattern: "[0-9]*" });
      input.dataset.kind = "bigint";
    }
  }
  input.dataset.kind ||= prop.type || (prop.anyOf && num.type ? "mixed" : "string");
  return el("div", { class: "field" }, el("label", { for: id }, label), input,
    el("small", { class: "hint" }, hint), el("p", { class: "error", "data-error-for": name }));
}

// a bound as the schema means it: 2^63 - 1 arrives rounded to a double, so it is written out
function bound(v) { return v > Number.MAX_SAFE_INTEGER ? "2⁶³ − 1 (9223372036854775807)" : String(v); }

// the params as JSON, with the integers typed as digits kept exact (a double holds 53 bits)
function paramsJson(params) {
  const exact = [];
  const text = JSON.stringify(params, (k, v) => (v && typeof v === "object" && v.digits !== undefined
    ? `@@exact${exact.push(v.digits) - 1}@@` : v));
  return text.replace(/"@@exact(\d+)@@"/g, (_, i) => exact[Number(i)]);
}

function clearErrors(form) { for (const p of form.querySelectorAll(".error")) p.textContent = ""; }

function showProblem(form, err) {
  if (!(err instanceof ApiError)) { $("[data-error-for=form]", form).textContent = explain(err); return; }
  const errors = err.problem.errors || [];
  let placed = false;
  for (const e of errors) {
    const field = (e.field || "").replace(/^params\.?/, "").split(".")[0] || "form";
    const slot = form.querySelector(`[data-error-for="${field}"]`);
    if (slot) { slot.textContent = field === "file" ? explain(err) : (e.message || err.problem.detail); placed = true; }
  }
  if (!placed) {
    const target = ["empty_file", "unsupported_media_type", "parse_error", "file_too_large", "too_many_faces",
      "zero_area", "no_faces", "non_finite", "unsafe_path", "unsupported_extension"].includes(err.problem.code) ? "file" : "form";
    form.querySelector(`[data-error-for="${target}"]`).textContent = explain(err);
  }
}

// the looks textarea: one NAME=PROMPT a line (blank lines skipped); throws an Error that says which line is wrong
function parseVariants(text, withPrompt) {
  const variants = [];
  const seen = new Set(withPrompt ? ["default"] : []);
  for (const [i, line] of text.split("\n").entries()) {
    if (!line.trim()) continue;
    const cut = line.indexOf("=");
    const name = cut >= 0 ? line.slice(0, cut).trim() : "";
    const prompt = cut >= 0 ? line.slice(cut + 1).trim() : "";
    if (!prompt) throw new Error(`Line ${i + 1}: write NAME=PROMPT.`);
    if (!VARIANT_NAME.test(name)) {
      throw new Error(`Line ${i + 1}: a look's name is 1–64 letters, digits, _ or - (starting with a letter or digit).`);
    }
    if (seen.has(name.toLowerCase())) {
      throw new Error(`Line ${i + 1}: the name ${name} is taken${withPrompt ? " (the prompt is the look \"default\")" : ""}.`);
    }
    seen.add(name.toLowerCase());
    variants.push({ name, prompt });
  }
  return variants;
}

class FieldError extends Error { constructor(field, message) { super(message); this.field = field; } }

function collectParams(form, variants = []) {
  const params = {};
  const picked = [...form.querySelectorAll('[name="materials"]:checked')].map((b) => b.value);
  if (picked.length) params.materials = picked.map((v) => (/^#\d+$/.test(v) ? Number(v.slice(1)) : v));
  if (form.prompt.value.trim()) params.prompt = form.prompt.value.trim();
  if (variants.length) params.variants = variants;
  if (form.negative_prompt.value.trim()) params.negative_prompt = form.negative_prompt.value.trim();
  for (const name of FORM_PARAMS) {
    const input = form.querySelector(`[name="${name}"]`);
    if (input && input.type === "checkbox") {
      params[name] = [...form.querySelectorAll(`[name="${name}"]:checked`)].map((b) => b.value);
      continue;
    }
    if (!input || input.value === "") continue;
    const raw = input.value.trim();
    if (input.dataset.kind === "bigint") {
      if (!/^\d+$/.test(raw)) throw new FieldError(name, "Write a whole number of digits.");
      params[name] = { digits: raw.replace(/^0+(?=\d)/, "") };
    } else if (input.dataset.kind === "integer") params[name] = Number.parseInt(raw, 10);
    else if (input.dataset.kind === "number") params[name] = Number(raw);
    else if (input.dataset.kind === "mixed") params[name] = raw === "auto" ? "auto" : Number(raw);
    else params[name] = /^\d+$/.test(raw) && name === "sh_order" ? Number(raw) : raw;
  }
  return params;
}

async function renderHome(view) {
  view.replaceChildren($("#tpl-home").content.cloneNode(true));
  const form = $("#submit-form");
  const fields = $("#param-fields");
  try {
    const schema = await loadSchema();
    const props = schema.TextureJobParams.properties;
    for (const name of FORM_PARAMS) if (props[name]) fields.append(paramField(name, props[name]));
  } catch (err) { notice(`The parameter schema cannot be loaded (${err.message}).`); }

  const file = $("#f-file");
  const drop = $("#drop");
  const showName = () => {
    $("#drop-name").textContent = file.files[0] ? file.files[0].name : "Drop a file here or choose one";
    inspectMaterials(file.files[0]);
  };
  file.addEventListener("change", showName);
  drop.addEventListener("dragover", (e) => { e.preventDefault(); drop.classList.add("over"); });
  drop.addEventListener("dragleave", () => drop.classList.remove("over"));
  drop.addEventListener("drop", (e) => {
    e.preventDefault(); drop.classList.remove("over");
    if (e.dataTransfer.files.length) { file.files = e.dataTransfer.files; showName(); }
  });
  drop.addEventListener("keydown", (e) => { if (e.key === "Enter" || e.key === " ") { e.preventDefault(); file.click(); } });

  form.addEventListener("submit", async (e) => {
    e.preventDefault();
    clearErrors(form);
    if (!file.files[0]) { $("[data-error-for=file]", form).textContent = "Choose a mesh file."; return; }
    let variants;
    try { variants = parseVariants(form.variants.value, !!form.prompt.value.trim()); }
    catch (err) { $("[data-error-for=variants]", form).textContent = err.message; return; }
    if (!form.prompt.value.trim() && !variants.length) {
      $("[data-error-for=prompt]", form).textContent = "Write a prompt, or some looks below.";
      return;
    }
    let params;
    try { params = collectParams(form, variants); } catch (err) {
      if (!(err instanceof FieldError)) throw err;
      $(`[data-error-for="${err.field}"]`, form).textContent = err.message;
      return;
    }
    // concept art: one image a view, each sent as a part named by its entry of params.references
    const art = [...form.querySelectorAll("#reference-inputs input[type=file]")].filter((i) => i.files[0]);
    if (art.length) {
      params.references = art.map((i) => ({ view: i.dataset.view, image: `${i.dataset.view}-${i.files[0].name}` }));
    }
    await inspection;  // the server reads a key's uploads one or two at a time: let the picker's read end
    const body = new FormData();
    body.append("params", paramsJson(params));
    body.append("file", file.files[0]);
    for (const i of art) body.append("reference", i.files[0], `${i.dataset.view}-${i.files[0].name}`);
    const button = $("#submit-button");
    button.disabled = true;
    try {
      const resp = await postWhenRead("/v1/jobs", body);
      const job = await resp.json();
      location.hash = `#/jobs/${job.id}`;  // its page: parameters, stages and outputs as they come
    } catch (err) {
      showProblem(form, err);
    } finally {
      button.disabled = false;
    }
  });

  $("#status-filter").addEventListener("change", () => refreshJobs(true));
  $("#more").addEventListener("click", () => refreshJobs(false, true));
  await refreshJobs(true);
  const timer = setInterval(() => refreshJobs(false), 1000);
  state.stop.push(() => clearInterval(timer));
}

// a POST of an upload that waits out the server's readers when they are all busy with this key's (or
// everyone's) uploads (429 too_many_validations, 503 validation_busy: Retry-After), a few times
async function postWhenRead(path, body, tries = 6) {
  for (let i = 1; ; i++) {
    try { return await api(path, { method: "POST", body }); } catch (err) {
      const busy = err instanceof ApiError && ["too_many_validations", "validation_busy"].includes(err.problem.code);
      if (!busy || i >= tries) throw err;
      const wait = Number(err.problem.retry_after || 0) || 2;
      await new Promise((r) => setTimeout(r, Math.min(wait, 5) * 1000));
    }
  }
}

// the chosen file's materials, from POST /v1/inspect (read as an upload is, nothing kept): one box each
let inspecting = 0;
let inspection = Promise.resolve();  // the read in flight: a submit waits for it (one read a key at a time)
function inspectMaterials(chosen) {
  inspection = readMaterials(chosen).catch(() => {});
  return inspection;
}

async function readMaterials(chosen) {
  const field = $("#materials-field");
  const box = $("#materials-choices");
  if (!field) return;
  const mine = ++inspecting;
  box.replaceChildren();
  field.hidden = true;
  if (!chosen) return;
  const body = new FormData();
  body.append("file", chosen);
  let found;
  try { found = await (await postWhenRead("/v1/inspect", body)).json(); } catch (err) {
    if (mine === inspecting) $("[data-error-for=file]").textContent = explain(err);
    return;
  }
  if (mine !== inspecting || !found.materials || found.materials.length < 2) return;  // one: nothing to choose
  const names = found.materials.map((m) => m.name);
  box.replaceChildren(...found.materials.map((m) => el("label", { class: "choice" },
    el("input", { type: "checkbox", name: "materials",
      value: names.filter((n) => n === m.name).length > 1 || !m.name ? `#${m.index}` : m.name }),
    ` ${m.name || `material ${m.index}`}`)));
  field.hidden = false;
}

let listCursor = null;
let listLimit = 20;

async function refreshJobs(reset, more = false) {
  const list = $("#jobs");
  if (!list) return;
  if (reset) listLimit = 20;
  if (more) listLimit = Math.min(100, listLimit + 20);
  const status = $("#status-filter").value;
  let data;
  try {
    data = await (await api(`/v1/jobs?limit=${listLimit}${status ? `&status=${status}` : ""}`)).json();
  } catch (err) { notice(explain(err)); return; }
  listCursor = data.next_cursor;
  $("#more").hidden = !listCursor || listLimit >= 100;
  const rows = data.items.map((job) => jobRow(job));
  list.replaceChildren(...rows);
  if (!rows.length) list.append(el("li", { class: "empty" }, "No jobs yet."));
}

function jobRow(job) {
  const thumb = el("img", { class: "thumb", alt: "", width: "64", height: "64" });
  if (job.artifacts["preview.png"]) blobUrl(job.artifacts["preview.png"]).then((u) => { thumb.src = u; }).catch(() => {});
  const prompt = jobLabel(job.params);
  return el("li", { class: "job", "data-job-id": job.id, "data-status": job.status },
    thumb,
    el("div", { class: "meta" },
      el("a", { href: `#/jobs/${job.id}`, class: "prompt" }, prompt || job.id),
      el("div", { class: "row small" }, el("span", { class: `badge ${job.status}` }, job.status),
        el("span", {}, age(job.created_at)), el("span", {}, duration(job) ? `ran ${duration(job)}` : ""),
        el("span", { class: "input-name", title: "the uploaded file" }, job.input_name || "")),
      progressBar(job)));
}

// ---------------------------------------------------------------------------------------------------
// routing

async function route() {
  for (const stop of state.stop.splice(0)) stop();
  notice("");
  delete document.body.dataset.jobStatus;
  const view = $("#view");
  const match = location.hash.match(/^#\/jobs\/([0-9a-f-]{36})$/);
  if (match) await renderJob(view, match[1]);
  else await renderHome(view);
}

$("#api-key").value = state.key;
$("#key-form").addEventListener("submit", (e) => {
  e.preventDefault();
  state.key = $("#api-key").value.trim();
  if (state.key) localStorage.setItem("meshtex.apiKey", state.key);
  else localStorage.removeItem("meshtex.apiKey");
  state.blobs.clear();
  notice("API key saved.", "ok");
  route();
});
window.addEventListener("hashchange", route);
window.addEventListener("unhandledrejection", (e) => { e.preventDefault(); notice(explain(e.reason)); });
route();
