// The dashboard page: the jobs table, the selected job's pictures, live through /events.
"use strict";
const MAPS = ["heights", "error", "pattern", "bed", "errors", "convergence"];
const LAYER_MAPS = ["heights", "error", "pattern"];  // what a picked layer shows of its own
const ENDED = ["done", "failed", "cancelled"];
const NAMES = { ol: "open loop", dmpc: "DMPC" };
let selected = null;
let busy = Promise.resolve();

async function getJSON(url, options) {
  const response = await fetch(url, options);
  if (!response.ok) throw new Error(`${url}: ${response.status} ${await response.text()}`);
  return response.json();
}

function cell(row, text, className = "") {
  const td = row.insertCell();
  td.textContent = text;
  td.className = className;
  return td;
}

const epoch = (iso) => (iso === null ? null : Date.parse(iso) / 1000);

function clock(seconds) {  // a time of day, with the date when it is not today
  const date = new Date(seconds * 1000);
  return date.toDateString() === new Date().toDateString()
    ? date.toLocaleTimeString() : date.toLocaleString();
}

function duration(seconds) {
  const s = Math.max(0, Math.round(seconds));
  if (s < 60) return `${s} s`;
  if (s < 3600) return `${Math.floor(s / 60)} min ${String(s % 60).padStart(2, "0")} s`;
  return `${Math.floor(s / 3600)} h ${String(Math.floor(s / 60) % 60).padStart(2, "0")} min`;
}

function length(mm) {  // µm below a millimetre, where a layer's errors mostly are
  return Math.abs(mm) < 1 ? `${(1000 * mm).toPrecision(3)} µm` : `${mm.toFixed(3)} mm`;
}

const controllerName = (controller) => NAMES[controller] || controller;

function tick() {  // the clocks that run: elapsed and time left
  const now = Date.now() / 1000;
  for (const element of document.querySelectorAll("[data-since]")) {
    const until = element.dataset.until ? Number(element.dataset.until) : now;
    element.textContent = duration(until - Number(element.dataset.since));
  }
  for (const element of document.querySelectorAll("[data-eta]")) {
    const at = Number(element.dataset.eta);
    element.textContent = at <= now ? `due now (${clock(at)})`
      : `${element.dataset.bound ? "≥ " : ""}${duration(at - now)} left, ${clock(at)}`;
  }
}

function times(row, job) {  // submitted, elapsed, and the ETA or when it finished
  cell(row, clock(epoch(job.submitted)), "submitted");
  const elapsed = cell(row, "", "elapsed");
  if (job.started !== null) {
    elapsed.dataset.since = String(epoch(job.started));
    if (job.finished !== null) elapsed.dataset.until = String(epoch(job.finished));
  }
  const end = cell(row, "", "eta");
  if (job.finished !== null) {
    end.textContent = `${job.status} ${clock(epoch(job.finished))}`;
  } else if (job.eta !== null) {
    end.dataset.eta = String(job.eta.at);
    if (job.eta.lower_bound) end.dataset.bound = "yes";
    end.title = job.status === "queued" ? queuedEta(job)
      : `${job.eta.layer_seconds.toFixed(1)} s a layer (the median), ` +
        `${job.layers_total - job.layers_done} layers left` +
        (job.eta.lower_bound ? "; DMPC's layers, still to come, take longer than open loop's" : "");
  } else if (job.status === "running") {
    end.textContent = "known after a layer";
  }
}

function queuedEta(job) {  // how a queued job's ETA was reckoned, for its tooltip
  const layers = Object.entries(job.eta.per_layer)
    .map(([controller, seconds]) => `${seconds.toFixed(1)} s (${controllerName(controller)})`);
  return `starts ${job.eta.lower_bound ? "at the earliest " : ""}${clock(job.eta.starts)}, ` +
    `when the jobs before it end; then ${job.layers} layers × ${layers.join(" + ")}, the ` +
    "median layer of the jobs with its settings timed here" + (job.eta.lower_bound
    ? "; a lower bound: DMPC's layers of the running job are still to come, or a job " +
      "you cannot see waits ahead" : "");
}

const dismissed = new Set();  // alerts the user closed, by worker and time

function showLost(lost) {  // one alert per worker lost, until dismissed
  const alerts = document.getElementById("alerts");
  for (const { worker, at } of lost) {
    const key = `${worker}@${at}`;
    if (dismissed.has(key) || alerts.querySelector(`[data-key="${CSS.escape(key)}"]`)) continue;
    const alert = document.createElement("div");
    alert.className = "alert";
    alert.dataset.key = key;
    alert.dataset.worker = worker;
    const when = new Date(at * 1000).toLocaleTimeString();
    alert.textContent = `worker ${worker} lost at ${when}: the coordinator moves its regions ` +
      "to the workers left, and the layer it was solving starts again ";
    const close = document.createElement("button");
    close.textContent = "dismiss";
    close.addEventListener("click", () => { dismissed.add(key); alert.remove(); });
    alert.append(close);
    alerts.append(alert);
  }
}

async function refreshJobs() {
  const { jobs, lost } = await getJSON("/api/jobs");
  showLost(lost);
  const body = document.querySelector("#jobs tbody");
  body.replaceChildren();
  for (const job of jobs) {
    const row = body.insertRow();
    row.dataset.job = job.id;
    row.classList.toggle("selected", job.id === selected);
    cell(row, job.id);
    cell(row, job.owner);
    cell(row, job.status).className = "status";
    const progress = document.createElement("progress");
    progress.max = job.layers_total;
    progress.value = job.layers_done;
    const counts = Object.entries(job.layers_by_controller)  // open loop and DMPC apart
      .map(([controller, done]) => `${controller} ${done}/${job.layers}`).join(" · ");
    const layers = cell(row, ` ${counts}`);
    layers.className = "layers";
    layers.prepend(progress);
    cell(row, job.last_seconds === null ? "" : `${job.last_seconds.toFixed(2)} s`);
    times(row, job);
    cell(row, job.message);
    const actions = row.insertCell();
    if (!ENDED.includes(job.status)) {
      const button = document.createElement("button");
      button.textContent = "cancel";
      button.className = "cancel";
      button.addEventListener("click", (event) => { event.stopPropagation(); cancel(job.id); });
      actions.append(button);
    }
    row.addEventListener("click", () => { selected = job.id; queue(refreshAll); });
  }
  if (!selected && jobs.length) {
    const running = jobs.find((job) => job.status === "running");
    selected = (running || jobs[jobs.length - 1]).id;
  }
  tick();
}

function loaded(image, url) {
  return new Promise((resolve) => {
    image.onload = image.onerror = () => resolve();
    image.src = url;
  });
}

function modelFit(data) {  // the newest layer's one-step model error, and whether it is too large
  const newest = data.history[data.history.length - 1];
  const fit = document.getElementById("fit");
  if (!newest || newest.model_error_share === undefined) {
    fit.textContent = "";
    fit.className = "";
    return;
  }
  const share = newest.model_error_share;
  fit.textContent = `model error ${(100 * share).toFixed(0)} % of the layer ` +
    `(RMS ${newest.model_error_um.toFixed(2)} µm)` + (share > data.model_mismatch
      ? ": the model does not match the printer (its model.flowability or droplet library)"
      : "");
  fit.className = share > data.model_mismatch ? "alert" : "";
}

function errors(layer) {  // one layer's error figures, and against open loop's same layer
  let text = `RMS error ${length(layer.rms_error_mm)}, max |error| ${length(layer.max_abs_error_mm)}`;
  if (layer.rms_to_open_loop !== undefined) {
    const ratio = layer.rms_to_open_loop;
    const against = ratio === null ? "open loop has no error to compare with"
      : ratio <= 1 ? `${(100 * (1 - ratio)).toFixed(0)} % lower than open loop`
        : `${(100 * (ratio - 1)).toFixed(0)} % higher than open loop`;
    text += `; open loop at this layer: RMS ${length(layer.open_loop_rms_error_mm)}, ` +
      `max ${length(layer.open_loop_max_abs_error_mm)}: ${controllerName(layer.controller)}'s RMS ${against}`;
  }
  return text;
}

function describe(layer, layers) {  // all a stored layer's figures, for the layer picker
  let text = `${controllerName(layer.controller)} layer ${layer.layer + 1}/${layers}: ${errors(layer)}`;
  if (layer.model_error_share !== undefined) {
    text += `; model error ${(100 * layer.model_error_share).toFixed(0)} % ` +
      `(RMS ${layer.model_error_um.toFixed(2)} µm)`;
  }
  if (layer.controller !== "ol") {
    text += `; ${layer.iterations} iterations, ${layer.seconds.toFixed(2)} s planning` +
      (layer.converged ? "" : ", not converged");
  }
  return text;
}

function compared(data) {  // the newest layer against the reference and open loop
  const newest = data.history[data.history.length - 1];
  if (!newest) return "";
  let text = `${controllerName(newest.controller)} layer ${newest.layer + 1}: ${errors(newest)}`;
  if (!data.job.controllers.includes("ol")) text += " (the job prints no open loop to compare with)";
  else if (newest.controller === "ol") text += " (DMPC prints after open loop)";
  return text;
}

const layerKey = (layer) => `${layer.controller}/${layer.layer}`;
const done = (data) => data.history.length;  // layers stored

function pickLayers(data) {  // the layer picker: every stored layer's figures, newest first
  const pick = document.getElementById("pick");
  if (pick.dataset.job !== data.job.id) delete pick.dataset.chosen;  // another job: its newest
  pick.dataset.job = data.job.id;
  pick.replaceChildren();
  for (const layer of [...data.history].reverse()) {
    pick.add(new Option(`${controllerName(layer.controller)} layer ${layer.layer + 1}`, layerKey(layer)));
  }
  if (pick.dataset.chosen !== undefined) pick.value = pick.dataset.chosen;  // else the newest
  pick.onchange = () => {  // an earlier layer stays picked; the newest follows new layers
    if (pick.selectedIndex === 0) delete pick.dataset.chosen;
    else pick.dataset.chosen = pick.value;
    showPicked(data);
    queue(refreshDetail);  // its maps
  };
  document.getElementById("layers").hidden = !data.history.length;
  return showPicked(data);
}

function showPicked(data) {  // the picked layer's figures; that layer, or null for the newest
  const pick = document.getElementById("pick");
  const layer = data.history.find((h) => layerKey(h) === pick.value);
  document.getElementById("picked").textContent = layer ? describe(layer, data.job.layers) : "";
  return pick.dataset.chosen === undefined ? null : layer;
}

function summary(data) {  // once a job ended: its final figures, times and where its results are
  const box = document.getElementById("summary");
  box.hidden = !ENDED.includes(data.job.status);
  if (box.hidden) return;
  const job = data.job;
  const last = {};  // each controller's newest layer
  for (const layer of data.history) last[layer.controller] = layer;
  const started = epoch(job.started), finished = epoch(job.finished);
  document.getElementById("summary-title").textContent = `Job ${job.status}` +
    (job.reason ? `: ${job.reason}` : "");
  document.getElementById("summary-times").textContent = (started === null
    ? `submitted ${clock(epoch(job.submitted))}, never started`
    : `${duration(finished - started)} from start to end (submitted ${clock(epoch(job.submitted))}, ` +
      `started ${clock(started)}, ended ${clock(finished)})`) + "; layers " +
    job.controllers.map((c) => `${c} ${last[c] ? last[c].layer + 1 : 0}/${job.layers}`).join(" · ");
  const newest = data.history[data.history.length - 1];  // DMPC's, against open loop's
  document.getElementById("summary-errors").textContent = newest
    ? `${job.status === "done" ? "final" : "last layer's"} error against the reference, ` +
      `${controllerName(newest.controller)} layer ${newest.layer + 1}: ${errors(newest)}`
    : "no layer was printed";
  document.getElementById("results").textContent = data.results;
  document.getElementById("fetch").textContent = `inkjet result ${job.id} --out results/${job.id}`;
  downloads(job.id, data.result_files);
}

function size(bytes) {
  return bytes < 1e3 ? `${bytes} B` : bytes < 1e6 ? `${(bytes / 1e3).toFixed(1)} kB`
    : `${(bytes / 1e6).toFixed(1)} MB`;
}

function downloads(id, files) {  // links to the result's files, and its final profile shown
  const base = `/jobs/${encodeURIComponent(id)}`;
  const links = document.getElementById("downloads");
  links.replaceChildren();
  const link = (href, text, className) => {
    const a = document.createElement("a");
    a.href = href;
    a.textContent = text;
    a.className = className;
    a.download = "";
    links.append(a, " ");
  };
  for (const name of ["final_profile.png", "metrics.json", "job.yaml"]) {
    if (name in files) link(`${base}/files/${name}`, `${name} (${size(files[name])})`, "file");
  }
  const all = Object.values(files);
  link(`${base}/results.zip`, `all ${all.length} files as a zip ` +
    `(${size(all.reduce((a, b) => a + b, 0))})`, "zip");
  const profile = document.getElementById("profile");
  const shown = "final_profile.png" in files;
  document.getElementById("profile-figure").hidden = !shown;
  if (shown && profile.dataset.job !== id) {  // loaded once a job: a finished result stays
    profile.dataset.job = id;
    profile.src = `${base}/files/final_profile.png`;
  }
}

function captions(scales) {  // each map's colour scale, as its bar shows it
  for (const [map, scale] of Object.entries(scales)) {
    document.getElementById(`${map}-scale`).textContent = scale.text;
  }
}

async function mapsShown(id, data, chosen) {  // the newest layer's maps, or those of a picked one
  const newest = data.history[data.history.length - 1];
  const live = `${done(data)}-${data.job.status}-${Object.keys(data.holders).length}`;
  const urls = {};
  for (const name of MAPS) urls[name] = `/jobs/${encodeURIComponent(id)}/${name}.png?v=${live}`;
  if (!chosen) {
    captions(data.scales);
    document.getElementById("maps-of").textContent = newest
      ? `maps of the newest layer, ${controllerName(newest.controller)} layer ${newest.layer + 1}` : "";
    return { urls, shown: "newest" };
  }
  const path = `${encodeURIComponent(id)}/layers/${encodeURIComponent(chosen.controller)}/${chosen.layer}`;
  const picked = await getJSON(`/api/jobs/${path}`);  // drawn once by the dashboard, then kept
  captions(picked.scales);
  for (const name of LAYER_MAPS) urls[name] = `/jobs/${path}/${name}.png`;
  document.getElementById("maps-of").textContent =
    `maps of ${controllerName(chosen.controller)} layer ${chosen.layer + 1} (picked below; ` +
    "pick the newest to follow the print again)";
  return { urls, shown: layerKey(chosen) };
}

async function refreshDetail() {
  if (!selected) return;
  const id = selected;
  const data = await getJSON(`/api/jobs/${encodeURIComponent(id)}`);
  document.getElementById("detail").hidden = false;
  document.getElementById("title").textContent = `${id} (${data.job.owner}, ${data.job.status})`;
  document.getElementById("layer").textContent = data.layer === null
    ? "no layer printed yet"
    : `${done(data)} layers stored, grid ${data.grid[0]} × ${data.grid[1]}`;
  document.getElementById("figures").textContent = compared(data);
  modelFit(data);
  summary(data);
  const { urls, shown } = await mapsShown(id, data, pickLayers(data));
  for (const name of MAPS) {  // a job with no layer yet has no maps: no broken images
    document.getElementById(name).closest("figure").hidden = !data.pictures.includes(name);
  }
  await Promise.all(MAPS.filter((name) => data.pictures.includes(name)).map((name) =>
    loaded(document.getElementById(name), urls[name])));
  document.body.dataset.job = id;
  document.body.dataset.layersShown = String(done(data));
  document.body.dataset.mapsOf = shown;
  document.body.dataset.shownAt = String(Date.now());
}

async function refreshAll() {
  if (!selected) await refreshJobs();  // it picks the job to show
  await Promise.all([refreshJobs(), refreshDetail()]);
}

const waiting = new Set();  // refreshes queued and not begun: the same one is not queued twice

function queue(task) {  // one refresh at a time, in order
  if (waiting.has(task)) return busy;
  waiting.add(task);
  busy = busy.then(() => { waiting.delete(task); return task(); })
    .catch((error) => { document.getElementById("live").textContent = String(error); });
  return busy;
}

async function cancel(id) {
  if (!window.confirm(`Cancel job ${id}? Its print stops at the layer being printed.`)) return;
  await queue(() => getJSON(`/api/jobs/${encodeURIComponent(id)}/cancel`,
    { method: "POST", headers: { "X-Inkjet-Dashboard": "cancel" } }));
  queue(refreshAll);
}

async function start() {
  const me = await getJSON("/api/me");
  document.getElementById("who").textContent = `signed in as ${me.user}${me.admin ? " (every job)" : ""}`;
  const events = new EventSource("/events");
  const live = document.getElementById("live");
  events.onopen = () => { live.textContent = "live"; live.className = "live"; };
  events.onerror = () => { live.textContent = "reconnecting…"; live.className = "offline"; };
  events.addEventListener("progress", (event) => {
    const change = JSON.parse(event.data);
    queue(change.job === selected || !selected ? refreshAll : refreshJobs);
  });
  events.addEventListener("workers", (event) => {
    const change = JSON.parse(event.data);
    if (change.gone) showLost([change]);
    queue(refreshDetail);
  });
  queue(refreshAll);
  setInterval(tick, 1000);
}

start();
