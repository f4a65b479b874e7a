// The operator's page: the same JSON routes as any client, polled while the page is open.
// No library: DOM and SVG built by hand, text set with textContent only (ids and reasons come
// from requests, so nothing is parsed as HTML).
"use strict";

const SVG = "http://www.w3.org/2000/svg";
const POLL_MS = 5000;
const HISTORY_MS = 15 * 60 * 1000;
const MAX_GREY_LINKS = 4000;
const MAX_TABLE_ROWS = 300;
// Beyond this many servers their labels would overlap: the tooltips name them instead.
const MAX_SERVER_LABELS = 12;
// The servers' circle, as a share of the drawing's side.
const RING = 0.26;
const EXAMPLE_CELL = {
  users: [
    {id: "u1", task_size: 0.42}, {id: "u2", task_size: 0.7, local_cpu: 0.2}, {id: "u3", task_size: 0.55},
    {id: "u4", task_size: 0.3}, {id: "u5", task_size: 0.9}, {id: "u6", task_size: 0.25},
  ],
  servers: [{id: "s1", cpu: 0.8}, {id: "s2", cpu: 0.5}, {id: "s3", cpu: 0.65}],
  channel_gains: [
    [0.31, 0.05, 0.2], [0.12, 0.6, 0.0], [0.4, 0.3, 0.7], [0.0, 0.8, 0.1], [0.5, 0.0, 0.45], [0.2, 0.25, 0.9],
  ],
};

const $ = (id) => document.getElementById(id);
const state = {history: [], previous: null, recent: [], notices: new Map()};

// -- HTTP --------------------------------------------------------------------------------

function token(admin) {
  const api = $("api-token").value.trim();
  const adminToken = $("admin-token").value.trim();
  return admin ? adminToken || api : api || adminToken;
}

async function call(path, {method = "GET", body, admin = false, text = false} = {}) {
  const headers = {};
  const bearer = token(admin);
  if (bearer) headers.Authorization = `Bearer ${bearer}`;
  if (body !== undefined) headers["Content-Type"] = "application/json";
  const response = await fetch(path, {method, headers, body: body === undefined ? undefined : JSON.stringify(body)});
  const raw = await response.text();
  if (!response.ok) {
    const body = parsed(raw);
    const error = body && body.error ? body.error : {code: String(response.status), message: response.statusText};
    throw Object.assign(new Error(`${method} ${path}: ${error.message}`), {status: response.status, error});
  }
  return text ? raw : parsed(raw);
}

function parsed(raw) {
  try {
    return JSON.parse(raw);
  } catch {
    return null;
  }
}

// One line per subject (versions, recent traffic, ...), each replaced by its next message.
function notice(subject, message) {
  if (message) state.notices.set(subject, message);
  else state.notices.delete(subject);
  const box = $("notice");
  box.hidden = state.notices.size === 0;
  box.replaceChildren(...[...state.notices.values()].map((line) => element("div", {}, line)));
}

function explain(error, what) {
  if (error.status === 401 || error.status === 403) return `${what}: ${error.error.message} (type a token above)`;
  return `${what}: ${error.message}`;
}

// -- DOM helpers -------------------------------------------------------------------------

function element(tag, attributes = {}, ...children) {
  const node = document.createElement(tag);
  for (const [key, value] of Object.entries(attributes)) {
    if (key === "class") node.className = value;
    else node.setAttribute(key, value);
  }
  for (const child of children) node.append(child instanceof Node ? child : String(child));
  return node;
}

function svg(tag, attributes = {}, title) {
  const node = document.createElementNS(SVG, tag);
  for (const [key, value] of Object.entries(attributes)) node.setAttribute(key, value);
  if (title) {
    const tooltip = document.createElementNS(SVG, "title");
    tooltip.textContent = title;
    node.append(tooltip);
  }
  return node;
}

function button(label, action) {
  const node = element("button", {type: "button"}, label);
  node.addEventListener("click", action);
  return node;
}

function fixed(value, digits = 3) {
  if (value === null || value === undefined) return "–";
  const number = Number(value);
  return Math.abs(number) >= 10 ** digits ? number.toFixed(0) : number.toPrecision(digits);
}
const percent = (value) => `${(100 * value).toFixed(1)} %`;

// -- serving version, versions and jobs ----------------------------------------------------

async function refreshServing() {
  const badge = $("serving");
  try {
    const ready = await call("readyz");
    badge.textContent = `serving version ${ready.model_version}`;
    badge.classList.remove("down");
  } catch (error) {
    badge.textContent = `not ready: ${error.error ? error.error.message : error.message}`;
    badge.classList.add("down");
  }
}

function versionFigures(entry) {
  const gate = entry.metrics && entry.metrics.gate;
  if (gate) {
    const families = Object.entries(gate.reference || {})
      .map(([family, figures]) => `${family} ×${fixed(figures.change)}`)
      .join(", ");
    return `gate: held-out ×${fixed(gate.change)} on ${gate.held_out} cells (${gate.decision})` +
      (families ? `; reference ${families}` : "");
  }
  const metrics = entry.metrics || {};
  if (metrics.held_out_mean_delay !== undefined) {
    return `trained: held-out mean delay ${fixed(metrics.held_out_mean_delay)} s on ${metrics.held_out_scenarios} cells`;
  }
  return entry.error ? `refused: ${entry.error}` : "–";
}

async function refreshVersions() {
  let models;
  try {
    models = await call("models");
  } catch (error) {
    notice("versions", explain(error, "versions"));
    return;
  }
  notice("versions");
  const rows = models.versions.slice().reverse().map((entry) => {
    const states = [entry.serving && "serving", entry.active && "active", !entry.good && "corrupt"].filter(Boolean);
    const activate = entry.good && !entry.serving
      ? button("Activate", () => activate(entry.version))
      : "";
    return element("tr", {class: entry.serving ? "version serving" : "version", "data-version": entry.version},
      element("td", {}, entry.version),
      element("td", {}, states.join(", ") || "stored"),
      element("td", {}, entry.lineage.join(" ← ")),
      element("td", {}, entry.created_at ? entry.created_at.replace("T", " ").slice(0, 19) : "–"),
      element("td", {}, versionFigures(entry)),
      element("td", {}, activate));
  });
  $("versions-rows").replaceChildren(...rows);
}

async function activate(version) {
  try {
    await call(`models/${encodeURIComponent(version)}/activate`, {method: "POST", admin: true});
    notice("action", `version ${version} activated`);
  } catch (error) {
    notice("action", explain(error, `activating version ${version}`));
  }
  await Promise.all([refreshServing(), refreshVersions()]);
}

function gateText(validation) {
  if (!validation || validation.change === null || validation.change === undefined) return "–";
  return `×${fixed(validation.change)} on ${validation.held_out} held out (${fixed(validation.candidate)} s vs ${fixed(validation.active)} s)`;
}

async function refreshJobs() {
  let answer;
  try {
    answer = await call("finetune", {admin: true});
  } catch (error) {
    $("jobs-rows").replaceChildren(element("tr", {}, element("td", {colspan: "7"}, explain(error, "jobs"))));
    return;
  }
  const rows = answer.jobs.map((job) => {
    const share = job.progress.total ? job.progress.step / job.progress.total : 0;
    const bar = element("div", {class: "progress", title: `${job.progress.step}/${job.progress.total} steps`},
      element("div", {style: `width: ${(100 * share).toFixed(1)}%`}));
    const cancel = job.status === "queued" || job.status === "running" ? button("Cancel", () => cancelJob(job.job_id)) : "";
    return element("tr", {class: "job", "data-status": job.status},
      element("td", {}, job.job_id),
      element("td", {class: `status-${job.status}`}, job.status),
      element("td", {}, bar, ` ${job.progress.step}/${job.progress.total}`),
      element("td", {}, `${job.base_version} → ${job.model_version || "–"}`),
      element("td", {}, gateText(job.validation)),
      element("td", {}, job.validation.reason || job.error || "–"),
      element("td", {}, cancel));
  });
  if (!rows.length) rows.push(element("tr", {}, element("td", {colspan: "7", class: "muted"}, "no jobs yet")));
  $("jobs-rows").replaceChildren(...rows);
}

async function startFinetune(event) {
  event.preventDefault();
  try {
    const accepted = await call("finetune", {method: "POST", admin: true, body: {steps: Number($("finetune-steps").value)}});
    notice("action", `fine-tune job ${accepted.job_id} queued`);
  } catch (error) {
    notice("action", explain(error, "fine-tune"));
  }
  await refreshJobs();
}

async function cancelJob(jobId) {
  try {
    await call(`finetune/${encodeURIComponent(jobId)}`, {method: "DELETE", admin: true});
  } catch (error) {
    notice("action", explain(error, `cancelling job ${jobId}`));
  }
  await refreshJobs();
}

// -- live figures from /metrics ----------------------------------------------------------------

function parseMetrics(text) {
  const samples = [];
  const line = /^([a-zA-Z_:][\w:]*)(?:\{(.*)\})?\s+(\S+)/;
  const label = /(\w+)="((?:[^"\\]|\\.)*)"/g;
  for (const row of text.split("\n")) {
    if (!row || row.startsWith("#")) continue;
    const match = line.exec(row);
    if (!match) continue;
    const labels = {};
    for (const [, key, value] of (match[2] || "").matchAll(label)) labels[key] = value;
    samples.push({name: match[1], labels, value: Number(match[3])});
  }
  return samples;
}

function allocateLatency(samples) {
  const ours = (name) => samples.filter((s) => s.name === name && s.labels.route === "/allocate");
  const total = (name) => ours(name).reduce((sum, s) => sum + s.value, 0);
  const buckets = new Map();
  for (const s of ours("lognn_http_request_duration_seconds_bucket")) {
    const bound = s.labels.le === "+Inf" ? Infinity : Number(s.labels.le);
    buckets.set(bound, (buckets.get(bound) || 0) + s.value);
  }
  return {
    count: total("lognn_http_request_duration_seconds_count"),
    sum: total("lognn_http_request_duration_seconds_sum"),
    buckets,
    requests: samples.filter((s) => s.name === "lognn_http_request_duration_seconds_count").reduce((a, s) => a + s.value, 0),
    errors: samples.filter((s) => s.name === "lognn_http_errors_total").reduce((a, s) => a + s.value, 0),
  };
}

// The 0.99 quantile of the requests between two scrapes, interpolated inside its bucket as
// Prometheus's histogram_quantile does.
function p99(now, before, count) {
  const bounds = [...now.buckets.keys()].sort((a, b) => a - b);
  let lower = 0;
  let below = 0;
  for (const bound of bounds) {
    const cumulative = now.buckets.get(bound) - (before.buckets.get(bound) || 0);
    if (cumulative >= 0.99 * count) {
      if (bound === Infinity) return lower;
      const inside = cumulative - below;
      return inside > 0 ? lower + (bound - lower) * ((0.99 * count - below) / inside) : bound;
    }
    lower = bound;
    below = cumulative;
  }
  return lower;
}

async function pollMetrics() {
  let text;
  try {
    text = await call("metrics", {text: true});
  } catch (error) {
    $("live-figures").textContent = explain(error, "metrics");
    return;
  }
  const samples = parseMetrics(text);
  const time = Date.now();
  const now = allocateLatency(samples);
  const point = {time, gaps: {}};
  for (const s of samples.filter((sample) => sample.name === "lognn_quality_gap_mean_ratio")) {
    point.gaps[s.labels.solver] = s.value;
  }
  const before = state.previous;
  if (before) {
    const count = now.count - before.count;
    const seconds = (time - before.time) / 1000;
    point.rate = (now.requests - before.requests) / seconds;
    point.errorRate = (now.errors - before.errors) / seconds;
    if (count > 0) {
      point.meanMs = (1000 * (now.sum - before.sum)) / count;
      point.p99Ms = 1000 * p99(now, before, count);
    }
  }
  state.previous = {...now, time};
  state.history.push(point);
  state.history = state.history.filter((entry) => entry.time >= time - HISTORY_MS);
  drawLive(samples);
}

function drawLive(samples) {
  const history = state.history;
  drawChart($("latency-chart"), [
    {colour: "#1f6feb", points: history.filter((p) => p.meanMs !== undefined).map((p) => [p.time, p.meanMs])},
    {colour: "#d97706", points: history.filter((p) => p.p99Ms !== undefined).map((p) => [p.time, p.p99Ms])},
  ], "no /allocate call since the last poll yet");
  const solvers = [...new Set(history.flatMap((p) => Object.keys(p.gaps)))];
  drawChart($("gap-chart"), solvers.map((solver, index) => ({
    colour: serverColour(index),
    label: solver,
    points: history.filter((p) => p.gaps[solver] !== undefined).map((p) => [p.time, 100 * p.gaps[solver]]),
  })), "no sampled answer: set LOGNN_QUALITY_SAMPLE above 0");
  const last = history[history.length - 1];
  const queue = (name) => (samples.find((s) => s.name === name && s.labels.queue === "/allocate") || {}).value;
  const build = samples.find((s) => s.name === "lognn_build_info");
  if (build) $("build").textContent = `lognn ${build.labels.version} · python ${build.labels.python} · torch ${build.labels.torch}`;
  const parts = [];
  if (last.rate !== undefined) parts.push(`${last.rate.toFixed(2)} requests/s`, `${last.errorRate.toFixed(2)} errors/s`);
  if (queue("lognn_admission_slots") !== undefined) {
    parts.push(`/allocate admission: ${queue("lognn_admission_in_flight")} of ${queue("lognn_admission_slots")} slots at work, ` +
      `${queue("lognn_admission_waiting")} of ${queue("lognn_admission_queue_length")} waiting`);
  }
  $("live-figures").textContent = parts.join(" · ");
}

function drawChart(chart, series, empty) {
  const width = 480;
  const height = 140;
  const pad = {left: 40, right: 8, top: 10, bottom: 18};
  const points = series.flatMap((s) => s.points);
  const children = [
    svg("line", {class: "axis", x1: pad.left, y1: height - pad.bottom, x2: width - pad.right, y2: height - pad.bottom}),
    svg("line", {class: "axis", x1: pad.left, y1: pad.top, x2: pad.left, y2: height - pad.bottom}),
  ];
  if (!points.length) {
    children.push(svg("text", {x: width / 2, y: height / 2, "text-anchor": "middle"}));
    children[children.length - 1].textContent = empty;
    chart.replaceChildren(...children);
    return;
  }
  const end = Date.now();
  const start = Math.min(end - 60 * 1000, ...points.map(([t]) => t));
  // Zero is always in view, and a tenth of the range is left above the highest point.
  const low = Math.min(0, ...points.map(([, v]) => v));
  const top = Math.max(0, ...points.map(([, v]) => v));
  const high = top + Math.max(0.1 * (top - low), 1e-9);
  const x = (t) => pad.left + ((t - start) / (end - start)) * (width - pad.left - pad.right);
  const y = (v) => height - pad.bottom - ((v - low) / (high - low)) * (height - pad.top - pad.bottom);
  const label = (text, attributes) => {
    const node = svg("text", attributes);
    node.textContent = text;
    return node;
  };
  children.push(label(fixed(high, 3), {x: pad.left - 4, y: pad.top + 8, "text-anchor": "end"}));
  children.push(label(fixed(low, 2), {x: pad.left - 4, y: height - pad.bottom, "text-anchor": "end"}));
  children.push(label(`-${Math.round((end - start) / 60000)} min`, {x: pad.left, y: height - 4}));
  children.push(label("now", {x: width - pad.right, y: height - 4, "text-anchor": "end"}));
  for (const s of series) {
    if (!s.points.length) continue;
    const path = s.points.map(([t, v]) => `${x(t).toFixed(1)},${y(v).toFixed(1)}`).join(" ");
    children.push(svg("polyline", {class: "series", points: path, fill: "none", stroke: s.colour, "stroke-width": 2}, s.label));
    const [t, v] = s.points[s.points.length - 1];
    children.push(svg("circle", {cx: x(t), cy: y(v), r: 3, fill: s.colour}, `${s.label || ""} ${fixed(v)}`));
    if (s.label) children.push(label(`${s.label} ${fixed(v)}`, {x: x(t) - 6, y: y(v) - 6, "text-anchor": "end"}));
  }
  chart.replaceChildren(...children);
}

// -- cell explorer -----------------------------------------------------------------------------

function serverColour(index) {
  return `hsl(${(index * 137.5 + 210) % 360}, 62%, 46%)`;
}

async function loadRecent() {
  const select = $("recent-cells");
  try {
    state.recent = (await call("traffic/recent?limit=10")).cells;
    notice("recent traffic");
  } catch (error) {
    state.recent = [];
    notice("recent traffic", explain(error, "recent traffic"));
  }
  const options = state.recent.map((cell, index) => element("option", {value: String(index)},
    `#${index + 1} (newest first): ${cell.users.length} users, ${cell.servers.length} servers, ${cell.links.length} links`));
  select.replaceChildren(element("option", {value: ""}, "(the example cell)"), ...options);
  if (state.recent.length) select.value = "0";
  showPicked();
}

function showPicked() {
  const picked = $("recent-cells").value;
  const cell = picked === "" ? EXAMPLE_CELL : state.recent[Number(picked)];
  $("cell-body").value = JSON.stringify(cell, null, 1);
}

async function solveCell(event) {
  if (event) event.preventDefault();
  let body;
  try {
    body = JSON.parse($("cell-body").value);
  } catch (error) {
    $("cell-summary").textContent = `the body is not valid JSON: ${error.message}`;
    return;
  }
  body.solver = $("solver").value;
  let answer;
  try {
    answer = await call("allocate", {method: "POST", body});
  } catch (error) {
    const details = error.error && error.error.details ? error.error.details.map((d) => d.message).slice(0, 3) : [];
    $("cell-summary").textContent = [explain(error, "allocate"), ...details].join("; ");
    return;
  }
  const delay = answer.predicted_delay;
  $("cell-summary").textContent =
    `${answer.solver}${answer.pipeline ? ` (${answer.pipeline})` : ""}, model version ${answer.model_version ?? "none"}: ` +
    `mean delay ${fixed(delay.mean)} s, max ${fixed(delay.max)} s over ${delay.served} served users` +
    `${answer.unserved.length ? `, ${answer.unserved.length} unserved` : ""}; solved in ${answer.inference_ms.toFixed(1)} ms`;
  drawCell(readCell(body), answer);
  document.body.dataset.drawn = String(Number(document.body.dataset.drawn || 0) + 1);
}

// The body's users, servers and links, whichever form it gives them in.
function readCell(body) {
  const users = body.users.map((user, index) => ({...user, index, links: []}));
  const servers = body.servers.map((server, index) => ({...server, index}));
  const userAt = new Map(users.map((user) => [user.id, user]));
  const serverAt = new Map(servers.map((server) => [server.id, server]));
  const links = [];
  if (body.channel_gains) {
    body.channel_gains.forEach((row, i) => row.forEach((gain, j) => gain > 0 && links.push({user: users[i], server: servers[j], gain})));
  } else {
    for (const link of body.links || []) {
      if (link.gain > 0) links.push({user: userAt.get(link.user), server: serverAt.get(link.server), gain: link.gain});
    }
  }
  for (const link of links) link.user.links.push(link);
  return {users, servers, links, userAt, serverAt};
}

function drawCell(cell, answer) {
  const size = 640;
  const centre = size / 2;
  const {users, servers, links, userAt, serverAt} = cell;
  const decided = new Map(users.map((user) => [user.id, []]));
  for (const row of answer.allocations) decided.get(row.user).push(row);
  const delays = new Map(answer.users.map((user) => [user.id, user]));

  // Each user sits in the sector of the server it sends most to, else of its strongest link.
  const group = (user) => {
    const rows = decided.get(user.id).filter((row) => row.server !== null);
    if (rows.length) return serverAt.get(rows.reduce((a, b) => (b.offload > a.offload ? b : a)).server).index;
    if (user.links.length) return user.links.reduce((a, b) => (b.gain > a.gain ? b : a)).server.index;
    return -1;
  };
  const ring = servers.length === 1 ? 0 : RING * size;
  servers.forEach((server, j) => {
    server.angle = (2 * Math.PI * j) / servers.length - Math.PI / 2;
    server.x = centre + ring * Math.cos(server.angle);
    server.y = centre + ring * Math.sin(server.angle);
  });
  // Dots as large as the drawing's free area allows: about one spacing squared per user.
  const spacing = Math.max(6, Math.min(19, Math.sqrt((Math.PI * (centre ** 2 - 40 ** 2)) / users.length)));
  const dot = (spacing - 3) / 2;
  const sectors = new Map();
  for (const user of users) {
    const key = group(user);
    if (!sectors.has(key)) sectors.set(key, []);
    sectors.get(key).push(user);
  }
  for (const [key, members] of sectors) placeSector(members, key === -1 ? null : servers[key], servers.length, centre, spacing);

  const maxTask = Math.max(...users.map((user) => user.task_size));
  const logs = answer.users.map((user) => Math.log(user.delay)).filter(Number.isFinite);
  const [lowDelay, highDelay] = [Math.min(...logs), Math.max(...logs)];
  const heat = (delay) => {
    const t = highDelay > lowDelay ? (Math.log(delay) - lowDelay) / (highDelay - lowDelay) : 0;
    return `hsl(${(120 * (1 - t)).toFixed(0)}, 70%, 45%)`;
  };

  const layers = {links: [], decisions: [], servers: [], users: []};
  // Unused links fade as they multiply, so the decision stays readable on a dense cell.
  const fade = Math.min(1, 600 / Math.max(links.length, 1)).toFixed(3);
  if (links.length <= MAX_GREY_LINKS) {
    for (const link of links) {
      layers.links.push(svg("line", {
        class: "link", x1: link.user.x, y1: link.user.y, x2: link.server.x, y2: link.server.y, "stroke-opacity": fade,
      }));
    }
  }
  const cpuUsed = new Map(servers.map((server) => [server.id, 0]));
  const served = new Map(servers.map((server) => [server.id, 0]));
  for (const row of answer.allocations) {
    if (row.server === null || row.offload <= 0) continue;
    const user = userAt.get(row.user);
    const server = serverAt.get(row.server);
    cpuUsed.set(server.id, cpuUsed.get(server.id) + row.cpu);
    served.set(server.id, served.get(server.id) + 1);
    layers.decisions.push(svg("line", {
      class: "assoc", x1: user.x, y1: user.y, x2: server.x, y2: server.y,
      stroke: serverColour(server.index), "stroke-width": (0.8 + 3 * row.offload).toFixed(2), "stroke-opacity": 0.85,
      "data-user": user.id, "data-server": server.id,
    }, `${user.id} → ${server.id}: offload ${fixed(row.offload)}, power ${fixed(row.power)} W, cpu ${fixed(row.cpu)}`));
  }
  const maxCpu = Math.max(...servers.map((server) => server.cpu));
  const largest = Math.min(34, (0.75 * 2 * Math.PI * ring) / servers.length || 34);
  for (const server of servers) {
    const side = largest * (0.4 + 0.6 * Math.sqrt(server.cpu / maxCpu));
    const use = cpuUsed.get(server.id) / server.cpu;
    layers.servers.push(svg("rect", {
      class: "server", x: server.x - side / 2, y: server.y - side / 2, width: side, height: side, rx: 3,
      fill: serverColour(server.index), stroke: "#1d232b", "stroke-width": 1, "data-server": server.id,
    }, `${server.id}: cpu ${fixed(server.cpu)}, ${percent(use)} given to ${served.get(server.id)} users`));
    // The label goes on the side towards the middle: the server's users sit outside it.
    const inward = servers.length === 1 ? {x: 0, y: -1} : {x: -Math.cos(server.angle), y: -Math.sin(server.angle)};
    const reach = side / 2 + 14;
    const text = svg("text", {
      class: "server-label", x: server.x + reach * inward.x, y: server.y + reach * inward.y + 4, "text-anchor": "middle",
    });
    text.textContent = `${server.id} · ${served.get(server.id)} users`;
    if (servers.length <= MAX_SERVER_LABELS) layers.servers.push(text);
  }
  for (const user of users) {
    const rows = decided.get(user.id);
    const delay = delays.get(user.id);
    const main = rows.filter((row) => row.server !== null).sort((a, b) => b.offload - a.offload)[0];
    const local = rows.some((row) => row.server === null);
    const radius = Math.max(1.5, dot * Math.sqrt(user.task_size / maxTask));
    const description = delay
      ? `${user.id}: delay ${fixed(delay.delay)} s (transmission ${fixed(delay.transmission_delay)}, computing ${fixed(delay.computing_delay)}); ` +
        rows.map((row) => `${row.server ?? "local"} ${percent(row.offload)}`).join(", ")
      : `${user.id}: unserved (no usable link and no local CPU)`;
    layers.users.push(svg("circle", {
      class: `user${local ? " local" : ""}`, cx: user.x, cy: user.y, r: radius.toFixed(2),
      fill: delay ? heat(delay.delay) : "#ffffff", stroke: main ? serverColour(serverAt.get(main.server).index) : "#66707c",
      "data-user": user.id,
    }, description));
  }
  $("cell-drawing").replaceChildren(...layers.links, ...layers.decisions, ...layers.servers, ...layers.users);
  fillDecisionTable(users, decided, delays, serverAt);
}

// Users of one sector on arcs around their server: rows outward to the edge, then inward
// towards the middle; the users of no sector (neither offload nor link) in the middle.
function placeSector(members, server, serverCount, centre, spacing) {
  if (!server) {
    members.forEach((user, k) => {
      const angle = k * 2.39996;
      const radius = spacing * Math.sqrt(k + 1);
      user.x = centre + radius * Math.cos(angle);
      user.y = centre + radius * Math.sin(angle);
    });
    return;
  }
  const span = serverCount === 1 ? 2 * Math.PI : ((2 * Math.PI) / serverCount) * 0.86;
  const base = serverCount === 1 ? 0 : RING * 2 * centre;
  const radii = [];
  for (let radius = base + 55; radius <= centre - 12; radius += spacing) radii.push(radius);
  for (let radius = base - 40; radius >= 40; radius -= spacing) radii.push(radius);
  let placed = 0;
  for (let row = 0; placed < members.length; row += 1) {
    const radius = radii[row % radii.length];
    const capacity = Math.max(1, Math.floor((span * radius) / spacing));
    const count = Math.min(capacity, members.length - placed);
    for (let k = 0; k < count; k += 1) {
      const angle = (serverCount === 1 ? 0 : server.angle) + span * ((k + 0.5) / count - 0.5) * (count / capacity);
      const user = members[placed + k];
      user.x = centre + radius * Math.cos(angle);
      user.y = centre + radius * Math.sin(angle);
    }
    placed += count;
  }
}

function fillDecisionTable(users, decided, delays, serverAt) {
  const rows = users.slice(0, MAX_TABLE_ROWS).map((user) => {
    const decisions = decided.get(user.id);
    const delay = delays.get(user.id);
    const cell = (text) => element("td", {class: "number"}, text);
    const where = decisions.map((row) => row.server ?? "local").join(", ") || "unserved";
    const shares = decisions.map((row) => (row.server === null
      ? "local"
      : percent(row.cpu / serverAt.get(row.server).cpu))).join(", ");
    return element("tr", {class: "user-row", "data-user": user.id},
      element("td", {}, user.id),
      element("td", {}, where),
      cell(decisions.map((row) => fixed(row.offload)).join(", ") || "–"),
      cell(fixed(decisions.reduce((sum, row) => sum + row.power, 0))),
      cell(shares || "–"),
      cell(delay ? fixed(delay.delay, 4) : "–"));
  });
  if (users.length > MAX_TABLE_ROWS) {
    rows.push(element("tr", {}, element("td", {colspan: "6", class: "muted"}, `and ${users.length - MAX_TABLE_ROWS} more users`)));
  }
  $("decision-rows").replaceChildren(...rows);
}

// -- start -----------------------------------------------------------------------------------

function keepTokens() {
  for (const id of ["api-token", "admin-token"]) {
    const input = $(id);
    input.value = sessionStorage.getItem(id) || "";
    input.addEventListener("change", async () => {
      sessionStorage.setItem(id, input.value);
      await refreshAll();
      if (!document.body.dataset.drawn) {
        await loadRecent();
        await solveCell();
      }
    });
  }
}

async function refreshAll() {
  await Promise.all([refreshServing(), refreshVersions(), refreshJobs(), pollMetrics()]);
}

async function start() {
  keepTokens();
  $("recent-cells").addEventListener("change", showPicked);
  $("cell-form").addEventListener("submit", solveCell);
  $("finetune-form").addEventListener("submit", startFinetune);
  await refreshAll();
  await loadRecent();
  await solveCell();
  setInterval(pollMetrics, POLL_MS);
  setInterval(() => Promise.all([refreshServing(), refreshJobs()]), POLL_MS);
  setInterval(refreshVersions, 6 * POLL_MS);
}

document.addEventListener("DOMContentLoaded", start);
