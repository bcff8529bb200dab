// The Nodes view: the site's registered nodes, registering one (its token shown once),
// setting a node's heading, rotating its token. Node management needs the admin role.

import { api, paths, can } from "./api.js";
import { append, el, guard, attempt, say, fmt } from "./ui.js";

function tokenBox(node, token) {
  const gw = `${location.protocol === "https:" ? "wss" : "ws"}://${location.host}`;
  const command = `lidar-ips node stream --gateway ${gw} --node ${node} --token ${token} --serial /dev/ttyUSB0`;
  const copy = el("button", { onclick: async () => {
    try {
      await navigator.clipboard.writeText(token);
      say("Token copied");
    } catch {
      say("Copying needs a secure page (https or localhost): select the token and copy it", "error");
    }
  } }, "Copy token");
  return el("div", { class: "token-box" },
    el("p", {}, el("b", {}, `Token of ${node}: shown this once. `), "Store it in the node now; the gateway keeps only its hash."),
    el("div", { class: "token", id: "node-token" }, token),
    el("div", { class: "row" }, copy),
    el("p", { class: "hint" }, "A laptop or Raspberry Pi with the X2 on USB streams with:"),
    el("div", { class: "token" }, command),
  );
}

export function mount(box, ctx) {
  const site = ctx.site.name;
  const tokenSlot = el("div");
  const body = el("tbody");
  const table = el("table", {}, el("thead", {}, el("tr", {}, el("th", {}, "node"), el("th", {}, "status"), el("th", {}, "heading °"), el("th", {}, "last seen"), el("th"))), body);

  async function fill() {
    const nodes = await attempt("Listing nodes", () => api.get("/nodes", { site }));
    if (!nodes) return;
    ctx.nodes = nodes;
    body.replaceChildren(...nodes.map((n) => {
      const heading = el("input", { type: "number", step: "0.1", value: n.heading_deg ?? "", placeholder: "not set", "aria-label": `heading of ${n.id}` });
      const save = el("button", { onclick: () => attempt(`Setting the heading of ${n.id}`, async () => {
        const v = heading.value === "" ? null : Number(heading.value);
        await api.patch(paths.node(n.id), { heading_deg: v });
        say(`${n.id}: heading ${v === null ? "cleared" : `${v}°`} (from its next connection)`);
        fill();
      }) }, "Set");
      const rotate = el("button", { onclick: () => attempt(`New token for ${n.id}`, async () => {
        if (!confirm(`Give ${n.id} a new token? Its stream closes now; the old token stops working.`)) return;
        const r = await api.post(`${paths.node(n.id)}/token`);
        tokenSlot.replaceChildren(tokenBox(n.id, r.token));
      }) }, "New token");
      guard("admin", heading, save, rotate);
      return el("tr", { dataset: { node: n.id } },
        el("td", {}, n.id), el("td", {}, n.status),
        el("td", {}, heading, save),
        el("td", {}, n.last_seen_at ? fmt.ago(Date.now() - Date.parse(n.last_seen_at)) : "never"),
        el("td", {}, rotate));
    }));
  }

  const id = el("input", { id: "new-node-id", placeholder: "cart-4", required: true, "aria-label": "node id" });
  const heading = el("input", { id: "new-node-heading", type: "number", step: "0.1", placeholder: "heading °", "aria-label": "heading" });
  const register = el("button", { class: "primary", id: "register-node", onclick: () => attempt("Registering the node", async () => {
    if (!id.value.trim()) { say("Give the node an id", "error"); return; }
    const r = await api.post("/nodes", { id: id.value.trim(), site, heading_deg: heading.value === "" ? null : Number(heading.value) });
    tokenSlot.replaceChildren(tokenBox(r.node.id, r.token));
    id.value = heading.value = "";
    fill();
  }) }, "Register");
  const why = guard("admin", id, heading, register);

  append(box, 
    el("h2", {}, `Nodes of ${site}`),
    el("p", { class: "hint" }, "Heading: the room bearing of the X2's 0° mark (degrees counter-clockwise from +x), for a node mounted fixed."),
    table,
    el("h3", {}, "Register a node"),
    el("div", { class: "row" }, id, heading, register),
    why,
    tokenSlot,
  );
  fill();
  return null;
}

