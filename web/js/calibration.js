// The Calibration view: the wizard over the gateway's calibration runs. Pick a node and the
// calibration point it stands on, collect (a progress bar counts scans to the target, the
// ranges and residuals per reference as they arrive), move it to the next point, finish,
// review the report (before and after per point, per reference bias and residual), apply.

import { api, paths } from "./api.js";
import { append, replace, el, guard, attempt, say, fmt } from "./ui.js";

const POLL_MS = 700;

export function mount(box, ctx) {
  const site = ctx.site.name;
  const plan = ctx.plan;
  const body = el("div", { id: "wizard" });
  const inForce = el("p", { class: "hint", id: "cal-in-force" });
  let timer = null;
  let target = 30;
  append(box, el("h2", {}, "Calibration"), inForce, body);

  async function showInForce() {
    const cals = await attempt("Listing calibrations", () => api.get(`${paths.site(site)}/calibrations`));
    if (!cals) return;
    const c = cals.find((x) => x.in_force);
    inForce.textContent = c ? `In force: calibration #${c.id} “${c.label}” (${c.method}, ${c.source}, ${fmt.time(c.created_at)}).` : "No calibration in force: the site runs uncalibrated.";
  }

  function stop() { clearTimeout(timer); timer = null; }

  // ---------------------------------------------------------------- step 1: pick
  function pickStep() {
    stop();
    const points = ctx.site.calibration_points;
    const node = el("select", { id: "cal-node", "aria-label": "node" }, ctx.nodes.map((n) => el("option", { value: n.id }, `${n.id} (${n.status})`)));
    const point = el("select", { id: "cal-point", "aria-label": "calibration point" }, points.map((p) => el("option", { value: p.id }, p.id)));
    const scans = el("input", { id: "cal-target", type: "number", min: 5, value: target, "aria-label": "target scans per point" });
    const start = el("button", { class: "primary", id: "cal-start", onclick: () => attempt("Starting the run", async () => {
      target = Number(scans.value) || 30;
      const run = await api.post(paths.runs(site), { node: node.value, point: point.value });
      collectStep(run);
    }) }, "Start collecting");
    const why = guard("operator", node, point, scans, start);
    plan.clickHandler = (x, y, t) => {
      const g = t?.closest?.(".cal");
      if (g) { point.value = g.dataset.id; plan.selected = `cal:${g.dataset.id}`; plan.changed(); }
    };
    replace(body, 
      el("h3", {}, "1 · Node and point"),
      points.length ? null : el("p", { class: "error" }, "This site has no calibration points: add some in Setup."),
      el("p", { class: "hint" }, "Put the node on a calibration point (click it on the plan), then start. Collect at three points or more."),
      el("div", { class: "row" }, el("label", {}, "node", node), el("label", {}, "point", point)),
      el("div", { class: "row" }, el("label", {}, "target", scans, "scans per point"), start),
      why,
    );
  }

  // ---------------------------------------------------------------- step 2: collect
  function collectStep(run) {
    stop();
    const bar = el("div", { id: "cal-progress-bar" });
    const progress = el("div", { class: "progress", role: "progressbar", "aria-label": "scans at this point", "aria-valuemin": "0" }, bar);
    const count = el("span", { id: "cal-count" });
    const connected = el("span", { class: "badge" });
    const refsBody = el("tbody");
    const done = el("tbody");
    const next = el("select", { id: "cal-next-point", "aria-label": "next point" }, ctx.site.calibration_points.map((p) => el("option", { value: p.id }, p.id)));
    const move = el("button", { id: "cal-move", onclick: () => attempt("Moving to the next point", async () => {
      show(await api.post(`${paths.run(site, run.id)}/point`, { point: next.value }));
    }) }, "Node moved there");
    const method = el("select", { id: "cal-method", "aria-label": "method" }, el("option", { value: "joint" }, "joint (ours)"), el("option", { value: "paper" }, "paper (EC)"));
    const finish = el("button", { class: "primary", id: "cal-finish", onclick: () => attempt("Finishing", async () => {
      const r = await api.post(`${paths.run(site, run.id)}/finish`, { method: method.value });
      reportStep(r);
    }) }, "Finish");
    const cancel = el("button", { id: "cal-cancel", onclick: () => attempt("Cancelling", async () => {
      await api.post(`${paths.run(site, run.id)}/cancel`);
      say(`Run ${run.id} cancelled`);
      pickStep();
    }) }, "Cancel run");
    const why = guard("operator", next, move, method, finish, cancel);
    replace(body, 
      el("h3", {}, `2 · Collecting (run ${run.id})`),
      el("div", { class: "row" }, el("span", { id: "cal-current" }), connected),
      progress, el("div", { class: "row" }, count),
      el("p", { class: "hint" }, "Per reference at this point: the ranges so far, their mean and spread, the distance the site gives from the point, and the residual (mean − expected: the bias the calibration will correct)."),
      el("table", { class: "bars", id: "cal-live" }, el("thead", {}, el("tr", {}, el("th", {}, "ref"), el("th", {}, "ranges"), el("th", {}, "mean mm"), el("th", {}, "± mm"), el("th", {}, "expected mm"), el("th", {}, "residual mm"), el("th"))), refsBody),
      el("h3", {}, "Points"),
      el("table", {}, el("tbody", {}, done)),
      el("div", { class: "row" }, el("label", {}, "next point", next), move),
      el("div", { class: "row" }, el("label", {}, "method", method), finish, cancel),
      why,
    );
    function show(r) {
      run = r;
      const cur = r.points.find((p) => p.point === r.current_point) ?? r.points[r.points.length - 1];
      const scans = cur?.scans ?? 0;
      bar.style.width = `${Math.min(100, (100 * scans) / target)}%`;
      progress.setAttribute("aria-valuemax", String(target));
      progress.setAttribute("aria-valuenow", String(Math.min(scans, target)));
      count.textContent = `${scans} / ${target} scans at ${cur?.point ?? "?"}${scans >= target ? ": enough, move the node to the next point or finish" : ""} (${r.scans} in all)`;
      body.querySelector("#cal-current").textContent = `${r.node} at point ${r.current_point}`;
      connected.textContent = r.node_connected ? "streaming" : "not streaming";
      connected.className = `badge ${r.node_connected ? "ok" : "coasting"}`;
      // One row per reference of the site (a reference not seen yet shows 0 ranges), then
      // any measured reference the site no longer has.
      const per = new Map((cur?.references ?? []).map((x) => [x.ref, x]));
      const ids = [...ctx.refs.map((x) => x.id), ...[...per.keys()].filter((id) => !ctx.refs.some((x) => x.id === id))];
      const max = Math.max(1, ...[...per.values()].map((x) => x.ranges));
      const mm = (v) => (v === null || v === undefined ? "–" : v.toFixed(1));
      const resClass = (v) => (v === null || v === undefined ? "" : Math.abs(v) > 50 ? "bad" : Math.abs(v) > 20 ? "warn" : "");
      refsBody.replaceChildren(...ids.map((id) => {
        const x = per.get(id);
        return el("tr", { dataset: { ref: id } }, el("td", {}, id), el("td", { class: "n" }, x?.ranges ?? 0),
          el("td", { class: "range" }, mm(x?.range_mm)), el("td", { class: "sd" }, mm(x?.range_sd_mm)),
          el("td", { class: "expected" }, mm(x?.expected_mm)), el("td", { class: `residual ${resClass(x?.residual_mm)}` }, mm(x?.residual_mm)),
          el("td", { class: "bar" }, el("div", { class: "b", style: `width:${(100 * (x?.ranges ?? 0)) / max}%` })));
      }));
      done.replaceChildren(...r.points.map((p) => el("tr", {}, el("td", {}, p.point), el("td", {}, `${p.scans} scans`), el("td", { class: "hint" }, p.finished_at ? "done" : "collecting"))));
      plan.selected = `cal:${r.current_point}`;
      plan.changed();
    }
    async function poll() {
      try {
        const r = await api.get(paths.run(site, run.id));
        if (r.status !== "running") { r.status === "finished" ? reportStep(r) : pickStep(); return; }
        show(r);
      } catch (exc) {
        say(`Progress: ${exc.describe ? exc.describe() : exc}`, "error");
      }
      timer = setTimeout(poll, POLL_MS);
    }
    show(run);
    timer = setTimeout(poll, POLL_MS);
  }

  // ---------------------------------------------------------------- step 3: report and apply
  async function reportStep(run) {
    stop();
    const cal = await attempt("Reading the result", () => api.get(paths.cal(site, run.result_calibration_id)));
    if (!cal) return;
    const doc = cal.document;
    const apply = el("button", { class: "primary", id: "cal-apply", onclick: () => attempt("Applying", async () => {
      const r = await api.post(`${paths.run(site, run.id)}/apply`);
      applied.textContent = `Calibration #${r.calibration_id} is in force.${r.pending_nodes.length ? ` Nodes still on the previous one until they reconnect: ${r.pending_nodes.join(", ")}.` : ""}`;
      apply.disabled = true;
      await showInForce();
      await ctx.reload();
    }) }, "Apply");
    const again = el("button", { onclick: pickStep }, "New run");
    const why = guard("operator", apply);
    const applied = el("p", { id: "cal-applied", class: "hint" });
    const mm = (v) => (v === null || v === undefined ? "–" : v.toFixed(1));
    replace(body, 
      el("h3", {}, `3 · Report: calibration #${cal.id} (${cal.method})`),
      (doc.warnings ?? []).concat(run.warnings ?? []).map((w) => el("p", { class: "why" }, w)),
      el("table", { id: "cal-points" }, el("thead", {}, el("tr", {}, el("th", {}, "point"), el("th", {}, "revolutions"), el("th", {}, "error before mm"), el("th", {}, "after mm"))),
        el("tbody", {}, (doc.points ?? []).map((p) => el("tr", {}, el("td", {}, p.id), el("td", {}, p.n_revolutions), el("td", {}, mm(p.error_before_mm)), el("td", {}, mm(p.error_after_mm)))))),
      el("table", { id: "cal-refs" }, el("thead", {}, el("tr", {}, el("th", {}, "reference"), el("th", {}, "bias mm"), el("th", {}, "residual rms mm"), el("th", {}, "moved mm"))),
        el("tbody", {}, (doc.references ?? []).map((r) => el("tr", {}, el("td", {}, r.id), el("td", {}, mm(r.bias_mm)), el("td", {}, mm(r.residual_rms_mm)),
          el("td", {}, mm(Math.hypot(r.xy[0] - r.surveyed_xy[0], r.xy[1] - r.surveyed_xy[1]))))))),
      el("p", { class: "hint" }, `Range scale ${((doc.scale ?? 0) * 100).toFixed(3)} %.`),
      el("div", { class: "row" }, apply, again), why, applied,
    );
  }

  showInForce();
  attempt("Listing runs", async () => {
    const runs = await api.get(paths.runs(site));
    const open = runs.find((r) => r.status === "running");
    if (open) collectStep(open);
    else pickStep();
  });
  return () => { stop(); plan.selected = null; plan.changed(); };
}

