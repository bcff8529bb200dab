// The History view: a node's stored poses over a time range, replayed on the plan with a
// timeline slider and a speed control; the same range exported as CSV or GeoJSON.

import { api, paths } from "./api.js";
import { append, el, attempt, say, svg } from "./ui.js";

const MAX_POSES = 100000;
const pad = (n) => String(n).padStart(2, "0");
/** A Date as the value of an <input type=datetime-local> (local time, seconds). */
const localValue = (d) => `${d.getFullYear()}-${pad(d.getMonth() + 1)}-${pad(d.getDate())}T${pad(d.getHours())}:${pad(d.getMinutes())}:${pad(d.getSeconds())}`;

export function mount(box, ctx) {
  const plan = ctx.plan;
  const now = new Date();
  const node = el("select", { id: "hist-node", "aria-label": "node" }, ctx.nodes.map((n) => el("option", { value: n.id }, n.id)));
  const start = el("input", { id: "hist-start", type: "datetime-local", step: 1, value: localValue(new Date(now - 15 * 60e3)), "aria-label": "from" });
  const end = el("input", { id: "hist-end", type: "datetime-local", step: 1, value: localValue(new Date(now.getTime() + 60e3)), "aria-label": "to" });
  const every = el("select", { id: "hist-every", "aria-label": "decimation" }, [["", "every pose"], ["500000", "1 per 0.5 s"], ["1000000", "1 per s"], ["5000000", "1 per 5 s"]].map(([v, t]) => el("option", { value: v }, t)));
  const info = el("p", { class: "hint", id: "hist-info" });
  const slider = el("input", { id: "hist-slider", type: "range", min: 0, max: 0, value: 0, step: 1, style: "width:100%", "aria-label": "time" });
  const clock = el("span", { id: "hist-clock" });
  const play = el("button", { id: "hist-play", class: "primary" }, "Play");
  const speed = el("select", { id: "hist-speed", "aria-label": "speed" }, [1, 2, 5, 10, 30, 100].map((s) => el("option", { value: s }, `${s}×`)));
  const st = { poses: [], fixes: [], t0: 0, playing: false, last: null, raf: 0, idx: -1 };

  const range = () => {
    const q = { start: new Date(start.value).toISOString(), end: new Date(end.value).toISOString() };
    if (every.value) q.every_us = every.value;
    return q;
  };

  const load = el("button", { id: "hist-load", onclick: () => attempt("Loading history", async () => {
    pause();
    const poses = [];
    let cursor = null;
    do {
      const page = await api.get(`${paths.node(node.value)}/poses`, { ...range(), limit: 10000, cursor });
      poses.push(...page.poses);
      cursor = page.next_cursor;
    } while (cursor && poses.length < MAX_POSES);
    st.poses = poses;
    st.fixes = poses.filter((p) => p.x_mm !== null);
    if (!st.fixes.length) { info.textContent = `${poses.length} poses, none with a position in this range.`; draw(); return; }
    st.t0 = st.fixes[0].t_us;
    slider.max = Math.ceil((st.fixes[st.fixes.length - 1].t_us - st.t0) / 1000);
    slider.value = 0;
    info.textContent = `${poses.length} poses (${st.fixes.length} with a position)${cursor ? `; the first ${MAX_POSES} shown` : ""}.`;
    draw();
  }) }, "Load");

  const exporter = (format, ext) => el("button", { onclick: () => attempt(`Exporting ${format}`, async () => {
    const res = await api.fetch(`${paths.node(node.value)}/poses/export`, { ...range(), format });
    const url = URL.createObjectURL(await res.blob());
    const a = el("a", { href: url, download: `${node.value}.${ext}` });
    document.body.append(a);
    a.click();
    a.remove();
    setTimeout(() => URL.revokeObjectURL(url), 10000);
    say(`${node.value}.${ext} saved`);
  }) }, format === "csv" ? "Export CSV" : "Export GeoJSON");

  /** The index of the last fix at or before time offset `ms` (binary search). */
  function indexAt(ms) {
    const t = st.t0 + ms * 1000;
    let lo = 0, hi = st.fixes.length - 1, best = -1;
    while (lo <= hi) {
      const mid = (lo + hi) >> 1;
      if (st.fixes[mid].t_us <= t) { best = mid; lo = mid + 1; } else hi = mid - 1;
    }
    return best;
  }

  const line = svg("polyline");
  const marker = svg("circle", { r: 7, id: "replay-marker" });
  plan.g.replay.replaceChildren(line, marker);
  function draw() {
    const i = st.fixes.length ? indexAt(Number(slider.value)) : -1;
    st.idx = i;
    if (i < 0) { line.setAttribute("points", ""); marker.style.display = "none"; clock.textContent = ""; return; }
    let pts = "";
    for (let k = 0; k <= i; k++) {
      const [x, y] = plan.toScreen(st.fixes[k].x_mm, st.fixes[k].y_mm);
      pts += `${x.toFixed(1)},${y.toFixed(1)} `;
    }
    line.setAttribute("points", pts);
    const p = st.fixes[i];
    const [x, y] = plan.toScreen(p.x_mm, p.y_mm);
    marker.setAttribute("cx", x.toFixed(2));
    marker.setAttribute("cy", y.toFixed(2));
    marker.style.display = "";
    marker.dataset.index = i;
    clock.textContent = `${new Date(p.t_us / 1000).toLocaleTimeString()} · (${Math.round(p.x_mm)}, ${Math.round(p.y_mm)}) mm · ${p.quality}`;
  }
  const dropLayer = plan.addLayer((viewChanged) => { if (viewChanged) draw(); });

  function tick(now) {
    if (!st.playing) return;
    const dt = st.last === null ? 0 : now - st.last;
    st.last = now;
    const v = Number(slider.value) + dt * Number(speed.value);
    slider.value = String(Math.min(v, Number(slider.max)));
    draw();
    if (Number(slider.value) >= Number(slider.max)) { pause(); return; }
    st.raf = requestAnimationFrame(tick);
  }
  function pause() { st.playing = false; cancelAnimationFrame(st.raf); play.textContent = "Play"; }
  play.addEventListener("click", () => {
    if (st.playing) { pause(); return; }
    if (!st.fixes.length) { say("Load a time range first", "error"); return; }
    if (Number(slider.value) >= Number(slider.max)) slider.value = "0";
    st.playing = true;
    st.last = null;
    play.textContent = "Pause";
    st.raf = requestAnimationFrame(tick);
  });
  slider.addEventListener("input", draw);

  append(box, 
    el("h2", {}, "History"),
    el("div", { class: "row" }, el("label", {}, "node", node), every),
    el("div", { class: "row" }, el("label", {}, "from", start)),
    el("div", { class: "row" }, el("label", {}, "to", end), load),
    info,
    slider,
    el("div", { class: "row" }, play, speed, clock),
    el("h3", {}, "Export this range"),
    el("div", { class: "row" }, exporter("csv", "csv"), exporter("geojson", "geojson")),
    el("p", { class: "hint" }, "GeoJSON coordinates are site millimetres [x, y], not longitude and latitude."),
  );
  return () => { pause(); dropLayer(); plan.g.replay.replaceChildren(); };
}
