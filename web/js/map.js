// The live map: every node's position, heading, 95 % uncertainty ellipse, fading trail and
// quality badge on the floor plan, from the push socket; a side panel listing the nodes.
// Messages only update the store; drawing happens once per animation frame (Plan.requestFrame)
// when anything changed: the whole layer is repainted on the plan's canvas from the latest
// poses, so 100 nodes at 6 Hz cost one canvas repaint per frame and no DOM work.

import { append, el, fmt, colourOf } from "./ui.js";

export const STALE_MS = 2500; // no pose for this long: greyed (the X2 turns at ~6 Hz)
const TRAIL = 48; // trail points kept per node (~8 s at 6 Hz)
const TRAIL_PARTS = 4; // the trail fades in this many steps
const CHI2_95_2DOF = 5.991; // P(chi^2_2 <= 5.991) = 0.95: the 95 % ellipse of a 2-D Gaussian
const ARROW_PX = 20;
const DOT_PX = 6;
const LABEL_FONT = "11px system-ui, -apple-system, 'Segoe UI', Roboto, sans-serif";
const HIT_PX = 12; // a tap this close to a node's centre follows it
// Above this many nodes only the followed node shows its quality line (a plan of 100
// quality lines is unreadable anyway).
export const MANY = 16;

/** Semi-axes (mm) and orientation (degrees CCW from +x) of the 95 % ellipse of cov [xx, xy, yy] (mm^2). */
export function ellipse95(cov) {
  const [xx, xy, yy] = cov;
  const mean = (xx + yy) / 2;
  const r = Math.sqrt(((xx - yy) / 2) ** 2 + xy ** 2);
  const l1 = Math.max(mean + r, 0), l2 = Math.max(mean - r, 0);
  const angle = (0.5 * Math.atan2(2 * xy, xx - yy) * 180) / Math.PI;
  return { a: Math.sqrt(CHI2_95_2DOF * l1), b: Math.sqrt(CHI2_95_2DOF * l2), angle };
}

/** A pose's quality in a few words: "ok · 3 refs · 4 mm rms" (the RMS residual of the fused
 * ranges, where the pose has one). */
export function qualityLine(p) {
  const r = p.residual_rms_mm;
  return `${p.quality} · ${p.refs_used.length} refs${r === null || r === undefined ? "" : ` · ${Math.round(r)} mm rms`}`;
}

export class LiveMap {
  constructor(plan) {
    this.plan = plan;
    this.nodes = new Map();
    this.dirty = new Set();
    this.following = null;
    this.socketLive = false;
    this.visible = true;
    this.onSelect = () => {};
    this.shown = new Map(); // name -> what the last frame drew (drawn(), nodeAt())
    this.sprites = new Map(); // label bitmaps by colour and text
    this.redraw = false;
    const css = getComputedStyle(document.documentElement);
    const v = (name, fallback) => css.getPropertyValue(name).trim() || fallback;
    this.colours = { stale: v("--stale", "#98a2b3"), arrow: v("--fg", "#1d2430"), text: v("--fg", "#1d2430"), follow: "#ffb000" };
    plan.tapHandler = (px, py) => {
      const name = this.visible ? this.nodeAt(px, py) : null;
      if (name) this.follow(this.following === name ? null : name);
      return name !== null;
    };
    plan.addLayer((viewChanged) => this.render(viewChanged));
    plan.beforeFrame = () => this._recentre();
    plan.onInteract = () => { if (this.following) this.follow(null); };
    // Staleness changes with time alone: look once a second.
    setInterval(() => this._restale(), 1000);
  }

  _node(name) {
    let n = this.nodes.get(name);
    if (!n) {
      n = { name, colour: colourOf(name), pose: null, poseAt: null, status: null, state: "registered", trail: [], times: [], lastSeen: null, stale: true, hasFix: false };
      this.nodes.set(name, n);
    }
    return n;
  }

  clear() {
    this.nodes.clear();
    this.following = null;
    this.redraw = true;
    this.plan.requestFrame();
  }

  /** Registered nodes and their stored latest poses (REST), before the socket speaks. */
  seed(registered, latest) {
    for (const r of registered) {
      const n = this._node(r.id);
      n.state = r.status;
      n.lastSeen = r.last_seen_at ? Date.parse(r.last_seen_at) : null;
    }
    for (const p of latest) this._pose(p, false);
    this.plan.requestFrame();
  }

  /** Push messages (pose, node_status); others are ignored here. */
  handle(msgs) {
    for (const m of msgs) {
      if (m.type === "pose") this._pose(m, true);
      else if (m.type === "node_status") {
        const n = this._node(m.node);
        n.status = m;
        n.lastSeen = Date.now();
        if (n.state !== m.state) {
          n.state = m.state;
          n.stale = this.isStale(n);
          this.dirty.add(n); // only the state shows on the plan (greyed, "offline")
        }
      }
    }
    if (this.dirty.size) this.plan.requestFrame();
  }

  _pose(p, live) {
    const n = this._node(p.node);
    n.pose = p;
    const t = Date.parse(p.t);
    if (live) {
      n.poseAt = performance.now();
      n.stale = this.isStale(n); // coloured again in this frame, not at the next look
      n.lastSeen = Date.now();
      n.times.push(t);
      if (n.times.length > 13) n.times.shift();
    }
    if (p.x_mm !== null && p.x_mm !== undefined) {
      n.hasFix = true;
      n.fix = p;
      if (live) {
        n.trail.push([p.x_mm, p.y_mm]);
        if (n.trail.length > TRAIL) n.trail.shift();
      }
    }
    this.dirty.add(n);
  }

  setSocketLive(live) {
    this.socketLive = live;
    this._restale(true);
  }

  isStale(n) {
    return !this.socketLive || n.state === "offline" || n.poseAt === null || performance.now() - n.poseAt > STALE_MS;
  }

  _restale(force = false) {
    for (const n of this.nodes.values()) {
      const stale = this.isStale(n);
      if (stale !== n.stale || force) { n.stale = stale; this.dirty.add(n); }
    }
    if (this.dirty.size) this.plan.requestFrame();
  }

  /** Pose rate over the last poses, Hz (null with fewer than 3). */
  rate(n) {
    const t = n.times;
    if (t.length < 3) return null;
    const span = (t[t.length - 1] - t[0]) / 1000;
    return span > 0 ? (t.length - 1) / span : null;
  }

  follow(name) {
    this.following = name;
    this.redraw = true;
    if (name) {
      const n = this.nodes.get(name);
      if (n?.fix) this.plan.centreOn(n.fix.x_mm, n.fix.y_mm);
    }
    this.plan.requestFrame();
    this.onSelect(name);
  }

  setVisible(v) {
    this.visible = v;
    this.plan.canvas.style.display = v ? "" : "none";
    this.plan.requestFrame();
  }

  /** What the last frame drew, node by node, in page (client) pixels: {name: {x, y, stale,
   * following, badge}}. For the browser tests (the markers are canvas pixels, not elements). */
  drawn() {
    const r = this.plan.canvas.getBoundingClientRect();
    const out = {};
    for (const [name, d] of this.shown) out[name] = { ...d, x: r.left + d.x, y: r.top + d.y };
    return out;
  }

  /** The node drawn nearest to plan pixel (px, py), within its dot's reach, or null. */
  nodeAt(px, py) {
    let best = null, bestD = HIT_PX;
    for (const [name, d] of this.shown) {
      const dist = Math.hypot(d.x - px, d.y - py);
      if (dist <= bestD) { best = name; bestD = dist; }
    }
    return best;
  }

  /** Before a frame draws: keep the followed node at the plan's centre (the view shifts in
   * this same frame, so the site and the nodes move together). */
  _recentre() {
    const f = this.following && this.nodes.get(this.following);
    if (!f?.fix || !this.dirty.has(f)) return;
    const plan = this.plan;
    const [px, py] = plan.toScreen(f.fix.x_mm, f.fix.y_mm);
    if (Math.abs(px - plan.width / 2) > 0.5 || Math.abs(py - plan.height / 2) > 0.5) {
      plan.ox += plan.width / 2 - px;
      plan.oy += plan.height / 2 - py;
      plan.viewDirty = true;
    }
  }

  render(viewChanged) {
    if (!viewChanged && !this.dirty.size && !this.redraw) return;
    this.dirty.clear();
    this.redraw = false;
    this._paint();
  }

  /** The whole live layer, from the latest poses: trails, ellipses, arrows, dots, labels.
   * Chromium paints a canvas in software without a GPU, so the drawing is arranged for the
   * rasteriser: no round joins, no stroked circles (a rim is a larger filled disc, all rims
   * one path), fills and strokes grouped, text from cached bitmaps. */
  _paint() {
    const plan = this.plan, ctx = plan.canvas.getContext("2d");
    ctx.setTransform(1, 0, 0, 1, 0, 0);
    ctx.clearRect(0, 0, plan.canvas.width, plan.canvas.height);
    this.shown = new Map();
    if (!this.visible) return;
    // CSS px of the plan to bitmap px (the device pixel ratio, corrected for rounding the
    // bitmap to whole pixels, so a node lands on its pixel at the far edge too)
    ctx.setTransform(plan.kx, 0, 0, plan.ky, 0, 0);
    const many = this.nodes.size > MANY;
    const order = [];
    const w = plan.width, h = plan.height, margin = 60; // a label's reach past the edge
    for (const n of this.nodes.values()) {
      if (!n.fix) continue;
      const [x, y] = plan.toScreen(n.fix.x_mm, n.fix.y_mm);
      const following = this.following === n.name;
      const badge = n.stale ? (n.state === "offline" ? "offline" : "stale") : qualityLine(n.pose);
      this.shown.set(n.name, { x, y, stale: n.stale, following, badge });
      const inView = x > -margin && y > -margin && x < w + margin && y < h + margin;
      order.push([n, x, y, following, inView]);
    }
    order.sort((a, b) => a[3] - b[3]); // the followed node on top
    const col = (n) => (n.stale ? this.colours.stale : n.colour);
    // trails: oldest part faintest, one path per node and fade step (a trail may cross the
    // view while its node is outside). One pixel wide: Skia draws those as hairlines, about
    // three times faster than a 2 px stroke, which was two thirds of the layer's raster time.
    ctx.lineWidth = 1;
    ctx.lineJoin = "miter";
    ctx.lineCap = "butt";
    const per = Math.ceil(TRAIL / TRAIL_PARTS);
    const { s, ox, oy } = plan;
    for (let i = 0; i < TRAIL_PARTS; i++) {
      ctx.globalAlpha = 0.25 + (0.75 * (i + 1)) / TRAIL_PARTS;
      for (const [n] of order) {
        const t = n.trail, from = i * per, to = Math.min(t.length, from + per + 1);
        if (to - from < 2) continue;
        ctx.beginPath();
        ctx.moveTo(ox + s * t[from][0], oy - s * t[from][1]);
        for (let k = from + 1; k < to; k++) ctx.lineTo(ox + s * t[k][0], oy - s * t[k][1]);
        ctx.strokeStyle = col(n);
        ctx.stroke();
      }
    }
    const shownHere = order.filter((o) => o[4]);
    // 95 % ellipses: outline only (a translucent fill per node doubles the raster work)
    ctx.lineWidth = 1;
    ctx.globalAlpha = 0.7;
    for (const [n, x, y] of shownHere) {
      const cov = n.fix.cov_mm2;
      if (!cov || !cov.every((v) => v !== null)) continue;
      const { a, b, angle } = ellipse95(cov);
      if (!(a > 0)) continue;
      ctx.beginPath();
      ctx.ellipse(x, y, Math.max(a * s, 0.5), Math.max(b * s, 0.5), (-angle * Math.PI) / 180, 0, 2 * Math.PI);
      ctx.strokeStyle = col(n);
      ctx.stroke();
    }
    ctx.globalAlpha = 1;
    // heading arrows (room bearing, CCW from +x; screen y is down), all one path
    ctx.lineWidth = 2;
    ctx.strokeStyle = this.colours.arrow;
    ctx.beginPath();
    for (const [n, x, y] of shownHere) {
      const hd = n.pose.heading_deg ?? n.fix.heading_deg;
      if (hd === null || hd === undefined) continue;
      const r = (hd * Math.PI) / 180, c = Math.cos(r), sn = -Math.sin(r);
      const tip = (along, across) => [x + c * along - sn * across, y + sn * along + c * across];
      ctx.moveTo(x, y);
      ctx.lineTo(...tip(ARROW_PX, 0));
      ctx.moveTo(...tip(ARROW_PX - 6, -4));
      ctx.lineTo(...tip(ARROW_PX, 0));
      ctx.lineTo(...tip(ARROW_PX - 6, 4));
    }
    ctx.stroke();
    // dots on a white rim (amber when followed): the rims one filled path, then the dots
    ctx.fillStyle = "#fff";
    ctx.beginPath();
    for (const [, x, y, following] of shownHere) {
      if (following) continue;
      ctx.moveTo(x + DOT_PX + 2, y);
      ctx.arc(x, y, DOT_PX + 2, 0, 2 * Math.PI);
    }
    ctx.fill();
    for (const [n, x, y, following] of shownHere) {
      if (following) {
        ctx.beginPath();
        ctx.arc(x, y, DOT_PX + 3, 0, 2 * Math.PI);
        ctx.fillStyle = this.colours.follow;
        ctx.fill();
      }
      ctx.beginPath();
      ctx.arc(x, y, DOT_PX, 0, 2 * Math.PI);
      ctx.fillStyle = col(n);
      ctx.fill();
    }
    // labels (cached bitmaps: text is the costliest thing to paint); with many nodes the
    // quality line only on the followed one
    for (const [n, x, y, following] of shownHere) {
      const d = this.shown.get(n.name);
      this._label(ctx, n.name, col(n), x + 10, y - 10);
      if (!many || following) this._label(ctx, d.badge, n.stale ? this.colours.stale : this.colours.text, x + 10, y + 20);
    }
  }

  /** `text` with a white halo, its baseline's left end at (x, y), from a bitmap cache. */
  _label(ctx, text, colour, x, y) {
    const dpr = this.plan.dpr;
    const key = `${dpr}|${colour}|${text}`; // a new ratio (another screen) draws them anew
    let sp = this.sprites.get(key);
    if (!sp) {
      if (this.sprites.size > 2000) this.sprites.clear();
      const c = document.createElement("canvas");
      let g = c.getContext("2d");
      g.font = LABEL_FONT;
      const wPx = Math.ceil(g.measureText(text).width + 6), hPx = 18;
      c.width = Math.ceil(wPx * dpr); // resizing resets the context's state
      c.height = Math.ceil(hPx * dpr);
      g = c.getContext("2d");
      g.scale(dpr, dpr);
      g.font = LABEL_FONT;
      g.lineJoin = "round";
      g.lineWidth = 3;
      g.strokeStyle = "#fff";
      g.fillStyle = colour;
      g.strokeText(text, 3, 13);
      g.fillText(text, 3, 13);
      sp = { c, w: wPx, h: hPx };
      this.sprites.set(key, sp);
    }
    ctx.drawImage(sp.c, Math.round(x - 3), Math.round(y - 13), sp.w, sp.h);
  }

  /** The side panel: every node with its connection, rate, drops, firmware, last seen. */
  panel(box) {
    const list = el("ul", { class: "node-list", id: "node-list" });
    const items = new Map(); // name -> {li, texts}
    const fill = () => {
      const names = [...this.nodes.keys()].sort((a, b) => a.localeCompare(b));
      if (names.length !== items.size) {
        for (const name of names) if (!items.has(name)) items.set(name, this._item(this.nodes.get(name)));
        list.replaceChildren(...names.map((name) => items.get(name).li));
      }
      for (const name of names) this._update(this.nodes.get(name), items.get(name));
    };
    fill();
    append(box, 
      el("h2", {}, "Nodes"),
      el("p", { class: "hint" }, "Click a node to follow it; drag or zoom the plan to stop following."),
      list,
    );
    return fill;
  }

  _item(n) {
    const parts = { swatch: el("span", { class: "swatch", style: `background:${n.colour}` }), name: el("span", { class: "name" }, n.name), state: el("span", { class: "badge" }), quality: el("span", { class: "badge" }), where: el("div", { class: "facts" }), facts: el("div", { class: "facts" }) };
    const li = el("li", { dataset: { node: n.name }, onclick: () => this.follow(this.following === n.name ? null : n.name) },
      parts.swatch, parts.name, " ", parts.state, " ", parts.quality, parts.where, parts.facts);
    return { li, parts, last: {} };
  }

  /** Refresh one list entry, touching the DOM only where its text changed. */
  _update(n, item) {
    const st = n.status ?? {};
    const rate = this.rate(n);
    const live = n.state === "online" && !n.stale;
    const stateText = n.state === "online" ? (n.stale ? "stale" : "live") : n.state;
    const facts = [
      rate ? `${rate.toFixed(1)} Hz` : null,
      st.frames_lost !== undefined ? `${st.frames_lost} frames lost` : null,
      st.bad_frames ? `${st.bad_frames} bad` : null,
      st.firmware ? `fw ${st.firmware}` : null,
      `seen ${fmt.ago(n.lastSeen === null ? null : Date.now() - n.lastSeen)}`,
    ].filter(Boolean).join(" · ");
    const p = n.pose;
    const where = n.fix ? `(${fmt.mm(n.fix.x_mm)}, ${fmt.mm(n.fix.y_mm)}) mm, σ ${fmt.mm(n.fix.sigma_mm)} mm` : "no fix yet";
    const want = {
      li: `${live ? "" : "stale"}${this.following === n.name ? " following" : ""}`,
      state: stateText, stateClass: `badge ${live ? "ok" : ""}`,
      quality: p ? qualityLine(p) : "", qualityClass: `badge ${p ? p.quality : ""}`,
      where, facts,
    };
    const { li, parts, last } = item;
    if (last.li !== want.li) li.className = want.li;
    if (last.state !== want.state) parts.state.textContent = want.state;
    if (last.stateClass !== want.stateClass) parts.state.className = want.stateClass;
    if (last.quality !== want.quality) parts.quality.textContent = want.quality;
    parts.quality.hidden = !p;
    if (last.qualityClass !== want.qualityClass) parts.quality.className = want.qualityClass;
    if (last.where !== want.where) parts.where.textContent = want.where;
    if (last.facts !== want.facts) parts.facts.textContent = want.facts;
    item.last = want;
  }
}

/** The Map view: the live node list beside the floor plan (the plan itself is always shown). */
export function mount(box, ctx) {
  const fill = ctx.live.panel(box);
  const timer = setInterval(fill, 1000); // the list changes slower than the markers
  ctx.live.onSelect = fill;
  return () => {
    clearInterval(timer);
    ctx.live.onSelect = () => {};
  };
}
