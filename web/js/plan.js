// The floor plan in screen pixels, drawn from site millimetres through the view (s px/mm,
// site origin at screen (ox, oy), y up on the floor plan and down on the screen). Three
// stacked surfaces: the site's SVG (outline, grid, references, calibration points; redrawn
// on pan and zoom only, and the target of the editing gestures), a canvas for the live
// nodes (redrawn whole in one frame: 100 moving nodes cost one bitmap, not hundreds of SVG
// elements to restyle and repaint) and a top SVG for replay and placement marks. Everything
// is drawn in screen coordinates (so markers keep their size at any zoom), at most once per
// animation frame: layers ask with requestFrame() and render together.

import { svg } from "./ui.js";

const MIN_S = 0.005, MAX_S = 5; // px/mm: 200 m to 0.2 m across a 1000 px plan
const NICE = [1, 2, 5];

/** The largest 1, 2 or 5 x 10^k mm that is at most `px` pixels at `s` px/mm. */
export function niceLength(px, s) {
  const raw = px / s;
  const p = 10 ** Math.floor(Math.log10(raw));
  let best = p;
  for (const n of NICE) if (n * p <= raw) best = n * p;
  return best;
}

export function lengthLabel(mm) {
  return mm >= 1000 ? `${mm / 1000} m` : mm >= 10 ? `${mm / 10} cm` : `${mm} mm`;
}

export class Plan {
  /** `root`: the SVG on top; `under`: the site's SVG beneath; `canvas`: the live layer between. */
  constructor(root, under, canvas) {
    this.root = root;
    this.under = under;
    this.canvas = canvas;
    this.dpr = 1; // device pixels per CSS pixel when the canvas was sized
    this.kx = 1; // the canvas's bitmap pixels per CSS pixel, across and down
    this.ky = 1;
    this.bitmapW = 1; // the size the canvas's bitmap should have, px
    this.bitmapH = 1;
    this.offscreen = false; // a worker owns the canvas (and sizes it from bitmapW, bitmapH)
    this.surface = root.parentElement; // takes the pointer events of both
    this.s = 0.1;
    this.ox = 40;
    this.oy = 400;
    this.scene = { outline: null, refs: [], cal: [], image: null, corrected: {} };
    this.selected = null; // "ref:A" or "cal:M"
    this.layers = [];
    this.viewDirty = true;
    this.frameRequested = false;
    this.interacted = false;
    this.dragHandler = null; // {can(id), move(id, x, y), end(id, x, y)}
    this.clickHandler = null; // (x_mm, y_mm, target) => void
    this.tapHandler = null; // (px, py) => true when the live layer took the tap (a node)
    this.onInteract = () => {};
    this.beforeFrame = () => {}; // may move the view before this frame draws (following)
    this.g = {};
    for (const name of ["grid", "image", "outline", "axes", "cal", "refs", "hud"]) {
      this.g[name] = under.appendChild(svg("g", { class: name }));
    }
    for (const name of ["replay", "placement"]) {
      this.g[name] = root.appendChild(svg("g", { class: name }));
    }
    this._gestures();
    new ResizeObserver(() => {
      if (!this.interacted) this.fit();
      else this.changed();
    }).observe(this.surface);
    this._watchPixelRatio();
  }

  /** Redraw when the device pixel ratio changes (browser zoom, a window moved to another
   * screen): the canvas's bitmap is sized for one ratio. */
  _watchPixelRatio() {
    const dpr = window.devicePixelRatio || 1;
    matchMedia(`(resolution: ${dpr}dppx)`).addEventListener("change", () => {
      this.changed();
      this._watchPixelRatio();
    }, { once: true });
  }

  get width() { return this.surface.clientWidth; }
  get height() { return this.surface.clientHeight; }

  toScreen(x, y) { return [this.ox + this.s * x, this.oy - this.s * y]; }
  toSite(px, py) { return [(px - this.ox) / this.s, (this.oy - py) / this.s]; }

  /** Set the view: `s` px/mm, the site origin at screen pixel (ox, oy). */
  setView(s, ox, oy) {
    this.s = Math.min(MAX_S, Math.max(MIN_S, s));
    this.ox = ox;
    this.oy = oy;
    this.changed();
  }

  changed() {
    this.viewDirty = true;
    this.requestFrame();
  }

  zoomAt(px, py, factor) {
    const s = Math.min(MAX_S, Math.max(MIN_S, this.s * factor));
    const k = s / this.s;
    this.setView(s, px - (px - this.ox) * k, py - (py - this.oy) * k);
  }

  centreOn(x, y) {
    this.setView(this.s, this.width / 2 - this.s * x, this.height / 2 + this.s * y);
  }

  /** The scene's extent in mm: [xmin, ymin, xmax, ymax] (outline, references, points). */
  bounds() {
    const pts = [...(this.scene.outline ?? [])];
    for (const r of this.scene.refs) pts.push([r.x_mm, r.y_mm]);
    for (const c of this.scene.cal) pts.push([c.x_mm, c.y_mm]);
    if (!pts.length) return [0, 0, 5000, 5000];
    const xs = pts.map((p) => p[0]), ys = pts.map((p) => p[1]);
    return [Math.min(...xs), Math.min(...ys), Math.max(...xs), Math.max(...ys)];
  }

  /** Fit the whole site in view with a margin. */
  fit() {
    const [x0, y0, x1, y1] = this.bounds();
    const w = this.width, h = this.height;
    if (!w || !h) return;
    const m = 48;
    const s = Math.min((w - 2 * m) / Math.max(x1 - x0, 1), (h - 2 * m) / Math.max(y1 - y0, 1));
    const cx = (x0 + x1) / 2, cy = (y0 + y1) / 2;
    this.setView(s, w / 2 - s * cx, h / 2 + s * cy);
  }

  setScene(scene) {
    Object.assign(this.scene, scene);
    this.changed();
  }

  /** A layer: render(viewChanged) is called in the next animation frame after requestFrame. */
  addLayer(render) { this.layers.push(render); return () => { this.layers = this.layers.filter((r) => r !== render); }; }

  requestFrame() {
    if (this.frameRequested) return;
    this.frameRequested = true;
    requestAnimationFrame(() => this._frame());
  }

  _frame() {
    this.frameRequested = false;
    this.beforeFrame();
    const viewChanged = this.viewDirty;
    this.viewDirty = false;
    if (viewChanged) { this._sizeCanvas(); this._drawStatic(); }
    for (const render of this.layers) render(viewChanged);
  }

  /** The canvas's bitmap at the plan's size times the device pixel ratio (sharp lines on
   * a high-DPI screen), and the scale from CSS to bitmap pixels it gives: the CSS box may be
   * a fraction of a pixel wide, the bitmap cannot. */
  _sizeCanvas() {
    const dpr = window.devicePixelRatio || 1;
    const box = this.canvas.getBoundingClientRect();
    const cw = box.width || this.width, ch = box.height || this.height;
    const w = Math.max(1, Math.round(cw * dpr)), h = Math.max(1, Math.round(ch * dpr));
    if (!this.offscreen && (this.canvas.width !== w || this.canvas.height !== h)) {
      this.canvas.width = w;
      this.canvas.height = h;
    }
    this.bitmapW = w;
    this.bitmapH = h;
    this.dpr = dpr;
    this.kx = w / cw;
    this.ky = h / ch;
  }

  // ------------------------------------------------------------------ static layers

  _drawStatic() {
    const { g } = this;
    for (const k of ["grid", "outline", "axes", "cal", "refs", "hud"]) g[k].replaceChildren();
    const step = niceLength(90, this.s);
    this._grid(step);
    const o = this.scene.outline;
    if (o && o.length >= 3) {
      const pts = o.map(([x, y]) => this.toScreen(x, y).map((v) => v.toFixed(1)).join(",")).join(" ");
      g.outline.append(svg("polygon", { points: pts }));
    }
    this._axes();
    for (const c of this.scene.cal) this._calPoint(c);
    for (const r of this.scene.refs) this._ref(r);
    this._scaleBar(step);
    this._image();
  }

  _grid(step) {
    const [x0, y1] = this.toSite(0, 0), [x1, y0] = this.toSite(this.width, this.height);
    const n = (x1 - x0) / step + (y1 - y0) / step;
    if (n > 400) return;
    for (let x = Math.ceil(x0 / step) * step; x <= x1; x += step) {
      const [px] = this.toScreen(x, 0);
      this.g.grid.append(svg("line", { x1: px, x2: px, y1: 0, y2: this.height }));
    }
    for (let y = Math.ceil(y0 / step) * step; y <= y1; y += step) {
      const [, py] = this.toScreen(0, y);
      this.g.grid.append(svg("line", { x1: 0, x2: this.width, y1: py, y2: py }));
    }
  }

  _axes() {
    const [px, py] = this.toScreen(0, 0);
    const a = this.g.axes, L = 56;
    a.append(svg("line", { class: "axis-x", x1: px, y1: py, x2: px + L, y2: py, "marker-end": "" }));
    a.append(svg("path", { class: "axis-x", d: `M${px + L - 6},${py - 4} L${px + L},${py} L${px + L - 6},${py + 4}`, fill: "none" }));
    a.append(svg("line", { class: "axis-y", x1: px, y1: py, x2: px, y2: py - L }));
    a.append(svg("path", { class: "axis-y", d: `M${px - 4},${py - L + 6} L${px},${py - L} L${px + 4},${py - L + 6}`, fill: "none" }));
    const t = (x, y, s) => { const e = svg("text", { class: "axis-label", x, y }); e.textContent = s; a.append(e); };
    t(px + L + 4, py + 4, "x");
    t(px - 4, py - L - 6, "y");
    t(px + 4, py + 14, "0");
  }

  _ref(r) {
    const [px, py] = this.toScreen(r.x_mm, r.y_mm);
    const id = `ref:${r.id}`;
    // moved by RPUM or a calibration: a revision of its own, or the calibration in force
    const corrected = this.scene.corrected?.[r.id];
    const moved = r.source === "rpum" || r.source === "calibration" || corrected !== undefined;
    const g = svg("g", { class: `ref${moved ? " moved" : ""}${this.selected === id ? " selected" : ""}`, "data-id": r.id, "data-x": px, "data-y": py, "data-drag": id });
    const why = [r.source === "rpum" || r.source === "calibration" ? `revision ${r.revision} by ${r.source}` : null,
      corrected ? `calibration #${corrected.calibration} moves it by ${Math.round(corrected.mm)} mm` : null].filter(Boolean);
    if (why.length) {
      const title = svg("title");
      title.textContent = `${r.id}: ${why.join("; ")}`;
      g.append(title);
    }
    if (r.kind === "pole") {
      const rr = Math.max(5, (r.radius_mm ?? 25) * this.s);
      g.append(svg("circle", { class: "halo", cx: px, cy: py, r: rr + 5 }));
      g.append(svg("circle", { class: "mark", cx: px, cy: py, r: rr }));
    } else {
      const f = ((r.facing_deg ?? 0) * Math.PI) / 180;
      const half = Math.max(6, ((r.width_mm ?? 160) * this.s) / 2);
      const dx = -Math.sin(f) * half, dy = -Math.cos(f) * half; // along the face, screen y down
      g.append(svg("circle", { class: "halo", cx: px, cy: py, r: half + 6 }));
      g.append(svg("line", { class: "plate", x1: px - dx, y1: py - dy, x2: px + dx, y2: py + dy }));
      g.append(svg("line", { class: "facing", x1: px, y1: py, x2: px + Math.cos(f) * 12, y2: py - Math.sin(f) * 12 }));
      // a wide invisible hit area so a thin plate is easy to grab
      g.append(svg("circle", { cx: px, cy: py, r: Math.max(10, half), fill: "transparent" }));
    }
    const t = svg("text", { x: px + 9, y: py - 9 });
    t.textContent = r.id;
    g.append(t);
    this.g.refs.append(g);
  }

  _calPoint(c) {
    const [px, py] = this.toScreen(c.x_mm, c.y_mm);
    const id = `cal:${c.id}`;
    const g = svg("g", { class: `cal${this.selected === id ? " selected" : ""}`, "data-id": c.id, "data-x": px, "data-y": py, "data-drag": id });
    g.append(svg("circle", { class: "halo", cx: px, cy: py, r: 11 }));
    g.append(svg("circle", { class: "mark", cx: px, cy: py, r: 7, fill: "transparent" }));
    g.append(svg("path", { class: "mark", d: `M${px - 7},${py} H${px + 7} M${px},${py - 7} V${py + 7}` }));
    const t = svg("text", { x: px + 9, y: py + 15 });
    t.textContent = c.id;
    g.append(t);
    this.g.cal.append(g);
  }

  _scaleBar(step) {
    const x = 16, y = this.height - 18, len = step * this.s;
    const h = this.g.hud;
    const bar = svg("g", { class: "scalebar" });
    bar.append(svg("line", { x1: x, y1: y, x2: x + len, y2: y }));
    bar.append(svg("line", { x1: x, y1: y - 5, x2: x, y2: y + 3 }));
    bar.append(svg("line", { x1: x + len, y1: y - 5, x2: x + len, y2: y + 3 }));
    const t = svg("text", { x: x + len + 6, y: y + 4 });
    t.textContent = lengthLabel(step);
    bar.append(t);
    bar.dataset.mm = step;
    bar.dataset.px = len;
    h.append(bar);
  }

  /** The floor-plan image: `scene.image` = {href, width, height, m: [a, b, c, d, e, f]}
   * mapping image pixels to site mm (x = a u + c v + e, y = b u + d v + f). */
  _image() {
    const im = this.scene.image;
    const layer = this.g.image;
    if (!im) { layer.replaceChildren(); return; }
    let node = layer.firstChild;
    if (!node || node.getAttribute("href") !== im.href) {
      node = svg("image", { href: im.href, width: im.width, height: im.height, opacity: im.opacity ?? 0.6, preserveAspectRatio: "none" });
      layer.replaceChildren(node);
    }
    const [a, b, c, d, e, f] = im.m;
    const s = this.s;
    // screen = (ox + s x, oy - s y) composed with the image-to-site map
    node.setAttribute("transform", `matrix(${s * a} ${-s * b} ${s * c} ${-s * d} ${this.ox + s * e} ${this.oy - s * f})`);
  }

  // ------------------------------------------------------------------ gestures

  _local(ev) {
    const r = this.surface.getBoundingClientRect();
    return [ev.clientX - r.left, ev.clientY - r.top];
  }

  _gestures() {
    const root = this.surface;
    const pointers = new Map();
    let drag = null, down = null, pinch = null;
    const pos = document.getElementById("cursor-pos");

    root.addEventListener("pointerdown", (ev) => {
      if (ev.pointerType === "mouse" && ev.button !== 0) return;
      if (ev.target.closest?.("button, .plan-tools")) return; // the plan's own buttons
      const [px, py] = this._local(ev);
      const target = ev.target.closest?.("[data-drag]");
      const id = target?.dataset.drag;
      root.setPointerCapture(ev.pointerId);
      if (id && this.dragHandler?.can(id) && pointers.size === 0) {
        drag = { id, pointerId: ev.pointerId, moved: false, target };
        return;
      }
      pointers.set(ev.pointerId, [px, py]);
      down = pointers.size === 1 ? { px, py, target, moved: false } : null;
      if (pointers.size === 2) {
        const [a, b] = [...pointers.values()];
        pinch = { d: Math.hypot(a[0] - b[0], a[1] - b[1]), m: [(a[0] + b[0]) / 2, (a[1] + b[1]) / 2] };
      }
      root.classList.add("panning");
    });
    root.addEventListener("pointermove", (ev) => {
      const [px, py] = this._local(ev);
      const [x, y] = this.toSite(px, py);
      if (pos) pos.textContent = `x ${Math.round(x)} mm, y ${Math.round(y)} mm`;
      if (drag && ev.pointerId === drag.pointerId) {
        drag.moved = true;
        this.dragHandler.move(drag.id, x, y);
        return;
      }
      if (!pointers.has(ev.pointerId)) return;
      const prev = pointers.get(ev.pointerId);
      pointers.set(ev.pointerId, [px, py]);
      if (pointers.size === 1) {
        if (down && Math.hypot(px - down.px, py - down.py) < 4 && !down.moved) return;
        if (down) down.moved = true;
        this._interact();
        this.setView(this.s, this.ox + px - prev[0], this.oy + py - prev[1]);
      } else if (pointers.size === 2 && pinch) {
        const [a, b] = [...pointers.values()];
        const d = Math.hypot(a[0] - b[0], a[1] - b[1]);
        const m = [(a[0] + b[0]) / 2, (a[1] + b[1]) / 2];
        this._interact();
        this.setView(this.s, this.ox + m[0] - pinch.m[0], this.oy + m[1] - pinch.m[1]);
        this.zoomAt(m[0], m[1], d / Math.max(pinch.d, 1));
        pinch = { d, m };
      }
    });
    const up = (ev) => {
      if (drag && ev.pointerId === drag.pointerId) {
        const [x, y] = this.toSite(...this._local(ev));
        const d = drag;
        drag = null;
        if (d.moved) this.dragHandler.end(d.id, x, y);
        else this.clickHandler?.(x, y, d.target);
        return;
      }
      if (!pointers.has(ev.pointerId)) return;
      pointers.delete(ev.pointerId);
      if (pointers.size < 2) pinch = null;
      if (pointers.size === 0) {
        root.classList.remove("panning");
        if (down && !down.moved && ev.type === "pointerup") {
          const [px, py] = this._local(ev);
          // Placing something, or a point under the pointer in a view that handles points
          // (setup, calibration), is the view's tap; otherwise a live node's (following).
          const onPoint = down.target?.closest?.("[data-drag]");
          const viewFirst = this.clickHandler && (onPoint || root.classList.contains("placing"));
          if (viewFirst || !this.tapHandler?.(px, py)) this.clickHandler?.(...this.toSite(px, py), down.target);
        }
        down = null;
      }
    };
    root.addEventListener("pointerup", up);
    root.addEventListener("pointercancel", up);
    root.addEventListener("wheel", (ev) => {
      ev.preventDefault();
      const [px, py] = this._local(ev);
      this._interact();
      this.zoomAt(px, py, Math.exp(-ev.deltaY * 0.0015));
    }, { passive: false });
  }

  _interact() {
    this.interacted = true;
    this.onInteract();
  }
}
