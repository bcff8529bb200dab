// The floor-plan image (PNG, SVG or JPEG) under the site: placed by clicking two points on
// it and entering the distance between them, where the first lies in the site and the
// bearing of the line, then checked against a third measured distance. The image and its
// placement are kept in this browser's local storage, per site (the gateway stores none).

import { can } from "./api.js";
import { el, guard, say } from "./ui.js";

const SLOT = (site) => `lidar-ips.plan-image.${site}`;

/** The stored image of `site` for Plan.setScene, or null. */
export function loadPlanImage(site) {
  try {
    return JSON.parse(localStorage.getItem(SLOT(site)) ?? "null");
  } catch {
    return null;
  }
}

/**
 * The image-to-site map [a, b, c, d, e, f] (x = a u + c v + e, y = b u + d v + f; u right,
 * v down in image pixels) that puts image point p1 at site point `origin` (mm) and p2 at
 * `distance` mm from it along the room bearing `bearingDeg` (CCW from +x): a rotation, a
 * uniform scale and an offset, with the image's downward v turned into the site's upward y.
 */
export function placeImage(p1, p2, distance, origin, bearingDeg) {
  const wr = p2[0] - p1[0], wi = -(p2[1] - p1[1]); // image vector, y up
  const th = (bearingDeg * Math.PI) / 180;
  const zr = distance * Math.cos(th), zi = distance * Math.sin(th);
  const n = wr * wr + wi * wi;
  if (!(n > 0) || !(distance > 0)) throw new Error("pick two different points and a distance above 0");
  const cr = (zr * wr + zi * wi) / n, ci = (zi * wr - zr * wi) / n; // z / w
  const [u1, v1] = p1;
  return [cr, ci, ci, -cr, origin[0] - (cr * u1 + ci * v1), origin[1] - (ci * u1 - cr * v1)];
}

/** Image pixel of site point (x, y) under map `m`. */
export function imagePixel(m, x, y) {
  const [a, b, c, d, e, f] = m;
  const det = a * d - b * c;
  return [(d * (x - e) - c * (y - f)) / det, (-b * (x - e) + a * (y - f)) / det];
}

export function sitePoint(m, u, v) {
  const [a, b, c, d, e, f] = m;
  return [a * u + c * v + e, b * u + d * v + f];
}

export function mountPlanImage(ctx) {
  const site = ctx.site.name;
  const plan = ctx.plan;
  const state = { picks: [], picking: 0 };
  const file = el("input", { type: "file", id: "plan-image-file", accept: "image/png,image/jpeg,image/svg+xml", "aria-label": "floor-plan image" });
  const status = el("div", { class: "hint", id: "plan-image-status" });
  const dist = el("input", { type: "number", id: "plan-image-distance", step: "1", placeholder: "mm", "aria-label": "distance between the two points (mm)" });
  const x1 = el("input", { type: "number", id: "plan-image-x1", value: 0, "aria-label": "first point x (mm)" });
  const y1 = el("input", { type: "number", id: "plan-image-y1", value: 0, "aria-label": "first point y (mm)" });
  const bearing = el("input", { type: "number", id: "plan-image-bearing", value: 0, step: "0.1", "aria-label": "bearing of the line (deg)" });
  const check = el("input", { type: "number", id: "plan-image-check", placeholder: "mm", "aria-label": "measured distance from the first point to a third (mm)" });
  const opacity = el("input", { type: "range", min: 0.1, max: 1, step: 0.05, value: loadPlanImage(site)?.opacity ?? 0.6, "aria-label": "image opacity" });

  function store(im) {
    try {
      if (im) localStorage.setItem(SLOT(site), JSON.stringify(im));
      else localStorage.removeItem(SLOT(site));
    } catch {
      say("The image is too large for this browser's storage (keep it under about 3 MB)", "error");
      return false;
    }
    ctx.drawScene();
    return true;
  }

  file.addEventListener("change", async () => {
    const f = file.files[0];
    if (!f) return;
    const href = await new Promise((ok, fail) => { const r = new FileReader(); r.onload = () => ok(r.result); r.onerror = fail; r.readAsDataURL(f); });
    const img = new Image();
    img.src = href;
    await img.decode().catch(() => {});
    const width = img.naturalWidth || 1000, height = img.naturalHeight || 1000;
    // Until placed: fitted over the site's extent, unrotated.
    const [bx0, by0, bx1, by1] = plan.bounds();
    const k = Math.min((bx1 - bx0) / width, (by1 - by0) / height) || 1;
    if (store({ href, width, height, m: [k, 0, 0, -k, bx0, by0 + k * height], opacity: Number(opacity.value) })) {
      status.textContent = `${f.name}: ${width} × ${height} px. Now pick two points on it whose distance you know.`;
    }
  });

  const pick = (n, label) => el("button", { id: `plan-image-pick${n}`, onclick: () => {
    if (!loadPlanImage(site)) { say("Upload an image first", "error"); return; }
    state.picking = n;
    plan.surface.classList.add("placing");
    status.textContent = `Click ${label} on the image.`;
    plan.clickHandler = (x, y) => {
      const im = loadPlanImage(site);
      state.picks[n - 1] = imagePixel(im.m, x, y);
      plan.surface.classList.remove("placing");
      status.textContent = `Point ${n} at image pixel (${state.picks[n - 1].map((v) => v.toFixed(0)).join(", ")}).`;
      drawPicks();
      plan.clickHandler = previous;
    };
  } }, label);
  const previous = plan.clickHandler;

  function drawPicks() {
    const im = loadPlanImage(site);
    plan.g.placement.replaceChildren();
    if (!im) return;
    state.picks.forEach((p, i) => {
      if (!p) return;
      const [px, py] = plan.toScreen(...sitePoint(im.m, p[0], p[1]));
      const c = document.createElementNS("http://www.w3.org/2000/svg", "circle");
      c.setAttribute("cx", px); c.setAttribute("cy", py); c.setAttribute("r", 5);
      const t = document.createElementNS("http://www.w3.org/2000/svg", "text");
      t.setAttribute("x", px + 7); t.setAttribute("y", py - 7); t.textContent = String(i + 1);
      plan.g.placement.append(c, t);
    });
  }
  const dropLayer = plan.addLayer((viewChanged) => { if (viewChanged) drawPicks(); });

  const place = el("button", { class: "primary", id: "plan-image-place", onclick: () => {
    const im = loadPlanImage(site);
    if (!im || !state.picks[0] || !state.picks[1]) { say("Upload an image and pick points 1 and 2 first", "error"); return; }
    try {
      im.m = placeImage(state.picks[0], state.picks[1], Number(dist.value), [Number(x1.value), Number(y1.value)], Number(bearing.value));
    } catch (exc) { say(String(exc.message), "error"); return; }
    if (store(im)) {
      status.textContent = `Placed: ${(Math.hypot(im.m[0], im.m[1])).toFixed(2)} mm per image pixel.`;
      drawPicks();
    }
  } }, "Place");
  const verify = el("button", { id: "plan-image-verify", onclick: () => {
    const im = loadPlanImage(site);
    if (!im || !state.picks[0] || !state.picks[2]) { say("Pick points 1 and 3 first", "error"); return; }
    const a = sitePoint(im.m, ...state.picks[0]), b = sitePoint(im.m, ...state.picks[2]);
    const got = Math.hypot(b[0] - a[0], b[1] - a[1]), want = Number(check.value);
    const diff = got - want;
    status.textContent = `Check: 1 to 3 is ${got.toFixed(0)} mm on the placed image, ${want.toFixed(0)} mm measured: ${diff >= 0 ? "+" : ""}${diff.toFixed(0)} mm (${((100 * diff) / want).toFixed(1)} %).`;
    status.dataset.checkErrorMm = diff.toFixed(1);
  } }, "Check");
  const remove = el("button", { onclick: () => { store(null); state.picks = []; drawPicks(); status.textContent = "Image removed."; } }, "Remove image");
  opacity.addEventListener("input", () => { const im = loadPlanImage(site); if (im) { im.opacity = Number(opacity.value); plan.g.image.replaceChildren(); store(im); } });
  const why = can("viewer") ? null : guard("viewer", file);
  const nodes = [
    el("h3", {}, "Floor-plan image"),
    el("p", { class: "hint" }, "Kept in this browser only. Upload, pick two points you measured between, give the distance, where point 1 is in the site (mm) and the room bearing from 1 to 2; then check with a third."),
    el("div", { class: "row" }, file),
    el("div", { class: "row" }, pick(1, "Point 1"), pick(2, "Point 2"), el("label", {}, "distance", dist, "mm")),
    el("div", { class: "row" }, el("label", {}, "point 1 at x", x1), el("label", {}, "y", y1), el("label", {}, "bearing 1→2", bearing, "°"), place),
    el("div", { class: "row" }, pick(3, "Point 3"), el("label", {}, "measured 1→3", check, "mm"), verify),
    el("div", { class: "row" }, el("label", {}, "opacity", opacity), remove),
    status, why,
  ];
  const cleanup = () => { dropLayer(); plan.g.placement.replaceChildren(); };
  return { nodes, cleanup };
}
