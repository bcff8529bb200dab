// The page: sign-in, the site, the shared floor plan and live map, and the view tabs.
// Each view (map, nodes, setup, calibration, history) is a module whose mount(panel, ctx)
// fills the side panel and returns a clean-up function.

import { api, paths, session, signIn, ApiError } from "./api.js";
import { PushSocket } from "./ws.js";
import { Plan } from "./plan.js";
import { LiveMap } from "./map.js";
import { el, say, attempt } from "./ui.js";
import * as mapView from "./map.js";
import * as nodesView from "./nodes.js";
import * as setupView from "./setup.js";
import * as calibrationView from "./calibration.js";
import * as historyView from "./history.js";
import { loadPlanImage } from "./planimage.js";

const VIEWS = { map: mapView, nodes: nodesView, setup: setupView, calibration: calibrationView, history: historyView };

const plan = new Plan(document.getElementById("plan"), document.getElementById("plan-static"), document.getElementById("plan-live"));
const live = new LiveMap(plan);
const panel = document.getElementById("panel");
const conn = document.getElementById("conn");

const ctx = {
  plan, live, api, paths,
  site: null, // SitePublic
  refs: [],
  nodes: [], // NodePublic of the site
  sites: [],
  view: "map",
  listeners: new Set(), // (msgs) => void, for views that watch the socket
  /** Reload the current site (after an edit) and redraw the view. */
  async reload() { if (ctx.site) await loadSite(ctx.site.name, { keepView: true }); },
  async selectSite(name) { await loadSite(name); },
  async refreshSites() {
    ctx.sites = await api.get("/sites");
    const sel = document.getElementById("site-select");
    sel.replaceChildren(...ctx.sites.map((s) => el("option", { value: s.name }, s.name)));
    if (ctx.site) sel.value = ctx.site.name;
    return ctx.sites;
  },
  corrected: {}, // ref id -> {mm, calibration}: how far the calibration in force moves it
  /** Draw the site's scene: outline, references, calibration points, plan image. */
  drawScene() {
    plan.setScene({ outline: ctx.site?.outline ?? null, refs: ctx.refs, cal: ctx.site?.calibration_points ?? [], image: ctx.site ? loadPlanImage(ctx.site.name) : null, corrected: ctx.corrected });
  },
};
window.lips = ctx; // for the browser tests and the curious

const push = new PushSocket(
  (msgs) => {
    live.handle(msgs);
    let refsChanged = false;
    for (const m of msgs) if (m.type === "reference_revision") refsChanged = true;
    if (refsChanged) refreshRefs();
    for (const fn of ctx.listeners) fn(msgs);
  },
  (state, detail) => {
    const text = { live: "live", stale: "stale", connecting: "connecting…", down: "offline" }[state];
    conn.textContent = detail && state !== "live" ? `${text}: ${detail}` : text;
    conn.className = `conn ${state}`;
    conn.title = state === "live" ? "live data" : "the data shown may be out of date";
    live.setSocketLive(state === "live");
  },
);
push.expectData = () => [...live.nodes.values()].some((n) => n.state === "online");

let refsTimer = null;
function refreshRefs() {
  clearTimeout(refsTimer);
  refsTimer = setTimeout(async () => {
    if (!ctx.site) return;
    const refs = await attempt("Reloading reference points", () => api.get(paths.refs(ctx.site.name)));
    if (refs) { ctx.refs = refs; ctx.drawScene(); }
  }, 200);
}

let unmount = null;
function show(view) {
  ctx.view = view;
  for (const b of document.querySelectorAll("#tabs button")) b.setAttribute("aria-selected", String(b.dataset.view === view));
  if (unmount) unmount();
  unmount = null;
  plan.dragHandler = null;
  plan.clickHandler = null;
  plan.surface.classList.remove("placing");
  live.setVisible(view !== "history");
  panel.replaceChildren();
  if (!session.me) return;
  if (!ctx.site && view !== "setup") {
    panel.append(el("h2", {}, "No site yet"), el("p", {}, "Create one in Setup."));
    return;
  }
  unmount = VIEWS[view].mount(panel, ctx) ?? null;
  if (location.hash !== `#${view}`) history.replaceState(null, "", `#${view}`);
}

async function loadSite(name, { keepView = false } = {}) {
  const [site, refs, nodes, latest] = await Promise.all([
    api.get(paths.site(name)),
    api.get(paths.refs(name)),
    api.get("/nodes", { site: name }),
    api.get("/poses/latest", { site: name }),
  ]);
  const changed = ctx.site?.name !== name;
  ctx.site = site;
  ctx.refs = refs;
  ctx.nodes = nodes;
  ctx.corrected = await correctedRefs(site);
  sessionStorage.setItem("lidar-ips.site", name);
  document.getElementById("site-select").value = name;
  ctx.drawScene();
  if (changed) {
    plan.interacted = false;
    plan.fit();
    live.clear();
    live.seed(nodes, latest);
    push.open(name);
  }
  if (!keepView || changed) show(ctx.view);
}

// A calibration that moves a reference by more than this is shown on the plan: less is
// within what a tape survey gets wrong anyway (mm).
const CORRECTED_MM = 10;

/** The references the site's calibration in force moves (its fitted against its surveyed
 * position), for the plan's highlight: {id: {mm, calibration}}. */
async function correctedRefs(site) {
  const id = site.calibration_in_force;
  if (id === null || id === undefined) return {};
  const cal = await attempt("Reading the calibration in force", () => api.get(paths.cal(site.name, id)));
  const out = {};
  for (const r of cal?.document?.references ?? []) {
    if (!r.xy || !r.surveyed_xy) continue;
    const mm = Math.hypot(r.xy[0] - r.surveyed_xy[0], r.xy[1] - r.surveyed_xy[1]);
    if (mm > CORRECTED_MM) out[r.id] = { mm, calibration: id };
  }
  return out;
}

async function afterSignIn() {
  const me = session.me;
  document.getElementById("who").textContent = `${me.name} · ${me.role}`;
  document.getElementById("sign-out").hidden = false;
  await ctx.refreshSites();
  const wanted = sessionStorage.getItem("lidar-ips.site");
  const first = ctx.sites.find((s) => s.name === wanted) ?? ctx.sites[0];
  if (first) await loadSite(first.name);
  else show("setup");
}

const dialog = document.getElementById("signin");
function askKey(message = "") {
  document.getElementById("signin-error").textContent = message;
  if (!dialog.open) dialog.showModal();
}

document.getElementById("signin-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const key = document.getElementById("key").value.trim();
  try {
    await signIn(key);
  } catch (exc) {
    askKey(exc instanceof ApiError ? `Not signed in: ${exc.describe()}` : String(exc));
    return;
  }
  dialog.close();
  document.getElementById("key").value = "";
  await attempt("Loading the sites", afterSignIn);
});
dialog.addEventListener("cancel", (ev) => ev.preventDefault()); // nothing works signed out

document.getElementById("sign-out").addEventListener("click", () => {
  session.clear();
  session.me = null;
  push.close();
  live.clear();
  ctx.site = null;
  location.hash = "";
  location.reload();
});
document.getElementById("site-select").addEventListener("change", (ev) => attempt("Opening the site", () => loadSite(ev.target.value)));
for (const b of document.querySelectorAll("#tabs button")) b.addEventListener("click", () => show(b.dataset.view));
document.getElementById("fit").addEventListener("click", () => { live.follow(null); plan.fit(); });
document.getElementById("zoom-in").addEventListener("click", () => plan.zoomAt(plan.width / 2, plan.height / 2, 1.4));
document.getElementById("zoom-out").addEventListener("click", () => plan.zoomAt(plan.width / 2, plan.height / 2, 1 / 1.4));

async function boot() {
  const view = location.hash.slice(1);
  if (view in VIEWS) ctx.view = view;
  if (!session.key()) { askKey(); return; }
  try {
    await signIn(session.key());
  } catch (exc) {
    askKey(exc instanceof ApiError ? `Sign in again: ${exc.describe()}` : String(exc));
    return;
  }
  await attempt("Loading the sites", afterSignIn);
}
boot();
