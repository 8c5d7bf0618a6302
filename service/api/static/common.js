// meshtex dashboard, shared parts: the API client, formatting, the event stream (the public /v1 API only).
export const STAGES = ["load", "uv", "cameras", "rasterize", "diffuse", "invert", "fill", "bake", "export"];
export const TERMINAL = ["succeeded", "failed", "canceled"];
export const state = { key: localStorage.getItem("meshtex.apiKey") || "", schema: null, stop: [], blobs: new Map() };

export const $ = (sel, root = document) => root.querySelector(sel);
export const el = (tag, attrs = {}, ...kids) => {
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

export function authHeaders() { return state.key ? { Authorization: `Bearer ${state.key}` } : {}; }

export class ApiError extends Error {
  constructor(status, problem) { super(problem.detail || `HTTP ${status}`); this.status = status; this.problem = problem; }
}

export async function api(path, opts = {}) {
  const resp = await fetch(path, { ...opts, headers: { ...authHeaders(), ...(opts.headers || {}) } });
  if (!resp.ok) {
    let problem;
    try { problem = await resp.json(); } catch { problem = { code: `http_${resp.status}`, detail: resp.statusText }; }
    problem.retry_after = resp.headers.get("Retry-After");
    throw new ApiError(resp.status, problem);
  }
  return resp;
}

export function explain(err) {
  if (!(err instanceof ApiError)) return `The server cannot be reached (${err.message}).`;
  if (err.status === 401) return "This server needs an API key: enter it at the top and save.";
  if (err.status === 403) return "This API key may not do that.";
  if (err.status === 404) return "Not found: it does not exist, or it belongs to another API key.";
  return `${err.problem.detail} (${err.problem.code})`;
}

export function notice(message, kind = "error") {
  const box = $("#notice");
  if (!message) { box.hidden = true; box.textContent = ""; return; }
  box.hidden = false;
  box.className = `notice ${kind}`;
  box.textContent = message;
}

export function fmtSeconds(s) {
  if (s === null || s === undefined || Number.isNaN(s)) return "";
  if (s < 60) return `${s.toFixed(s < 10 ? 1 : 0)} s`;
  const m = Math.floor(s / 60);
  return m < 60 ? `${m} min ${Math.round(s % 60)} s` : `${Math.floor(m / 60)} h ${m % 60} min`;
}

export function age(iso) { return iso ? fmtSeconds((Date.now() - Date.parse(iso)) / 1000) + " ago" : ""; }

export function duration(job) {
  if (!job.started_at || job.status === "queued") return "";  // a requeued job has not run yet this time
  const end = job.finished_at ? Date.parse(job.finished_at) : Date.now();
  return fmtSeconds((end - Date.parse(job.started_at)) / 1000);
}

export function progressBar(job) {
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

export async function blobUrl(url) {
  if (state.blobs.has(url)) return state.blobs.get(url);
  const resp = await api(url);
  const obj = URL.createObjectURL(await resp.blob());
  state.blobs.set(url, obj);
  return obj;
}

// ---------------------------------------------------------------------------------------------------
// SSE over fetch (EventSource cannot send an Authorization header); resumes with Last-Event-ID

export function followEvents(jobId, onEvent) {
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

// what a job shows as its name: the prompt, each look as NAME: PROMPT, or an images job's prompts
export function jobLabel(params) {
  const parts = params.prompt ? [params.prompt] : [];
  for (const v of params.variants || []) parts.push(`${v.name}: ${v.prompt}`);
  return parts.concat(params.prompts || []).join(" | ");
}
