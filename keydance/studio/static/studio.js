// keydance studio: the page. Hand-written canvas drawing (as keydance's own viewer), no library.
"use strict";
(function () {
  const $ = (id) => document.getElementById(id);
  const PART_COLOURS = ["#e2b04a", "#5aa7e2", "#e2725c", "#52c28f", "#b380e2"];
  const PART_RADIUS = [6.5, 4.2, 4.2, 5.5, 5.5];  // cm
  const CURVE_SAMPLES = 24, CURVE_MAX = 3;
  const STORE = "keydance-studio-project";
  const S = {
    info: null, ck: null, clips: [], clipData: {}, clip: null, clipFrame: 0,
    project: null, sel: { key: null, seg: null }, dance: null, frame: 0, playing: false,
    yaw: -0.6, pitch: 0.35, zoom: 1.0, seq: 0, client: Math.random().toString(36).slice(2, 12),
    draws: 0, busy: false, lastError: "",
  };

  // ------------------------------------------------------------------ API
  async function api(method, url, body, raw) {
    const opt = { method, headers: {} };
    if (body !== undefined) {
      opt.headers["Content-Type"] = "application/json";
      opt.body = raw ? body : JSON.stringify(body);
    }
    let res;
    try { res = await fetch(url, opt); } catch (e) { return { ok: false, status: 0, json: { error: "the studio server is not answering" } }; }
    let json = null;
    try { json = await res.json(); } catch (e) { json = { error: "answer was not JSON (" + res.status + ")" }; }
    return { ok: res.ok, status: res.status, json };
  }
  function setStatus(text, state, fraction) {
    $("status-text").textContent = text;
    if (state) document.body.dataset.state = state;
    $("progress-bar").style.width = (100 * (fraction === undefined ? (state === "busy" ? 0.1 : 1) : fraction)) + "%";
  }
  function sleep(ms) { return new Promise((r) => setTimeout(r, ms)); }

  // ------------------------------------------------------------------ project
  function newProject() {
    return { format: "keydance-studio", version: 1, checkpoint: S.info.default_checkpoint, keys: [],
             variants: 1, pick: 0, seed: 0, follow: true };
  }
  function defaultSegment() { return { path: "auto", points: [], speeds: {}, curve: null }; }
  function keys() { return S.project.keys; }
  function saveLocal() { try { localStorage.setItem(STORE, JSON.stringify(S.project)); } catch (e) { /* full or off */ } }
  function edited(regenerate = true) {
    saveLocal();
    refreshPanels();
    if (regenerate) scheduleGenerate();
    draw();
  }
  function round2(a) { return a.map((v) => Math.round(v * 100) / 100); }
  function clipPose(data, frame) {
    const J = S.ck.skeleton.joints.length, p = data.positions[frame], out = [];
    for (let j = 0; j < J; j++) out.push(round2([p[3 * j], p[3 * j + 1], p[3 * j + 2]]));
    return out;
  }
  function makeKey(time) {
    const data = S.clipData[S.clip];
    const f = S.clipFrame;
    return { clip: S.clip, frame: f, time, mirror: false, pose: clipPose(data, f),
             before: f > 0 ? clipPose(data, f - 1) : null, segment: defaultSegment() };
  }
  function addKey() {
    if (!S.clip || !S.clipData[S.clip]) return;
    const ks = keys();
    let time = 0;
    if (ks.length) {
      const last = ks[ks.length - 1];
      let gap = 50;
      if (last.clip === S.clip && S.clipFrame > last.frame && !last.mirror) gap = S.clipFrame - last.frame;
      time = last.time + Math.max(S.info.limits.min_length, Math.min(S.info.limits.max_length, gap));
    }
    ks.push(makeKey(time));
    S.sel = { key: ks.length - 1, seg: ks.length >= 2 ? ks.length - 2 : null };
    edited();
  }
  function insertKey() {
    if (!S.clip || !S.clipData[S.clip]) return;
    const ks = keys(), t = S.frame, m = S.info.limits.min_length;
    for (let i = 0; i + 1 < ks.length; i++) {
      if (t - ks[i].time >= m && ks[i + 1].time - t >= m) {
        const k = makeKey(t);
        k.segment = JSON.parse(JSON.stringify(ks[i].segment));
        if (k.segment.path === "drawn") { k.segment.path = "auto"; k.segment.points = []; ks[i].segment.path = "auto"; ks[i].segment.points = []; }
        ks.splice(i + 1, 0, k);
        S.sel = { key: i + 1, seg: i + 1 };
        edited();
        return;
      }
    }
    if (!ks.length || t > ks[ks.length - 1].time) addKey();
    else setStatus("no room for a key at frame " + t + " (segments are at least " + m + " frames)", "ready");
  }
  function deleteKey(i) {
    const ks = keys();
    ks.splice(i, 1);
    if (ks.length && ks[0].time !== 0) { const t0 = ks[0].time; ks.forEach((k) => { k.time -= t0; }); }
    S.sel = { key: null, seg: ks.length >= 2 ? Math.min(Math.max(i - 1, 0), ks.length - 2) : null };
    edited();
  }
  function setKeyTime(i, t) {
    const ks = keys(), L = S.info.limits;
    if (i === 0) return false;
    const lo = ks[i - 1].time + L.min_length, hiPrev = ks[i - 1].time + L.max_length;
    let hi = hiPrev;
    if (i + 1 < ks.length) hi = Math.min(hi, ks[i + 1].time - L.min_length);
    let t2 = Math.max(lo, Math.min(hi, Math.round(t)));
    if (i + 1 < ks.length && ks[i + 1].time - t2 > L.max_length) t2 = ks[i + 1].time - L.max_length;
    if (t2 === ks[i].time) return false;
    ks[i].time = t2;
    return true;
  }

  // ------------------------------------------------------------------ generation
  let genTimer = null;
  function scheduleGenerate() { clearTimeout(genTimer); genTimer = setTimeout(generate, 40); }
  async function generate() {
    const seq = ++S.seq;
    if (keys().length < 2) {
      S.dance = null; setStatus(keys().length ? "add one more key" : "pick a clip frame and add keys", "ready");
      draw(); return;
    }
    setStatus("generating", "busy", 0.05);
    let r = await api("POST", "/api/generate?wait=2", { project: S.project, client: S.client });
    while (r.ok && r.json.state !== "done" && r.json.state !== "error") {
      if (seq !== S.seq) return;
      const j = r.json;
      setStatus("generating segment " + Math.min(j.done + 1, j.total) + " of " + j.total +
                (j.reused ? " (" + j.reused + " reused)" : ""), "busy", j.total ? j.done / j.total : 0.1);
      await sleep(120);
      r = await api("GET", "/api/jobs/" + j.job);
    }
    if (seq !== S.seq) return;
    if (!r.ok || r.json.state === "error") {
      S.lastError = r.json.error || "failed";
      setStatus(S.lastError, "error");
      return;
    }
    setDance(r.json.dance);
    const d = r.json.dance;
    setStatus(d.frames + " frames: " + d.generated + " segment(s) generated, " + d.reused + " reused, " +
              Math.round(d.ms) + " ms", "ready");
  }
  function setDance(d) {
    const J = S.ck.skeleton.joints.length;
    d.cands = d.candidates.map((c) => { const a = new Float32Array(c.length * J * 3); c.forEach((f, t) => a.set(f, t * J * 3)); return a; });
    delete d.candidates;
    let h = 0;
    const a = d.cands[d.pick];
    for (let i = 0; i < a.length; i += 7) h = (h * 31 + Math.round(a[i] * 10)) | 0;
    d.hash = (h >>> 0).toString(16) + "-" + d.frames;
    S.dance = d;
    S.frame = Math.min(S.frame, d.frames - 1);
    document.body.dataset.dance = d.hash;
    $("scrub").max = String(d.frames - 1);
    $("warnings").textContent = d.warnings.join(" \u00b7 ");
    refreshVariantBar();
    draw();
  }

  // ------------------------------------------------------------------ camera and drawing
  function camera(canvas, centre, span, yaw, pitch, zoom) {
    const W = canvas.width, H = canvas.height, dist = span * 2.2;
    return { W, H, dist, f0: Math.min(W, H) * 0.5 / span * zoom, cx: centre[0], cy: centre[1], cz: centre[2],
             c: Math.cos(yaw), s: Math.sin(yaw), cp: Math.cos(pitch), sp: Math.sin(pitch) };
  }
  function project(cam, x, y, z) {
    x -= cam.cx; y -= cam.cy; z -= cam.cz;
    const x1 = cam.c * x + cam.s * z, z1 = -cam.s * x + cam.c * z;
    const y2 = cam.cp * y - cam.sp * z1, z2 = cam.sp * y + cam.cp * z1;
    const k = cam.f0 * cam.dist / Math.max(cam.dist - z2, 1e-3);
    return [cam.W / 2 + x1 * k, cam.H / 2 - y2 * k, -z2, k];
  }
  function unprojectFloor(cam, sx, sy, floorY) {
    // the ray through screen point (sx, sy), met with the plane y = floorY
    const u = (sx - cam.W / 2) / cam.f0, v = -(sy - cam.H / 2) / cam.f0, d = cam.dist;
    const yr = floorY - cam.cy, den = cam.cp * v - cam.sp * d;
    if (Math.abs(den) < 1e-9) return null;
    const s = (yr - cam.sp * d) / den;
    if (s <= 0) return null;
    const x1 = u * s, y2 = v * s, z2 = d * (1 - s);
    const z1 = -cam.sp * y2 + cam.cp * z2;
    return [cam.c * x1 - cam.s * z1 + cam.cx, cam.s * x1 + cam.c * z1 + cam.cz];
  }
  function shade(hex, f) {
    const n = parseInt(hex.slice(1), 16);
    const ch = [(n >> 16) & 255, (n >> 8) & 255, n & 255].map((c) => Math.max(0, Math.min(255, Math.round(f >= 0 ? c + (255 - c) * f : c * (1 + f)))));
    return "rgb(" + ch.join(",") + ")";
  }
  // The body as capsules (bones, torso, hips, shoulders) and a head sphere, depth-sorted.
  function bodyPrims(pos, base, dx) {
    const sk = S.ck.skeleton, J = sk.joints.length;
    const P = (j) => [pos[base + 3 * j] + dx, pos[base + 3 * j + 1], pos[base + 3 * j + 2]];
    const mid = (a, b) => [(a[0] + b[0]) / 2, (a[1] + b[1]) / 2, (a[2] + b[2]) / 2];
    const prims = [];
    const head = sk.head;
    for (let j = 0; j < J; j++) {
      const p = sk.parents[j];
      if (p < 0) continue;
      if (head.includes(j) && head.includes(p)) continue;
      const part = Math.max(0, sk.part_of[j]);
      prims.push({ a: P(p), b: P(j), r: PART_RADIUS[part] * (head.includes(j) ? 0.8 : 1), col: PART_COLOURS[part] });
    }
    const [lh, rh] = sk.hips, [ls, rs] = sk.shoulders;
    const hipC = mid(P(lh), P(rh)), shC = mid(P(ls), P(rs));
    prims.push({ a: hipC, b: shC, r: 11, col: PART_COLOURS[0] });
    prims.push({ a: P(lh), b: P(rh), r: 7, col: PART_COLOURS[0] });
    prims.push({ a: P(ls), b: P(rs), r: 6, col: PART_COLOURS[0] });
    if (head.length) {
      const c = [0, 0, 0];
      head.forEach((j) => { const q = P(j); c[0] += q[0] / head.length; c[1] += q[1] / head.length; c[2] += q[2] / head.length; });
      prims.push({ a: c, b: c, r: 10.5, col: PART_COLOURS[0], sphere: true });
    }
    return prims;
  }
  function drawPrims(ctx, cam, prims, alpha, outline) {
    const list = prims.map((q) => {
      const A = project(cam, q.a[0], q.a[1], q.a[2]), B = project(cam, q.b[0], q.b[1], q.b[2]);
      return { q, A, B, depth: (A[2] + B[2]) / 2 };
    }).sort((m, n) => m.depth - n.depth);
    ctx.globalAlpha = alpha;
    ctx.lineCap = "round";
    for (const { q, A, B } of list) {
      const w = Math.max(2, 2 * q.r * (A[3] + B[3]) / 2);
      if (q.sphere) {
        const g = ctx.createRadialGradient(A[0] - w * 0.15, A[1] - w * 0.15, w * 0.05, A[0], A[1], w / 2);
        g.addColorStop(0, shade(q.col, 0.45)); g.addColorStop(1, shade(q.col, -0.35));
        ctx.fillStyle = g; ctx.beginPath(); ctx.arc(A[0], A[1], w / 2, 0, 2 * Math.PI); ctx.fill();
        if (outline) { ctx.strokeStyle = outline; ctx.lineWidth = 2; ctx.stroke(); }
        continue;
      }
      ctx.strokeStyle = outline || shade(q.col, -0.45); ctx.lineWidth = w + (outline ? 1.5 : 2);
      ctx.beginPath(); ctx.moveTo(A[0], A[1]); ctx.lineTo(B[0], B[1]); ctx.stroke();
      ctx.strokeStyle = shade(q.col, -0.1); ctx.lineWidth = w;
      ctx.beginPath(); ctx.moveTo(A[0], A[1]); ctx.lineTo(B[0], B[1]); ctx.stroke();
      ctx.strokeStyle = shade(q.col, 0.35); ctx.lineWidth = w * 0.35;
      const o = -w * 0.18;
      ctx.beginPath(); ctx.moveTo(A[0] + o, A[1] + o); ctx.lineTo(B[0] + o, B[1] + o); ctx.stroke();
    }
    ctx.globalAlpha = 1;
  }
  function drawShadow(ctx, cam, prims, floorY) {
    ctx.globalAlpha = 0.28; ctx.strokeStyle = "#000"; ctx.fillStyle = "#000"; ctx.lineCap = "round";
    for (const q of prims) {
      const A = project(cam, q.a[0], floorY, q.a[2]), B = project(cam, q.b[0], floorY, q.b[2]);
      ctx.lineWidth = Math.max(2, 2 * q.r * A[3]);
      ctx.beginPath(); ctx.moveTo(A[0], A[1]); ctx.lineTo(B[0] + 0.01, B[1]); ctx.stroke();
    }
    ctx.globalAlpha = 1;
  }
  function drawGrid(ctx, cam, centre, half, floorY) {
    ctx.strokeStyle = "#343a42"; ctx.lineWidth = 1; ctx.setLineDash([]);
    const step = 50, g = Math.ceil(half / step) * step;
    const x0 = Math.round(centre[0] / step) * step, z0 = Math.round(centre[2] / step) * step;
    for (let v = -g; v <= g; v += step) {
      let a = project(cam, x0 + v, floorY, z0 - g), b = project(cam, x0 + v, floorY, z0 + g);
      ctx.beginPath(); ctx.moveTo(a[0], a[1]); ctx.lineTo(b[0], b[1]); ctx.stroke();
      a = project(cam, x0 - g, floorY, z0 + v); b = project(cam, x0 + g, floorY, z0 + v);
      ctx.beginPath(); ctx.moveTo(a[0], a[1]); ctx.lineTo(b[0], b[1]); ctx.stroke();
    }
  }
  function polyline(ctx, cam, pts, floorY, colour, width, dash) {
    ctx.strokeStyle = colour; ctx.lineWidth = width; ctx.setLineDash(dash || []);
    ctx.beginPath();
    pts.forEach((p, i) => { const q = project(cam, p[0], floorY, p[1]); if (i) ctx.lineTo(q[0], q[1]); else ctx.moveTo(q[0], q[1]); });
    ctx.stroke(); ctx.setLineDash([]);
  }
  function spacing() { return 170; }
  function offsets(K) { const out = []; for (let k = 0; k < K; k++) out.push((k - (K - 1) / 2) * spacing()); return out; }

  let viewCam = null, viewFloor = 0;
  function sceneBounds() {
    const J = S.ck ? S.ck.skeleton.joints.length : 0;
    let lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
    const add = (x, y, z) => { if (x < lo[0]) lo[0] = x; if (x > hi[0]) hi[0] = x; if (y < lo[1]) lo[1] = y; if (y > hi[1]) hi[1] = y; if (z < lo[2]) lo[2] = z; if (z > hi[2]) hi[2] = z; };
    if (S.dance) {
      const offs = offsets(S.dance.cands.length);
      S.dance.cands.forEach((a, k) => { for (let i = 0; i < a.length; i += 3 * 3) add(a[i] + offs[k], a[i + 1], a[i + 2]); });
    } else if (S.project) {
      for (const k of keys()) if (k.pose) k.pose.forEach((p) => add(p[0], p[1], p[2]));
    }
    if (!isFinite(lo[0])) { lo = [-100, 0, -100]; hi = [100, 180, 100]; }
    return { lo, hi, J };
  }
  function draw() {
    S.draws++;
    const canvas = $("view"), ctx = canvas.getContext("2d");
    const w = canvas.clientWidth, h = canvas.clientHeight;
    if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
    ctx.fillStyle = "#1d2126"; ctx.fillRect(0, 0, canvas.width, canvas.height);
    if (!S.ck) return;
    const { lo, hi } = sceneBounds();
    const floorY = lo[1];
    const centre = [(lo[0] + hi[0]) / 2, floorY + (hi[1] - floorY) / 2, (lo[2] + hi[2]) / 2];
    const span = Math.max(hi[0] - lo[0], hi[2] - lo[2], hi[1] - lo[1], 160);
    const cam = camera(canvas, centre, span, S.yaw, S.pitch, S.zoom);
    viewCam = cam; viewFloor = floorY;
    drawGrid(ctx, cam, centre, span * 0.8, floorY);
    const J = S.ck.skeleton.joints.length, r = S.ck.skeleton.root;
    const d = S.dance;
    if (d) {
      const offs = offsets(d.cands.length);
      const K = d.cands.length;
      // the target path (blue, dashed) and the dancer's root path so far (yellow), per candidate
      if (K === 1) polyline(ctx, cam, d.trajectory.map((p) => [p[0], p[2]]), floorY, "#5b8fd6", 1.5, [6, 5]);
      for (let k = 0; k < K; k++) {
        const a = d.cands[k], pts = [];
        for (let t = 0; t <= S.frame; t++) pts.push([a[t * J * 3 + 3 * r] + offs[k], a[t * J * 3 + 3 * r + 2]]);
        polyline(ctx, cam, pts, floorY, "#f5c518", 1.2);
      }
      // the keys: ghost poses (red) and their roots on the floor
      const a = d.cands[d.pick];
      for (const kf of d.key_frames) {
        if (kf === S.frame || K > 1) continue;
        drawPrims(ctx, cam, bodyPrims(a, kf * J * 3, 0).map((q) => ({ ...q, col: "#e0302a" })), 0.16);
      }
      for (let k = 0; k < K; k++) drawShadow(ctx, cam, bodyPrims(d.cands[k], S.frame * J * 3, offs[k]), floorY);
      for (let k = 0; k < K; k++) {
        const isKey = d.key_frames.includes(S.frame);
        drawPrims(ctx, cam, bodyPrims(d.cands[k], S.frame * J * 3, offs[k]),
                  K > 1 && k !== d.pick ? 0.5 : 1, isKey ? "#e0302a" : null);
        if (K > 1) {
          const top = project(cam, d.cands[k][S.frame * J * 3 + 3 * r] + offs[k], hi[1] + 15, d.cands[k][S.frame * J * 3 + 3 * r + 2]);
          ctx.fillStyle = k === d.pick ? "#f5c518" : "#8a939d"; ctx.font = "bold 13px system-ui"; ctx.textAlign = "center";
          ctx.fillText("variant " + (k + 1) + (k === d.pick ? " (picked)" : ""), top[0], top[1]);
          ctx.textAlign = "left";
        }
      }
    } else {
      for (const k of keys()) if (k.pose) {
        const flat = [].concat(...k.pose);
        drawPrims(ctx, cam, bodyPrims(flat, 0, 0).map((q) => ({ ...q, col: "#e0302a" })), 0.35);
      }
    }
    for (const k of keys()) if (k.pose) {
      const q = project(cam, k.pose[r][0], floorY, k.pose[r][2]);
      ctx.fillStyle = "#e0302a"; ctx.beginPath(); ctx.arc(q[0], q[1], 4, 0, 2 * Math.PI); ctx.fill();
    }
    drawHandles(ctx, cam, floorY);
    drawTimeline();
    drawSpeedPlot();
    const T = d ? d.frames : 0;
    $("frame-label").textContent = d ? "frame " + S.frame + " / " + (T - 1) + (d.key_frames.includes(S.frame) ? "  key" : "") : "no dance yet";
    $("scrub").value = String(S.frame);
    document.body.dataset.drawn = String(S.draws);
    document.body.dataset.frame = String(S.frame);
  }
  function segPolyline(i) {
    const ks = keys(), r = S.ck.skeleton.root;
    const a = ks[i].pose[r], b = ks[i + 1].pose[r];
    return [[a[0], a[2]]].concat(ks[i].segment.points.map((p) => [p[0], p[1]]), [[b[0], b[2]]]);
  }
  function drawHandles(ctx, cam, floorY) {
    const i = S.sel.seg;
    if (i === null || i + 1 >= keys().length || keys()[i].segment.path !== "drawn") return;
    polyline(ctx, cam, segPolyline(i), floorY, "rgba(255,255,255,0.5)", 1, [3, 3]);
    keys()[i].segment.points.forEach((p) => {
      const q = project(cam, p[0], floorY, p[1]);
      ctx.fillStyle = "#fff"; ctx.strokeStyle = "#222"; ctx.lineWidth = 1.5;
      ctx.beginPath(); ctx.arc(q[0], q[1], 6, 0, 2 * Math.PI); ctx.fill(); ctx.stroke();
    });
  }

  // ------------------------------------------------------------------ timeline and speed plot
  function timeSpan() {
    const ks = keys();
    const last = ks.length ? ks[ks.length - 1].time : 0;
    return Math.max(100, Math.ceil((last + 60) / 50) * 50);
  }
  function tx(canvas, t) { return 14 + (canvas.width - 28) * t / timeSpan(); }
  function tinv(canvas, x) { return (x - 14) / (canvas.width - 28) * timeSpan(); }
  function fitCanvas(c) { const w = c.clientWidth; if (c.width !== w) c.width = w; }
  function drawTimeline() {
    const c = $("timeline"), ctx = c.getContext("2d"); fitCanvas(c);
    ctx.fillStyle = "#202429"; ctx.fillRect(0, 0, c.width, c.height);
    const ks = keys();
    ctx.font = "10px system-ui"; ctx.fillStyle = "#6b747e";
    for (let t = 0; t <= timeSpan(); t += 50) { const x = tx(c, t); ctx.fillRect(x, 54, 1, 6); ctx.fillText(String(t), x + 2, 62); }
    for (let i = 0; i + 1 < ks.length; i++) {
      const x0 = tx(c, ks[i].time), x1 = tx(c, ks[i + 1].time), seg = ks[i].segment;
      ctx.fillStyle = S.sel.seg === i ? "#3d5576" : "#2d343c"; ctx.fillRect(x0, 14, x1 - x0, 26);
      const sp = Object.entries(seg.speeds).filter(([, v]) => Math.abs(v - 1) > 1e-9);
      const seginfo = S.dance && S.dance.segments[i];
      ctx.fillStyle = "#c4ccd4";
      ctx.fillText(seg.path + (seginfo ? "\u2192" + seginfo.path : "") + (sp.length ? " \u00b7 speeds" : "") + (seg.curve ? " \u00b7 curve" : ""), x0 + 10, 31);
    }
    ks.forEach((k, i) => {
      const x = tx(c, k.time);
      ctx.fillStyle = S.sel.key === i ? "#ff8a80" : "#e0302a";
      ctx.beginPath(); ctx.moveTo(x, 8); ctx.lineTo(x + 7, 27); ctx.lineTo(x, 46); ctx.lineTo(x - 7, 27); ctx.closePath(); ctx.fill();
      if (k.mirror) { ctx.fillStyle = "#fff"; ctx.fillText("M", x - 3, 52); }
    });
    if (S.dance) { const x = tx(c, S.frame); ctx.fillStyle = "#f5c518"; ctx.fillRect(x - 1, 4, 2, 48); }
  }
  function drawSpeedPlot() {
    const c = $("speedplot"), ctx = c.getContext("2d"); fitCanvas(c);
    ctx.fillStyle = "#202429"; ctx.fillRect(0, 0, c.width, c.height);
    const H = c.height - 8, ks = keys();
    ctx.font = "10px system-ui";
    if (S.dance) {
      const g = S.dance.generated_factors, tg = S.dance.target_factors;
      let top = 1;
      g.forEach((f) => f.forEach((v) => { if (v > top) top = v; }));
      tg.forEach((f) => f.forEach((v) => { if (v > top) top = v; }));
      for (let p = 0; p < 5; p++) {
        for (const [arr, dash, width] of [[tg, [3, 3], 1], [g, [], 1.3]]) {
          ctx.strokeStyle = PART_COLOURS[p]; ctx.lineWidth = width; ctx.setLineDash(dash); ctx.globalAlpha = dash.length ? 0.5 : 0.9;
          ctx.beginPath();
          arr.forEach((f, t) => { const x = tx(c, t), y = 4 + H * (1 - f[p] / top); if (t) ctx.lineTo(x, y); else ctx.moveTo(x, y); });
          ctx.stroke();
        }
      }
      ctx.setLineDash([]); ctx.globalAlpha = 1;
      ctx.fillStyle = "#8a939d"; ctx.fillText("velocity factors (cm/frame), solid: the dance, dashed: asked; top " + top.toFixed(1), 8, 12);
    } else {
      ctx.fillStyle = "#6b747e"; ctx.fillText("speed curves appear here", 8, 12);
    }
    // painted speed curves (white, 0..3 times the segment's speeds; the grey line is 1)
    for (let i = 0; i + 1 < ks.length; i++) {
      const cv = ks[i].segment.curve;
      const x0 = tx(c, ks[i].time), x1 = tx(c, ks[i + 1].time);
      if (S.sel.seg === i && cv) { ctx.fillStyle = "rgba(255,255,255,0.04)"; ctx.fillRect(x0, 0, x1 - x0, c.height); }
      if (!cv) continue;
      const y1 = 4 + H * (1 - 1 / CURVE_MAX);
      ctx.strokeStyle = "#555"; ctx.lineWidth = 1; ctx.beginPath(); ctx.moveTo(x0, y1); ctx.lineTo(x1, y1); ctx.stroke();
      ctx.strokeStyle = "#fff"; ctx.lineWidth = 2; ctx.beginPath();
      cv.forEach((v, s) => { const x = x0 + (x1 - x0) * s / (cv.length - 1), y = 4 + H * (1 - v / CURVE_MAX); if (s) ctx.lineTo(x, y); else ctx.moveTo(x, y); });
      ctx.stroke();
    }
  }

  // ------------------------------------------------------------------ the clip preview
  function drawClip() {
    const canvas = $("clip-view"), ctx = canvas.getContext("2d");
    canvas.width = canvas.clientWidth || 260; canvas.height = canvas.clientHeight || 190;
    ctx.fillStyle = "#191c20"; ctx.fillRect(0, 0, canvas.width, canvas.height);
    const data = S.clipData[S.clip];
    if (!data || !S.ck) return;
    const J = S.ck.skeleton.joints.length, f = data.positions[S.clipFrame];
    let lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
    for (let j = 0; j < J; j++) for (let a = 0; a < 3; a++) { lo[a] = Math.min(lo[a], f[3 * j + a]); hi[a] = Math.max(hi[a], f[3 * j + a]); }
    const centre = [(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, (lo[2] + hi[2]) / 2];
    const cam = camera(canvas, centre, Math.max(hi[1] - lo[1], 100) * 1.1, S.yaw, 0.2, 1);
    drawGrid(ctx, cam, centre, 100, lo[1]);
    drawPrims(ctx, cam, bodyPrims(f, 0, 0), 1);
    ctx.fillStyle = "#8a939d"; ctx.font = "11px system-ui";
    ctx.fillText(data.name + " @ " + S.clipFrame + " / " + (data.frames - 1), 6, 14);
  }
  async function selectClip(id) {
    if (!id) return;
    S.clip = id;
    if (!S.clipData[id]) {
      setStatus("reading clip " + id, "busy");
      const r = await api("GET", "/api/clips/" + id.split("/").map(encodeURIComponent).join("/") + "?checkpoint=" + encodeURIComponent(S.project.checkpoint));
      if (!r.ok) { setStatus(r.json.error, "error"); return; }
      S.clipData[id] = r.json;
      setStatus("clip " + r.json.name + ": " + r.json.frames + " frames", "ready");
    }
    const data = S.clipData[id];
    $("clip-select").value = id;
    $("clip-frame").max = String(data.frames - 1);
    $("clip-frame-num").max = String(data.frames - 1);
    setClipFrame(Math.min(S.clipFrame, data.frames - 1));
  }
  function setClipFrame(f) {
    const data = S.clipData[S.clip];
    if (!data) return;
    S.clipFrame = Math.max(0, Math.min(data.frames - 1, f | 0));
    $("clip-frame").value = String(S.clipFrame);
    $("clip-frame-num").value = String(S.clipFrame);
    drawClip();
  }
  async function refreshClips(select) {
    const r = await api("GET", "/api/clips");
    if (!r.ok) return;
    S.clips = r.json.clips;
    const sel = $("clip-select");
    sel.innerHTML = "";
    for (const c of S.clips) { const o = document.createElement("option"); o.value = c.id; o.textContent = c.name + (c.upload ? " (upload)" : "") + "  [" + c.id + "]"; sel.appendChild(o); }
    if (select) await selectClip(select);
    else if (S.clips.length && !S.clip) await selectClip(S.clips[0].id);
  }

  // ------------------------------------------------------------------ panels
  function refreshPanels() {
    const ks = keys();
    const ki = S.sel.key, si = S.sel.seg;
    $("key-panel").hidden = ki === null || ki >= ks.length;
    if (!$("key-panel").hidden) {
      const k = ks[ki];
      $("key-title").textContent = (ki + 1) + ": " + (k.clip || "pose") + " @ " + k.frame + (k.mirror ? ", mirrored" : "");
      if (document.activeElement !== $("key-time")) $("key-time").value = String(k.time);
      $("key-time").disabled = ki === 0;
      $("key-mirror").classList.toggle("on", k.mirror);
    }
    $("segment-panel").hidden = si === null || si + 1 >= ks.length;
    if (!$("segment-panel").hidden) {
      const seg = ks[si].segment;
      $("segment-title").textContent = (si + 1) + ": frames " + ks[si].time + "\u2013" + ks[si + 1].time;
      $("segment-path").value = seg.path;
      $("drawn-tools").hidden = seg.path !== "drawn";
      for (const p of S.info.parts) {
        const v = seg.speeds[p] === undefined ? 1 : seg.speeds[p];
        $("speed-" + p).value = String(v);
        $("speed-" + p + "-v").textContent = v.toFixed(2);
      }
      $("curve-on").checked = !!seg.curve;
    }
    const served = S.ck && S.ck.serves_predicted_path;
    $("segment-path").querySelector("option[value=predicted]").disabled = !served;
    // (not while the person is typing in them)
    if (document.activeElement !== $("variants")) $("variants").value = String(S.project.variants);
    if (document.activeElement !== $("seed")) $("seed").value = String(S.project.seed);
    $("follow").checked = S.project.follow;
    $("checkpoint").value = S.project.checkpoint;
    document.body.dataset.keys = String(ks.length);
    refreshVariantBar();
  }
  function refreshVariantBar() {
    const bar = $("variant-bar"), d = S.dance;
    const K = d ? d.cands.length : 1;
    bar.hidden = K < 2;
    if (K < 2) return;
    bar.innerHTML = "<span>pick:</span>";
    for (let k = 0; k < K; k++) {
      const b = document.createElement("button");
      b.textContent = String(k + 1); b.id = "pick-" + k;
      b.classList.toggle("on", k === S.project.pick);
      b.addEventListener("click", () => { S.project.pick = k; if (S.dance) S.dance.pick = k; edited(true); });
      bar.appendChild(b);
    }
  }
  function buildSpeeds() {
    const box = $("speeds");
    box.innerHTML = "";
    for (const p of S.info.parts) {
      const row = document.createElement("div"); row.className = "speed";
      row.innerHTML = '<span>' + p.replace("_", " ") + '</span><input type="range" min="0" max="3" step="0.05" value="1" id="speed-' + p + '"><span id="speed-' + p + '-v">1.00</span>';
      box.appendChild(row);
      const input = row.querySelector("input");
      input.addEventListener("input", () => {
        const si = S.sel.seg; if (si === null) return;
        const v = parseFloat(input.value);
        const seg = keys()[si].segment;
        if (Math.abs(v - 1) < 1e-9) delete seg.speeds[p]; else seg.speeds[p] = v;
        $("speed-" + p + "-v").textContent = v.toFixed(2);
        edited();
      });
    }
  }

  // ------------------------------------------------------------------ input
  function hookInputs() {
    $("clip-select").addEventListener("change", (e) => selectClip(e.target.value));
    $("clip-frame").addEventListener("input", (e) => setClipFrame(parseInt(e.target.value, 10)));
    $("clip-frame-num").addEventListener("change", (e) => setClipFrame(parseInt(e.target.value, 10) || 0));
    $("add-key").addEventListener("click", addKey);
    $("insert-key").addEventListener("click", insertKey);
    $("key-mirror").addEventListener("click", () => { const k = keys()[S.sel.key]; if (k) { k.mirror = !k.mirror; edited(); } });
    $("key-delete").addEventListener("click", () => { if (S.sel.key !== null) deleteKey(S.sel.key); });
    $("key-replace").addEventListener("click", () => {
      const i = S.sel.key; if (i === null || !S.clipData[S.clip]) return;
      const old = keys()[i], k = makeKey(old.time); k.segment = old.segment; k.mirror = old.mirror; keys()[i] = k; edited();
    });
    $("key-time").addEventListener("change", (e) => { if (S.sel.key !== null && setKeyTime(S.sel.key, parseInt(e.target.value, 10))) edited(); else refreshPanels(); });
    $("segment-path").addEventListener("change", (e) => {
      const seg = keys()[S.sel.seg].segment; seg.path = e.target.value;
      if (seg.path === "drawn" && !seg.points.length) addPoint(S.sel.seg);
      edited();
    });
    $("point-add").addEventListener("click", () => { addPoint(S.sel.seg); edited(); });
    $("points-clear").addEventListener("click", () => { keys()[S.sel.seg].segment.points = []; edited(); });
    $("speeds-reset").addEventListener("click", () => { keys()[S.sel.seg].segment.speeds = {}; edited(); });
    $("curve-on").addEventListener("change", (e) => { keys()[S.sel.seg].segment.curve = e.target.checked ? new Array(CURVE_SAMPLES).fill(1) : null; edited(); });
    $("curve-reset").addEventListener("click", () => { const s = keys()[S.sel.seg].segment; if (s.curve) { s.curve = new Array(CURVE_SAMPLES).fill(1); edited(); } });
    $("variants").addEventListener("change", (e) => {
      S.project.variants = Math.max(1, Math.min(S.info.limits.max_variants, parseInt(e.target.value, 10) || 1));
      if (S.project.pick >= S.project.variants) S.project.pick = 0;
      edited();
    });
    $("seed").addEventListener("change", (e) => { S.project.seed = Math.max(0, parseInt(e.target.value, 10) || 0); edited(); });
    $("follow").addEventListener("change", (e) => { S.project.follow = e.target.checked; edited(); });
    $("checkpoint").addEventListener("change", async (e) => { S.project.checkpoint = e.target.value; await loadCheckpoint(); S.clipData = {}; await selectClip(S.clip); edited(); });
    $("play").addEventListener("click", togglePlay);
    $("scrub").addEventListener("input", (e) => { S.frame = parseInt(e.target.value, 10); draw(); });
    $("save-project").addEventListener("click", saveProject);
    $("load-project").addEventListener("change", loadProjectFile);
    $("new-project").addEventListener("click", () => { S.project = newProject(); S.sel = { key: null, seg: null }; S.dance = null; edited(); });
    $("upload").addEventListener("change", uploadClip);
    document.querySelectorAll("button.export").forEach((b) => b.addEventListener("click", () => exportDance(b.dataset.format)));
    window.addEventListener("keydown", (e) => {
      if (e.target.tagName === "INPUT" || e.target.tagName === "SELECT") return;
      if (e.code === "Space") { e.preventDefault(); togglePlay(); }
      else if (e.code === "ArrowRight") stepFrame(1);
      else if (e.code === "ArrowLeft") stepFrame(-1);
    });
    window.addEventListener("resize", () => { draw(); drawClip(); });
    hookView(); hookTimeline(); hookSpeedPlot();
  }
  function addPoint(i) {
    const pts = segPolyline(i);
    let best = 0, len = -1;
    for (let k = 0; k + 1 < pts.length; k++) { const d = Math.hypot(pts[k + 1][0] - pts[k][0], pts[k + 1][1] - pts[k][1]); if (d > len) { len = d; best = k; } }
    const a = pts[best], b = pts[best + 1];
    // a new point half way along the longest leg, pushed sideways so the path bends visibly
    const nx = -(b[1] - a[1]), nz = b[0] - a[0], n = Math.hypot(nx, nz) || 1, push = Math.max(20, 0.25 * len);
    keys()[i].segment.points.splice(best, 0, [Math.round((a[0] + b[0]) / 2 + nx / n * push), Math.round((a[1] + b[1]) / 2 + nz / n * push)]);
  }
  function stepFrame(s) { if (!S.dance) return; S.frame = Math.max(0, Math.min(S.dance.frames - 1, S.frame + s)); draw(); }
  let last = null, acc = 0;
  function togglePlay() {
    S.playing = !S.playing; $("play").textContent = S.playing ? "Pause" : "Play";
    last = null; acc = 0; if (S.playing) requestAnimationFrame(tick);
  }
  function tick(now) {
    if (!S.playing) return;
    if (S.dance) {
      if (last !== null) acc += (now - last) / 1000 * S.dance.fps;
      last = now;
      if (acc >= 1) { const s = Math.floor(acc); acc -= s; S.frame = (S.frame + s) % S.dance.frames; draw(); }
    }
    requestAnimationFrame(tick);
  }
  function hookView() {
    const canvas = $("view");
    let drag = null;
    canvas.addEventListener("mousedown", (e) => {
      const rect = canvas.getBoundingClientRect(), x = e.clientX - rect.left, y = e.clientY - rect.top;
      const i = S.sel.seg;
      if (viewCam && i !== null && i + 1 < keys().length && keys()[i].segment.path === "drawn") {
        const pts = keys()[i].segment.points;
        for (let k = 0; k < pts.length; k++) {
          const q = project(viewCam, pts[k][0], viewFloor, pts[k][1]);
          if (Math.hypot(q[0] - x, q[1] - y) < 10) {
            if (e.shiftKey) { pts.splice(k, 1); edited(); return; }
            drag = { point: k, moved: false }; return;
          }
        }
      }
      drag = { orbit: [e.clientX, e.clientY] }; canvas.style.cursor = "grabbing";
    });
    window.addEventListener("mouseup", () => {
      if (drag && drag.point !== undefined && drag.moved) edited();
      drag = null; canvas.style.cursor = "grab";
    });
    window.addEventListener("mousemove", (e) => {
      if (!drag) return;
      if (drag.point !== undefined) {
        const rect = canvas.getBoundingClientRect();
        const hit = unprojectFloor(viewCam, e.clientX - rect.left, e.clientY - rect.top, viewFloor);
        if (hit) { keys()[S.sel.seg].segment.points[drag.point] = [Math.round(hit[0]), Math.round(hit[1])]; drag.moved = true; draw(); }
        return;
      }
      S.yaw += (e.clientX - drag.orbit[0]) * 0.01;
      S.pitch = Math.max(-0.1, Math.min(1.45, S.pitch + (e.clientY - drag.orbit[1]) * 0.01));
      drag.orbit = [e.clientX, e.clientY]; draw();
    });
    canvas.addEventListener("wheel", (e) => { e.preventDefault(); S.zoom = Math.max(0.2, Math.min(8, S.zoom * Math.exp(-e.deltaY * 0.001))); draw(); }, { passive: false });
  }
  function hookTimeline() {
    const c = $("timeline");
    let drag = null;
    c.addEventListener("mousedown", (e) => {
      const x = e.offsetX, ks = keys();
      for (let i = ks.length - 1; i >= 0; i--) {
        if (Math.abs(tx(c, ks[i].time) - x) < 8) {
          S.sel = { key: i, seg: i + 1 < ks.length ? i : (i > 0 ? i - 1 : null) };
          drag = { key: i, moved: false }; refreshPanels(); draw(); return;
        }
      }
      const t = tinv(c, x);
      if (e.offsetY < 42) for (let i = 0; i + 1 < ks.length; i++) {
        if (t > ks[i].time && t < ks[i + 1].time) { S.sel = { key: null, seg: i }; refreshPanels(); }
      }
      if (S.dance) { S.frame = Math.max(0, Math.min(S.dance.frames - 1, Math.round(t))); }
      drag = { scrub: true }; draw();
    });
    window.addEventListener("mousemove", (e) => {
      if (!drag) return;
      const rect = c.getBoundingClientRect(), t = tinv(c, e.clientX - rect.left);
      if (drag.key !== undefined) { if (setKeyTime(drag.key, t)) { drag.moved = true; refreshPanels(); draw(); } }
      else if (drag.scrub && S.dance) { S.frame = Math.max(0, Math.min(S.dance.frames - 1, Math.round(t))); draw(); }
    });
    window.addEventListener("mouseup", () => { if (drag && drag.moved) edited(); drag = null; });
  }
  function hookSpeedPlot() {
    const c = $("speedplot");
    let painting = null;
    function paint(e) {
      const rect = c.getBoundingClientRect(), x = e.clientX - rect.left, y = e.clientY - rect.top;
      const t = tinv(c, x), ks = keys(), H = c.height - 8;
      for (let i = 0; i + 1 < ks.length; i++) {
        if (t < ks[i].time || t > ks[i + 1].time) continue;
        const seg = ks[i].segment;
        if (!seg.curve) seg.curve = new Array(CURVE_SAMPLES).fill(1);
        const s = Math.round((t - ks[i].time) / (ks[i + 1].time - ks[i].time) * (CURVE_SAMPLES - 1));
        const v = Math.max(0, Math.min(CURVE_MAX, (1 - (y - 4) / H) * CURVE_MAX));
        if (painting.last && painting.last[0] === i) {
          const [, s0, v0] = painting.last, n = Math.abs(s - s0);
          for (let k = 1; k < n; k++) seg.curve[s0 + Math.sign(s - s0) * k] = Math.round((v0 + (v - v0) * k / n) * 100) / 100;
        }
        seg.curve[s] = Math.round(v * 100) / 100;
        painting.last = [i, s, v]; painting.changed = true;
        if (S.sel.seg !== i) { S.sel = { key: null, seg: i }; refreshPanels(); }
        drawSpeedPlot();
      }
    }
    c.addEventListener("mousedown", (e) => { painting = { last: null, changed: false }; paint(e); });
    window.addEventListener("mousemove", (e) => { if (painting) paint(e); });
    window.addEventListener("mouseup", () => { if (painting && painting.changed) edited(); painting = null; });
  }

  // ------------------------------------------------------------------ files
  function download(blob, name) {
    const a = document.createElement("a");
    a.href = URL.createObjectURL(blob); a.download = name; document.body.appendChild(a); a.click();
    setTimeout(() => { URL.revokeObjectURL(a.href); a.remove(); }, 1000);
  }
  function saveProject() {
    download(new Blob([JSON.stringify(S.project, null, 1)], { type: "application/json" }), "dance.keydance-studio.json");
  }
  async function loadProjectFile(e) {
    const file = e.target.files[0]; e.target.value = "";
    if (!file) return;
    const text = await file.text();
    const r = await api("POST", "/api/project/validate", text, true);
    if (!r.ok) { setStatus("project file refused: " + r.json.error, "error"); return; }
    await useProject(r.json);
    setStatus("loaded " + file.name, "ready");
  }
  async function useProject(p) {
    S.project = p;
    S.sel = { key: null, seg: p.keys.length >= 2 ? 0 : null };
    await loadCheckpoint();
    const k = p.keys.find((k) => k.clip && S.clips.some((c) => c.id === k.clip));
    if (k) await selectClip(k.clip);
    edited();
  }
  async function uploadClip(e) {
    const file = e.target.files[0]; e.target.value = "";
    if (!file) return;
    if (file.size > S.info.limits.max_upload_bytes) { setStatus("file is over the upload limit of " + S.info.limits.max_upload_bytes + " bytes", "error"); return; }
    setStatus("uploading " + file.name, "busy");
    const form = new FormData(); form.append("file", file);
    let res, json;
    try { res = await fetch("/api/clips/upload", { method: "POST", body: form }); json = await res.json(); }
    catch (err) { setStatus("upload failed", "error"); return; }
    if (!res.ok) { setStatus("upload refused: " + json.error, "error"); return; }
    await refreshClips(json.id);
  }
  async function exportDance(fmt) {
    if (keys().length < 2) { setStatus("nothing to export yet", "error"); return; }
    setStatus("exporting " + fmt.toUpperCase(), "busy");
    let res;
    try {
      res = await fetch("/api/export?format=" + fmt, { method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(S.project) });
    } catch (err) { setStatus("export failed", "error"); return; }
    if (!res.ok) { let j = {}; try { j = await res.json(); } catch (err) { /* not JSON */ } setStatus("export refused: " + (j.error || res.status), "error"); return; }
    download(await res.blob(), "dance." + fmt);
    setStatus("exported dance." + fmt, "ready");
    document.body.dataset.exported = fmt;
  }
  async function loadCheckpoint() {
    const r = await api("GET", "/api/checkpoints/" + encodeURIComponent(S.project.checkpoint));
    if (!r.ok) { setStatus(r.json.error, "error"); return false; }
    S.ck = r.json;
    return true;
  }

  // ------------------------------------------------------------------ start
  async function start() {
    const r = await api("GET", "/api/info");
    if (!r.ok) { setStatus(r.json.error, "error"); return; }
    S.info = r.json;
    const sel = $("checkpoint");
    for (const name of S.info.checkpoints) { const o = document.createElement("option"); o.value = o.textContent = name; sel.appendChild(o); }
    buildSpeeds();
    hookInputs();
    S.project = newProject();
    let stored = null;
    try { stored = localStorage.getItem(STORE); } catch (e) { stored = null; }
    if (stored) {
      const v = await api("POST", "/api/project/validate", stored, true);
      if (v.ok) S.project = v.json;
    }
    await loadCheckpoint();
    await refreshClips();
    await useProject(S.project);
    if (keys().length < 2) setStatus("pick a clip frame and add keys", "ready");
  }
  window.keydanceStudio = { state: S };
  start();
})();
