// The live map: every node's position, heading, 95 % uncertainty ellipse, fading trail and
// quality badge on the floor plan, from the push socket; a side panel listing the nodes.
// Messages only update the store; drawing happens once per animation frame (Plan.requestFrame)
// for the nodes that changed, so 100 nodes at 6 Hz cost a few element updates per frame.

import { append, el, fmt, svg, colourOf } from "./ui.js";

export const STALE_MS = 2500; // no pose for this long: greyed (the X2 turns at ~6 Hz)
const TRAIL = 48; // trail points kept per node (~8 s at 6 Hz)
const TRAIL_PARTS = 4; // the trail fades in this many steps
const CHI2_95_2DOF = 5.991; // P(chi^2_2 <= 5.991) = 0.95: the 95 % ellipse of a 2-D Gaussian
const ARROW_PX = 20;
// Above this many nodes the trails are drawn as one path per fade step (a few elements to
// paint instead of four per node) and only the followed node shows its quality line.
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

export class LiveMap {
  constructor(plan) {
    this.plan = plan;
    this.nodes = new Map();
    this.dirty = new Set();
    this.following = null;
    this.socketLive = false;
    this.visible = true;
    this.onSelect = () => {};
    plan.addLayer((viewChanged) => this.render(viewChanged));
    plan.onInteract = () => { if (this.following) this.follow(null); };
    // Staleness changes with time alone: look once a second.
    setInterval(() => this._restale(), 1000);
  }

  _node(name) {
    let n = this.nodes.get(name);
    if (!n) {
      n = { name, colour: colourOf(name), pose: null, poseAt: null, status: null, state: "registered", trail: [], times: [], lastSeen: null, el: null, stale: true, hasFix: false };
      this.nodes.set(name, n);
    }
    return n;
  }

  clear() {
    for (const n of this.nodes.values()) { n.el?.g.remove(); n.el?.trail.remove(); }
    this.nodes.clear();
    this.following = null;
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
        n.state = m.state;
        n.lastSeen = Date.now();
        this.dirty.add(n);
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
    for (const n of this.nodes.values()) this.dirty.add(n);
    if (name) {
      const n = this.nodes.get(name);
      if (n?.fix) this.plan.centreOn(n.fix.x_mm, n.fix.y_mm);
    }
    this.plan.requestFrame();
    this.onSelect(name);
  }

  setVisible(v) {
    this.visible = v;
    this.plan.g.nodes.style.display = this.plan.g.trails.style.display = v ? "" : "none";
  }

  render(viewChanged) {
    if (this.following) {
      const f = this.nodes.get(this.following);
      if (f?.fix && this.dirty.has(f)) {
        const [px, py] = this.plan.toScreen(f.fix.x_mm, f.fix.y_mm);
        if (Math.abs(px - this.plan.width / 2) > 0.5 || Math.abs(py - this.plan.height / 2) > 0.5) {
          // recentre without a second frame: shift the view, then draw everything
          this.plan.ox += this.plan.width / 2 - px;
          this.plan.oy += this.plan.height / 2 - py;
          this.plan.viewDirty = true;
          this.plan.frameRequested || this.plan.requestFrame();
        }
      }
    }
    const many = this.nodes.size > MANY;
    if (many !== this.many) {
      this.many = many;
      this.plan.g.nodes.classList.toggle("many", many);
      for (const n of this.nodes.values()) n.el?.trail.replaceChildren();
      this.shared?.remove();
      this.shared = null;
      viewChanged = true;
    }
    const todo = viewChanged ? this.nodes.values() : this.dirty;
    const changed = this.dirty.size > 0 || viewChanged;
    for (const n of todo) this._draw(n);
    this.dirty.clear();
    if (many && changed) this._sharedTrails();
  }

  /** Every node's trail in TRAIL_PARTS paths, one per fade step (many nodes). */
  _sharedTrails() {
    if (!this.shared) {
      this.shared = svg("g", { class: "trail shared", stroke: "#1f5fa8" });
      this.sharedParts = [];
      for (let i = 0; i < TRAIL_PARTS; i++) {
        const p = svg("path", { "stroke-opacity": (0.1 + (0.45 * (i + 1)) / TRAIL_PARTS).toFixed(2), fill: "none" });
        this.sharedParts.push(p);
        this.shared.append(p);
      }
      this.plan.g.trails.append(this.shared);
    }
    const d = Array.from({ length: TRAIL_PARTS }, () => []);
    const per = Math.ceil(TRAIL / TRAIL_PARTS);
    const plan = this.plan;
    for (const n of this.nodes.values()) {
      const t = n.trail;
      if (t.length < 2) continue;
      const start = Math.max(0, t.length - TRAIL);
      for (let i = 0; i < TRAIL_PARTS; i++) {
        const from = start + i * per, to = Math.min(t.length, from + per + 1);
        if (to - from < 2) continue;
        let s = "M";
        for (let k = from; k < to; k++) {
          const [sx, sy] = plan.toScreen(t[k][0], t[k][1]);
          s += `${sx.toFixed(1)},${sy.toFixed(1)}${k + 1 < to ? "L" : ""}`;
        }
        d[i].push(s);
      }
    }
    for (let i = 0; i < TRAIL_PARTS; i++) this.sharedParts[i].setAttribute("d", d[i].join(""));
  }

  _elements(n) {
    if (n.el) return n.el;
    const g = svg("g", { class: "node", "data-node": n.name });
    const ell = svg("ellipse", { class: "ellipse", fill: n.colour, stroke: n.colour });
    const arrow = svg("path", { class: "arrow", d: `M0,0 L${ARROW_PX},0 M${ARROW_PX - 6},-4 L${ARROW_PX},0 L${ARROW_PX - 6},4` });
    const dot = svg("circle", { class: "dot", r: 6, fill: n.colour });
    const label = svg("text", { x: 10, y: -10, fill: n.colour });
    const badge = svg("text", { x: 10, y: 20, class: "q" });
    g.append(ell, arrow, dot, label, badge);
    g.addEventListener("click", () => this.follow(this.following === n.name ? null : n.name));
    const trail = svg("g", { class: "trail", stroke: n.colour });
    const parts = [];
    for (let i = 0; i < TRAIL_PARTS; i++) {
      const pl = svg("polyline", { "stroke-opacity": (0.15 + (0.75 * (i + 1)) / TRAIL_PARTS).toFixed(2) });
      parts.push(pl);
      trail.append(pl);
    }
    this.plan.g.nodes.append(g);
    this.plan.g.trails.append(trail);
    n.el = { g, ell, arrow, dot, label, badge, trail, parts, labelText: "", badgeText: "" };
    return n.el;
  }

  _draw(n) {
    if (!n.fix) return;
    const e = this._elements(n);
    const p = n.fix;
    const plan = this.plan;
    const [px, py] = plan.toScreen(p.x_mm, p.y_mm);
    e.g.setAttribute("transform", `translate(${px.toFixed(2)} ${py.toFixed(2)})`);
    const cls = `node${n.stale ? " stale" : ""}${this.following === n.name ? " following" : ""}`;
    if (e.g.getAttribute("class") !== cls) e.g.setAttribute("class", cls);
    if (p.cov_mm2 && p.cov_mm2.every((v) => v !== null)) {
      const { a, b, angle } = ellipse95(p.cov_mm2);
      e.ell.setAttribute("rx", (a * plan.s).toFixed(2));
      e.ell.setAttribute("ry", (b * plan.s).toFixed(2));
      e.ell.setAttribute("transform", `rotate(${(-angle).toFixed(1)})`);
    } else {
      e.ell.setAttribute("rx", 0);
      e.ell.setAttribute("ry", 0);
    }
    const h = n.pose.heading_deg ?? p.heading_deg;
    e.arrow.style.display = h === null || h === undefined ? "none" : "";
    if (h !== null && h !== undefined) e.arrow.setAttribute("transform", `rotate(${(-h).toFixed(1)})`);
    if (e.labelText !== n.name) { e.label.textContent = e.labelText = n.name; }
    const q = n.stale ? (n.state === "offline" ? "offline" : "stale") : `${n.pose.refs_used.length} refs · ${n.pose.quality}`;
    if (e.badgeText !== q) { e.badge.textContent = e.badgeText = q; }
    if (this.many) return; // trails: _sharedTrails
    // the trail, oldest part faintest
    const t = n.trail;
    const per = Math.ceil(TRAIL / TRAIL_PARTS);
    const start = Math.max(0, t.length - TRAIL);
    for (let i = 0; i < TRAIL_PARTS; i++) {
      const from = start + i * per, to = Math.min(t.length, from + per + 1);
      let pts = "";
      for (let k = from; k < to; k++) {
        const [sx, sy] = plan.toScreen(t[k][0], t[k][1]);
        pts += `${sx.toFixed(1)},${sy.toFixed(1)} `;
      }
      e.parts[i].setAttribute("points", pts);
    }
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
      quality: p ? `${p.quality} · ${p.refs_used.length} refs` : "", qualityClass: `badge ${p ? p.quality : ""}`,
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
