// The live layer's painter, in a worker: the page hands it the plan's canvas
// (transferControlToOffscreen) and posts a frame description whenever something changed;
// the worker paints the latest one at its next animation frame (frames that arrive in
// between are skipped, never queued). The page's main thread then spends nothing on
// rasterising 100 nodes, so panning, the side panel and the socket stay responsive.
//
// Messages in: {type: "init", canvas}, {type: "frame", frame} (see livepaint.js),
// {type: "pixel", id, x, y} (bitmap px; for the browser tests), {type: "stats", id}.
// Messages out: {type: "pixel", id, rgba}, {type: "stats", id, paints, paintMs}.

import { paint, Sprites } from "./livepaint.js";

let canvas = null, ctx = null, pending = null, scheduled = false;
let paints = 0, paintMs = 0;
const sprites = new Sprites((w, h) => new OffscreenCanvas(w, h));
const nextFrame = self.requestAnimationFrame ? (fn) => self.requestAnimationFrame(fn) : (fn) => setTimeout(fn, 16);

function flush() {
  scheduled = false;
  if (!pending || !ctx) return;
  const f = pending;
  pending = null;
  if (canvas.width !== f.w) canvas.width = f.w;
  if (canvas.height !== f.h) canvas.height = f.h;
  const t = performance.now();
  paint(ctx, f, sprites);
  paintMs += performance.now() - t;
  paints += 1;
}

self.onmessage = (ev) => {
  const m = ev.data;
  if (m.type === "init") {
    canvas = m.canvas;
    ctx = canvas.getContext("2d");
  } else if (m.type === "frame") {
    pending = m.frame;
    if (!scheduled) {
      scheduled = true;
      nextFrame(flush);
    }
  } else if (m.type === "pixel") {
    flush(); // what the page last asked for
    const rgba = [...ctx.getImageData(m.x, m.y, 1, 1).data];
    self.postMessage({ type: "pixel", id: m.id, rgba });
  } else if (m.type === "stats") {
    self.postMessage({ type: "stats", id: m.id, paints, paintMs });
  }
};
