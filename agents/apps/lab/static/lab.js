// The experiment page: poll the state (the page reloads when it changes, or when the report's
// figures are ready) and, while the experiment runs, draw the live plot from server-sent events.
"use strict";

function poll(box) {
  const id = box.dataset.id, state = box.dataset.state, report = box.dataset.report;
  fetch(`/experiments/${id}/status.json`, {headers: {accept: "application/json"}})
    .then(r => r.ok ? r.json() : null)
    .then(s => {
      if (!s) return;
      if (s.state !== state || (s.report || "") !== report) { location.reload(); return; }
      const pos = document.getElementById("position");
      if (pos && s.position) pos.textContent = `place ${s.position} in the queue, about ${(s.wait_s / 60).toFixed(1)} min to wait`;
    })
    .catch(() => {})
    .finally(() => setTimeout(() => poll(box), 1000));
}

const SERIES = [["h1", "#1f77b4", 0], ["h2", "#ff7f0e", 0], ["r", "#444", 0], ["u", "#2ca02c", 1]];

function draw(canvas, d) {
  const ctx = canvas.getContext("2d"), W = canvas.width, H = canvas.height, pad = 40;
  const panels = [[10, H * 0.62], [H * 0.62 + 20, H - 25]];
  ctx.clearRect(0, 0, W, H);
  const n = d.t.length;
  if (!n) return;
  const t0 = d.t[0], t1 = Math.max(d.t[n - 1], t0 + 1);
  const range = [[0, 30], [0, 12]];
  const x = t => pad + (W - pad - 10) * (t - t0) / (t1 - t0);
  ctx.font = "11px sans-serif";
  panels.forEach(([top, bot], p) => {
    ctx.strokeStyle = "#ccc"; ctx.strokeRect(pad, top, W - pad - 10, bot - top);
    ctx.fillStyle = "#666";
    ctx.fillText(`${range[p][1]} ${p ? "V" : "cm"}`, 2, top + 10);
    ctx.fillText(`${range[p][0]}`, 2, bot);
  });
  ctx.fillText(`t = ${t0.toFixed(1)} … ${d.t[n - 1].toFixed(1)} s`, pad, H - 5);
  for (const [name, color, p] of SERIES) {
    const [top, bot] = panels[p], [lo, hi] = range[p];
    const y = v => bot - (bot - top) * (v - lo) / (hi - lo);
    ctx.strokeStyle = color; ctx.lineWidth = name === "r" ? 1 : 1.5;
    ctx.setLineDash(name === "r" ? [5, 3] : []);
    ctx.beginPath();
    let pen = false;
    const step = Math.max(1, Math.floor(n / (2 * W)));
    for (let i = 0; i < n; i += step) {
      const v = d[name][i];
      if (v === null || v === undefined) { pen = false; continue; }
      pen ? ctx.lineTo(x(d.t[i]), y(v)) : ctx.moveTo(x(d.t[i]), y(v));
      pen = true;
    }
    ctx.stroke();
    ctx.setLineDash([]);
    ctx.fillStyle = color;
    ctx.fillText(name, W - 120 + 26 * SERIES.findIndex(s => s[0] === name), top + 14);
  }
}

function live(canvas) {
  const d = {t: [], h1: [], h2: [], r: [], u: []};
  const es = new EventSource(canvas.dataset.url);
  es.onmessage = ev => {
    const m = JSON.parse(ev.data);
    for (const k of Object.keys(d)) d[k].push(...m[k]);
    canvas.dataset.points = String(d.t.length);
    canvas.dataset.lastT = d.t.length ? String(d.t[d.t.length - 1]) : "";
    canvas.dataset.lastU = d.u.length ? String(d.u[d.u.length - 1]) : "";
    draw(canvas, d);
    const tab = document.getElementById("internals");
    if (tab) tab.replaceChildren(...Object.entries(m.internals).map(([k, v]) => {
      const tr = document.createElement("tr");
      tr.append(Object.assign(document.createElement("th"), {textContent: k}),
                Object.assign(document.createElement("td"), {textContent: Number(v).toPrecision(4)}));
      return tr;
    }));
    const evs = document.getElementById("events");
    if (evs) evs.replaceChildren(...m.events.slice(-12).reverse().map(e =>
      Object.assign(document.createElement("li"), {textContent: `${e.t.toFixed(1)} s ${e.source} ${e.kind}: ${e.message}`})));
  };
  es.addEventListener("end", () => { es.close(); setTimeout(() => location.reload(), 300); });
}

document.addEventListener("DOMContentLoaded", () => {
  const box = document.getElementById("experiment");
  if (box) setTimeout(() => poll(box), 1000);
  const canvas = document.getElementById("live");
  if (canvas) live(canvas);
});
