// Painting the live layer from a frame description: trails, 95 % ellipses, heading arrows,
// dots and labels. No DOM: the same code runs in the live layer's worker (liveworker.js, on
// an OffscreenCanvas, so the rasterising is off the page's main thread) and, where a
// browser cannot hand a canvas to a worker, on the page itself.
//
// A frame (built by LiveMap on the main thread, CSS pixels of the plan):
//   { w, h: bitmap size (px); kx, ky: bitmap px per CSS px; dpr: device pixel ratio;
//     s, ox, oy: the view (px/mm, site origin in CSS px; screen y down);
//     colours: { arrow, text, follow, stale };
//     trail: Float32Array of site (x, y) mm pairs, every node's trail one after another;
//     nodes: [{ x, y (CSS px), colour, stale, following, inView,
//               trailFrom, trailLen (points in `trail`),
//               ell: [a_px, b_px, rot_rad] | null, heading: screen radians | null,
//               name, badge: text or null }] } (the followed node last: drawn on top)

export const TRAIL_PARTS = 4; // the trail fades in this many steps
const ARROW_PX = 20;
const DOT_PX = 6;
const LABEL_FONT = "11px system-ui, -apple-system, 'Segoe UI', Roboto, sans-serif";

/** Label bitmaps by device pixel ratio, colour and text (text is the costliest thing to
 * paint; a label's text changes far less often than its position). */
export class Sprites {
  /** @param {(w: number, h: number) => HTMLCanvasElement | OffscreenCanvas} make */
  constructor(make) {
    this.make = make;
    this.cache = new Map();
  }

  get(text, colour, dpr) {
    const key = `${dpr}|${colour}|${text}`;
    let sp = this.cache.get(key);
    if (sp) return sp;
    if (this.cache.size > 2000) this.cache.clear();
    let c = this.make(1, 1);
    let g = c.getContext("2d");
    g.font = LABEL_FONT;
    const w = Math.ceil(g.measureText(text).width + 6), h = 18;
    c = this.make(Math.ceil(w * dpr), Math.ceil(h * dpr));
    g = c.getContext("2d");
    g.scale(dpr, dpr);
    g.font = LABEL_FONT;
    g.lineJoin = "round";
    g.lineWidth = 3;
    g.strokeStyle = "#fff";
    g.fillStyle = colour;
    g.strokeText(text, 3, 13);
    g.fillText(text, 3, 13);
    sp = { c, w, h };
    this.cache.set(key, sp);
    return sp;
  }
}

/** Paint frame `f` on `ctx` (whose canvas is f.w x f.h), the whole layer anew.
 * Chromium paints a canvas in software without a GPU, so the drawing is arranged for the
 * rasteriser: trails as 1 px hairlines (about three times faster than a 2 px stroke, which
 * was two thirds of the layer's raster time), no round joins, no stroked circles (a rim is
 * a larger filled disc, all rims one path), text from cached bitmaps. */
export function paint(ctx, f, sprites) {
  ctx.setTransform(1, 0, 0, 1, 0, 0);
  ctx.clearRect(0, 0, f.w, f.h);
  ctx.setTransform(f.kx, 0, 0, f.ky, 0, 0);
  const { s, ox, oy, trail, nodes, colours } = f;
  const col = (n) => (n.stale ? colours.stale : n.colour);
  // trails: oldest part faintest, one path per node and fade step (a trail may cross the
  // view while its node is outside)
  ctx.lineWidth = 1;
  ctx.lineJoin = "miter";
  ctx.lineCap = "butt";
  for (let i = 0; i < TRAIL_PARTS; i++) {
    ctx.globalAlpha = 0.25 + (0.75 * (i + 1)) / TRAIL_PARTS;
    for (const n of nodes) {
      const per = Math.ceil(n.trailLen / TRAIL_PARTS) || 1;
      const from = i * per, to = Math.min(n.trailLen, from + per + 1);
      if (to - from < 2) continue;
      let k = 2 * (n.trailFrom + from);
      ctx.beginPath();
      ctx.moveTo(ox + s * trail[k], oy - s * trail[k + 1]);
      for (let j = from + 1; j < to; j++) {
        k += 2;
        ctx.lineTo(ox + s * trail[k], oy - s * trail[k + 1]);
      }
      ctx.strokeStyle = col(n);
      ctx.stroke();
    }
  }
  const here = nodes.filter((n) => n.inView);
  // 95 % ellipses: outline only (a translucent fill per node doubles the raster work)
  ctx.globalAlpha = 0.7;
  for (const n of here) {
    if (!n.ell) continue;
    ctx.beginPath();
    ctx.ellipse(n.x, n.y, n.ell[0], n.ell[1], n.ell[2], 0, 2 * Math.PI);
    ctx.strokeStyle = col(n);
    ctx.stroke();
  }
  ctx.globalAlpha = 1;
  // heading arrows, all one path
  ctx.lineWidth = 2;
  ctx.strokeStyle = colours.arrow;
  ctx.beginPath();
  for (const n of here) {
    if (n.heading === null) continue;
    const c = Math.cos(n.heading), sn = Math.sin(n.heading), { x, y } = n;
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
  for (const n of here) {
    if (n.following) continue;
    ctx.moveTo(n.x + DOT_PX + 2, n.y);
    ctx.arc(n.x, n.y, DOT_PX + 2, 0, 2 * Math.PI);
  }
  ctx.fill();
  for (const n of here) {
    if (n.following) {
      ctx.beginPath();
      ctx.arc(n.x, n.y, DOT_PX + 3, 0, 2 * Math.PI);
      ctx.fillStyle = colours.follow;
      ctx.fill();
    }
    ctx.beginPath();
    ctx.arc(n.x, n.y, DOT_PX, 0, 2 * Math.PI);
    ctx.fillStyle = col(n);
    ctx.fill();
  }
  // labels: the name above right, the quality line below (when the frame has it)
  for (const n of here) {
    label(ctx, sprites, f.dpr, n.name, col(n), n.x + 10, n.y - 10);
    if (n.badge !== null) label(ctx, sprites, f.dpr, n.badge, n.stale ? colours.stale : colours.text, n.x + 10, n.y + 20);
  }
}

/** `text` with a white halo, its baseline's left end at (x, y) CSS px. */
function label(ctx, sprites, dpr, text, colour, x, y) {
  const sp = sprites.get(text, colour, dpr);
  ctx.drawImage(sp.c, Math.round(x - 3), Math.round(y - 13), sp.w, sp.h);
}
