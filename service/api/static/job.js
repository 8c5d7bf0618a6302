// the job page: its input, warnings, progress and stages as they come, its outputs once they exist.
import { STAGES, TERMINAL, state, $, el, authHeaders, ApiError, api, explain, notice, fmtSeconds, age, duration, progressBar, blobUrl, followEvents, jobLabel } from "./common.js";
import { showModel } from "./viewer.js";

export async function renderJob(view, jobId) {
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
  const refs = (job.params && job.params.references) || [];
  $("#references-panel").hidden = !refs.length;
  const shots = [["#preview", "preview.png"], ["#views", "views.png"]];
  if (refs.length) shots.push(["#references", "references.png"]);
  for (const [id, name] of shots) {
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
  $("#reference-fit").replaceChildren(...(metrics.references || []).flatMap((r) => [
    el("dt", {}, `${r.view}${r.look ? ` (${r.look})` : ""}`),
    el("dd", {}, `overlap ${r.iou.toFixed(3)}, scale ${r.scale.toFixed(3)}, rotation ${r.rotation_deg.toFixed(1)}°`)]));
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
