// The live map: every node's position, heading, 95 % uncertainty ellipse, fading trail and
// quality badge on the floor plan, from the push socket; a side panel listing the nodes.
// Messages only update the store; drawing happens once per animation frame (Plan.requestFrame)
// when anything changed: the whole layer is described from the latest poses and repainted on
// the plan's canvas (livepaint.js), by a worker that owns the canvas where the browser allows
// it, so 100 nodes at 6 Hz cost the page one small message per frame and no DOM work.

import { append, el, fmt, colourOf } from "./ui.js";
import { paint, Sprites } from "./livepaint.js";

export const STALE_MS = 2500; // no pose for this long: greyed (the X2 turns at ~6 Hz)
const TRAIL = 48; // trail points kept per node (~8 s at 6 Hz)
const CHI2_95_2DOF = 5.991; // P(chi^2_2 <= 5.991) = 0.95: the 95 % ellipse of a 2-D Gaussian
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

/** Paints frames on the live canvas: in a worker that owns the canvas where the browser can
 * hand one over (OffscreenCanvas), else on the page. */
class Painter {
  constructor(canvas) {
    this.worker = null;
    this.replies = new Map();
    this.asked = 0;
    if (canvas.transferControlToOffscreen && typeof Worker !== "undefined") {
      const worker = new Worker(new URL("./liveworker.js", import.meta.url), { type: "module" });
      const off = canvas.transferControlToOffscreen();
      worker.postMessage({ type: "init", canvas: off }, [off]);
      worker.onmessage = (ev) => {
        const reply = this.replies.get(ev.data.id);
        this.replies.delete(ev.data.id);
        reply?.(ev.data);
      };
      worker.onerror = (ev) => console.error(`live layer worker: ${ev.message}`);
      this.worker = worker;
    } else {
      this.canvas = canvas;
      this.ctx = canvas.getContext("2d");
      this.sprites = new Sprites((w, h) => Object.assign(document.createElement("canvas"), { width: w, height: h }));
    }
  }

  get offscreen() { return this.worker !== null; }

  draw(frame) {
    if (this.worker) {
      this.worker.postMessage({ type: "frame", frame }, [frame.trail.buffer]);
    } else {
      if (this.canvas.width !== frame.w) this.canvas.width = frame.w;
      if (this.canvas.height !== frame.h) this.canvas.height = frame.h;
      paint(this.ctx, frame, this.sprites);
    }
  }

  _ask(msg) {
    const id = ++this.asked;
    return new Promise((resolve) => {
      this.replies.set(id, resolve);
      this.worker.postMessage({ ...msg, id });
    });
  }

  /** RGBA at bitmap pixel (x, y). */
  async pixel(x, y) {
    if (!this.worker) return [...this.ctx.getImageData(x, y, 1, 1).data];
    return (await this._ask({ type: "pixel", x, y })).rgba;
  }

  /** Frames painted and the painter's own time on them (ms; the rasteriser's not included). */
  async stats() {
    if (!this.worker) return { offscreen: false };
    const r = await this._ask({ type: "stats" });
    return { offscreen: true, paints: r.paints, paintMs: r.paintMs };
  }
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
    this.painter = new Painter(plan.canvas);
    plan.offscreen = this.painter.offscreen; // the page can no longer size that canvas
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
    n.quality = qualityLine(p); // made once per pose, not once per frame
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
      const cov = p.cov_mm2;
      n.ellipse = cov && cov.every((v) => v !== null) ? ellipse95(cov) : null; // mm, degrees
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
    this.redraw = true; // what it shows again is now, not what it showed when hidden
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

  /** The whole live layer, from the latest poses: this frame's description (positions in
   * the plan's CSS pixels) for the painter, which draws it in its worker. */
  _paint() {
    // Per frame this allocates little (the frame's own objects, none per trail point): at
    // 45 frames a second every kilobyte here is a garbage collection sooner, and a
    // collection is a long frame.
    const plan = this.plan;
    const many = this.nodes.size > MANY;
    const { s, ox, oy } = plan;
    const w = plan.width, h = plan.height, margin = 60; // a label's reach past the edge
    const nodes = [];
    let points = 0;
    if (this.visible) for (const n of this.nodes.values()) if (n.fix) points += n.trail.length;
    const trail = new Float32Array(2 * points);
    let at = 0;
    for (const name of this.shown.keys()) {
      const n = this.nodes.get(name);
      if (!this.visible || !n?.fix) this.shown.delete(name);
    }
    for (const n of this.visible ? this.nodes.values() : []) {
      if (!n.fix) continue;
      const x = ox + s * n.fix.x_mm, y = oy - s * n.fix.y_mm;
      const following = this.following === n.name;
      const badge = n.stale ? (n.state === "offline" ? "offline" : "stale") : n.quality;
      let d = this.shown.get(n.name);
      if (!d) this.shown.set(n.name, (d = {}));
      d.x = x; d.y = y; d.stale = n.stale; d.following = following; d.badge = badge;
      const trailFrom = at / 2;
      for (const q of n.trail) { trail[at++] = q[0]; trail[at++] = q[1]; }
      const e = n.ellipse;
      const hd = n.pose.heading_deg ?? n.fix.heading_deg;
      nodes.push({
        x, y, colour: n.colour, stale: n.stale, following, name: n.name,
        inView: x > -margin && y > -margin && x < w + margin && y < h + margin,
        trailFrom, trailLen: n.trail.length,
        // screen y is down: the ellipse and the heading turn the other way
        ell: e && e.a > 0 ? [Math.max(e.a * s, 0.5), Math.max(e.b * s, 0.5), (-e.angle * Math.PI) / 180] : null,
        heading: hd === null || hd === undefined ? null : (-hd * Math.PI) / 180, // room bearing, CCW
        // with many nodes the quality line only on the followed one (100 are unreadable)
        badge: !many || following ? badge : null,
      });
    }
    nodes.sort((a, b) => a.following - b.following); // the followed node on top
    this.painter.draw({
      w: plan.bitmapW, h: plan.bitmapH, kx: plan.kx, ky: plan.ky, dpr: plan.dpr, s, ox, oy,
      colours: this.colours, trail, nodes,
    });
  }

  /** The live canvas's RGBA at page pixel (x, y), as painted (for the browser tests). */
  async pixelAt(x, y) {
    const r = this.plan.canvas.getBoundingClientRect();
    return this.painter.pixel(Math.floor((x - r.left) * this.plan.kx), Math.floor((y - r.top) * this.plan.ky));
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
      el("p", { class: "hint" }, "Click a node here or tap it on the plan to follow it; tap it again, drag or zoom the plan to stop."),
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
      // the last known quality, in grey once it is no longer live
      quality: p ? qualityLine(p) : "", qualityClass: `badge ${p && live ? p.quality : ""}`,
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
