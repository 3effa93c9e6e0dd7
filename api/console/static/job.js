/* One job, live: the SSE stream (resumed with Last-Event-ID after a drop, every event shown
 * once) drives step, SPS, ETA, ε, the return curve, stage transitions and evaluations; cancel;
 * and, once it has succeeded, the registered model with its lineage. */
"use strict";

(() => {
  const { el, $, clear, show, dl, badge, fmtNum, fmtDate, fmtDuration, api, stream, pages, flash } = HA;
  const TERMINAL = ["succeeded", "failed", "cancelled"];

  pages.job = async () => {
    const id = document.body.dataset.id;
    const base = `/v1/jobs/${encodeURIComponent(id)}`;
    let job = await api(base);
    $("#page-title").textContent = `Job ${job.id.slice(0, 8)} · ${job.kind} · ${job.env_id}`;
    const total = job.spec.total_steps;
    const state = { status: job.status, progress: { ...job.progress }, attempt: job.attempt };
    const curve = { steps: [], eps: [], retSteps: [], ret: [], evalSteps: [], evalMean: [] };
    const seen = new Set();

    const plots = $("#job-plots");
    const charts = [];
    const xDomain = () => [0, Math.max(total, state.progress.step || 0)];
    function drawCharts() {
      clear(plots);
      charts.length = 0;
      const ret = new Plot.LineChart(plots, { id: "job-return", title: "Return", xDomain: xDomain(), height: 140,
        series: [{ name: "recent mean (training)", xs: curve.retSteps, ys: curve.ret, cls: "c0" },
          { name: "eval mean", xs: curve.evalSteps, ys: curve.evalMean, cls: "c1" }] });
      const eps = new Plot.LineChart(plots, { id: "job-epsilon", title: "ε (exploration)", xDomain: xDomain(), height: 90,
        series: [{ name: "ε", xs: curve.steps, ys: curve.eps, cls: "c2" }] });
      charts.push(ret, eps);
      for (const c of charts) c.render();
    }
    let drawPending = false;
    function redraw() {
      if (drawPending) return;
      drawPending = true;
      requestAnimationFrame(() => { drawPending = false; drawCharts(); });
    }
    window.addEventListener("resize", redraw);

    function stats() {
      const p = state.progress;
      const step = p.step || 0;
      $("#job-state").replaceWith(Object.assign(badge(state.status), { id: "job-state" }));
      $("#progress-bar").value = Math.min(1, step / Math.max(1, total));
      dl($("#job-stats"), [
        ["Step", `${fmtNum(step)} / ${fmtNum(total)}`], ["SPS", fmtNum(p.sps, 0)], ["ETA", TERMINAL.includes(state.status) ? "–" : fmtDuration(p.eta_s)],
        ["ε", fmtNum(p.epsilon, 3)], ["Recent mean return", fmtNum(p.recent_mean_raw_return)], ["Loss", fmtNum(p.loss)],
        ["Stage", p.stage ?? "–"], ["Last eval", p.last_eval ? p.last_eval.map((v) => fmtNum(v)).join(", ") : "–"],
        ["Attempt", fmtNum(state.attempt)], ["Created", fmtDate(job.created_at)],
      ]);
      show($("#cancel"), !TERMINAL.includes(state.status));
    }

    function logEvent(ev) {
      const d = ev.data;
      let text = ev.type;
      if (ev.type === "status") text += ` → ${d.status}${d.reason ? ` (${d.reason})` : ""}${d.error ? `: ${d.error}` : ""}`;
      else if (ev.type === "progress") text += ` step ${fmtNum(d.step)}, ${fmtNum(d.sps, 0)} SPS`;
      else if (ev.type === "metric") text += ` eval at ${fmtNum(d.step)}: mean ${fmtNum(d.eval_mean_return)}`;
      else if (ev.type === "stage_transition") text += ` ${d.from_stage} → ${d.to_stage ?? "end"} at ${fmtNum(d.step)} (${d.reason})`;
      else if (ev.type === "stage_started") text += ` ${d.stage}`;
      else if (d.step !== undefined) text += ` at step ${fmtNum(d.step)}`;
      $("#event-log").append(el("li", { dataset: { seq: ev.id, type: ev.type } }, el("span", { class: "seq", text: `#${ev.id}` }), " ", text));
    }

    function addReturn(step, value) {
      // Training return from progress and eval reports, kept in step order.
      if (value === null || value === undefined) return;
      let i = curve.retSteps.length;
      while (i > 0 && curve.retSteps[i - 1] > step) i--;
      curve.retSteps.splice(i, 0, step);
      curve.ret.splice(i, 0, value);
    }

    function onEvent(ev) {
      if (seen.has(ev.id)) return; // the stream already drops repeats; belt and braces
      seen.add(ev.id);
      const d = ev.data;
      logEvent(ev);
      if (ev.type === "status") {
        state.status = d.status;
        if (d.attempt) state.attempt = d.attempt;
        if (d.status === "failed") { $("#job-error").textContent = `Failed: ${d.error || "no reason recorded"}`; show($("#job-error"), true); }
      } else if (ev.type === "progress") {
        state.progress = d;
        curve.steps.push(d.step);
        curve.eps.push(d.epsilon ?? null);
        addReturn(d.step, d.recent_mean_raw_return);
        redraw();
      } else if (ev.type === "metric") {
        addReturn(d.step, d.train_mean_return);
        curve.evalSteps.push(d.step);
        curve.evalMean.push(d.eval_mean_return ?? null);
        $("#evals tbody").append(el("tr", {}, el("td", { class: "num", text: fmtNum(d.step) }), el("td", { text: d.stage ?? "–" }),
          el("td", { class: "num", text: fmtNum(d.eval_mean_return) }), el("td", { text: (d.eval_returns || []).map((v) => fmtNum(v)).join(", ") })));
        redraw();
      } else if (ev.type === "stage_transition") {
        $("#transitions tbody").append(el("tr", {}, el("td", { class: "num", text: fmtNum(d.step) }), el("td", { text: d.from_stage }),
          el("td", { text: d.to_stage ?? "end" }), el("td", { text: d.reason }), el("td", { text: d.metric ?? "–" }),
          el("td", { class: "num", text: fmtNum(d.value) }),
          el("td", { class: "num", text: d.threshold === undefined ? "–" : `${d.op ?? ""} ${fmtNum(d.threshold)}`.trim() })));
      } else if (ev.type === "resumed") {
        state.attempt = d.attempt || state.attempt;
      }
      stats();
      document.body.dataset.lastSeq = String(ev.id);
      document.body.dataset.jobStatus = state.status;
    }

    async function showModel() {
      job = await api(base);
      if (!job.model_name) return;
      try {
        const model = await api(`/v1/models/${encodeURIComponent(job.model_name)}`);
        clear($("#model-box")).append(HA.modelCard(model));
        show($("#model-section"), true);
      } catch (e) {
        clear($("#model-box")).append(el("p", { class: "error", text: `The model ${job.model_name} could not be read: ${e.message}` }));
        show($("#model-section"), true);
      }
    }

    $("#cancel").addEventListener("click", async () => {
      $("#cancel").disabled = true;
      try { await api(`${base}/cancel`, { method: "POST" }); } catch (e) { flash(e.message); }
      $("#cancel").disabled = false;
    });

    stats();
    drawCharts();
    if (job.error) { $("#job-error").textContent = `Failed: ${job.error}`; show($("#job-error"), true); }
    const streamState = $("#stream-state");
    await new Promise((resolve) => {
      let first = true;
      stream(`${base}/events`, {
        onEvent,
        isFinal: (ev) => ev.type === "status" && TERMINAL.includes(ev.data.status),
        onState: (s) => {
          streamState.textContent = s === "live" ? "live" : s === "ended" ? "" : s;
          document.body.dataset.stream = s;
          if (s === "reconnecting") document.body.dataset.reconnects = String(Number(document.body.dataset.reconnects || 0) + 1);
          if (s === "ended") {
            if (state.status === "succeeded") showModel();
          }
          if (first) { first = false; resolve(); }
        },
      });
    });
  };
})();
