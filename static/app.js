// The landing page of the live demo: polls the API, draws live plots (uPlot, served from /static/vendor)
// and wires the controls to the API. Defaults (decimation, the paper's push) come from the server's
// OpenAPI schema, so the page and the API cannot disagree.
"use strict";

(() => {
  const METRICS_MS = 250; // ~4 Hz
  const HEALTH_MS = 1000;
  const HISTORY_MS = 500;
  const RUNS_MS = 15000; // the list is also refreshed whenever a recording starts or stops
  const SWITCHES = ["tau_rec", "tau_biman", "tau_vft"];
  const PLOT_HEIGHT = 210;
  const CMP_DT_S = 0.05;
  const COLOURS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2"];
  const ARM_COLOURS = { left: "#1f77b4", right: "#ff7f0e" };
  const STATE_MS = 1000; // gains, translation, load and CMP (they change rarely)
  const SIGNAL_MS = 3000; // the signal picker re-reads a run while it records
  // The smallest y span of a live plot: the estimator's noise at rest must not fill the plot.
  const MIN_SPAN = { force_n: 5, error_mm: 1 };
  // The smallest y span of a signal, by its column's unit (forces at least +-5 N around 0).
  const SIGNAL_MIN_SPAN = { N: 10, "N m": 2, m: 0.01, rad: 0.02, "rad/s": 0.1, "1": 1 };
  const { KEYS, keyAction, request, enumOf } = window.demoCommon; // static/common.js
  // Run-log column names: key, key[index], key[index].part or key.part (as app/server/columns.py).
  const COLUMN_NAME = /^([A-Za-z_][A-Za-z0-9_]*)(?:\[([^\]]+)\])?(?:\.(\w+))?$/;

  const $ = (id) => document.getElementById(id);
  const ui = {
    ready: false,
    enabled: false,
    sceneShown: false,
    paused: false,
    playing: true,
    // pause, resume, play, stop, reset and step requests in flight, and how many have answered: metrics
    // asked for before an answer, or while one is in flight, may predate it and set neither paused nor playing
    controlsInFlight: 0,
    controlsDone: 0,
    recording: null,
    switchPending: 0,
    lastEvent: 0,
    plots: {},
    cmpLoaded: false,
    cmpTrajectory: null,
    variants: ["none", "rec", "biman", "vft", "entire"], // replaced by the server's list (OpenAPI)
    translations: [],
    gainLimits: {},
    gainsPending: 0,
    translationPending: 0,
    compareShown: null, // the rigs' compare list last shown (the field follows it while nobody edits it)
    compareEdited: false, // the field was typed into (or a variant added) since the last switch
    switchingCompare: false,
    compareNote: "", // the last switch's answer ("Apply compare: done: ..." or "... refused: <reason>")
    signal: { run: null, columns: [], recording: false, keyChosen: false, generation: 0 },
  };

  // -- API -------------------------------------------------------------------------------------
  async function api(method, path, body) {
    const { res, data } = await request(method, path, body);
    if (!res.ok) {
      const err = new Error(reason(res, data, path));
      err.status = res.status;
      throw err;
    }
    return data;
  }

  // What a refusal says: the server's detail (a 422's issues as "field: message"), or for a 404 that
  // this server has no such endpoint yet.
  function reason(res, data, path) {
    const detail = data && data.detail;
    if (res.status === 404 && (!detail || detail === "Not Found")) {
      return `this server has no ${path.split("?")[0]} (404 Not Found)`;
    }
    if (Array.isArray(detail)) {
      return detail.map((d) => `${(d.loc || []).filter((x) => x !== "body").join(".") || "request"}: ${d.msg}`).join("; ");
    }
    if (detail) return typeof detail === "string" ? detail : JSON.stringify(detail);
    return `${res.status} ${res.statusText}`;
  }

  // An acknowledgement: "done" once the loop applied it, "queued" while a stalled loop has not yet.
  const ack = (r) => (r && (r.queued || r.applied === false) ? "queued: the loop applies it when it catches up" : "done");

  function say(text, kind) {
    const el = $("message");
    el.textContent = text;
    el.className = kind || "";
  }

  const fmt = (v, digits) => (typeof v === "number" && isFinite(v) ? v.toFixed(digits) : "–");
  const sig = (v) => (typeof v === "number" && isFinite(v) ? v.toPrecision(2) : "–");

  // -- defaults from the OpenAPI schema ----------------------------------------------------------
  async function loadDefaults() {
    let schema;
    try {
      schema = await api("GET", "/openapi.json");
    } catch (_) {
      return; // the form keeps its own values
    }
    const models = (schema.components && schema.components.schemas) || {};
    const prop = (model, name) => {
      const m = models[model];
      return m && m.properties && m.properties[name] ? m.properties[name].default : undefined;
    };
    const variantEnum = enumOf(models, "SwitchesRequest", "variant");
    if (variantEnum.length) ui.variants = variantEnum;
    ui.translations = enumOf(models, "SwitchesRequest", "vft_translation");
    buildTranslation();
    buildCompareVariants();
    buildGains(models.GainsUpdate);
    showKeys();
    const decimation = prop("RecordingRequest", "decimation");
    if (decimation !== undefined) $("record-form").elements.decimation.value = decimation;
    const f = $("push-form").elements;
    const push = {
      arm: prop("PushRequest", "arm"),
      direction: prop("PushRequest", "direction"),
      peak_n: prop("PushRequest", "peak_n"),
      start_s: prop("PushRequest", "start_s"),
      duration_s: prop("PushRequest", "duration_s"),
    };
    if (push.arm) f.arm.value = push.arm;
    if (Array.isArray(push.direction)) [f.dx.value, f.dy.value, f.dz.value] = push.direction;
    ["peak_n", "start_s", "duration_s"].forEach((k) => { if (push[k] !== undefined) f[k].value = push[k]; });
    const d = push.direction || [];
    $("btn-paper-push").title =
      `the push of the paper's experiments (the server's defaults): ${push.peak_n} N on the ${push.arm} TCP ` +
      `along (${d.join(", ")}) for ${push.duration_s} s`;
  }

  // A number property's limits (an optional one is anyOf [number, null]).
  function limitsOf(p) {
    const o = [p, ...(p.anyOf || [])].find((x) => x.minimum !== undefined || x.maximum !== undefined) || {};
    return { min: o.minimum, max: o.maximum };
  }

  // -- keys ------------------------------------------------------------------------------------
  function showKeys() {
    const list = $("key-list");
    list.innerHTML = "";
    KEYS.forEach(([, label, what]) => {
      const dt = document.createElement("dt");
      const kbd = document.createElement("kbd");
      kbd.textContent = label;
      dt.appendChild(kbd);
      const dd = document.createElement("dd");
      dd.textContent = label === "1-5" ? `${what}: ${ui.variants.map((v, i) => `${i + 1} ${v}`).join(", ")}` : what;
      list.appendChild(dt);
      list.appendChild(dd);
    });
  }

  // One handler for the page and the embedded scene (same origin: its window's keys come here too).
  function onKey(ev) {
    if (!ui.enabled) return;
    const action = keyAction(ev, ui.paused, ui.variants.length);
    if (!action) return;
    ev.preventDefault();
    if (action.control) control(action.control);
    else if (action.push) sendPush({});
    else setVariant(ui.variants[action.variant]);
  }

  function listenForKeys(win) {
    try {
      win.addEventListener("keydown", onKey);
    } catch (_) {
      // another origin: its keys stay there
    }
  }

  async function setVariant(variant) {
    try {
      const r = await api("POST", "/api/switches", { variant });
      SWITCHES.forEach((n) => { $(`sw-${n}`).checked = Boolean(r.switches[n]); });
      say(`variant "${variant}": ${ack(r)}`, "ok");
    } catch (err) {
      say(`variant ${variant} refused: ${err.message}`, "error");
    }
  }

  // -- translation and gains (the same commands as the scene panel's) ---------------------------
  function buildTranslation() {
    const select = $("vft-translation");
    select.innerHTML = "";
    ui.translations.forEach((t) => {
      const opt = document.createElement("option");
      opt.value = t;
      opt.textContent = t === "force" ? "force (the paper)" : t;
      select.appendChild(opt);
    });
  }

  function buildGains(model) {
    const list = $("gain-list");
    if (!model || !model.properties) {
      list.innerHTML = '<span class="muted">the server did not describe its gains</span>';
      return;
    }
    list.innerHTML = "";
    Object.entries(model.properties).forEach(([name, p]) => {
      const lim = limitsOf(p);
      ui.gainLimits[name] = lim;
      const label = document.createElement("label");
      label.className = "gain";
      label.title = `${name}: ${p.description || ""}`;
      const text = document.createElement("span");
      text.textContent = name;
      const input = document.createElement("input");
      input.type = "number";
      input.step = "any";
      input.dataset.gain = name;
      input.setAttribute("aria-label", name);
      if (lim.min !== undefined) input.placeholder = `${lim.min}…${lim.max}`;
      input.addEventListener("change", () => sendGain(name, input));
      label.appendChild(text);
      label.appendChild(input);
      list.appendChild(label);
    });
  }

  async function sendGain(name, input) {
    const value = Number(input.value);
    ui.gainsPending += 1;
    try {
      const r = await api("POST", "/api/gains", { [name]: value });
      showGains(r.gains, true);
      say(`${name} = ${r.gains[name]}: ${ack(r)}`, "ok");
    } catch (err) {
      const lim = ui.gainLimits[name] || {};
      const range = lim.min !== undefined ? ` (allowed: ${lim.min} to ${lim.max})` : "";
      say(`${name} refused: ${err.message}${range}`, "error");
      pollState(true);
    } finally {
      ui.gainsPending -= 1;
    }
  }

  function showGains(gains, force) {
    if (!gains || (ui.gainsPending && !force)) return;
    document.querySelectorAll("input[data-gain]").forEach((el) => {
      const v = gains[el.dataset.gain];
      if (v !== undefined && (force || document.activeElement !== el)) el.value = Number(v.toPrecision(6));
    });
  }

  // The state that changes rarely: gains, translation, the plant's load and the CMP running.
  async function pollState(force) {
    if (!ui.ready) return;
    let st;
    try {
      st = await api("GET", "/api/state");
    } catch (_) {
      return;
    }
    showGains(st.gains, Boolean(force));
    const sel = $("vft-translation");
    if (!ui.translationPending && document.activeElement !== sel && st.vft_translation) sel.value = st.vft_translation;
    const parts = [];
    if (st.load_kg) parts.push(`load: left ${fmt(st.load_kg.left, 2)} kg, right ${fmt(st.load_kg.right, 2)} kg`);
    if (st.cmp) parts.push(`CMP running: ${st.cmp}`);
    $("plant-state").textContent = parts.length ? parts.join(" · ") : "";
    showCompare(st.rigs || []);
    if (st.cmp) {
      const run = $("cmp-run");
      if (document.activeElement !== run && [...run.options].some((o) => o.value === st.cmp)) run.value = st.cmp;
    }
  }

  // -- health and learning -----------------------------------------------------------------------
  async function pollHealth() {
    let h;
    try {
      h = await api("GET", "/api/health");
    } catch (_) {
      setStatus("offline", "server unreachable");
      return;
    }
    const bar = $("learn-progress");
    if (h.status === "running" && h.ready) {
      setStatus("running", `running · v${h.version}`);
      bar.hidden = true;
      if (!ui.ready) {
        ui.ready = true; // the controls are enabled once the first metrics have set them
        refreshRuns();
        if (!ui.cmpLoaded) loadCmps();
      }
    } else if (h.status === "running" || h.status === "stalled") {
      // the loop stalls: say why, and keep the controls (the loop queues what they send)
      setStatus("stalled", `stalled: ${h.reason || "the control loop is not ticking"} · commands are queued`);
      bar.hidden = true;
      ui.ready = false;
    } else if (h.status === "learning" || h.status === "starting") {
      // once the CMP is learned, health's reason says what the server does until the loop runs (a first
      // start compiles the control law for a while)
      const doing = (h.reason || "").replace(/^the live session is not ready: /, "");
      const learned = h.learning_progress >= 1 && doing !== "" && doing !== h.status;
      setStatus("learning", learned ? `${doing}…` : `learning the CMP… ${Math.round(100 * h.learning_progress)} %`);
      bar.hidden = false;
      bar.value = h.learning_progress;
      ui.ready = false;
      setEnabled(false);
    } else {
      // stalled, restarting, error (a failed loop, or a session that could not start): health's reason
      const failed = h.status === "error";
      setStatus(failed ? "error" : "learning", `${failed ? "error" : h.status}: ${h.reason || h.error || "unknown"}`);
      bar.hidden = true;
      ui.ready = false;
      setEnabled(false);
    }
    showScene(sceneAddress(h));
  }

  // The scene's address: scene_url (the scene proxied on this origin) or, from older servers, its port.
  function sceneAddress(h) {
    if (h.scene_url) return new URL(h.scene_url, location.href).href;
    if (h.viser_port) return `${location.protocol}//${location.hostname}:${h.viser_port}/`;
    return null;
  }

  function setStatus(status, text) {
    $("status").dataset.status = status;
    $("status-text").textContent = text;
  }

  function setEnabled(on) {
    ui.enabled = on;
    document.querySelectorAll("input[data-switch], .buttons button, form button, #vft-translation").forEach((el) => {
      el.disabled = !on;
    });
  }

  function showScene(url) {
    const frame = $("scene-frame");
    const placeholder = $("scene-placeholder");
    if (new URLSearchParams(location.search).get("scene") === "0") {
      placeholder.textContent = "the 3D scene is not embedded (?scene=0)";
      if (url) showSceneLink(url);
      return;
    }
    if (!url) {
      placeholder.textContent = "the 3D scene is not running (see the server's log)";
      return;
    }
    if (ui.sceneShown) return;
    ui.sceneShown = true;
    const iframe = document.createElement("iframe");
    iframe.src = url;
    iframe.title = "3D scene (viser)";
    iframe.allow = "fullscreen";
    iframe.addEventListener("load", () => listenForKeys(iframe.contentWindow));
    placeholder.remove();
    frame.appendChild(iframe);
    showSceneLink(url);
  }

  function showSceneLink(url) {
    const link = $("scene-link");
    link.href = url;
    link.hidden = false;
  }

  // -- metrics ---------------------------------------------------------------------------------
  async function pollMetrics() {
    if (!ui.ready) return;
    let m;
    const controlsDone = ui.controlsDone;
    try {
      m = await api("GET", "/api/metrics");
    } catch (err) {
      ui.ready = false; // back to polling /api/health until the session answers again
      if (err.status === 503) return; // a stall: the status says so; the controls stay (commands are queued)
      say(`metrics: ${err.message}`, "error");
      setEnabled(false);
      return;
    }
    $("m-eabs").textContent = fmt(1e3 * m.e_abs_m, 2);
    $("m-erel").textContent = fmt(1e3 * m.e_rel_m, 3);
    $("m-rate").textContent = fmt(m.loop.rate_hz, 0);
    $("m-lag").textContent = fmt(m.loop.lag_p99_ms, 2);
    m.arms.forEach((arm, i) => {
      $(`m-app-${arm}`).textContent = fmt(m.applied_n[i], 1);
      $(`m-est-${arm}`).textContent = fmt(m.estimated_n[i], 1);
    });
    $("m-time").textContent = `t = ${fmt(m.sim_t_s, 1)} s · task ${fmt(m.traj_t_s, 1)} s`;
    const flags = $("m-flags");
    flags.textContent = m.safety_stop ? "SAFETY STOP" : m.paused ? "paused (. steps one tick)" : "";
    flags.className = m.safety_stop ? "alert" : "";

    if (ui.switchPending === 0) {
      SWITCHES.forEach((name) => { $(`sw-${name}`).checked = Boolean(m.switches[name]); });
    }
    $("variant").textContent = m.variant ? `variant ${m.variant}` : "custom";
    if (ui.controlsInFlight === 0 && controlsDone === ui.controlsDone) {
      ui.paused = m.paused;
      ui.playing = m.playing;
    }
    showPlayback();
    showHold(m);
    if (m.recording !== ui.recording) {
      ui.recording = m.recording;
      showRecording();
      refreshRuns();
    }
    showEvents(m.events);
    if (!ui.enabled) setEnabled(true);
  }

  // While the trajectory is stopped, say what is held and why a small error can remain.
  function showHold(m) {
    const note = $("hold-note");
    note.hidden = m.playing;
    if (m.playing) return;
    note.textContent =
      `Trajectory stopped at task time ${fmt(m.traj_t_s, 2)} s: the arms hold that instant's q_d at rest ` +
      `(zero desired velocity). The error left (now ${fmt(1e3 * m.e_abs_m, 2)} mm absolute) is the part of ` +
      "τ_rec that accelerated the load when it was learned in motion: up to a few mm at the task's fastest instants.";
  }

  function showEvents(events) {
    const fresh = events.filter((e) => e.t_wall > ui.lastEvent);
    if (!fresh.length) return;
    ui.lastEvent = fresh[fresh.length - 1].t_wall;
    const list = $("events");
    if (list.firstElementChild && list.firstElementChild.classList.contains("muted")) list.innerHTML = "";
    fresh.forEach((e) => {
      const li = document.createElement("li");
      li.dataset.kind = e.kind;
      const kind = document.createElement("span");
      kind.className = "kind";
      kind.textContent = e.kind;
      li.appendChild(kind);
      li.appendChild(document.createTextNode(`t=${fmt(e.sim_t_s, 1)} s · ${e.message}`));
      list.insertBefore(li, list.firstChild);
    });
    while (list.children.length > 50) list.removeChild(list.lastChild);
  }

  // -- plots -----------------------------------------------------------------------------------
  // A uPlot chart in el that follows el's width. series: [{label, stroke, dash}], x in seconds.
  // yRange(min, max) -> [lo, hi] fixes the y scale (a minimum span) instead of uPlot's autoscale.
  function makePlot(el, title, yLabel, series, xLabel, yRange) {
    const y = yRange ? { range: (u, lo, hi) => yRange(lo, hi) } : {};
    const opts = {
      title,
      width: Math.max(el.clientWidth, 200),
      height: PLOT_HEIGHT,
      scales: { x: { time: false }, y },
      legend: { live: false },
      cursor: { drag: { x: false, y: false } },
      series: [{ label: xLabel }, ...series.map((s) => ({ width: 1.5, points: { show: false }, ...s }))],
      axes: [
        { label: xLabel, size: 40 },
        { label: yLabel, size: 56, labelSize: 18, labelFont: "11px system-ui, sans-serif", ticks: { show: true } },
      ],
    };
    const plot = new uPlot(opts, [[], ...series.map(() => [])], el);
    new ResizeObserver(() => plot.setSize({ width: Math.max(el.clientWidth, 200), height: PLOT_HEIGHT })).observe(el);
    return plot;
  }

  // A magnitude's range: from 0 to at least span, with room above the largest value.
  const magnitudeRange = (span) => (lo, hi) => [0, Math.max(span, isFinite(hi) ? 1.15 * hi : span)];

  // A signal's range: the data with at least span around its middle; for forces around 0 as well.
  function spanRange(span, aroundZero) {
    return (lo, hi) => {
      if (!isFinite(lo) || !isFinite(hi)) return aroundZero ? [-span / 2, span / 2] : [0, span];
      if (aroundZero) { lo = Math.min(lo, -span / 2); hi = Math.max(hi, span / 2); }
      if (hi - lo < span) { const mid = (lo + hi) / 2; lo = mid - span / 2; hi = mid + span / 2; }
      const pad = 0.05 * (hi - lo);
      return [lo - pad, hi + pad];
    };
  }

  function buildLivePlots() {
    const x = "time [s] (0 = now)";
    ui.plots.errors = makePlot($("plot-errors"), "task errors (magnitudes)", "|e| [mm] (magnitude)", [
      { label: "|e_abs| [mm]", stroke: "#1f77b4" },
      { label: "|e_rel| [mm]", stroke: "#d62728" },
    ], x, magnitudeRange(MIN_SPAN.error_mm));
    ["left", "right"].forEach((arm) => {
      ui.plots[arm] = makePlot($(`plot-force-${arm}`), `force on the ${arm} arm (magnitude)`, "|F| [N] (magnitude)", [
        { label: "|applied| [N]", stroke: ARM_COLOURS[arm] },
        { label: "|estimated| [N]", stroke: "#2a9d8f", dash: [6, 4] },
      ], x, magnitudeRange(MIN_SPAN.force_n));
    });
  }

  // Seconds before now of each sample; a reset (time going back) is bridged with the usual step.
  function secondsAgo(t) {
    const n = t.length;
    if (!n) return [];
    const steps = [];
    for (let i = 1; i < n; i++) steps.push(t[i] - t[i - 1]);
    const usual = steps.filter((s) => s > 0).sort((a, b) => a - b)[Math.floor(steps.length / 2)] || 0.02;
    const x = new Array(n);
    x[n - 1] = 0;
    for (let i = n - 2; i >= 0; i--) x[i] = x[i + 1] - (steps[i] > 0 ? steps[i] : usual);
    return x;
  }

  async function pollHistory() {
    if (!ui.ready || !ui.plots.errors) return;
    let h;
    try {
      h = await api("GET", "/api/history");
    } catch (_) {
      return;
    }
    const x = secondsAgo(h.t_s);
    ui.plots.errors.setData([x, h.e_abs_m.map((v) => 1e3 * v), h.e_rel_m.map((v) => 1e3 * v)]);
    h.arms.forEach((arm, i) => {
      if (!ui.plots[arm]) return;
      ui.plots[arm].setData([x, h.applied_n.map((r) => r[i]), h.estimated_n.map((r) => r[i])]);
    });
  }

  // -- CMP view --------------------------------------------------------------------------------
  async function loadCmps() {
    let r;
    try {
      r = await api("GET", "/api/cmps");
    } catch (err) {
      $("cmp-info").textContent = `CMPs: ${err.message}`;
      return;
    }
    ui.cmpLoaded = true;
    ["cmp-name", "cmp-run"].forEach((id) => {
      const select = $(id);
      select.innerHTML = "";
      r.cmps.forEach((c) => {
        const opt = document.createElement("option");
        opt.value = c.name;
        const load = c.load_kg !== undefined ? ` · ${fmt(c.load_kg, 2)} kg` : "";
        opt.textContent = `${c.name}${load}${c.active ? " (running)" : ""}`;
        if (c.active) opt.selected = true;
        select.appendChild(opt);
      });
    });
    if (!r.cmps.length) {
      $("cmp-info").textContent = "no stored CMP yet";
      return;
    }
    await showCmp();
  }

  async function showCmp() {
    const name = $("cmp-name").value;
    if (!name) return;
    let tr, detail;
    try {
      [tr, detail] = await Promise.all([
        api("GET", `/api/cmps/${encodeURIComponent(name)}/trajectory?dt_s=${CMP_DT_S}`),
        api("GET", `/api/cmps/${encodeURIComponent(name)}`),
      ]);
    } catch (err) {
      $("cmp-info").textContent = `CMP ${name}: ${err.message}`;
      return;
    }
    ui.cmpTrajectory = tr;
    const link = $("cmp-download");
    link.href = `/api/cmps/${encodeURIComponent(name)}/npz`;
    link.setAttribute("download", `${name}.npz`);
    link.textContent = "download .npz";
    link.hidden = false;
    const i = detail.info;
    $("cmp-info").textContent =
      `load ${fmt(i.load_kg, 2)} kg · ${fmt(i.duration_s, 1)} s · ${i.n_joints} joints · ` +
      `${i.n_kernels_q} DMP and ${i.n_kernels_tau} torque kernels per joint · fit RMS ≤ ` +
      `${sig(i.fit_rms_max_q_rad)} rad, ${sig(i.fit_rms_max_tau_nm)} N m · created ${i.created_utc}`;
    drawCmp();
  }

  function drawCmp() {
    const tr = ui.cmpTrajectory;
    if (!tr) return;
    const arm = $("cmp-arm").value;
    const joints = tr.joint_names.map((j, k) => [j, k]).filter(([j]) => j.startsWith(`${arm}/`));
    const series = joints.map(([j], n) => ({ label: j.split("/")[1], stroke: COLOURS[n % COLOURS.length] }));
    ["q", "tau"].forEach((kind) => {
      const el = $(`plot-cmp-${kind}`);
      const old = ui.plots[`cmp-${kind}`];
      if (old) old.destroy();
      el.innerHTML = "";
      const title = kind === "q" ? `q_d(t), ${arm} arm` : `τ_rec(t), ${arm} arm`;
      const unit = kind === "q" ? "q_d [rad]" : "τ_rec [N m]";
      const plot = makePlot(el, title, unit, series, "task time [s]");
      const rows = kind === "q" ? tr.q_d : tr.tau_f;
      plot.setData([tr.t_s, ...joints.map(([, k]) => rows.map((r) => r[k]))]);
      ui.plots[`cmp-${kind}`] = plot;
    });
  }

  // -- controls --------------------------------------------------------------------------------
  function wireSwitches() {
    SWITCHES.forEach((name) => {
      const box = $(`sw-${name}`);
      box.addEventListener("change", async () => {
        ui.switchPending += 1;
        try {
          const r = await api("POST", "/api/switches", { [name]: box.checked });
          SWITCHES.forEach((n) => { $(`sw-${n}`).checked = Boolean(r.switches[n]); });
          say(`switches: ${r.variant ? `variant "${r.variant}"` : "custom"}`, "ok");
        } catch (err) {
          box.checked = !box.checked;
          say(`switch refused: ${err.message}`, "error");
        } finally {
          ui.switchPending -= 1;
        }
      });
    });
  }

  function wireButtons() {
    $("btn-pause").addEventListener("click", () => control(ui.paused ? "resume" : "pause"));
    $("btn-step").addEventListener("click", () => control("step"));
    $("btn-play").addEventListener("click", () => control(ui.playing ? "stop" : "play"));
    $("btn-reset").addEventListener("click", () => control("reset"));
    $("vft-translation").addEventListener("change", async (ev) => {
      const value = ev.target.value;
      ui.translationPending += 1; // the state poll must not put back the old value meanwhile
      try {
        const r = await api("POST", "/api/switches", { vft_translation: value });
        ev.target.value = r.vft_translation;
        say(`tau_vft copies the ${r.vft_translation}: ${ack(r)}`, "ok");
      } catch (err) {
        say(`translation refused: ${err.message}`, "error");
      } finally {
        ui.translationPending -= 1;
      }
      if (!ui.translationPending) pollState(true);
    });
  }

  // The buttons' names: the same words as the scene panel's (app/server/scene/gui.py LABELS).
  const LABELS = {
    pause: "Pause",
    resume: "Resume",
    step: "Step",
    reset: "Reset",
    play: "Play trajectory",
    stop: "Stop trajectory",
    push: "Push",
    paper_push: "Replay the paper's push",
    compare: "Apply compare",
    compare_off: "One rig",
  };

  // -- compare mode (POST /api/control {action: "compare"}, as the scene panel's "Apply compare") -----
  // The compare list of the rigs in /api/state: each rig's variant (the main rig's name when its
  // switches form none), "" for one rig (as app/server/scene/gui.py compare_text).
  const compareText = (rigs) => rigs.map((r) => r.variant || r.name).join(",");
  const rigCount = (n) => `${n} rig${n === 1 ? "" : "s"}`;

  function buildCompareVariants() {
    const box = $("compare-variants");
    box.innerHTML = "";
    ui.variants.forEach((v) => {
      const b = document.createElement("button");
      b.type = "button";
      b.textContent = `+ ${v}`;
      b.dataset.variant = v;
      b.disabled = !ui.enabled;
      b.addEventListener("click", () => {
        const field = $("compare-list");
        const items = field.value.split(",").map((t) => t.trim()).filter((t) => t);
        field.value = [...items, v].join(",");
        ui.compareEdited = true;
      });
      box.appendChild(b);
    });
  }

  function showCompare(rigs) {
    if (ui.switchingCompare) return;
    const text = compareText(rigs);
    const now = rigs.length
      ? `running ${rigCount(rigs.length)}: ${rigs.map((r, i) => (i === 0 ? `${r.name} (main)` : r.name)).join(", ")}`
      : "one rig (list variants and apply to compare them side by side)";
    $("compare-state").textContent = ui.compareNote ? `${now} · ${ui.compareNote}` : now;
    if (text !== ui.compareShown) { // only when the rigs change, and never over what someone typed
      ui.compareShown = text;
      if (!ui.compareEdited) $("compare-list").value = text;
    }
  }

  async function switchCompare(text) {
    const name = LABELS[text.trim() ? "compare" : "compare_off"];
    ui.switchingCompare = true;
    $("compare-state").textContent = "switching: the loop starts the new rigs…";
    say(`${name}: switching…`, "");
    try {
      const r = await api("POST", "/api/control", { action: "compare", compare: text });
      const now = r.rigs.length ? `${rigCount(r.rigs.length)} (${r.rigs.map((x) => x.name).join(", ")})` : "one rig";
      const stopped = r.stopped_recording ? `; recording ${r.stopped_recording} stopped (its log is complete)` : "";
      ui.compareNote = `${name}: done: ${now}${stopped}`;
      say(ui.compareNote, "ok");
      ui.switchingCompare = false;
      ui.compareEdited = false;
      ui.compareShown = null; // the field shows the rigs now running
      showCompare(r.rigs);
    } catch (err) {
      ui.compareNote = `${name} refused: ${err.message}`;
      say(ui.compareNote, "error");
      ui.switchingCompare = false;
      $("compare-state").textContent = ui.compareNote;
    }
  }

  function wireCompare() {
    $("compare-form").addEventListener("submit", (ev) => {
      ev.preventDefault();
      switchCompare($("compare-list").value);
    });
    $("btn-compare-off").addEventListener("click", () => switchCompare(""));
    $("compare-list").addEventListener("input", () => { ui.compareEdited = true; });
  }

  // The pause and play buttons' labels and the step button, from what the page holds as the loop's state.
  function showPlayback() {
    $("btn-pause").textContent = ui.paused ? LABELS.resume : LABELS.pause;
    $("btn-play").textContent = ui.playing ? LABELS.stop : LABELS.play;
    $("btn-step").disabled = !ui.paused;
  }

  // The loop's commands from this page, sent one after the other in the order they were given: two on
  // separate connections at once could reach the server the other way round.
  let controlChain = Promise.resolve();

  function control(action) {
    const name = LABELS[action] || action;
    if (action === "step" && !ui.paused) {
      say("Step: pause first (space), then . steps one control tick", "error");
      return controlChain;
    }
    // A pause, resume, play or stop counts at once: Space (or the button) pressed again before the answer,
    // or before the next metrics, asks for the other one, as the user means, instead of the same one again.
    const asked = { pause: ["paused", true], resume: ["paused", false], play: ["playing", true], stop: ["playing", false] }[action];
    if (asked) ui[asked[0]] = asked[1];
    ui.controlsInFlight += 1;
    const send = async () => {
      try {
        const r = await api("POST", "/api/control", { action });
        if (ui.controlsInFlight === 1) { // the last one given: its answer is the state (a queued one's: as asked)
          ui.paused = r.paused;
          ui.playing = r.playing;
          if (asked) ui[asked[0]] = asked[1];
        }
        say(`${name}: ${ack(r)}`, "ok");
      } catch (err) {
        say(`${name} refused: ${err.message}`, "error");
      } finally {
        ui.controlsInFlight -= 1;
        ui.controlsDone += 1;
        showPlayback();
      }
    };
    controlChain = controlChain.then(send);
    return controlChain;
  }

  function showPushError(text) {
    const el = $("push-error");
    el.textContent = text || "";
    el.hidden = !text;
    $("push-form").elements.peak_n.toggleAttribute("aria-invalid", Boolean(text));
  }

  async function sendPush(body) {
    showPushError("");
    try {
      const r = await api("POST", "/api/push", body);
      say(`push on the ${r.arm} arm: ${fmt(r.peak_n, 1)} N over ${fmt(r.duration_s, 2)} s: ${ack(r)}`, "ok");
    } catch (err) {
      // a peak is a magnitude: say how to push the other way
      const why = typeof body.peak_n === "number" && body.peak_n < 0
        ? " The peak is the force's magnitude (>= 0); to push the other way, reverse the direction."
        : "";
      showPushError(`Refused: ${err.message}.${why}`);
      say(`push refused: ${err.message}`, "error");
    }
  }

  function wirePlant() {
    $("load-form").addEventListener("submit", async (ev) => {
      ev.preventDefault();
      const f = ev.target.elements;
      const body = { arm: f.arm.value, kg: Number(f.kg.value) };
      try {
        const r = await api("POST", "/api/load", body);
        say(`load ${fmt(body.kg, 2)} kg on ${body.arm === "both" ? "both arms" : `the ${body.arm} arm`}: ${ack(r)}`, "ok");
        pollState(true);
      } catch (err) {
        say(`load refused: ${err.message}`, "error");
        $("plant-state").textContent = `load refused: ${err.message}`;
      }
    });
    $("cmp-run-form").addEventListener("submit", async (ev) => {
      ev.preventDefault();
      const name = $("cmp-run").value;
      try {
        const r = await api("POST", "/api/cmp", { name });
        say(`CMP ${name} runs: ${ack(r)}`, "ok");
        ui.cmpLoaded = false;
        loadCmps();
        pollState(true);
      } catch (err) {
        say(`CMP refused: ${err.message}`, "error");
        $("plant-state").textContent = `CMP refused: ${err.message}`;
      }
    });
  }

  // -- any signal of a run log ------------------------------------------------------------------
  function parseColumn(name) {
    const m = COLUMN_NAME.exec(name);
    return m ? { key: m[1], index: m[2] || "", part: m[3] || "" } : { key: name, index: "", part: "" };
  }

  function fillSelect(id, values, keep) {
    const sel = $(id);
    const old = keep ? sel.value : null;
    sel.innerHTML = "";
    values.forEach((v) => {
      const opt = document.createElement("option");
      opt.value = v;
      opt.textContent = v || "–";
      sel.appendChild(opt);
    });
    if (old !== null && values.includes(old)) sel.value = old;
    sel.disabled = values.length <= 1 && values[0] === "";
  }

  async function signalRuns(runs, recording) {
    const ids = runs.map((r) => r.run_id);
    fillSelect("sig-run", ids, true);
    if (!ids.length) return;
    if (recording && $("sig-run").value !== recording && ui.signal.run === null) $("sig-run").value = recording;
    if ($("sig-run").value !== ui.signal.run) await signalColumns();
    ui.signal.recording = $("sig-run").value === recording;
  }

  async function signalColumns() {
    const run = $("sig-run").value;
    if (!run) return;
    let meta;
    try {
      meta = await api("GET", `/api/runs/${encodeURIComponent(run)}`);
    } catch (err) {
      $("sig-info").textContent = `run ${run}: ${err.message}`;
      return;
    }
    ui.signal.run = run;
    ui.signal.columns = (meta.columns || []).map((c) => ({ ...c, ...parseColumn(c.name) }));
    const keys = [...new Set(ui.signal.columns.map((c) => c.key))].filter((k) => k !== "t_s");
    fillSelect("sig-key", keys, ui.signal.keyChosen);
    if (!ui.signal.keyChosen && keys.includes("applied_n")) $("sig-key").value = "applied_n";
    signalIndices();
  }

  function signalIndices() {
    const key = $("sig-key").value;
    const cols = ui.signal.columns.filter((c) => c.key === key);
    fillSelect("sig-index", [...new Set(cols.map((c) => c.index))], true);
    signalParts();
  }

  function signalParts() {
    const key = $("sig-key").value;
    const index = $("sig-index").value;
    const cols = ui.signal.columns.filter((c) => c.key === key && c.index === index);
    fillSelect("sig-part", [...new Set(cols.map((c) => c.part))], true);
    drawSignal();
  }

  function signalColumn() {
    const [key, index, part] = ["sig-key", "sig-index", "sig-part"].map((id) => $(id).value);
    return ui.signal.columns.find((c) => c.key === key && c.index === index && c.part === part);
  }

  async function drawSignal() {
    const col = signalColumn();
    const run = ui.signal.run;
    if (!col || !run) return;
    const generation = ++ui.signal.generation; // a later choice wins over an earlier one still loading
    let text;
    try {
      const res = await fetch(`/api/runs/${encodeURIComponent(run)}/csv`);
      if (!res.ok) throw new Error(`${res.status} ${res.statusText}`);
      text = await res.text();
    } catch (err) {
      $("sig-info").textContent = `run ${run}: ${err.message}`;
      return;
    }
    if (generation !== ui.signal.generation) return;
    const lines = text.split("\n").filter((l) => l.trim());
    const header = (lines.shift() || "").split(",");
    const it = header.indexOf("t_s");
    const ic = header.indexOf(col.name);
    if (it < 0 || ic < 0) {
      $("sig-info").textContent = `run ${run} has no column ${col.name}`;
      return;
    }
    const t = [], v = [];
    lines.forEach((l) => {
      const cells = l.split(",");
      t.push(Number(cells[it]));
      v.push(Number(cells[ic]));
    });
    const unit = col.unit || "";
    const el = $("plot-signal");
    if (ui.plots.signal) ui.plots.signal.destroy();
    el.innerHTML = "";
    const span = SIGNAL_MIN_SPAN[unit] || 1e-9;
    const yLabel = `${col.name} [${unit || "–"}]`;
    ui.plots.signal = makePlot(el, col.name, yLabel, [{ label: yLabel, stroke: "#6a3d9a" }],
      "time since the recording started [s]", spanRange(span, unit === "N"));
    ui.plots.signal.setData([t, v]);
    $("sig-info").textContent = `${col.name}: ${col.description} [${unit || "–"}] · ${t.length} rows of ${run}` +
      (ui.signal.recording ? " (recording: refreshed every few seconds)" : "");
  }

  function wireSignal() {
    $("sig-run").addEventListener("change", () => { ui.signal.run = null; signalColumns(); });
    $("sig-key").addEventListener("change", () => { ui.signal.keyChosen = true; signalIndices(); });
    $("sig-index").addEventListener("change", signalParts);
    $("sig-part").addEventListener("change", drawSignal);
  }

  function wirePush() {
    $("push-form").addEventListener("submit", (ev) => {
      ev.preventDefault();
      const f = ev.target.elements;
      const num = (el) => Number(el.value);
      sendPush({
        arm: f.arm.value,
        direction: [num(f.dx), num(f.dy), num(f.dz)],
        peak_n: num(f.peak_n),
        start_s: num(f.start_s),
        duration_s: num(f.duration_s),
      });
    });
    $("btn-paper-push").addEventListener("click", () => sendPush({})); // the server's defaults
    $("push-form").addEventListener("input", () => showPushError(""));
  }

  function wireRecording() {
    $("record-form").addEventListener("submit", async (ev) => {
      ev.preventDefault();
      const f = ev.target.elements;
      try {
        if (ui.recording) {
          const r = await api("POST", "/api/runs/stop", { run_id: ui.recording });
          say(r.run_id ? `stopped ${r.run_id} (${r.meta ? r.meta.rows : "?"} rows)` : "nothing was recording", "ok");
          ui.recording = null;
        } else {
          const body = { note: f.note.value };
          if (f.decimation.value !== "") body.decimation = Math.round(Number(f.decimation.value));
          const r = await api("POST", "/api/runs/start", body);
          ui.recording = r.run_id;
          say(`recording ${r.run_id}`, "ok");
        }
      } catch (err) {
        say(`recording: ${err.message}`, "error");
      }
      showRecording();
      refreshRuns();
    });
  }

  function showRecording() {
    const btn = $("btn-record");
    btn.textContent = ui.recording ? "stop recording" : "start recording";
    btn.classList.toggle("recording", Boolean(ui.recording));
  }

  // The downloads of a run: the CSV, the MCAP file (Foxglove) and a figure.
  function runFiles(run) {
    const base = `/api/runs/${encodeURIComponent(run.run_id)}`;
    return [
      ["CSV", run.csv_url || `${base}/csv`, `${run.run_id}.csv`, "the log: one line per recorded tick"],
      ["MCAP", run.mcap_url || `${base}/mcap`, `${run.run_id}.mcap`, "for Foxglove: the robot, its frames, joint states, forces"],
      ["figure", run.figure_url || `${base}/figure.png`, `${run.run_id}.png`, "errors, forces and torque terms over time"],
    ];
  }

  async function refreshRuns() {
    let r;
    try {
      r = await api("GET", "/api/runs");
    } catch (_) {
      return;
    }
    if (typeof uPlot === "function") signalRuns(r.runs, r.recording);
    const body = $("runs");
    body.innerHTML = "";
    if (!r.runs.length) {
      const tr = document.createElement("tr");
      const td = document.createElement("td");
      td.colSpan = 6;
      td.className = "muted";
      td.textContent = "no runs yet";
      tr.appendChild(td);
      body.appendChild(tr);
      return;
    }
    r.runs.forEach((run) => {
      const tr = document.createElement("tr");
      const live = run.run_id === r.recording;
      if (live) tr.className = "live";
      const cells = [
        run.run_id,
        (run.started_utc || "").replace("T", " ").replace("+00:00", ""),
        run.rows ?? "",
        run.decimation ?? "",
        run.note || "",
      ];
      cells.forEach((text) => {
        const td = document.createElement("td");
        td.textContent = String(text);
        td.title = String(text);
        tr.appendChild(td);
      });
      const td = document.createElement("td");
      td.className = "files";
      runFiles(run).forEach(([label, href, file, title]) => {
        const a = document.createElement("a");
        a.href = href;
        a.textContent = label;
        a.title = live ? `${title} (so far: the run is being recorded)` : title;
        a.setAttribute("download", file);
        td.appendChild(a);
      });
      tr.appendChild(td);
      body.appendChild(tr);
    });
  }

  // -- start -----------------------------------------------------------------------------------
  function start() {
    wireSwitches();
    wireButtons();
    wirePush();
    wireRecording();
    wirePlant();
    wireCompare();
    wireSignal();
    showKeys();
    listenForKeys(window);
    $("cmp-name").addEventListener("change", showCmp);
    $("cmp-arm").addEventListener("change", drawCmp);
    if (typeof uPlot === "function") {
      buildLivePlots();
    } else {
      $("plots-note").textContent = "the plotting library did not load (/static/vendor/uplot)";
    }
    loadDefaults();
    poll();
    every(HISTORY_MS, pollHistory);
    every(RUNS_MS, async () => { if (ui.ready) await refreshRuns(); });
    every(STATE_MS, () => pollState(false));
    every(SIGNAL_MS, async () => { if (ui.ready && ui.signal.recording) await drawSignal(); });
  }

  // One request at a time: /api/health (1 Hz) until the session runs, then /api/metrics (4 Hz).
  async function poll() {
    const ready = ui.ready;
    try {
      await (ready ? pollMetrics() : pollHealth());
    } finally {
      setTimeout(poll, ready && ui.ready ? METRICS_MS : ui.ready ? 0 : HEALTH_MS);
    }
  }

  // Call fn ms after each call has finished (never two requests of one kind at once).
  function every(ms, fn) {
    const loop = async () => {
      try { await fn(); } finally { setTimeout(loop, ms); }
    };
    setTimeout(loop, ms);
  }

  // For the browser tests: the live plots (uPlot instances: their scales and axes) and the key table.
  window.demoPage = { plots: ui.plots, keys: KEYS.map(([, label, what]) => [label, what]), labels: LABELS };
  // what static/compare.js draws its plots with
  window.bimanualDemo = { makePlot, secondsAgo };

  document.addEventListener("DOMContentLoaded", start);
})();
