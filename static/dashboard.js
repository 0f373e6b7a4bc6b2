// cohaptic site dashboard: the session, the live links and the loop health, from the
// site's REST API (GET /api/session, /api/peers, /api/metrics). Plain JS, no libraries.
"use strict";

// Site colours: the same list as server/viewer/palette.py (Tableau-10).
const SITE_COLOURS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#17becf"];
const POLL_MS = 1000;
const SESSION_POLL_MS = 5000;

function siteColour(id) { return SITE_COLOURS[(id - 1) % SITE_COLOURS.length]; }

function el(tag, attrs = {}, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === "class") e.className = v; else if (k === "style") e.style.cssText = v; else e.setAttribute(k, v);
  }
  for (const c of children) e.append(c instanceof Node ? c : document.createTextNode(String(c)));
  return e;
}

function num(v, digits, unit = "") {
  if (v === null || v === undefined || typeof v !== "number" || !isFinite(v)) return "–";
  return v.toFixed(digits) + unit;
}

async function getJSON(path) {
  const r = await fetch(path, { cache: "no-store" });
  if (!r.ok) throw new Error(`${path}: HTTP ${r.status}`);
  return r.json();
}

function setRows(tbody, rows, colspan, emptyText) {
  tbody.replaceChildren(...(rows.length ? rows
    : [el("tr", { class: "empty" }, el("td", { colspan: String(colspan) }, emptyText))]));
}

function summary(dl, items) {
  dl.replaceChildren(...items.map(([k, v, cls]) =>
    el("div", {}, el("dt", {}, k), el("dd", cls ? { class: cls } : {}, v))));
}

// ------------------------------------------------------------------ links to other pages
const params = new URLSearchParams(location.search);

function viewerUrl(doc) {
  return params.get("viewer") || doc.viewer_url
    || `${location.protocol}//${location.hostname}:${8080 + doc.site}/`;
}

// Peers this site dials report their address in /api/peers; their dashboards live there.
const peerDashboards = {};

function dashboardUrl(doc, j) {
  return (doc.peer_dashboards || {})[String(j)] || peerDashboards[String(j)]
    || `${location.protocol}//${location.hostname}:${8000 + j}/`;
}

// ------------------------------------------------------------------ session
let siteId = null;

function renderSession(doc) {
  const s = doc.session;
  siteId = doc.site;
  document.title = `cohaptic site ${doc.site} · ${s.name}`;
  document.getElementById("title").textContent = `cohaptic · site ${doc.site}`;
  document.getElementById("site-dot").style.background = siteColour(doc.site);
  document.getElementById("viewer-link").href = viewerUrl(doc);
  const peers = s.sites.map((x) => x.id).filter((id) => id !== doc.site);
  document.getElementById("peer-links").replaceChildren(...peers.map((j) =>
    el("a", { href: dashboardUrl(doc, j), "data-site": String(j) },
      el("span", { class: "swatch", style: `background:${siteColour(j)}` }), `site ${j} dashboard`)));
  summary(document.getElementById("session-summary"), [
    ["session", s.name], ["scheme", s.scheme], ["topology", s.topology],
    ["interaction", s.interaction], ["fingerprint", doc.fingerprint],
    ["control period", num(s.control_period_s * 1e3, 2, " ms")],
    ["box mass", num(s.box.mass_kg, 2, " kg")],
    ["wall", `${num(s.wall.stiffness_n_per_m, 0, " N/m")} at y = ${num(s.wall.surface_y_m * 1e3, 0, " mm")}`],
  ]);
  setRows(document.getElementById("sites-body"), s.sites.map((x) =>
    el("tr", { "data-site": String(x.id) },
      el("td", {}, el("span", { class: "swatch", style: `background:${siteColour(x.id)}` }),
        x.id === doc.site ? `${x.id} (this site)` : String(x.id)),
      el("td", {}, x.name || `site ${x.id}`), el("td", {}, num(x.local_stiffness_n_per_m, 1)),
      el("td", {}, num(x.local_damping_n_s_per_m, 2)), el("td", {}, num(x.hand_mass_kg, 2)),
      el("td", {}, num(x.max_force_n, 1)))), 6, "no sites");
  const rows = [];
  for (const ln of s.links) {
    const [a, b] = ln.sites;
    for (const [i, j] of [[a, b], [b, a]]) {
      const g = Object.assign({}, ln, (ln.at_site || {})[String(i)] || {});
      const oneWay = i === a ? ln.one_way_delay_s : (ln.reverse_delay_s ?? ln.one_way_delay_s);
      rows.push(el("tr", {}, el("td", {}, `at ${i} for ${j}`),
        el("td", {}, num(oneWay * 1e3, 0, " ms")), el("td", {}, num(ln.packet_period_s * 1e3, 0, " ms")),
        el("td", {}, num(g.user_stiffness_n_per_m, 1)), el("td", {}, num(g.user_damping_n_s_per_m, 2)),
        el("td", {}, num(g.copy_stiffness_n_per_m, 1)), el("td", {}, num(g.copy_damping_n_s_per_m, 2))));
    }
  }
  setRows(document.getElementById("gains-body"), rows, 7, "no links");
}

// ------------------------------------------------------------------ links and loop
function renderLinks(peers, metrics) {
  const sync = (metrics && metrics.sync) || {};
  const gap = sync.copy_discrepancy_m || {};
  const weight = sync.peer_weight || {};
  const rows = peers.map((p) => {
    const k = String(p.site);
    return el("tr", { "data-site": k },
      el("td", {}, el("span", { class: "swatch", style: `background:${siteColour(p.site)}` }), k),
      el("td", { class: p.connected ? "ok" : "bad" }, p.connected ? "yes" : "no"),
      el("td", { class: "rtt" }, num(p.rtt_ms, 1, " ms")), el("td", {}, num(p.jitter_ms, 2, " ms")),
      el("td", {}, num(typeof p.loss === "number" ? 100 * p.loss : null, 1, " %")),
      el("td", {}, num(p.rx_hz, 0, " Hz")), el("td", {}, num(p.one_way_delay_ms, 1, " ms")),
      el("td", {}, p.reordered ?? "–"), el("td", {}, num(p.horizon_ms, 0, " ms")),
      el("td", {}, num(typeof gap[k] === "number" ? gap[k] * 1e3 : null, 2, " mm")),
      el("td", {}, num(weight[k], 2)));
  });
  setRows(document.getElementById("links-body"), rows, 11, "this site has no peers");
  for (const p of peers) {            // a peer we dial: its dashboard is at its API address
    if (typeof p.url !== "string" || !/^wss?:\/\//.test(p.url)) continue;
    peerDashboards[String(p.site)] = p.url.replace(/^ws/, "http").replace(/\/ws\/peer$/, "/");
    const link = document.querySelector(`#peer-links a[data-site="${p.site}"]`);
    if (link) link.href = peerDashboards[String(p.site)];
  }
}

function renderLoop(metrics) {
  const l = metrics.loop || {};
  const late = l.lateness_p99_ms;
  summary(document.getElementById("loop-health"), [
    ["running", l.running ? "yes" : "no", l.running ? "ok" : "bad"],
    ["rate", num(l.rate_hz, 1, " Hz")],
    ["lateness p50", num(l.lateness_p50_ms, 3, " ms")],
    ["lateness p99", num(late, 3, " ms"), typeof late === "number" && late > 1 ? "warn" : ""],
    ["lateness max", num(l.lateness_max_ms, 3, " ms")],
    ["late ticks (last 1000)", String(l.late_ticks ?? "–")],
    ["ticks", String(l.ticks ?? "–")],
    ["SCHED_FIFO", l.realtime ? "yes" : "no"],
    ["rejected messages", String(metrics.rejected_total ?? 0), metrics.rejected_total ? "warn" : ""],
  ]);
}

// ------------------------------------------------------------------ polling
function status(text, cls = "muted") {
  const s = document.getElementById("status");
  s.textContent = text;
  s.className = cls;
}

async function pollSession() {
  try { renderSession(await getJSON("/api/session")); } catch (e) { status(`session: ${e.message}`, "bad"); }
}

async function pollLive() {
  try {
    const [peers, metrics] = await Promise.all([getJSON("/api/peers"), getJSON("/api/metrics")]);
    renderLinks(peers, metrics);
    renderLoop(metrics);
    status(`updated ${new Date().toLocaleTimeString()}`);
  } catch (e) {
    status(`site API unreachable: ${e.message}`, "bad");
  }
}

pollSession();
pollLive();
setInterval(pollSession, SESSION_POLL_MS);
setInterval(pollLive, POLL_MS);
