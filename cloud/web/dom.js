// Building the pages' elements from data: text goes in as text nodes only (never HTML),
// and the header's caller box and status banner shared by every page.

import { API, getJSON } from "./api.js";

/**
 * A new element: `attrs` keys are attributes (`class`, `data-*`, `href`, ...; `hidden`
 * and `disabled` as booleans), `children` strings (as text) or nodes.
 */
export function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === null || v === undefined || v === false) continue;
    node.setAttribute(k, v === true ? "" : String(v));
  }
  for (const c of children) {
    if (c === null || c === undefined) continue;
    node.append(typeof c === "string" || typeof c === "number" ? String(c) : c);
  }
  return node;
}

/** Set a node's text only when it changed (no layout work for an unchanged value). */
export function setText(node, text) {
  if (node && node.textContent !== text) node.textContent = text;
}

/** Set a data attribute only when it changed. */
export function setData(node, key, value) {
  if (node && node.dataset[key] !== value) node.dataset[key] = value;
}

/** Show (text) or hide (null) the page's status banner, `#banner`. */
export function banner(text) {
  const b = document.getElementById("banner");
  if (!b) return;
  if (text) {
    setText(b, text);
    b.hidden = false;
  } else {
    b.hidden = true;
  }
}

/**
 * Ask /api/v1/me who is calling and fill the header's `#caller` box (name, role and the
 * logout form) when the receiver has tokens. Resolves to the answer, or null when the
 * receiver cannot say (treated as "may do everything": the API still checks).
 */
export async function loadCaller() {
  let me = null;
  try {
    me = await getJSON(`${API}/me`);
  } catch {
    me = null;
  }
  const box = document.getElementById("caller");
  if (me && typeof me === "object") {
    document.body.dataset.role = me.role === "viewer" ? "viewer" : "operator";
    document.body.dataset.auth = me.auth ? "true" : "false";
    if (box && me.auth) {
      setText(document.getElementById("caller-name"), String(me.name ?? ""));
      setText(document.getElementById("caller-role"), me.role === "viewer" ? "viewer" : "operator");
      box.hidden = false;
    }
  }
  return me;
}
