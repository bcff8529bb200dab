// The Setup view: create a site, add, drag and edit reference points and calibration points
// (numbers editable precisely), see a reference's revisions, place a floor-plan image.
// Reference points change one at a time (each change a revision); calibration points are
// part of the site document, so they are saved by replacing the document.

import { api, paths, can } from "./api.js";
import { append, el, guard, attempt, say, fmt } from "./ui.js";
import { mountPlanImage } from "./planimage.js";

const num = (v) => (v === "" || v === null || v === undefined ? null : Number(v));
const r1 = (v) => Math.round(v * 10) / 10;

function freeId(taken, prefix = "") {
  for (let i = 0; i < 26 * 27; i++) {
    const id = prefix + (i < 26 ? String.fromCharCode(65 + i) : String.fromCharCode(65 + Math.floor(i / 26) - 1) + String.fromCharCode(65 + (i % 26)));
    if (!taken.has(id)) return id;
  }
  return `${prefix}${Date.now()}`;
}

/** A new site document: a W x D mm rectangle with three poles to drag to their places. */
export function starterDocument(name, w, d) {
  const m = Math.min(300, w / 4, d / 4);
  return {
    name,
    outline: [[0, 0], [w, 0], [w, d], [0, d]],
    reference_points: [
      { id: "A", kind: "pole", x: m, y: m, radius_mm: 25 },
      { id: "B", kind: "pole", x: w - m, y: m, radius_mm: 25 },
      { id: "C", kind: "pole", x: w / 2, y: d - m, radius_mm: 25 },
    ],
    calibration_points: [],
    nodes: [],
  };
}

function createSection(ctx) {
  const name = el("input", { id: "new-site-name", placeholder: "room-209", "aria-label": "site name" });
  const w = el("input", { id: "new-site-w", type: "number", value: 6, step: "0.01", min: "0.5", "aria-label": "width (m)" });
  const d = el("input", { id: "new-site-d", type: "number", value: 4, step: "0.01", min: "0.5", "aria-label": "depth (m)" });
  const create = el("button", { class: "primary", id: "create-site", onclick: () => attempt("Creating the site", async () => {
    const n = name.value.trim();
    if (!n) { say("Give the site a name", "error"); return; }
    await api.post("/sites", starterDocument(n, Number(w.value) * 1000, Number(d.value) * 1000));
    say(`Site ${n} created with three poles: drag them to their surveyed places`);
    await ctx.refreshSites();
    await ctx.selectSite(n);
  }) }, "Create");
  const file = el("input", { type: "file", accept: ".json,.yaml,.yml", "aria-label": "site document" });
  file.addEventListener("change", () => attempt("Importing the site document", async () => {
    const f = file.files[0];
    if (!f) return;
    const text = await f.text();
    const yaml = /\.ya?ml$/i.test(f.name);
    const body = yaml ? text : JSON.parse(text);
    const res = yaml ? await api.postText("/sites", body, "application/yaml") : await api.post("/sites", body);
    await ctx.refreshSites();
    await ctx.selectSite(res.site.name);
    say(`Site ${res.site.name} imported`);
  }));
  const why = guard("operator", name, w, d, create, file);
  return [
    el("h3", {}, "New site"),
    el("div", { class: "row" }, name, el("label", {}, w, "m ×"), el("label", {}, d, "m"), create),
    el("div", { class: "row" }, el("label", {}, "or import a site document ", file)),
    why,
  ];
}

export function mount(box, ctx) {
  append(box, el("h2", {}, ctx.site ? `Setup of ${ctx.site.name}` : "Setup"));
  if (!ctx.site) { append(box, ...createSection(ctx)); return null; }
  const site = ctx.site.name;
  const editable = can("operator");
  const plan = ctx.plan;
  const revisions = el("div", { id: "revisions" });
  let adding = null; // "pole", "plate" or "cal"

  // ---------------------------------------------------------------- drag and click on the plan
  plan.dragHandler = {
    can: (id) => editable && (id.startsWith("ref:") || id.startsWith("cal:")),
    move(id, x, y) {
      const item = find(id);
      if (!item) return;
      item.x_mm = x;
      item.y_mm = y;
      plan.selected = id;
      plan.changed();
    },
    end: (id, x, y) => attempt(`Moving ${id.slice(4)}`, async () => {
      try {
        if (id.startsWith("ref:")) {
          await api.patch(paths.ref(site, id.slice(4)), { x_mm: r1(x), y_mm: r1(y), note: "moved on the floor plan" });
        } else {
          await saveCalPoints((pts) => pts.map((p) => (p.id === id.slice(4) ? { ...p, x: r1(x), y: r1(y) } : p)));
        }
      } finally {
        await ctx.reload();
        fillTables();
      }
    }),
  };
  plan.clickHandler = (x, y, target) => {
    if (adding) { place(adding, x, y); return; }
    const g = target?.closest?.("[data-drag]");
    if (g) select(g.dataset.drag);
  };

  function find(id) {
    const key = id.slice(4);
    return id.startsWith("ref:") ? ctx.refs.find((r) => r.id === key) : ctx.site.calibration_points.find((c) => c.id === key);
  }

  function select(id) {
    plan.selected = id;
    plan.changed();
    for (const tr of box.querySelectorAll("tr[data-item]")) tr.classList.toggle("selected", tr.dataset.item === id);
    if (id.startsWith("ref:")) showRevisions(id.slice(4));
  }

  async function showRevisions(ref) {
    const revs = await attempt(`Revisions of ${ref}`, () => api.get(`${paths.ref(site, ref)}/revisions`));
    if (!revs) return;
    revisions.replaceChildren(el("h3", {}, `Revisions of ${ref}`), el("table", {}, el("tbody", {}, revs.slice().reverse().map((r) =>
      el("tr", { class: r.source === "rpum" || r.source === "calibration" ? "moved" : "" },
        el("td", {}, `#${r.revision}`), el("td", {}, r.deleted ? "deleted" : `(${fmt.mm(r.x_mm)}, ${fmt.mm(r.y_mm)})`),
        el("td", {}, r.source, r.author ? ` · ${r.author}` : ""), el("td", { class: "hint" }, fmt.time(r.created_at), r.note ? ` · ${r.note}` : ""))))));
  }

  async function place(kind, x, y) {
    adding = null;
    plan.surface.classList.remove("placing");
    addHint.textContent = "";
    if (kind === "cal") {
      const id = freeId(new Set(ctx.site.calibration_points.map((c) => c.id)), "P");
      await attempt("Adding a calibration point", () => saveCalPoints((pts) => [...pts, { id, x: r1(x), y: r1(y) }]));
    } else {
      const id = freeId(new Set(ctx.refs.map((r) => r.id)));
      const body = { id, kind, x_mm: r1(x), y_mm: r1(y), note: "placed on the floor plan" };
      if (kind === "pole") body.radius_mm = 25;
      else body.facing_deg = 0;
      await attempt(`Adding reference ${id}`, () => api.post(paths.refs(site), body));
    }
    await ctx.reload();
    fillTables();
  }

  async function saveCalPoints(change) {
    const doc = await api.get(`${paths.site(site)}/document`);
    doc.calibration_points = change(doc.calibration_points ?? []);
    await api.put(paths.site(site), doc);
  }

  // ---------------------------------------------------------------- tables
  const refBody = el("tbody");
  const calBody = el("tbody");
  function fillTables() {
    refBody.replaceChildren(...ctx.refs.map((r) => {
      const x = el("input", { type: "number", step: "0.1", value: r1(r.x_mm), "aria-label": `${r.id} x` });
      const y = el("input", { type: "number", step: "0.1", value: r1(r.y_mm), "aria-label": `${r.id} y` });
      const extra = r.kind === "pole"
        ? el("input", { type: "number", step: "0.1", value: r.radius_mm, title: "radius mm", "aria-label": `${r.id} radius` })
        : el("input", { type: "number", step: "0.1", value: r.facing_deg, title: "facing ° (CCW from +x)", "aria-label": `${r.id} facing` });
      const save = el("button", { onclick: () => attempt(`Saving ${r.id}`, async () => {
        const body = { x_mm: num(x.value), y_mm: num(y.value), note: "edited in the setup table" };
        body[r.kind === "pole" ? "radius_mm" : "facing_deg"] = num(extra.value);
        await api.patch(paths.ref(site, r.id), body);
        await ctx.reload();
        fillTables();
        say(`${r.id} saved`);
      }) }, "Save");
      const del = el("button", { title: "delete", onclick: () => attempt(`Deleting ${r.id}`, async () => {
        if (!confirm(`Delete reference ${r.id}?`)) return;
        await api.del(paths.ref(site, r.id));
        await ctx.reload();
        fillTables();
      }) }, "✕");
      guard("operator", x, y, extra, save, del);
      const moved = r.source === "rpum" || r.source === "calibration";
      return el("tr", { dataset: { item: `ref:${r.id}` }, class: moved ? "moved" : "" },
        el("td", { onclick: () => select(`ref:${r.id}`), style: "cursor:pointer" }, el("b", {}, r.id), el("div", { class: "hint" }, `${r.kind} · rev ${r.revision}${moved ? ` · ${r.source}` : ""}`)),
        el("td", {}, x), el("td", {}, y), el("td", {}, extra), el("td", {}, save, del));
    }));
    calBody.replaceChildren(...ctx.site.calibration_points.map((c) => {
      const x = el("input", { type: "number", step: "0.1", value: r1(c.x_mm), "aria-label": `${c.id} x` });
      const y = el("input", { type: "number", step: "0.1", value: r1(c.y_mm), "aria-label": `${c.id} y` });
      const save = el("button", { onclick: () => attempt(`Saving point ${c.id}`, async () => {
        await saveCalPoints((pts) => pts.map((p) => (p.id === c.id ? { ...p, x: num(x.value), y: num(y.value) } : p)));
        await ctx.reload();
        fillTables();
      }) }, "Save");
      const del = el("button", { title: "delete", onclick: () => attempt(`Deleting point ${c.id}`, async () => {
        await saveCalPoints((pts) => pts.filter((p) => p.id !== c.id));
        await ctx.reload();
        fillTables();
      }) }, "✕");
      guard("operator", x, y, save, del);
      return el("tr", { dataset: { item: `cal:${c.id}` } }, el("td", {}, el("b", {}, c.id)), el("td", {}, x), el("td", {}, y), el("td", {}, save, del));
    }));
  }

  const addHint = el("span", { class: "hint" });
  const adder = (kind, label) => {
    const b = el("button", { onclick: () => {
      adding = kind;
      plan.surface.classList.add("placing");
      addHint.textContent = `Click on the plan where the ${label} goes.`;
    } }, `Add ${label}`);
    return b;
  };
  const addPole = adder("pole", "pole"), addPlate = adder("plate", "plate"), addCal = adder("cal", "calibration point");
  const why = guard("operator", addPole, addPlate, addCal);

  append(box, 
    el("p", { class: "hint" }, editable ? "Drag a reference or calibration point on the plan, or type its numbers (mm, room frame). Each change of a reference is kept as a revision." : ""),
    why,
    el("h3", {}, "Reference points"),
    el("div", { class: "row" }, addPole, addPlate, addHint),
    el("table", {}, el("thead", {}, el("tr", {}, el("th", {}, "id"), el("th", {}, "x mm"), el("th", {}, "y mm"), el("th", {}, "r / facing"), el("th"))), refBody),
    revisions,
    el("h3", {}, "Calibration points"),
    el("div", { class: "row" }, addCal),
    el("table", {}, el("thead", {}, el("tr", {}, el("th", {}, "id"), el("th", {}, "x mm"), el("th", {}, "y mm"), el("th"))), calBody),
  );
  fillTables();
  const image = mountPlanImage(ctx);
  append(box, ...image.nodes);
  append(box, ...createSection(ctx));
  return () => {
    image.cleanup();
    plan.selected = null;
    plan.changed();
  };
}
