/* hybrid_agent console: the shared core (API client, API key, DOM helpers, SSE reader).
 * Only the public /v1 API is used. Data is always put in the DOM as text (textContent or
 * attribute values), never parsed as HTML. */
"use strict";

const HA = (() => {
  const KEY_STORAGE = "hybrid_agent.api_key";
  const KEY_HEADER = "X-API-Key";
  const SVG_NS = "http://www.w3.org/2000/svg";
  const pages = {};

  // ------------------------------------------------------------------ DOM
  function el(tag, attrs, ...children) {
    const node = document.createElement(tag);
    setAttrs(node, attrs);
    append(node, children);
    return node;
  }
  function svg(tag, attrs, ...children) {
    const node = document.createElementNS(SVG_NS, tag);
    setAttrs(node, attrs);
    append(node, children);
    return node;
  }
  function setAttrs(node, attrs) {
    for (const [k, v] of Object.entries(attrs || {})) {
      if (v === null || v === undefined || v === false) continue;
      if (k === "text") node.textContent = String(v);
      else if (k === "class") node.setAttribute("class", v);
      else if (k.startsWith("on") && typeof v === "function") node.addEventListener(k.slice(2), v);
      else if (k === "dataset") Object.assign(node.dataset, v);
      else node.setAttribute(k, v === true ? "" : String(v));
    }
  }
  function append(node, children) {
    for (const c of children.flat()) {
      if (c === null || c === undefined || c === false) continue;
      node.append(c instanceof Node ? c : document.createTextNode(String(c)));
    }
  }
  const $ = (sel, root) => (root || document).querySelector(sel);
  function clear(node) { while (node.firstChild) node.firstChild.remove(); return node; }
  function show(node, on) { node.classList.toggle("hidden", !on); return node; }

  // ------------------------------------------------------------------ formatting
  function fmtNum(v, digits) {
    if (v === null || v === undefined || Number.isNaN(v)) return "–";
    if (typeof v !== "number") return String(v);
    if (Number.isInteger(v) && digits === undefined) return v.toLocaleString("en-US");
    const d = digits === undefined ? (Math.abs(v) >= 100 ? 1 : 3) : digits;
    return v.toLocaleString("en-US", { maximumFractionDigits: d, minimumFractionDigits: 0 });
  }
  function fmtDate(iso) {
    if (!iso) return "–";
    const d = new Date(iso);
    if (Number.isNaN(d.getTime())) return String(iso);
    const pad = (n) => String(n).padStart(2, "0");
    return `${d.getFullYear()}-${pad(d.getMonth() + 1)}-${pad(d.getDate())} ` +
      `${pad(d.getHours())}:${pad(d.getMinutes())}:${pad(d.getSeconds())}`;
  }
  function fmtDuration(s) {
    if (s === null || s === undefined || !Number.isFinite(s)) return "–";
    s = Math.max(0, Math.round(s));
    const h = Math.floor(s / 3600), m = Math.floor((s % 3600) / 60), sec = s % 60;
    return h ? `${h} h ${m} min` : m ? `${m} min ${sec} s` : `${sec} s`;
  }
  function badge(status) { return el("span", { class: `badge s-${status}`, text: status }); }
  function dl(node, pairs) {
    clear(node);
    for (const [k, v] of pairs) {
      node.append(el("div", {}, el("dt", { text: k }), el("dd", {}, v instanceof Node ? v : String(v))));
    }
    return node;
  }

  // ------------------------------------------------------------------ flash
  function flash(message) {
    const box = $("#flash");
    box.textContent = message;
    show(box, Boolean(message));
  }

  // ------------------------------------------------------------------ API key
  let keyWaiters = [];
  function apiKey() { return sessionStorage.getItem(KEY_STORAGE); }
  function askForKey(reason) {
    const panel = $("#key-panel");
    show(panel, true);
    show($("#key-button"), true);
    if (reason) flash(reason);
    $("#key-input").focus();
    return new Promise((resolve) => keyWaiters.push(resolve));
  }
  function initKeyPanel() {
    const form = $("#key-form");
    if (!form) return;
    if (apiKey()) show($("#key-button"), true);
    $("#key-button").addEventListener("click", () => show($("#key-panel"), true));
    $("#key-forget").addEventListener("click", () => {
      sessionStorage.removeItem(KEY_STORAGE);
      $("#key-input").value = "";
    });
    form.addEventListener("submit", (ev) => {
      ev.preventDefault();
      const key = $("#key-input").value.trim();
      if (!key) return;
      sessionStorage.setItem(KEY_STORAGE, key);
      show($("#key-panel"), false);
      flash("");
      const waiters = keyWaiters;
      keyWaiters = [];
      waiters.forEach((w) => w());
    });
  }
  function headers(extra) {
    const h = new Headers(extra || {});
    const key = apiKey();
    if (key) h.set(KEY_HEADER, key);
    return h;
  }

  // ------------------------------------------------------------------ API
  class ApiError extends Error {
    constructor(status, problem) {
      const fields = (problem && problem.errors) || [];
      const detail = (problem && (problem.detail || problem.title)) || `HTTP ${status}`;
      super(fields.length ? `${detail} (${fields.map((e) => `${e.field}: ${e.message}`).join("; ")})` : detail);
      this.status = status;
      this.problem = problem;
    }
  }
  async function request(path, opts) {
    opts = opts || {};
    const init = { method: opts.method || "GET", headers: headers(opts.headers), signal: opts.signal };
    if (opts.json !== undefined) {
      init.body = JSON.stringify(opts.json);
      init.headers.set("Content-Type", "application/json");
    }
    const r = await fetch(path, init);
    if (r.status === 401) {
      await askForKey(apiKey() ? "That API key was refused; enter another." : "");
      return request(path, opts);
    }
    return r;
  }
  async function api(path, opts) {
    const r = await request(path, opts);
    const type = r.headers.get("content-type") || "";
    const body = type.includes("json") ? await r.json() : await r.text();
    if (!r.ok) throw new ApiError(r.status, typeof body === "object" ? body : null);
    return body;
  }
  async function apiBytes(path) {
    const r = await request(path);
    if (!r.ok) throw new ApiError(r.status, null);
    return { type: r.headers.get("content-type") || "", data: await r.arrayBuffer() };
  }
  function query(params) {
    const q = new URLSearchParams();
    for (const [k, v] of Object.entries(params)) if (v !== "" && v !== null && v !== undefined) q.set(k, v);
    const s = q.toString();
    return s ? `?${s}` : "";
  }

  // ------------------------------------------------------------------ server-sent events
  /* A fetch-based EventSource: it can send X-API-Key (EventSource can't) and resumes with
   * Last-Event-ID after a drop. Events with an id at or below the last one seen are dropped,
   * so every event reaches onEvent exactly once, in order. */
  function stream(url, { onEvent, onState, isFinal, lastId }) {
    let last = lastId || 0, stopped = false, controller = null, retryMs = 500;
    async function once() {
      controller = new AbortController();
      const h = last ? { "Last-Event-ID": String(last) } : {};
      const r = await request(url, { headers: h, signal: controller.signal });
      if (!r.ok) throw new ApiError(r.status, await r.json().catch(() => null));
      onState("live");
      retryMs = 500;
      const reader = r.body.getReader();
      const decoder = new TextDecoder();
      let buf = "";
      for (;;) {
        const { done, value } = await reader.read();
        if (done) return false;
        buf += decoder.decode(value, { stream: true });
        let cut;
        while ((cut = buf.search(/\r?\n\r?\n/)) >= 0) {
          const block = buf.slice(0, cut);
          buf = buf.slice(cut).replace(/^\r?\n\r?\n/, "");
          const ev = { id: null, type: "message", data: "" };
          const data = [];
          for (const line of block.split(/\r?\n/)) {
            if (!line || line.startsWith(":")) continue;
            const i = line.indexOf(":");
            const field = i < 0 ? line : line.slice(0, i);
            const val = i < 0 ? "" : line.slice(i + 1).replace(/^ /, "");
            if (field === "id") ev.id = Number(val);
            else if (field === "event") ev.type = val;
            else if (field === "data") data.push(val);
          }
          if (!data.length) continue;
          if (ev.id !== null && ev.id <= last) continue; // seen before a reconnect
          if (ev.id !== null) last = ev.id;
          ev.data = JSON.parse(data.join("\n"));
          onEvent(ev);
          if (isFinal(ev)) { stopped = true; controller.abort(); return true; }
        }
      }
    }
    (async () => {
      while (!stopped) {
        try {
          if (await once()) break;
          onState("reconnecting");
        } catch (e) {
          if (stopped) break;
          if (e instanceof ApiError && e.status < 500) { onState(`error: ${e.message}`); break; }
          onState("reconnecting");
        }
        await new Promise((res) => setTimeout(res, retryMs));
        retryMs = Math.min(retryMs * 2, 5000);
      }
      if (stopped) onState("ended");
    })();
    return {
      stop() { stopped = true; if (controller) controller.abort(); },
      get lastId() { return last; },
    };
  }

  // ------------------------------------------------------------------ pages
  function markReady() {
    window.__consoleReadyMs = performance.now();
    document.body.dataset.ready = "1";
  }
  function markFailed(e) {
    flash(e && e.message ? e.message : String(e));
    document.body.dataset.ready = "error";
  }
  document.addEventListener("DOMContentLoaded", () => {
    initKeyPanel();
    const run = pages[document.body.dataset.page];
    if (!run) { markReady(); return; }
    Promise.resolve().then(run).then(markReady, markFailed);
  });

  return {
    el, svg, $, clear, show, dl, badge, flash, fmtNum, fmtDate, fmtDuration,
    api, apiBytes, request, query, stream, pages, ApiError, markReady,
  };
})();
