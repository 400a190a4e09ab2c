// The dashboard page: the jobs table, the selected job's pictures, live through /events.
"use strict";
const MAPS = ["heights", "error", "pattern", "bed", "convergence"];
let selected = null;
let busy = Promise.resolve();

async function getJSON(url, options) {
  const response = await fetch(url, options);
  if (!response.ok) throw new Error(`${url}: ${response.status} ${await response.text()}`);
  return response.json();
}

function cell(row, text) {
  const td = row.insertCell();
  td.textContent = text;
  return td;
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
    cell(row, job.message);
    const actions = row.insertCell();
    if (!["done", "failed", "cancelled"].includes(job.status)) {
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

async function refreshDetail() {
  if (!selected) return;
  const id = selected;
  const data = await getJSON(`/api/jobs/${encodeURIComponent(id)}`);
  const done = data.history.length;
  document.getElementById("detail").hidden = false;
  document.getElementById("title").textContent = `${id} (${data.job.owner}, ${data.job.status})`;
  document.getElementById("layer").textContent = data.layer === null
    ? "no layer printed yet"
    : `${data.controller} layer ${data.layer + 1}: ${done} layers stored, grid ${data.grid[0]} × ${data.grid[1]}`;
  modelFit(data);
  const version = `${done}-${data.job.status}-${Object.keys(data.holders).length}`;
  for (const name of MAPS) {  // a job with no layer yet has no maps: no broken images
    document.getElementById(name).closest("figure").hidden = !data.pictures.includes(name);
  }
  await Promise.all(MAPS.filter((name) => data.pictures.includes(name)).map((name) =>
    loaded(document.getElementById(name), `/jobs/${encodeURIComponent(id)}/${name}.png?v=${version}`)));
  document.body.dataset.job = id;
  document.body.dataset.layersShown = String(done);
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
}

start();
