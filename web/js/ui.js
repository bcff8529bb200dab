// Small DOM helpers shared by the views.

import { whyNot } from "./api.js";

/** An element: el("button", {class: "primary", onclick}, "text", child, ...). */
export function el(tag, attrs = {}, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (v === undefined || v === null || v === false) continue;
    if (k.startsWith("on")) e.addEventListener(k.slice(2), v);
    else if (k === "class") e.className = v;
    else if (k === "dataset") Object.assign(e.dataset, v);
    else if (k in e && typeof v !== "string") e[k] = v;
    else e.setAttribute(k, v === true ? "" : v);
  }
  for (const c of children.flat()) {
    if (c === null || c === undefined || c === false) continue;
    e.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
  return e;
}

const SVG_NS = "http://www.w3.org/2000/svg";
/** An SVG element with attributes. */
export function svg(tag, attrs = {}) {
  const e = document.createElementNS(SVG_NS, tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  return e;
}

/** Disable `controls` unless the key has `role`; the reason shows beside them. */
export function guard(role, ...controls) {
  const why = whyNot(role);
  for (const c of controls) {
    if (why) {
      c.disabled = true;
      c.title = why;
    }
  }
  return why ? el("span", { class: "why" }, why) : null;
}

/** A message at the bottom of the page (errors stay longer). */
export function say(text, kind = "info") {
  const box = document.getElementById("messages");
  const m = el("div", { class: kind, role: kind === "error" ? "alert" : "status" }, text);
  box.append(m);
  setTimeout(() => m.remove(), kind === "error" ? 8000 : 4000);
  while (box.children.length > 4) box.firstChild.remove();
}

/** Run `fn`; a refusal becomes a message (prefixed with what was tried), never a throw. */
export async function attempt(what, fn) {
  try {
    return await fn();
  } catch (exc) {
    say(`${what}: ${exc.describe ? exc.describe() : exc.message ?? exc}`, "error");
    return undefined;
  }
}

export const fmt = {
  mm: (v) => (v === null || v === undefined ? "–" : `${Math.round(v)}`),
  ago(ms) {
    if (ms === null || ms === undefined) return "never";
    const s = ms / 1000;
    if (s < 2) return "now";
    if (s < 90) return `${Math.round(s)} s ago`;
    if (s < 5400) return `${Math.round(s / 60)} min ago`;
    return `${Math.round(s / 3600)} h ago`;
  },
  time: (iso) => (iso ? new Date(iso).toLocaleString() : "–"),
};

/** A distinct colour per node name (stable across reloads). */
export function colourOf(name) {
  let h = 0;
  for (const ch of name) h = (h * 31 + ch.charCodeAt(0)) >>> 0;
  return `hsl(${(h * 137.5) % 360} 70% 42%)`;
}

/** box.append(...children) without the null and false entries (absent optional parts). */
export function append(box, ...children) {
  box.append(...children.flat().filter((c) => c !== null && c !== undefined && c !== false));
}

/** box.replaceChildren(...children) without the absent (null, false) entries. */
export function replace(box, ...children) {
  box.replaceChildren();
  append(box, ...children);
}
