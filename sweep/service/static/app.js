// The sweep dashboard: plain JS over the /v1 JSON API (same origin). The token lives in sessionStorage only.
"use strict";

const TOKEN_KEY = "sweep-token";
const SVGNS = "http://www.w3.org/2000/svg";
const ACTIVE = ["queued", "running", "cancelling"];
let view = { name: null, timer: null, stream: null, cid: null, heatmapTimer: null, seq: 0 };

function token() { return sessionStorage.getItem(TOKEN_KEY); }

async function api(method, path, body) {
  const headers = { "Content-Type": "application/json", "Accept": "application/json" };
  const t = token();
  if (t) headers["Authorization"] = "Bearer " + t;
  const r = await fetch("/v1" + path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body),
                                        credentials: "omit", cache: "no-store" });
  if (r.status === 401) { logout("the token was refused: " + (await r.json()).detail); throw new Error("401"); }
  const data = r.status === 204 ? null : await r.json();
  if (!r.ok) { const e = new Error(data && (data.detail || data.title) || r.statusText); e.status = r.status; throw e; }
  return data;
}

function el(tag, attrs, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (k === "class") e.className = v; else if (k.startsWith("on")) e.addEventListener(k.slice(2), v);
    else if (k === "bg") e.style.background = v;  // CSSOM, allowed by the page's CSP (a style attribute is not)
    else e.setAttribute(k, v);
  }
  for (const c of children) e.append(c instanceof Node ? c : document.createTextNode(c == null ? "" : String(c)));
  return e;
}

function svg(tag, attrs) {
  const e = document.createElementNS(SVGNS, tag);
  for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
  return e;
}

function fmtTime(s) { return s ? new Date(s).toISOString().replace("T", " ").slice(0, 19) + " UTC" : ""; }
function fmtDuration(sec) {
  if (sec == null) return "";
  sec = Math.round(sec);
  const h = Math.floor(sec / 3600), m = Math.floor(sec % 3600 / 60), s = sec % 60;
  return (h ? h + ":" + String(m).padStart(2, "0") : m) + ":" + String(s).padStart(2, "0");
}
function fmtRate(r) { return r == null ? "" : r.toPrecision(3) + " pt/s"; }
function pct(p) { return p.points_total ? Math.floor(100 * p.points_done / p.points_total) : 0; }
function num(x, digits) { return x == null ? "—" : Number(x).toExponential(digits); }

function show(name) {
  for (const id of ["login", "list", "campaign"]) document.getElementById(id).hidden = id !== name;
  document.getElementById("logout").hidden = name === "login";
}

function stopView() {
  clearInterval(view.timer); clearTimeout(view.heatmapTimer);
  if (view.stream) view.stream.abort();
  view = { name: null, timer: null, stream: null, cid: null, heatmapTimer: null, seq: 0 };
}

function logout(message) {
  sessionStorage.removeItem(TOKEN_KEY);
  stopView();
  document.getElementById("login-error").textContent = message || "";
  show("login");
}

// ---------------------------------------------------------------- the list of campaigns and the queue
async function refreshList() {
  const [page, queue] = await Promise.all([api("GET", "/campaigns?limit=200"), api("GET", "/queue")]);
  const body = document.querySelector("#campaigns tbody");
  body.replaceChildren(...page.items.slice().reverse().map(c => {
    const p = c.progress;
    return el("tr", { "data-id": c.id, "data-state": c.state },
      el("td", {}, el("a", { href: "#/c/" + c.id }, c.id)),
      el("td", { class: "state state-" + c.state }, c.state), el("td", {}, c.owner), el("td", {}, fmtTime(c.created)),
      el("td", { class: "points" }, `${p.points_done}/${p.points_total} (${pct(p)} %)`),
      el("td", {}, fmtRate(p.points_per_second)), el("td", {}, fmtDuration(p.eta_seconds)), el("td", {}, c.priority));
  }));
  document.getElementById("queue-line").textContent =
    `queue: ${queue.running.length} running, ${queue.queued.length} queued (all users; at most ` +
    `${queue.caps.max_running} at once)` + (queue.scheduler_connected ? "" : " — the scheduler is not connected");
}

function openList() {
  stopView();
  view.name = "list";
  show("list");
  const tick = () => refreshList().catch(e => { document.getElementById("queue-line").textContent = e.message; });
  tick();
  view.timer = setInterval(tick, 2000);
}

// ---------------------------------------------------------------- one campaign
function renderCampaign(c) {
  const p = c.progress;
  document.getElementById("c-title").textContent = "Campaign " + c.id;
  const st = document.getElementById("c-state");
  st.textContent = c.state; st.className = "state state-" + c.state;
  document.getElementById("c-owner").textContent = `owner ${c.owner}, created ${fmtTime(c.created)}, run ${c.runs}`;
  document.getElementById("c-message").textContent = c.message || "";
  document.getElementById("c-bar").style.width = pct(p) + "%";
  let text = `${p.points_done}/${p.points_total} points (${pct(p)} %), ${p.units_done}/${p.units_total} units`;
  if (p.points_failed) text += `, ${p.points_failed} points failed`;
  if (p.points_per_second != null) text += `, ${fmtRate(p.points_per_second)}, ETA ${fmtDuration(p.eta_seconds)}`;
  const prog = document.getElementById("c-progress");
  prog.textContent = text; prog.dataset.done = p.points_done; prog.dataset.total = p.points_total;
  prog.dataset.state = c.state;
  const prio = document.getElementById("c-priority");
  if (document.activeElement !== prio) prio.value = c.priority;
  document.getElementById("c-cancel").disabled = !["queued", "running"].includes(c.state) || c.cancel_requested;
  document.getElementById("c-resubmit").disabled = ACTIVE.includes(c.state) || c.resubmit_requested;
}

function renderSummary(rows) {
  const f = x => x == null ? "—" : x;
  document.querySelector("#summary tbody").replaceChildren(...rows.map(r => el("tr", {},
    el("td", {}, r.branch), el("td", {}, r.gamma), el("td", {}, r.h), el("td", {}, r.points), el("td", {}, r.computed),
    el("td", {}, r.states), el("td", {}, r.failed),
    el("td", {}, r.stable_fraction == null ? "—" : (100 * r.stable_fraction).toFixed(1) + " %"),
    el("td", {}, num(r.max_re_lambda, 3)), el("td", {}, f(r.omega_at)), el("td", {}, f(r.c1_at)))));
}

function tipText(cell) {
  return `ω = ${cell.omega}  c1 = ${cell.c1}\nmax Re λ = ${num(cell.max_re_lambda, 6)}\n` +
    `Im λ = ${num(cell.leading_imag, 6)}\npower = ${num(cell.power, 6)}\nverdict = ${cell.verdict || "—"}\n` +
    `status = ${cell.status}` + (cell.marks.length ? `\nmarks = ${cell.marks.join(", ")}` : "");
}

function patterns(defs) {
  const dots = svg("pattern", { id: "hatch-finite_size", width: 4, height: 4, patternUnits: "userSpaceOnUse" });
  dots.append(svg("circle", { cx: 2, cy: 2, r: 0.7, fill: "#262626" }));
  const slash = svg("pattern", { id: "hatch-delocalized", width: 5, height: 5, patternUnits: "userSpaceOnUse" });
  slash.append(svg("path", { d: "M0,5 L5,0", stroke: "#262626", "stroke-width": 0.7 }));
  defs.append(dots, slash);
}

function renderHeatmap(data) {
  const root = document.getElementById("panels");
  const tip = document.getElementById("tip");
  root.dataset.pointsDrawn = data.points_drawn;
  const legend = document.getElementById("legend");
  legend.replaceChildren("max Re λ (symlog, shared by the panels): ",
    ...data.scale.flatMap(s => [el("span", { class: "swatch", bg: s.colour }), num(s.value, 1)]),
    el("span", { class: "swatch", bg: data.greys.below_onset }), "below onset (no state)",
    el("span", { class: "swatch", bg: data.greys.no_state }), "no state (not converged, …)",
    " · dots: finite-size instability (verdict) · ring: unresolved (verdict) · slashes: delocalized state" +
    " · dashed: existence region 0 < ν_s < |c2 − c1|");
  root.replaceChildren(...data.panels.map(p => {
    const nx = p.omega.length, ny = p.c1.length;
    const cw = Math.max(6, Math.min(36, Math.floor(420 / nx))), ch = Math.max(6, Math.min(36, Math.floor(300 / ny)));
    const left = 44, top = 6, W = left + nx * cw + 8, H = top + ny * ch + 30;
    const s = svg("svg", { width: W, height: H, "data-branch": p.branch, "data-gamma": p.gamma, "data-h": p.h });
    const defs = svg("defs"); patterns(defs); s.append(defs);
    s.append(svg("rect", { x: left, y: top, width: nx * cw, height: ny * ch, fill: "#fff", stroke: "#999" }));
    const x = j => left + j * cw, y = i => top + (ny - 1 - i) * ch;  // c1 grows upwards, as in `sweep plot`
    for (const c of p.cells) {
      const r = svg("rect", { class: "cell", x: x(c.j), y: y(c.i), width: cw, height: ch, fill: c.colour,
                              "data-omega": c.omega, "data-c1": c.c1, "data-status": c.status,
                              "data-verdict": c.verdict || "", "data-stability": c.stability || "" });
      r.addEventListener("mousemove", ev => {
        tip.textContent = tipText(c); tip.hidden = false;
        tip.style.left = (ev.clientX + 14) + "px"; tip.style.top = (ev.clientY + 14) + "px";
      });
      r.addEventListener("mouseleave", () => { tip.hidden = true; });
      s.append(r);
      for (const m of c.marks) {
        if (m === "unresolved") {
          s.append(svg("circle", { class: "mark mark-unresolved", cx: x(c.j) + cw / 2, cy: y(c.i) + ch / 2,
                                   r: Math.min(cw, ch) / 3, fill: "none", stroke: "#000", "stroke-width": 1,
                                   "pointer-events": "none" }));
        } else {
          s.append(svg("rect", { class: "mark mark-" + m, x: x(c.j), y: y(c.i), width: cw, height: ch,
                                 fill: `url(#hatch-${m})`, "pointer-events": "none" }));
        }
      }
    }
    // the analytic existence region (dashed), in the cells' coordinates
    const w0 = p.omega[0], dw = nx > 1 ? p.omega[1] - p.omega[0] : 1, c0 = p.c1[0], dc = ny > 1 ? p.c1[1] - p.c1[0] : 1;
    for (const line of p.existence) {
      const pts = line.filter(q => q[0] != null).map(q => [left + ((q[0] - w0) / dw + 0.5) * cw,
                                                           top + (ny - 0.5 - (q[1] - c0) / dc) * ch])
        .filter(q => q[0] >= left && q[0] <= left + nx * cw && q[1] >= top && q[1] <= top + ny * ch);
      if (pts.length > 1) s.append(svg("polyline", { points: pts.map(q => q.join(",")).join(" "), fill: "none",
                                                     stroke: "#000", "stroke-dasharray": "4,3",
                                                     "pointer-events": "none" }));
    }
    for (const [i, c1] of p.c1.entries()) {
      if (ny <= 8 || i % Math.ceil(ny / 8) === 0) {
        const t = svg("text", { x: left - 4, y: y(i) + ch / 2 + 3, "text-anchor": "end" }); t.textContent = c1.toFixed(3);
        s.append(t);
      }
    }
    for (const [j, w] of p.omega.entries()) {
      if (nx <= 8 || j % Math.ceil(nx / 8) === 0) {
        const t = svg("text", { x: x(j) + cw / 2, y: top + ny * ch + 12, "text-anchor": "middle" });
        t.textContent = w.toFixed(3); s.append(t);
      }
    }
    const xl = svg("text", { x: left + nx * cw / 2, y: H - 4, "text-anchor": "middle" }); xl.textContent = "ω";
    s.append(xl);
    return el("div", { class: "panel" }, el("h3", {}, p.label + ` (${p.cells.length} of ${nx * ny} points)`), s);
  }));
}

async function refreshAtlas(cid) {
  try {
    const [hm, sm] = await Promise.all([api("GET", `/campaigns/${cid}/heatmap`), api("GET", `/campaigns/${cid}/summary`)]);
    if (view.cid !== cid) return;
    renderHeatmap(hm); renderSummary(sm.rows);
  } catch (e) {
    if (e.status !== 409) throw e;  // no atlas yet
  }
}

function scheduleAtlas(cid) {
  clearTimeout(view.heatmapTimer);
  view.heatmapTimer = setTimeout(() => refreshAtlas(cid).catch(console.error), 250);
}

function addEvent(ev) {
  const list = document.getElementById("events");
  const d = ev.data || {};
  const bits = Object.entries(d).filter(([k]) => !["by"].includes(k)).slice(0, 6).map(([k, v]) => `${k}=${JSON.stringify(v)}`);
  list.prepend(el("li", { "data-seq": ev.seq, "data-type": ev.type },
    `#${ev.seq} ${fmtTime(typeof ev.time === "number" ? ev.time * 1000 : ev.time)} ${ev.type} ${bits.join(" ")}`));
}

// the campaign's event stream (text/event-stream read through fetch, so that it carries the bearer header)
async function streamEvents(cid) {
  const ctrl = new AbortController();
  view.stream = ctrl;
  const headers = { "Accept": "text/event-stream", "Content-Type": "application/json" };
  if (token()) headers["Authorization"] = "Bearer " + token();
  if (view.seq) headers["Last-Event-ID"] = String(view.seq);
  const r = await fetch(`/v1/campaigns/${cid}/events?after=${view.seq}`, { headers, signal: ctrl.signal,
                                                                         credentials: "omit", cache: "no-store" });
  if (!r.ok) throw new Error("events: " + r.status);
  const reader = r.body.pipeThrough(new TextDecoderStream()).getReader();
  let buf = "";
  for (;;) {
    const { value, done } = await reader.read();
    if (done) return "closed";
    buf += value;
    let k;
    while ((k = buf.indexOf("\n\n")) >= 0) {
      const block = buf.slice(0, k); buf = buf.slice(k + 2);
      let type = "message", data = "";
      for (const line of block.split("\n")) {
        if (line.startsWith("event:")) type = line.slice(6).trim();
        else if (line.startsWith("data:")) data += line.slice(5).trim();
      }
      if (!data) continue;
      if (type === "end") return "end";
      const ev = JSON.parse(data);
      view.seq = Math.max(view.seq, ev.seq);
      addEvent(ev);
      api("GET", `/campaigns/${cid}`).then(c => { if (view.cid === cid) renderCampaign(c); }).catch(() => {});
      scheduleAtlas(cid);
    }
  }
}

async function followCampaign(cid) {
  // the stream until the campaign ends; then a long poll for a resubmission, which starts the stream again
  while (view.cid === cid) {
    try {
      await streamEvents(cid);
    } catch (e) {
      if (e.name === "AbortError" || view.cid !== cid) return;
      await new Promise(res => setTimeout(res, 2000));
      continue;
    }
    if (view.cid !== cid) return;
    const c = await api("GET", `/campaigns/${cid}`);
    renderCampaign(c); await refreshAtlas(cid);
    try {
      const next = await api("GET", `/campaigns/${cid}?wait=30&after_seq=${Math.max(view.seq, c.seq)}`);
      if (view.cid === cid) renderCampaign(next);
    } catch (e) {
      if (view.cid !== cid) return;
      await new Promise(res => setTimeout(res, 2000));
    }
  }
}

async function openCampaign(cid) {
  stopView();
  view.name = "campaign"; view.cid = cid;
  show("campaign");
  document.getElementById("events").replaceChildren();
  document.getElementById("panels").replaceChildren();
  document.querySelector("#summary tbody").replaceChildren();
  document.getElementById("c-action-msg").textContent = "";
  try {
    renderCampaign(await api("GET", `/campaigns/${cid}`));
  } catch (e) {
    document.getElementById("c-title").textContent = e.message;
    return;
  }
  await refreshAtlas(cid).catch(console.error);
  followCampaign(cid);
}

async function action(method, path, body, what) {
  const msg = document.getElementById("c-action-msg");
  try {
    const c = await api(method, path, body);
    msg.textContent = what; msg.className = "";
    if (c) renderCampaign(c);
  } catch (e) {
    msg.textContent = e.message; msg.className = "error";
  }
}

// ---------------------------------------------------------------- routing and login
function route() {
  if (token() === null) { stopView(); show("login"); return; }
  document.getElementById("who").textContent = token() ? "logged in (token in this tab only)" : "open service";
  const m = location.hash.match(/^#\/c\/([A-Za-z0-9_-]+)$/);
  if (m) openCampaign(m[1]); else openList();
}

document.addEventListener("DOMContentLoaded", () => {
  document.getElementById("login-form").addEventListener("submit", async ev => {
    ev.preventDefault();
    sessionStorage.setItem(TOKEN_KEY, document.getElementById("token").value.trim());
    document.getElementById("token").value = "";
    try {
      await api("GET", "/campaigns?limit=1");
      document.getElementById("login-error").textContent = "";
      route();
    } catch (e) {
      if (e.message !== "401") document.getElementById("login-error").textContent = e.message;
    }
  });
  document.getElementById("logout").addEventListener("click", () => logout(""));
  document.getElementById("c-cancel").addEventListener("click", () =>
    action("POST", `/campaigns/${view.cid}/cancel`, {}, "cancel requested"));
  document.getElementById("c-resubmit").addEventListener("click", async () => {
    await action("POST", `/campaigns/${view.cid}/resubmit`, {}, "resubmitted");
  });
  document.getElementById("c-priority-set").addEventListener("click", () =>
    action("PATCH", `/campaigns/${view.cid}`, { priority: Number(document.getElementById("c-priority").value) },
           "priority set"));
  window.addEventListener("hashchange", route);
  route();
});
