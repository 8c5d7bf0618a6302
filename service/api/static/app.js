// meshtex dashboard: uses only the public /v1 API (and /openapi.json for the parameter bounds).
const STAGES = ["load", "uv", "cameras", "rasterize", "diffuse", "invert", "fill", "bake", "export"];
const FORM_PARAMS = ["model", "quality", "seed", "views", "fill_views", "camera_layout", "guidance_scale", "steps", "sh_order", "alpha",
  "resolution", "invert_steps",
  "latent_texture_size", "texture_size", "uv", "outputs", "variant_alpha"];
const VARIANT_NAME = /^[A-Za-z0-9][A-Za-z0-9_-]{0,63}$/;
const TERMINAL = ["succeeded", "failed", "canceled"];
const state = { key: localStorage.getItem("meshtex.apiKey") || "", schema: null, stop: [], blobs: new Map() };

const $ = (sel, root = document) => root.querySelector(sel);
const el = (tag, attrs = {}, ...kids) => {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === "class") node.className = v;
    else if (k === "style") {  // through the CSSOM: the page's CSP refuses style attributes
      for (const decl of String(v).split(";")) {
        const [prop, ...rest] = decl.split(":");
        if (prop.trim()) node.style.setProperty(prop.trim(), rest.join(":").trim());
      }
    }
    else if (k.startsWith("on")) node.addEventListener(k.slice(2), v);
    else if (v !== undefined && v !== null) node.setAttribute(k, v);
  }
  for (const kid of kids) if (kid !== null && kid !== undefined) node.append(kid);
  return node;
};

function authHeaders() { return state.key ? { Authorization: `Bearer ${state.key}` } : {}; }

class ApiError extends Error {
  constructor(status, problem) { super(problem.detail || `HTTP ${status}`); this.status = status; this.problem = problem; }
}

async function api(path, opts = {}) {
  const resp = await fetch(path, { ...opts, headers: { ...authHeaders(), ...(opts.headers || {}) } });
  if (!resp.ok) {
    let problem;
    try { problem = await resp.json(); } catch { problem = { code: `http_${resp.status}`, detail: resp.statusText }; }
    problem.retry_after = resp.headers.get("Retry-After");
    throw new ApiError(resp.status, problem);
  }
  return resp;
}

function explain(err) {
  if (!(err instanceof ApiError)) return `The server cannot be reached (${err.message}).`;
  if (err.status === 401) return "This server needs an API key: enter it at the top and save.";
  if (err.status === 403) return "This API key may not do that.";
  if (err.status === 404) return "Not found: it does not exist, or it belongs to another API key.";
  return `${err.problem.detail} (${err.problem.code})`;
}

function notice(message, kind = "error") {
  const box = $("#notice");
  if (!message) { box.hidden = true; box.textContent = ""; return; }
  box.hidden = false;
  box.className = `notice ${kind}`;
  box.textContent = message;
}

function fmtSeconds(s) {
  if (s === null || s === undefined || Number.isNaN(s)) return "";
  if (s < 60) return `${s.toFixed(s < 10 ? 1 : 0)} s`;
  const m = Math.floor(s / 60);
  return m < 60 ? `${m} min ${Math.round(s % 60)} s` : `${Math.floor(m / 60)} h ${m % 60} min`;
}

function age(iso) { return iso ? fmtSeconds((Date.now() - Date.parse(iso)) / 1000) + " ago" : ""; }

function duration(job) {
  if (!job.started_at || job.status === "queued") return "";  // a requeued job has not run yet this time
  const end = job.finished_at ? Date.parse(job.finished_at) : Date.now();
  return fmtSeconds((end - Date.parse(job.started_at)) / 1000);
}

function progressBar(job) {
  const p = job.progress || {};
  const done = job.status === "succeeded";
  const fraction = done ? 1 : (p.fraction || 0);
  const label = done ? "done" : job.status === "running"
    ? `${p.stage || "starting"} ${p.total ? `${p.step}/${p.total}` : ""}${p.eta_s != null ? ` · ETA ${fmtSeconds(p.eta_s)}` : ""}`
    : job.status;
  return el("div", { class: "progress", role: "progressbar", "aria-valuemin": "0", "aria-valuemax": "100",
      "aria-valuenow": String(Math.round(fraction * 100)), "data-stage": done ? "done" : (p.stage || job.status) },
    el("div", { class: "bar", style: `width:${(fraction * 100).toFixed(1)}%` }),
    el("span", { class: "label" }, label));
}

async function blobUrl(url) {
  if (state.blobs.has(url)) return state.blobs.get(url);
  const resp = await api(url);
  const obj = URL.createObjectURL(await resp.blob());
  state.blobs.set(url, obj);
  return obj;
}

// ---------------------------------------------------------------------------------------------------
// SSE over fetch (EventSource cannot send an Authorization header); resumes with Last-Event-ID

function followEvents(jobId, onEvent) {
  const ctrl = new AbortController();
  let lastId = null;
  let stopped = false;
  (async () => {
    while (!stopped) {
      try {
        const headers = lastId ? { "Last-Event-ID": lastId } : {};
        const resp = await api(`/v1/jobs/${jobId}/events`, { headers, signal: ctrl.signal });
        const reader = resp.body.getReader();
        const decoder = new TextDecoder();
        let buf = "";
        for (;;) {
          const { value, done } = await reader.read();
          if (done) break;
          buf += decoder.decode(value, { stream: true });
          let cut;
          while ((cut = buf.indexOf("\n\n")) >= 0) {
            const block = buf.slice(0, cut);
            buf = buf.slice(cut + 2);
            const ev = {};
            for (const line of block.split("\n")) {
              if (line.startsWith("id: ")) ev.id = line.slice(4);
              else if (line.startsWith("event: ")) ev.type = line.slice(7);
              else if (line.startsWith("data: ")) ev.data = JSON.parse(line.slice(6));
            }
            if (ev.id) lastId = ev.id;
            if (ev.type) onEvent(ev);
            if (ev.type === "terminal") { stopped = true; return; }
          }
        }
        return;
      } catch (err) {
        if (stopped || ctrl.signal.aborted) return;
        if (err instanceof ApiError && err.status < 500) { notice(explain(err)); return; }
        // the server is busy (503 too_many_streams) or gone for a moment: poll until it takes us again
        onEvent({ type: "poll" });
        const wait = err instanceof ApiError ? 5000 : 1000;
        await new Promise((r) => setTimeout(r, wait));
      }
    }
  })();
  return () => { stopped = true; ctrl.abort(); };
}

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
    await inspection;  // the server reads a key's uploads one or two at a time: let the picker's read end
    const body = new FormData();
    body.append("params", paramsJson(params));
    body.append("file", file.files[0]);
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

// what a job shows as its name: the prompt, each look as NAME: PROMPT, or an images job's prompts
function jobLabel(params) {
  const parts = params.prompt ? [params.prompt] : [];
  for (const v of params.variants || []) parts.push(`${v.name}: ${v.prompt}`);
  return parts.concat(params.prompts || []).join(" | ");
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
// job page

async function renderJob(view, jobId) {
  view.replaceChildren($("#tpl-job").content.cloneNode(true));
  shownArtifacts = "";
  let job;
  try { job = await (await api(`/v1/jobs/${jobId}`)).json(); } catch (err) {
    if (err instanceof ApiError && err.status === 404) {  // deleted (or another key's): no live buttons
      view.replaceChildren(el("section", { class: "panel", id: "job-gone" },
        el("h2", {}, "No such job"),
        el("p", {}, `Job ${jobId} no longer exists: it was deleted, or it belongs to another API key.`),
        el("p", {}, el("a", { href: "#/" }, "\u2190 All jobs"))));
      return;
    }
    notice(explain(err));
    return;
  }
  const stages = [];  // [stage, start ms] from the event stream (its ids are Redis stream ids: ms-seq)
  paintJob(job);
  $("#manifest").textContent = JSON.stringify(job.params, null, 2);  // the manifest replaces it at the end
  $("#cancel").addEventListener("click", async () => {
    try { paintJob(await (await api(`/v1/jobs/${jobId}/cancel`, { method: "POST" })).json()); }
    catch (err) { notice(explain(err)); }
  });
  $("#delete").addEventListener("click", async () => {
    if (!window.confirm("Delete this job and its files?")) return;
    try { await api(`/v1/jobs/${jobId}`, { method: "DELETE" }); location.hash = "#/"; }
    catch (err) { notice(explain(err)); }
  });
  if (!TERMINAL.includes(job.status)) {
    const ticker = setInterval(() => { if (job.status === "running") paintStages(stages); }, 1000);
    state.stop.push(() => clearInterval(ticker));
    const stop = followEvents(jobId, async (ev) => {
      try {
        if (ev.type === "stage" && ev.data && ev.data.stage && ev.id) {
          stages.push([ev.data.stage, Number(ev.id.split("-")[0])]);
          paintStages(stages);
        }
        if (["progress", "stage", "status", "poll"].includes(ev.type)) {
          job = await (await api(`/v1/jobs/${jobId}`)).json();
          paintJob(job);
        }
        if (ev.type === "terminal") {
          job = await (await api(`/v1/jobs/${jobId}`)).json();
          paintJob(job);
          await loadResults(job);
        }
      } catch (err) { notice(explain(err)); }
    });
    state.stop.push(stop);
  } else {
    await loadResults(job);
  }
}

function paintJob(job) {
  if (!$("#job-title")) return;
  $("#job-title").textContent = jobLabel(job.params) || `Job ${job.id.slice(0, 8)}`;
  const badge = $("#job-status");
  badge.textContent = job.status;
  badge.className = `badge ${job.status}`;
  $("#job-progress").replaceChildren(progressBar(job));
  $("#job-error").textContent = job.error ? `${job.error.message} (${job.error.code})` : "";
  $("#cancel").disabled = TERMINAL.includes(job.status);
  const p = job.params || {};
  $("#job-input").textContent = [job.input_name, p.model && `model ${p.model}`, p.quality && `quality ${p.quality}`,
    p.texture_size && `texture ${p.texture_size}²`, p.seed !== undefined && `seed ${p.seed}`].filter(Boolean).join(" · ");
  $("#job-warnings").replaceChildren(...(job.warnings || []).map((w) =>
    el("li", { "data-code": w.code }, `${w.message} (${w.code})`)));
  document.body.dataset.jobStatus = job.status;
  paintArtifacts(job);
}

// the stages so far, from the event stream: each one's time to the next, the running one's to now
function paintStages(stages) {
  const list = $("#timeline");
  if (!list || !stages.length) return;
  const ends = stages.slice(1).map(([, t]) => t).concat([Date.now()]);
  const summed = new Map();  // a stage that comes back (the model step's load, a look's bake): one row
  stages.forEach(([s, t], i) => {
    const [d] = summed.get(s) || [0];
    summed.set(s, [d + Math.max(0, (ends[i] - t) / 1000), i === stages.length - 1]);
  });
  const spans = [...summed].map(([s, [d, now]]) => [s, d, now]);
  const total = spans.reduce((a, [, d]) => a + d, 0) || 1;
  list.replaceChildren(...spans.filter(([s]) => STAGES.includes(s)).map(([s, d, now]) =>
    el("li", { class: now ? "running" : "", "data-stage": s }, el("span", { class: "stage" }, s),
      el("span", { class: "dur" }, now ? `${fmtSeconds(d)} so far` : fmtSeconds(d)),
      el("span", { class: "tbar", style: `width:${Math.max(2, (100 * d) / total).toFixed(1)}%` }))));
}

// each artifact once it exists: its download, and the two pictures (hidden until then: no broken images)
let shownArtifacts = "";
function paintArtifacts(job) {
  const names = Object.keys(job.artifacts).sort().join("\n");
  if (!$("#downloads") || names === shownArtifacts) return;
  shownArtifacts = names;
  const downloads = $("#downloads");
  downloads.replaceChildren(...Object.entries(job.artifacts).map(([name, url]) => {
    const a = el("a", { href: url, download: name, class: "download", "data-artifact": name }, name);
    if (state.key) {
      a.addEventListener("click", async (e) => {
        e.preventDefault();
        try {
          const link = el("a", { href: await blobUrl(url), download: name });
          document.body.append(link); link.click(); link.remove();
        } catch (err) { notice(explain(err)); }
      });
    }
    return el("li", {}, a);
  }));
  if (!Object.keys(job.artifacts).length) downloads.append(el("li", { class: "pending" }, "The outputs appear here as the job makes them."));
  for (const [id, name] of [["#preview", "preview.png"], ["#views", "views.png"]]) {
    const img = $(id);
    const pending = $(`[data-pending-for="${name}"]`);
    if (!job.artifacts[name]) {
      if (TERMINAL.includes(job.status)) pending.textContent = `This job made no ${name}.`;
      continue;
    }
    blobUrl(job.artifacts[name]).then((u) => {
      if (!img.isConnected) return;  // the page has moved on
      img.src = u; img.hidden = false; pending.hidden = true;
    }).catch((err) => notice(explain(err)));
  }
}

async function loadResults(job) {
  shownArtifacts = "";
  paintArtifacts(job);
  const metrics = job.metrics || {};
  const pct = (v) => `${(v * 100).toFixed(1)} %`;
  const fillViews = (metrics.fill && metrics.fill.views) || [];
  const rows = [["coverage", metrics.coverage, pct],
    ["visible surface seen", metrics.visible_coverage, pct],
    ["… after the fill views", metrics.visible_coverage_after_fill, pct],
    ["fill views", metrics.fill && metrics.fill.cap ? fillViews.length : undefined, (v) => String(v)],
    ["cross-view spread", metrics.cross_view_spread, (v) => v.toFixed(4)],
    ["spread before inversion", metrics.cross_view_spread_before_inversion, (v) => v.toFixed(4)],
    ["seam", metrics.seam, (v) => v.toFixed(4)],
    ["reprojection PSNR", metrics.reprojection_psnr_db, (v) => `${v.toFixed(2)} dB`],
    ["latent texture", metrics.latent_texture_size, (v) => `${v}²`]];
  const looks = metrics.variants || [];
  if (looks.length) {
    rows.push(["looks", looks.map((v) => v.name).join(", "), (v) => v],
      ["looks' coupling (variant alpha)", metrics.variant_alpha, (v) => String(v)]);
  }
  $("#metrics").replaceChildren(...rows.filter(([, v]) => v !== undefined && v !== null)
    .flatMap(([k, v, f]) => [el("dt", {}, k), el("dd", {}, f(v))]));
  const seconds = metrics.seconds || {};
  const total = Object.values(seconds).reduce((a, b) => a + b, 0) || 1;
  $("#timeline").replaceChildren(...STAGES.filter((s) => seconds[s] !== undefined).map((s) =>
    el("li", {}, el("span", { class: "stage" }, s), el("span", { class: "dur" }, fmtSeconds(seconds[s])),
      el("span", { class: "tbar", style: `width:${Math.max(2, (100 * seconds[s]) / total).toFixed(1)}%` }))));
  if (job.artifacts["manifest.json"]) {
    try {
      const manifest = await (await api(job.artifacts["manifest.json"])).json();
      $("#manifest").textContent = JSON.stringify(manifest, null, 2);
    } catch (err) { notice(explain(err)); }
  } else {
    $("#manifest").textContent = JSON.stringify(job.params, null, 2);
  }
  if (job.artifacts["model.glb"]) await showModel(job.artifacts["model.glb"]);
}

// KHR_materials_variants for the GLTFLoader, which has no plugin for it (after three.js's example
// webgl_loader_gltf_variants): the root lists the looks, each primitive maps looks to materials. After
// loading, gltf.userData.variants holds the names and gltf.userData.selectVariant(i) switches the materials.
class MaterialsVariantsPlugin {
  constructor(parser) { this.parser = parser; this.name = "KHR_materials_variants"; this.ticket = 0; }

  afterRoot(gltf) {
    const parser = this.parser;
    const ext = (parser.json.extensions || {})[this.name];
    if (!ext || !Array.isArray(ext.variants)) return null;
    const meshes = [];
    gltf.scene.traverse((mesh) => {
      const ref = mesh.isMesh ? parser.associations.get(mesh) : null;
      if (!ref || ref.meshes === undefined || ref.primitives === undefined) return;
      const primitive = parser.json.meshes[ref.meshes].primitives[ref.primitives];
      const mappings = ((primitive.extensions || {})[this.name] || {}).mappings || [];
      mesh.userData.variantMaterials = new Map(mappings.flatMap((m) => (m.variants || []).map((v) => [v, m.material])));
      mesh.userData.originalMaterial = mesh.material;
      meshes.push(mesh);
    });
    gltf.userData.variants = ext.variants.map((v, i) => v.name || `look ${i + 1}`);
    // resolves true once every mesh wears look `index`, false if another call came after this one
    gltf.userData.selectVariant = async (index) => {
      const ticket = ++this.ticket;
      const materials = await Promise.all(meshes.map((mesh) => {
        const m = mesh.userData.variantMaterials.get(index);
        return m === undefined ? null : parser.getDependency("material", m);
      }));
      if (ticket !== this.ticket) return false;
      meshes.forEach((mesh, i) => {
        if (materials[i]) { mesh.material = materials[i]; parser.assignFinalMaterial(mesh); }
        else mesh.material = mesh.userData.originalMaterial;
      });
      return true;
    };
    return null;
  }
}

// the look selector over the viewer, for a model with variants; the first look (the default materials) is shown
async function showVariants(box, gltf, draw) {
  const bar = $("#variant-bar");
  const select = $("#variant-select");
  const names = gltf.userData.variants || [];
  if (!bar || !select || !names.length) return;
  await gltf.userData.selectVariant(0);
  select.replaceChildren(...names.map((name, i) => el("option", { value: String(i) }, name)));
  select.value = "0";
  box.dataset.variant = names[0];
  bar.hidden = false;
  select.addEventListener("change", async () => {
    const index = Number(select.value);
    delete box.dataset.variant;
    try {
      if (!(await gltf.userData.selectVariant(index))) return;
      draw();
      box.dataset.variant = names[index];
    } catch (err) { notice(`The look ${names[index]} cannot be shown (${err.message}).`); }
  });
}

async function showModel(url) {
  const box = $("#viewer");
  if (!box) return;
  const THREE = await import("three");
  const { GLTFLoader } = await import("three/addons/loaders/GLTFLoader.js");
  const { OrbitControls } = await import("three/addons/controls/OrbitControls.js");
  const data = await (await api(url)).arrayBuffer();
  const width = box.clientWidth || 480;
  const height = Math.max(240, Math.round(width * 0.6));
  let renderer;
  try {
    renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
  } catch (err) {
    box.textContent = "This browser cannot show WebGL; download model.glb instead.";
    return;
  }
  renderer.setPixelRatio(window.devicePixelRatio || 1);
  renderer.setSize(width, height);
  renderer.setClearColor(0x2b2f36);
  box.replaceChildren(renderer.domElement);
  const scene = new THREE.Scene();
  scene.add(new THREE.HemisphereLight(0xffffff, 0x444444, 2.0));
  const sun = new THREE.DirectionalLight(0xffffff, 1.5);
  sun.position.set(2, 3, 4);
  scene.add(sun);
  const loader = new GLTFLoader().register((parser) => new MaterialsVariantsPlugin(parser));
  const gltf = await new Promise((resolve, reject) => loader.parse(data, "", resolve, reject));
  scene.add(gltf.scene);
  const bounds = new THREE.Box3().setFromObject(gltf.scene);
  const center = bounds.getCenter(new THREE.Vector3());
  const radius = bounds.getSize(new THREE.Vector3()).length() / 2 || 1;
  const camera = new THREE.PerspectiveCamera(40, width / height, radius / 100, radius * 100);
  camera.position.copy(center).add(new THREE.Vector3(0, radius * 0.6, radius * 2.6));
  const controls = new OrbitControls(camera, renderer.domElement);
  controls.target.copy(center);
  controls.update();
  const draw = () => renderer.render(scene, camera);
  controls.addEventListener("change", draw);
  await showVariants(box, gltf, draw);
  draw();
  box.dataset.ready = "true";
  state.stop.push(() => { controls.dispose(); renderer.dispose(); });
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
