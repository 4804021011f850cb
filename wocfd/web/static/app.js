// wocfd's web page: plain JavaScript, no build step, no external resources.
// Every number comes from the HTTP API (/api/v1/..., docs/http.md); text goes in through
// textContent only, never as markup.
"use strict";

const API = "/api/v1";
const SVG = "http://www.w3.org/2000/svg";
let session = { actions: false, signed_in: false, csrf: null };
let status = null;
let stopPage = () => {};

function el(tag, attrs, ...children) {
  const node = tag.startsWith("svg:") ? document.createElementNS(SVG, tag.slice(4))
                                      : document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === null || v === undefined || v === false) continue;
    if (k.startsWith("on")) node.addEventListener(k.slice(2), v);
    else node.setAttribute(k, v === true ? "" : String(v));
  }
  for (const c of children.flat()) {
    if (c === null || c === undefined) continue;
    node.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
  return node;
}

const fmt = (v, d = 3) => (v === null || v === undefined) ? "–" : Number(v).toFixed(d);
const vec = (a, d) => a ? a.map(v => fmt(v, d)).join(", ") : "–";
const when = (t) => t ? t.replace("T", " ").replace(/\.\d+\+00:00$/, " UTC") : "–";

function say(text, kind) {
  const m = document.getElementById("message");
  m.textContent = text || "";
  m.className = kind || "";
}

async function getJSON(path) {
  const r = await fetch(API + path, { credentials: "same-origin" });
  const body = await r.json();
  if (!r.ok) throw new Error(body.error ? body.error.text : r.statusText);
  return body;
}

async function post(path, body) {
  const headers = { "Content-Type": "application/json" };
  if (session.csrf) headers["X-CSRF-Token"] = session.csrf;
  const r = await fetch(API + path, { method: "POST", headers, credentials: "same-origin",
                                      body: JSON.stringify(body || {}) });
  const doc = await r.json();
  if (!r.ok) {
    const e = doc.error || {};
    throw new Error((e.code ? `${e.code}: ` : "") + (e.text || r.statusText));
  }
  return doc;
}

// --- session -----------------------------------------------------------------------------
async function loadSession() {
  session = await getJSON("/session");
  document.getElementById("signin").hidden = !session.actions || session.signed_in;
  document.getElementById("signed-in").hidden = !session.signed_in;
  document.getElementById("read-only").hidden = session.actions;
  document.querySelectorAll("[data-action]").forEach(b => { b.disabled = !session.signed_in; });
  const hint = document.getElementById("signin-hint");
  if (hint) hint.hidden = session.signed_in;
}

document.getElementById("signin").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const input = document.getElementById("token");
  try {
    await post("/session", { token: input.value });
    input.value = "";
    say("signed in: actions enabled", "ok");
  } catch (e) { say(`sign-in refused: ${e.message}`, "error"); }
  await loadSession();
});

document.getElementById("signout").addEventListener("click", async () => {
  await fetch(API + "/session", { method: "DELETE", credentials: "same-origin" });
  say("signed out");
  await loadSession();
});

// --- live status (server-sent events) ------------------------------------------------------
const statusWatchers = new Set();
function watchStatus(fn) { statusWatchers.add(fn); if (status) fn(status); return () => statusWatchers.delete(fn); }
function startEvents() {
  const source = new EventSource(API + "/events");
  source.addEventListener("status", (ev) => {
    status = JSON.parse(ev.data);
    const badge = document.getElementById("cell-state");
    badge.textContent = status.state + (status.state === "BUSY" ? ` ${status.percent}%` : "");
    badge.className = `badge ${status.state}`;
    badge.id = "cell-state";
    statusWatchers.forEach(fn => fn(status));
  });
}

// --- live frames ----------------------------------------------------------------------------
// Fetches frames one after another (long poll), shows each in `img`, hands its numbers to `onMeta`.
function frameLoop(img, onMeta, onError) {
  let seq = 0, stopped = false, url = null;
  (async () => {
    while (!stopped) {
      try {
        const r = await fetch(`${API}/camera/frame?after=${seq}`, { credentials: "same-origin" });
        if (!r.ok) {
          const body = await r.json().catch(() => ({}));
          onError((body.error && body.error.text) || r.statusText);
          await new Promise(res => setTimeout(res, 1000));
          continue;
        }
        const meta = JSON.parse(r.headers.get("X-Wocfd-Frame") || "{}");
        const blob = await r.blob();
        if (stopped) break;
        if (meta.seq === seq) { await new Promise(res => setTimeout(res, 200)); continue; }
        seq = meta.seq;
        const next = URL.createObjectURL(blob);
        img.src = next;
        if (url) URL.revokeObjectURL(url);
        url = next;
        onMeta(meta);
      } catch (e) {
        onError(String(e));
        await new Promise(res => setTimeout(res, 1000));
      }
    }
  })();
  return () => { stopped = true; };
}

// --- pages ------------------------------------------------------------------------------------
// A <dl> whose rows keep their elements: set(id, text) changes only the text.
function factList(rows) {
  const dl = el("dl", { class: "facts" });
  const cells = {};
  for (const [id, label] of rows) {
    cells[id] = el("dd", { id }, "–");
    dl.append(el("dt", {}, label), cells[id]);
  }
  dl.set = (id, text) => { if (cells[id].textContent !== String(text)) cells[id].textContent = text; };
  return dl;
}

function cameraPage(main) {
  const img = el("img", { id: "live", class: "view", alt: "live camera view" });
  const facts = factList([["frame-state", "frame"], ["frame-source", "source"], ["frame-size", "image"],
    ["cusp", "cusp"], ["offset", "offset from centre"], ["focus", "focus (Laplacian variance)"],
    ["contrast", "contrast (2–98 %)"], ["fps", "frames per second"]]);
  facts.id = "camera-facts";
  const rate = { times: [] };
  main.append(el("h1", {}, "Camera"),
    el("div", { class: "grid" },
      el("div", { class: "card" }, img),
      el("div", { class: "card" }, facts,
        el("p", { class: "muted" }, "The live view only reads the camera: the robot never moves for it. " +
          "Blue cross: the image centre; red ring and green legs: the detected cusp."))));
  facts.set("frame-state", "waiting…");
  return frameLoop(img, (m) => {
    const now = performance.now();
    rate.times.push(now);
    rate.times = rate.times.filter(t => now - t < 3000);
    const fps = rate.times.length > 1 ? (rate.times.length - 1) / ((now - rate.times[0]) / 1000) : 0;
    const d = m.detection;
    const c = m.centre_px || [0, 0];
    facts.set("frame-state", `#${m.seq}`);
    facts.set("frame-source", m.source === "run" ? `the running calibration (${m.purpose})` : "live");
    facts.set("frame-size", `${m.width} × ${m.height} px`);
    facts.set("cusp", d ? `(${fmt(d.u, 2)}, ${fmt(d.v, 2)}) px, score ${fmt(d.score, 2)}` : `none: ${m.error || "not found"}`);
    facts.set("offset", d ? `(${fmt(d.u - c[0], 2)}, ${fmt(d.v - c[1], 2)}) px` : "–");
    facts.set("focus", fmt(m.focus, 1));
    facts.set("contrast", fmt(m.contrast, 0));
    facts.set("fps", fmt(fps, 1));
  }, (why) => facts.set("frame-state", why));
}

async function drawDiagram(svg) {
  const d = await getJSON("/machine");
  const W = 150, H = 44, GX = 40, GY = 56, TOP = 44;
  const width = d.columns * (W + GX), height = TOP + d.rows * (H + GY);
  svg.setAttribute("viewBox", `0 0 ${width} ${height}`);
  const pos = {};
  d.nodes.forEach(n => { pos[n.id] = { x: 10 + n.col * (W + GX), y: TOP + n.row * (H + GY) }; });
  svg.append(el("svg:defs", {}, el("svg:marker", { id: "arrow", viewBox: "0 0 10 10", refX: 10, refY: 5,
    markerWidth: 7, markerHeight: 7, orient: "auto-start-reverse" }, el("svg:path", { d: "M0,0 L10,5 L0,10 z", fill: "#68737d" }))));
  for (const e of d.edges) {
    const a = pos[e.from], b = pos[e.to];
    let x1 = a.x + W / 2, y1 = a.y + H / 2, x2 = b.x + W / 2, y2 = b.y + H / 2;
    if (a.y === b.y) { x1 = a.x + W; x2 = b.x; if (b.x < a.x) { x1 = a.x; x2 = b.x + W; } }
    else { y1 = a.y + H; y2 = b.y; }
    // a jump along the main row (a shortcut such as IDLE -> POINTS) arcs over the boxes between
    const curved = a.y === b.y && Math.abs(b.x - a.x) > W + GX;
    const ax = a.x + W / 2, bx = b.x + W / 2;
    const path = curved ? `M${ax},${a.y} C${ax},${a.y - TOP + 6} ${bx},${b.y - TOP + 6} ${bx},${b.y}`
                        : `M${x1},${y1} L${x2},${y2}`;
    svg.append(el("svg:path", { d: path, fill: "none", stroke: e.side ? "#c9ced3" : "#68737d",
      "stroke-width": e.side ? 1 : 1.6, "marker-end": "url(#arrow)" },
      el("svg:title", {}, `${e.from} → ${e.to} on ${e.event}`)));
  }
  for (const n of d.nodes) {
    const p = pos[n.id];
    svg.append(el("svg:g", { "data-state": n.id, class: "state" },
      el("svg:rect", { x: p.x, y: p.y, width: W, height: H, rx: 8, fill: "#fff", stroke: "#68737d", "stroke-width": n.final ? 2.5 : 1.2 }),
      el("svg:text", { x: p.x + W / 2, y: p.y + H / 2 + 4, "text-anchor": "middle", "font-size": 12 }, n.id)));
  }
}

function highlight(svg, state, cellState) {
  svg.querySelectorAll("g.state").forEach(g => {
    const on = g.getAttribute("data-state") === state;
    const colour = cellState === "BUSY" ? "#fdebd0" : (state === "FAILED" || state === "ABORTED") ? "#fbdada" : "#d8f0dd";
    g.querySelector("rect").setAttribute("fill", on ? colour : "#fff");
    g.querySelector("rect").setAttribute("stroke-width", on ? 3 : 1.2);
    if (on) g.setAttribute("data-current", ""); else g.removeAttribute("data-current");
  });
}

function actionsCard(wobjs) {
  const select = el("select", { id: "wobj-select", "aria-label": "work object" },
    wobjs.map(w => el("option", { value: w.id }, `${w.id}: ${w.name}`)));
  const act = (label, id, fn) => el("button", { type: "button", id, "data-action": "", disabled: !session.signed_in,
    onclick: async () => {
      try { const r = await fn(select.value); say(`${label}: started (run ${r.run_id || "-"})`, "ok"); }
      catch (e) { say(`${label} refused: ${e.message}`, "error"); }
    } }, label);
  return el("div", { class: "card actions" }, el("h2", {}, "Actions"),
    session.actions ? null : el("p", { class: "muted" }, "Read-only: the daemon has no web token configured."),
    session.actions ? el("p", { class: "muted", id: "signin-hint", hidden: session.signed_in }, "Sign in with the token (top right) to start runs.") : null,
    el("label", {}, "work object ", select), el("br"),
    act("CAL", "btn-cal", (w) => post(`/work-objects/${w}/calibrate`, { full: false })),
    act("CAL FULL", "btn-cal-full", (w) => post(`/work-objects/${w}/calibrate`, { full: true })),
    act("VERIFY", "btn-verify", (w) => post(`/work-objects/${w}/verify`, {})),
    act("ABORT", "btn-abort", () => post("/abort", {}).then(r => ({ run_id: r.aborted ? "aborting" : "nothing running" }))));
}

async function statusPage(main) {
  const svg = el("svg:svg", { id: "diagram", width: "100%", role: "img", "aria-label": "calibration state machine" });
  const bar = el("div", {});
  const facts = factList([["percent", "progress"], ["step", "step"], ["code", "error code"],
    ["robot", "robot"], ["camera", "camera"], ["status-line", "command port"], ["run-id", "run"]]);
  const img = el("img", { id: "step-image", class: "view", alt: "the image the running step took last" });
  const wobjs = (await getJSON("/work-objects")).work_objects;
  main.append(el("h1", {}, "Status"),
    el("div", { class: "card" }, svg),
    el("div", { class: "grid" },
      el("div", { class: "card" }, el("h2", {}, "The image the running step took"), img),
      el("div", {}, el("div", { class: "card" }, el("div", { class: "big", id: "state" }, "…"),
        el("div", { class: "bar", id: "progress" }, bar), facts), actionsCard(wobjs))));
  await drawDiagram(svg);
  let frames = null;
  const unwatch = watchStatus((s) => {
    document.getElementById("state").textContent = s.state + (s.verb ? ` ${s.verb} ${s.work_object}` : "");
    bar.style.width = `${s.state === "BUSY" ? s.percent : (s.state === "DONE" ? 100 : 0)}%`;
    facts.set("percent", `${s.percent} %`);
    facts.set("step", s.step || "–");
    facts.set("code", s.code || "–");
    facts.set("robot", s.devices.robot.ready ? "ready" : s.devices.robot.error);
    facts.set("camera", s.devices.camera.ready ? "ready" : s.devices.camera.error);
    facts.set("status-line", s.status_line);
    facts.set("run-id", s.run_id || "–");
    highlight(svg, s.machine_state, s.state);
    if (s.state === "BUSY" && !frames) frames = frameLoop(img, () => {}, () => {});
    if (s.state !== "BUSY" && frames) { frames(); frames = null; }
  });
  return () => { unwatch(); if (frames) frames(); };
}

function driftPlot(points) {
  const W = 720, H = 260, L = 56, R = 14, T = 24, B = 40;
  const svg = el("svg:svg", { id: "drift-plot", viewBox: `0 0 ${W} ${H}`, width: "100%", role: "img", "aria-label": "drift over time" });
  svg.append(el("svg:rect", { x: 0, y: 0, width: W, height: H, fill: "#fff" }));
  if (!points.length) {
    svg.append(el("svg:text", { x: W / 2, y: H / 2, "text-anchor": "middle", fill: "#68737d" }, "no drift yet: it needs a second CAL or a VERIFY"));
    return svg;
  }
  const ts = points.map(p => Date.parse(p.time_utc));
  const t0 = Math.min(...ts), t1 = Math.max(...ts) + 1;
  const ymax = Math.max(0.05, ...points.map(p => p.drift_mm)) * 1.15;
  const X = t => L + (W - L - R) * (t - t0) / (t1 - t0 || 1), Y = v => H - B - (H - T - B) * v / ymax;
  svg.append(el("svg:line", { x1: L, y1: H - B, x2: W - R, y2: H - B, stroke: "#68737d" }),
             el("svg:line", { x1: L, y1: T, x2: L, y2: H - B, stroke: "#68737d" }));
  for (let i = 0; i <= 4; i++) {
    const v = ymax * i / 4;
    svg.append(el("svg:text", { x: L - 6, y: Y(v) + 4, "text-anchor": "end", "font-size": 11 }, v.toFixed(3)),
               el("svg:line", { x1: L, y1: Y(v), x2: W - R, y2: Y(v), stroke: "#eef0f2" }));
  }
  svg.append(el("svg:text", { x: L - 6, y: 12, "font-size": 11, fill: "#68737d", "text-anchor": "end" }, "drift, mm"),
             el("svg:text", { x: L, y: H - 12, "font-size": 11, fill: "#68737d" }, new Date(t0).toISOString().slice(0, 19).replace("T", " ")),
             el("svg:text", { x: W - R, y: H - 12, "font-size": 11, fill: "#68737d", "text-anchor": "end" }, new Date(t1).toISOString().slice(0, 19).replace("T", " ")));
  points.forEach((p, i) => {
    const cx = X(ts[i]), cy = Y(p.drift_mm);
    const mark = p.kind === "VERIFY"
      ? el("svg:rect", { x: cx - 5, y: cy - 5, width: 10, height: 10, fill: p.passed ? "#1a7f37" : "#c62828", class: "point" })
      : el("svg:circle", { cx, cy, r: 5, fill: "#0b63c5", class: "point" });
    mark.append(el("svg:title", {}, `${p.kind} ${when(p.time_utc)}: ${fmt(p.drift_mm)} mm, ${fmt(p.drift_deg, 4)} deg`));
    svg.append(mark);
  });
  svg.append(el("svg:circle", { cx: W - 190, cy: T + 6, r: 5, fill: "#0b63c5" }),
             el("svg:text", { x: W - 180, y: T + 10, "font-size": 11 }, "CAL vs previous CAL"),
             el("svg:rect", { x: W - 195, y: T + 18, width: 10, height: 10, fill: "#1a7f37" }),
             el("svg:text", { x: W - 180, y: T + 28, "font-size": 11 }, "VERIFY (red: failed)"));
  return svg;
}

function frameFacts(cur) {
  return el("dl", { class: "facts" },
    el("dt", {}, "position"), el("dd", { class: "xyz" }, `${vec(cur.xyz_mm, 3)} mm`),
    el("dt", {}, "roll, pitch, yaw"), el("dd", {}, `${vec(cur.rpy_deg, 4)} deg`),
    el("dt", {}, "UR pose"), el("dd", {}, cur.ur_pose_text),
    el("dt", {}, "uncertainty (95 %)"), el("dd", {}, `${fmt(cur.uncertainty_mm)} mm, ${fmt(cur.uncertainty_deg, 4)} deg`),
    el("dt", {}, "residual"), el("dd", {}, `${fmt(cur.residual_mm)} mm`),
    el("dt", {}, "measured"), el("dd", {}, when(cur.time_utc), " by run ", el("a", { href: `/runs/${cur.run_id}` }, cur.run_id)),
    el("dt", {}, "how"), el("dd", {}, cur.camera_calibration_reused ? "points only, cached camera calibration" : "full: camera, virtual TCP, second view and points"),
    el("dt", {}, "robot time"), el("dd", {}, `${fmt(cur.stats && cur.stats.robot_time_s, 1)} s, ${cur.stats && cur.stats.moves} moves, ${cur.stats && cur.stats.images} images`));
}

async function workObjectsPage(main, id) {
  if (id === undefined) {
    const list = (await getJSON("/work-objects")).work_objects;
    main.append(el("h1", {}, "Work objects"), el("table", { id: "wobj-table" },
      el("tr", {}, ["id", "name", "x, y, z (mm)", "roll, pitch, yaw (deg)", "uncertainty (mm)", "measured"].map(h => el("th", {}, h))),
      list.map(w => el("tr", {}, el("td", {}, el("a", { href: `/work-objects/${w.id}` }, w.id)), el("td", {}, w.name),
        el("td", { class: "num" }, w.current ? vec(w.current.xyz_mm, 3) : (w.error || "not calibrated")),
        el("td", { class: "num" }, w.current ? vec(w.current.rpy_deg, 4) : "–"),
        el("td", { class: "num" }, w.current ? fmt(w.current.uncertainty_mm) : "–"),
        el("td", {}, w.current ? when(w.current.time_utc) : "–")))));
    return;
  }
  const w = await getJSON(`/work-objects/${encodeURIComponent(id)}`);
  main.append(el("h1", {}, `Work object ${w.id}: ${w.name}`),
    el("div", { class: "grid" },
      el("div", { class: "card" }, el("h2", {}, "Drift over time"), driftPlot(w.drift)),
      el("div", { class: "card", id: "current-frame" }, el("h2", {}, "Current frame"),
        w.current ? frameFacts(w.current) : el("p", { class: "muted" }, "not calibrated yet"))),
    el("h2", {}, "History"),
    el("table", { id: "history" }, el("tr", {}, ["measured", "how", "x, y, z (mm)", "roll, pitch, yaw (deg)", "uncertainty (mm)", "residual (mm)", "run"].map(h => el("th", {}, h))),
      w.history.map(h => el("tr", {}, el("td", {}, when(h.time_utc)),
        el("td", {}, h.camera_calibration_reused ? "points only" : "full"), el("td", { class: "num" }, vec(h.xyz_mm, 3)),
        el("td", { class: "num" }, vec(h.rpy_deg, 4)), el("td", { class: "num" }, fmt(h.uncertainty_mm)),
        el("td", { class: "num" }, fmt(h.residual_mm)),
        el("td", {}, el("a", { href: `/runs/${h.run_id}` }, h.run_id))))));
}

async function runsPage(main, id) {
  if (id === undefined) {
    const runs = (await getJSON("/runs")).runs;
    main.append(el("h1", {}, "Runs"), el("table", { id: "runs-table" },
      el("tr", {}, ["started", "run", "verb", "work object", "outcome", "from", "time (s)", "images"].map(h => el("th", {}, h))),
      runs.map(r => el("tr", {}, el("td", {}, when(r.started_utc)), el("td", {}, el("a", { href: `/runs/${r.run_id}` }, r.run_id)),
        el("td", {}, r.verb + (r.full ? " FULL" : "")), el("td", {}, r.work_object),
        el("td", {}, el("span", { class: `badge ${r.outcome}` }, r.outcome + (r.code ? ` ${r.code}` : ""))),
        el("td", {}, r.origin), el("td", { class: "num" }, fmt(r.wall_s, 1)), el("td", { class: "num" }, r.images)))));
    return;
  }
  const r = await getJSON(`/runs/${encodeURIComponent(id)}`);
  main.append(el("h1", {}, `Run ${r.run_id}`),
    el("dl", { class: "facts card" },
      el("dt", {}, "what"), el("dd", {}, `${r.verb}${r.full ? " FULL" : ""} of work object ${r.work_object} (${r.work_object_name})`),
      el("dt", {}, "outcome"), el("dd", {}, el("span", { class: `badge ${r.outcome}`, id: "run-outcome" }, r.outcome), r.code ? ` code ${r.code}` : "", r.message ? ` – ${r.message}` : ""),
      el("dt", {}, "from"), el("dd", {}, r.origin || "–"),
      el("dt", {}, "started, finished"), el("dd", {}, `${when(r.started_utc)}, ${when(r.finished_utc)}`),
      el("dt", {}, "times"), el("dd", {}, `${fmt(r.timings.wall_s, 1)} s wall, ${fmt(r.stats.robot_time_s, 1)} s robot, ${fmt(r.stats.vision_time_s, 2)} s vision`),
      r.frame ? [el("dt", {}, "frame"), el("dd", {}, `${vec(r.frame.xyz_mm, 3)} mm, ${vec(r.frame.rpy_deg, 4)} deg`)] : null,
      r.verify ? [el("dt", {}, "drift"), el("dd", {}, `${fmt(r.verify.drift_mm)} mm, ${fmt(r.verify.drift_deg, 4)} deg: ${r.verify.passed ? "PASS" : "FAIL"}`)] : null),
    el("h2", {}, "Transitions"),
    el("table", {}, el("tr", {}, ["t (s)", "from", "to", "reason"].map(h => el("th", {}, h))),
      r.transitions.map(t => el("tr", {}, el("td", { class: "num" }, fmt(t.t_s, 2)), el("td", {}, t.from), el("td", {}, t.to), el("td", {}, t.reason)))),
    el("h2", {}, `Images (${r.images.length}): as taken and annotated`),
    el("div", { id: "run-images" }, r.images.map(i => el("div", { class: "pair run-image" },
      el("figure", {}, i.raw_url ? el("img", { src: i.raw_url, alt: `image ${i.n} as taken`, loading: "lazy", class: "raw" }) : el("p", { class: "muted" }, "raw image not kept"),
        el("figcaption", {}, `${i.n}. ${i.purpose}: as taken`)),
      el("figure", {}, i.annotated_url ? el("img", { src: i.annotated_url, alt: `image ${i.n} annotated`, loading: "lazy", class: "annotated" }) : null,
        el("figcaption", {}, i.detection && i.detection.u !== undefined ? `cusp (${fmt(i.detection.u, 2)}, ${fmt(i.detection.v, 2)}) px` : "no cusp"))))),
    el("h2", {}, `Moves (${r.moves.length})`),
    el("table", {}, el("tr", {}, ["t (s)", "commanded x, y, z (mm)", "reached x, y, z (mm)", "duration (s)"].map(h => el("th", {}, h))),
      r.moves.map(m => el("tr", {}, el("td", { class: "num" }, fmt(m.t_s, 2)), el("td", { class: "num" }, vec(m.commanded, 3)),
        el("td", { class: "num" }, vec(m.reached, 3)), el("td", { class: "num" }, fmt(m.duration_s, 2))))));
}

// --- routing ------------------------------------------------------------------------------------
async function route() {
  const main = document.getElementById("main");
  const parts = location.pathname.split("/").filter(Boolean);
  const page = parts[0] || "status";
  document.querySelectorAll("nav a").forEach(a => a.classList.toggle("current", a.dataset.page === page));
  main.replaceChildren();
  document.title = `wocfd – ${page}`;
  try {
    if (page === "camera") stopPage = cameraPage(main);
    else if (page === "status") stopPage = await statusPage(main);
    else if (page === "work-objects") await workObjectsPage(main, parts[1]);
    else if (page === "runs") await runsPage(main, parts[1]);
    else main.append(el("p", {}, "no such page"));
    main.setAttribute("data-ready", "");
  } catch (e) {
    main.append(el("p", { class: "error" }, String(e.message || e)));
  }
}

(async () => {
  await loadSession().catch(e => say(String(e), "error"));
  startEvents();
  await route();
})();
