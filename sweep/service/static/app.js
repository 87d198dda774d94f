// The sweep dashboard: plain JS over the /v1 JSON API (same origin). The token lives in sessionStorage only.
"use strict";

const TOKEN_KEY = "sweep-token";
const SVGNS = "http://www.w3.org/2000/svg";
const ACTIVE = ["queued", "running", "cancelling"];
let view = { name: null, timer: null, stream: null, cid: null, heatmapTimer: null, seq: 0 };

function token() { return sessionStorage.getItem(TOKEN_KEY); }

// A GET answered 429 (the service's request-rate limit, or a per-user cap on streams and long polls) is asked
// again after its Retry-After, at most RATE_RETRIES times and only for a Retry-After of at most
// MAX_RETRY_AFTER seconds (the rule of the CLI's client, sweep.service.client); a POST, PATCH or DELETE never
// is (the 429 is shown). Each wait is counted in <body data-rate-waits> and named in the status line.
const RATE_RETRIES = 5, MAX_RETRY_AFTER = 60;

function retryAfter(r) {
  const header = r.status === 429 ? r.headers.get("Retry-After") : null;
  const s = Number(header);
  return header !== null && Number.isFinite(s) && s >= 0 && s <= MAX_RETRY_AFTER ? s : null;
}

async function waitOut(seconds, what) {
  document.body.dataset.rateWaits = Number(document.body.dataset.rateWaits || 0) + 1;
  const line = document.getElementById("rate-line");
  if (line) line.textContent = `the service asks to slow down: ${what} again in ${seconds} s`;
  await sleep(Math.max(seconds, 0.1) * 1000);
  if (line) line.textContent = "";
}

async function api(method, path, body) {
  const headers = { "Content-Type": "application/json", "Accept": "application/json" };
  const t = token();
  if (t) headers["Authorization"] = "Bearer " + t;
  let r;
  for (let tries = 0; ; tries++) {
    r = await fetch("/v1" + path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body),
                                    credentials: "omit", cache: "no-store" });
    const wait = method === "GET" && tries < RATE_RETRIES ? retryAfter(r) : null;
    if (wait === null) break;
    await r.body?.cancel();
    await waitOut(wait, "GET " + path.split("?")[0]);
  }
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
// The list follows the per-user event stream GET /v1/events (server-sent events read through fetch, so that
// they carry the bearer header): `ids` at each connection, then `campaign`, `removed` and `queue` events. The
// stream reconnects with Last-Event-ID (a cursor: the campaigns changed since are sent again); after three
// failed connections in a row the list falls back to polling every 5 s, and tries the stream again after 30 s.
const sleep = ms => new Promise(res => setTimeout(res, ms));

function queueText(q) {
  return `queue: ${q.running} running, ${q.queued} queued (all users; at most ${q.max_running} at once)` +
    (q.scheduler_connected ? "" : " — the scheduler is not connected");
}

function renderList(me) {
  if (view !== me) return;
  const rows = [...me.rows.values()].sort((a, b) => (b.created || "").localeCompare(a.created || "") ||
                                                    b.id.localeCompare(a.id));
  document.querySelector("#campaigns tbody").replaceChildren(...rows.slice(0, 200).map(c => {
    const p = c.progress;
    return el("tr", { "data-id": c.id, "data-state": c.state },
      el("td", {}, el("a", { href: "#/c/" + c.id }, c.id)),
      el("td", { class: "state state-" + c.state }, c.state), el("td", {}, c.owner), el("td", {}, fmtTime(c.created)),
      el("td", { class: "points" }, `${p.points_done}/${p.points_total} (${pct(p)} %)`),
      el("td", {}, fmtRate(p.points_per_second)), el("td", {}, fmtDuration(p.eta_seconds)), el("td", {}, c.priority));
  }));
  if (me.queue) document.getElementById("queue-line").textContent = queueText(me.queue);
}

function scheduleList(me) {
  if (me.renderPending) return;
  me.renderPending = true;
  setTimeout(() => { me.renderPending = false; renderList(me); }, 50);
}

// the fallback: one page of campaigns and the queue
async function pollList(me) {
  const [page, queue] = await Promise.all([api("GET", "/campaigns?limit=200"), api("GET", "/queue")]);
  if (view !== me) return;
  me.rows = new Map(page.items.map(c => [c.id, c]));
  me.queue = { running: queue.running.length, queued: queue.queued.length, max_running: queue.caps.max_running,
               scheduler_connected: queue.scheduler_connected };
  renderList(me);
}

function sseBlocks(reader, onEvent) {
  // calls onEvent({id, type, data}) per event; resolves when the stream closes (or onEvent returns true)
  return (async () => {
    let buf = "";
    for (;;) {
      const { value, done } = await reader.read();
      if (done) return "closed";
      buf += value;
      let k;
      while ((k = buf.indexOf("\n\n")) >= 0) {
        const block = buf.slice(0, k); buf = buf.slice(k + 2);
        let type = "message", data = "", id = null;
        for (const line of block.split("\n")) {
          if (line.startsWith("event:")) type = line.slice(6).trim();
          else if (line.startsWith("data:")) data += line.slice(5).trim();
          else if (line.startsWith("id:")) id = line.slice(3).trim();
        }
        if (!data) continue;
        if (onEvent({ id, type, data: JSON.parse(data) })) return "end";
      }
    }
  })();
}

async function listStream(me) {
  const ctrl = new AbortController();
  me.stream = ctrl;
  const headers = { "Accept": "text/event-stream", "Content-Type": "application/json" };
  if (token()) headers["Authorization"] = "Bearer " + token();
  if (me.cursor) headers["Last-Event-ID"] = me.cursor;
  const r = await fetch("/v1/events", { headers, signal: ctrl.signal, credentials: "omit", cache: "no-store" });
  if (r.status === 401) { logout("the token was refused"); return "401"; }
  const wait = retryAfter(r);
  if (wait !== null) { await r.body?.cancel(); return { retryAfter: wait }; }
  if (!r.ok || !(r.headers.get("content-type") || "").startsWith("text/event-stream")) {
    throw new Error("list stream: " + r.status);
  }
  const reader = r.body.pipeThrough(new TextDecoderStream()).getReader();
  return sseBlocks(reader, ev => {
    if (view !== me) return true;
    if (ev.type === "ids") {
      const keep = new Set(ev.data);
      for (const id of [...me.rows.keys()]) if (!keep.has(id)) me.rows.delete(id);
      document.getElementById("list").dataset.live = "stream";
      me.connections += 1;
      document.getElementById("list").dataset.connections = me.connections;
    } else if (ev.type === "campaign") me.rows.set(ev.data.id, ev.data);
    else if (ev.type === "removed") me.rows.delete(ev.data.id);
    else if (ev.type === "queue") me.queue = ev.data;
    else if (ev.type === "error") return true;
    if (ev.id) me.cursor = ev.id;
    scheduleList(me);
    return false;
  });
}

async function followList(me) {
  let failures = 0;
  while (view === me) {
    try {
      const how = await listStream(me);
      if (how === "401") return;
      if (how && how.retryAfter !== undefined) {  // refused (rate or stream cap): not a failure, wait as asked
        await waitOut(how.retryAfter, "the list's event stream");
        continue;
      }
      failures = 0;  // closed by the server (its time limit): reconnect at once, with the cursor
    } catch (e) {
      if (e.name === "AbortError" || view !== me) return;
      failures += 1;
    }
    if (view !== me) return;
    if (failures >= 3) {
      document.getElementById("list").dataset.live = "poll";
      const until = Date.now() + 30000;
      while (view === me && Date.now() < until) {
        await pollList(me).catch(e => { document.getElementById("queue-line").textContent = e.message; });
        await sleep(5000);
      }
      failures = 2;  // one more failed connection and the list polls again
    } else if (failures) {
      await sleep(1000 * failures);
    }
  }
}

function openList() {
  stopView();
  view.name = "list";
  view.rows = new Map(); view.queue = null; view.cursor = null; view.connections = 0;
  const list = document.getElementById("list");
  list.dataset.live = ""; list.dataset.connections = 0;
  document.querySelector("#campaigns tbody").replaceChildren();
  show("list");
  followList(view);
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
  document.getElementById("c-trace").disabled = ACTIVE.includes(c.state) || c.resubmit_requested;
}

function renderSummary(rows) {
  const f = x => x == null ? "—" : x;
  document.querySelector("#summary tbody").replaceChildren(...rows.map(r => el("tr", {},
    el("td", {}, r.branch), el("td", {}, r.gamma), el("td", {}, r.h), el("td", {}, r.points), el("td", {}, r.computed),
    el("td", {}, r.states), el("td", {}, r.failed),
    el("td", {}, r.stable_fraction == null ? "—" : (100 * r.stable_fraction).toFixed(1) + " %"),
    el("td", {}, num(r.max_re_lambda, 3)), el("td", {}, f(r.omega_at)), el("td", {}, f(r.c1_at)))));
}

function tipText(data, p, k) {
  const v = p.verdict[k], s = p.status[k];
  const marks = data.marks.filter((m, bit) => (p.marks[k] >> bit) & 1);
  const no = p.omega.length, i = Math.floor(k / no), j = k % no;
  return `ω = ${p.omega[j]}  c1 = ${p.c1[i]}\nmax Re λ = ${num(p.max_re_lambda[k], 6)}\n` +
    `Im λ = ${num(p.leading_imag[k], 6)}\npower = ${num(p.power[k], 6)}\n` +
    `verdict = ${v < 0 ? "—" : (data.verdict_names[v] || v)}\nstatus = ${data.status_names[s] || s}` +
    (marks.length ? `\nmarks = ${marks.join(", ")}` : "");
}

function patterns(defs) {
  const dots = svg("pattern", { id: "hatch-finite_size", width: 4, height: 4, patternUnits: "userSpaceOnUse" });
  dots.append(svg("circle", { cx: 2, cy: 2, r: 0.7, fill: "#262626" }));
  const slash = svg("pattern", { id: "hatch-delocalized", width: 5, height: 5, patternUnits: "userSpaceOnUse" });
  slash.append(svg("path", { d: "M0,5 L5,0", stroke: "#262626", "stroke-width": 0.7 }));
  defs.append(dots, slash);
}

// the fractional index of v on an axis (piecewise linear; extrapolated past its ends)
function axisIndex(axis, v) {
  const n = axis.length;
  if (n < 2) return 0;
  let k = 0;
  while (k < n - 2 && v > axis[k + 1]) k++;
  return k + (v - axis[k]) / (axis[k + 1] - axis[k]);
}

function renderHeatmap(data) {
  const root = document.getElementById("panels");
  const tip = document.getElementById("tip");
  root.dataset.pointsDrawn = data.points_drawn;
  root.dataset.traced = data.traced ? "1" : "0";
  const legend = document.getElementById("legend");
  legend.replaceChildren("max Re λ (symlog, shared by the panels): ",
    ...data.scale.flatMap(s => [el("span", { class: "swatch", bg: s.colour }), num(s.value, 1)]),
    el("span", { class: "swatch", bg: data.greys.below_onset }), "below onset (no state)",
    el("span", { class: "swatch", bg: data.greys.no_state }), "no state (not converged, …)",
    " · dots: finite-size instability (verdict) · ring: unresolved (verdict) · slashes: delocalized state" +
    " · dashed: existence region 0 < ν_s < |c2 − c1| · " +
    (data.traced ? "traced boundaries: solid exponential, dash-dotted oscillatory (grey: finite-size, green: " +
                   "fold), circles: type change, squares: band edge"
                 : "black contour: grid stability boundary (not traced yet)"));
  root.replaceChildren(...data.panels.map(p => {
    const nx = p.omega.length, ny = p.c1.length;
    const cw = Math.max(6, Math.min(36, Math.floor(420 / nx))), ch = Math.max(6, Math.min(36, Math.floor(300 / ny)));
    const left = 44, top = 6, W = left + nx * cw + 8, H = top + ny * ch + 30;
    const s = svg("svg", { width: W, height: H, "data-branch": p.branch, "data-gamma": p.gamma, "data-h": p.h,
                           "data-left": left, "data-top": top, "data-cw": cw, "data-ch": ch });
    const defs = svg("defs"); patterns(defs); s.append(defs);
    s.append(svg("rect", { x: left, y: top, width: nx * cw, height: ny * ch, fill: "#fff", stroke: "#999" }));
    const x = j => left + j * cw, y = i => top + (ny - 1 - i) * ch;  // c1 grows upwards, as in `sweep plot`
    // data -> pixels: the centre of cell (i, j) is at index (i, j)
    const px = w => left + (axisIndex(p.omega, w) + 0.5) * cw, py = c => top + (ny - 0.5 - axisIndex(p.c1, c)) * ch;
    const inside = q => q[0] >= left - 0.01 && q[0] <= left + nx * cw + 0.01 && q[1] >= top - 0.01 &&
                        q[1] <= top + ny * ch + 0.01;
    for (let k = 0; k < p.status.length; k++) {
      if (p.status[k] === 0) continue;  // not computed: not drawn
      const i = Math.floor(k / nx), j = k % nx;
      const st = p.stability[k];
      const r = svg("rect", { class: "cell", x: x(j), y: y(i), width: cw, height: ch, fill: data.palette[p.colour[k]],
                              "data-omega": p.omega[j], "data-c1": p.c1[i],
                              "data-status": data.status_names[p.status[k]] || p.status[k],
                              "data-verdict": p.verdict[k] < 0 ? "" : (data.verdict_names[p.verdict[k]] || ""),
                              "data-stability": data.stability_names[st] || "" });
      r.addEventListener("mousemove", ev => {
        tip.textContent = tipText(data, p, k); tip.hidden = false;
        tip.style.left = (ev.clientX + 14) + "px"; tip.style.top = (ev.clientY + 14) + "px";
      });
      r.addEventListener("mouseleave", () => { tip.hidden = true; });
      s.append(r);
      data.marks.forEach((m, bit) => {
        if (!((p.marks[k] >> bit) & 1)) return;
        if (m === "unresolved") {
          s.append(svg("circle", { class: "mark mark-unresolved", cx: x(j) + cw / 2, cy: y(i) + ch / 2,
                                   r: Math.min(cw, ch) / 3, fill: "none", stroke: "#000", "stroke-width": 1,
                                   "pointer-events": "none" }));
        } else {
          s.append(svg("rect", { class: "mark mark-" + m, x: x(j), y: y(i), width: cw, height: ch,
                                 fill: `url(#hatch-${m})`, "pointer-events": "none" }));
        }
      });
    }
    const polyline = (pts, attrs) => {
      const shown = pts.filter(q => q[0] != null && q[1] != null);
      const pix = shown.map(q => [px(q[0]), py(q[1])]);
      if (pix.length < 2) return;
      s.append(svg("polyline", { points: pix.map(q => q[0].toFixed(2) + "," + q[1].toFixed(2)).join(" "),
                                 "data-points": shown.map(q => q.join(",")).join(" "), fill: "none",
                                 "pointer-events": "none", ...attrs }));
    };
    // the analytic existence region (dashed), clipped to the grid
    for (const line of p.existence) {
      const pts = line.filter(q => q[0] != null && inside([px(q[0]), py(q[1])]));
      polyline(pts, { class: "existence", stroke: "#000", "stroke-dasharray": "4,3" });
    }
    // the grid stability contour until the atlas is traced, then the traced boundaries (as `sweep plot`)
    for (const line of p.contour) polyline(line, { class: "contour", stroke: "#000", "stroke-width": 0.8 });
    if (p.boundaries) {
      for (const line of p.boundaries.lines) {
        const st = data.boundary_styles[line.kind + "/" + line.type] || { stroke: "#000", width: 1, dash: null };
        const attrs = { class: `boundary boundary-${line.kind} boundary-${line.type}`, stroke: st.stroke,
                        "stroke-width": st.width, "data-kind": line.kind, "data-type": line.type,
                        "data-curve": line.curve };
        if (st.dash) attrs["stroke-dasharray"] = st.dash.join(",");
        polyline(line.points, attrs);
      }
      for (const m of p.boundaries.markers) {
        for (const q of m.points) {
          const cx = px(q[0]), cy = py(q[1]);
          const attrs = { class: `codim2 codim2-${m.flag}`, fill: "#fff", stroke: "#000", "stroke-width": 0.9,
                          "data-omega": q[0], "data-c1": q[1], "pointer-events": "none" };
          s.append(m.marker === "circle" ? svg("circle", { cx, cy, r: 3.5, ...attrs })
                                         : svg("rect", { x: cx - 3.2, y: cy - 3.2, width: 6.4, height: 6.4, ...attrs }));
        }
      }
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
    return el("div", { class: "panel" }, el("h3", {}, p.label + ` (${p.points_drawn} of ${nx * ny} points)`), s);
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
  const wait = retryAfter(r);
  if (wait !== null) {  // refused (rate or stream cap): wait as asked, then the caller opens it again
    await r.body?.cancel();
    await waitOut(wait, "the campaign's event stream");
    return "refused";
  }
  if (!r.ok) throw new Error("events: " + r.status);
  const reader = r.body.pipeThrough(new TextDecoderStream()).getReader();
  let ended = false;
  const how = await sseBlocks(reader, ev => {
    if (view.cid !== cid) return true;
    if (ev.type === "end") { ended = true; return true; }
    if (ev.type === "error") return true;
    view.seq = Math.max(view.seq, ev.data.seq);
    addEvent(ev.data);
    api("GET", `/campaigns/${cid}`).then(c => { if (view.cid === cid) renderCampaign(c); }).catch(() => {});
    scheduleAtlas(cid);
    return false;
  });
  return ended ? "end" : how;
}

async function followCampaign(cid) {
  // the stream until the campaign ends; then a long poll for a resubmission, which starts the stream again
  while (view.cid === cid) {
    try {
      if (await streamEvents(cid) !== "end") { await sleep(200); continue; }  // closed by the server (its time limit)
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
  document.getElementById("c-trace").addEventListener("click", async () => {
    const msg = document.getElementById("c-action-msg");
    try {
      const b = await api("POST", `/campaigns/${view.cid}/boundaries`, {});
      msg.textContent = b.state === "tracing" ? "tracing the boundaries…" : "boundaries: " + b.state; msg.className = "";
    } catch (e) {
      msg.textContent = e.message; msg.className = "error";
    }
  });
  document.getElementById("c-priority-set").addEventListener("click", () =>
    action("PATCH", `/campaigns/${view.cid}`, { priority: Number(document.getElementById("c-priority").value) },
           "priority set"));
  window.addEventListener("hashchange", route);
  route();
});
