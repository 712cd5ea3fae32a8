// The landing page of the live demo: polls the API and wires the controls to it (no libraries).
"use strict";

(() => {
  const METRICS_MS = 250; // ~4 Hz
  const HEALTH_MS = 1000;
  const RUNS_MS = 15000; // the list is also refreshed whenever a recording starts or stops
  const SWITCHES = ["tau_rec", "tau_biman", "tau_vft"];

  const $ = (id) => document.getElementById(id);
  const ui = {
    ready: false,
    enabled: false,
    sceneShown: false,
    paused: false,
    playing: true,
    recording: null,
    switchPending: 0,
    lastEvent: 0,
  };

  // -- API -------------------------------------------------------------------------------------
  async function api(method, path, body) {
    const init = { method, headers: {} };
    if (body !== undefined) {
      init.headers["Content-Type"] = "application/json";
      init.body = JSON.stringify(body);
    }
    const res = await fetch(path, init);
    const text = await res.text();
    let data = null;
    try { data = text ? JSON.parse(text) : null; } catch (_) { data = { detail: text }; }
    if (!res.ok) {
      const detail = data && data.detail ? data.detail : `${res.status} ${res.statusText}`;
      throw new Error(typeof detail === "string" ? detail : JSON.stringify(detail));
    }
    return data;
  }

  function say(text, kind) {
    const el = $("message");
    el.textContent = text;
    el.className = kind || "";
  }

  const fmt = (v, digits) => (typeof v === "number" && isFinite(v) ? v.toFixed(digits) : "–");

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
      }
    } else if (h.status === "error") {
      setStatus("error", `error: ${h.error || "unknown"}`);
      bar.hidden = true;
      ui.ready = false;
      setEnabled(false);
    } else {
      setStatus("learning", `learning the CMP… ${Math.round(100 * h.learning_progress)} %`);
      bar.hidden = false;
      bar.value = h.learning_progress;
      ui.ready = false;
      setEnabled(false);
    }
    showScene(h.scene_url);
  }

  function setStatus(status, text) {
    $("status").dataset.status = status;
    $("status-text").textContent = text;
  }

  function setEnabled(on) {
    ui.enabled = on;
    document.querySelectorAll("input[data-switch], .buttons button, form button").forEach((el) => {
      el.disabled = !on;
    });
  }

  function showScene(port) {
    const frame = $("scene-frame");
    const placeholder = $("scene-placeholder");
    if (new URLSearchParams(location.search).get("scene") === "0") {
      placeholder.textContent = "the 3D scene is not embedded (?scene=0)";
      if (port) showSceneLink(port);
      return;
    }
    if (!port) {
      placeholder.textContent = "the 3D scene is not running (see the server's log)";
      return;
    }
    if (ui.sceneShown) return;
    ui.sceneShown = true;
    const iframe = document.createElement("iframe");
    iframe.src = sceneUrl(port);
    iframe.title = "3D scene (viser)";
    iframe.allow = "fullscreen";
    placeholder.remove();
    frame.appendChild(iframe);
    showSceneLink(port);
  }

  const sceneUrl = (url) => url; // /api/health gives the scene's address on this same port

  function showSceneLink(port) {
    const link = $("scene-link");
    link.href = sceneUrl(port);
    link.hidden = false;
  }

  // -- metrics ---------------------------------------------------------------------------------
  async function pollMetrics() {
    if (!ui.ready) return;
    let m;
    try {
      m = await api("GET", "/api/metrics");
    } catch (err) {
      say(`metrics: ${err.message}`, "error");
      ui.ready = false; // back to polling /api/health until the session answers again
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
    flags.textContent = m.safety_stop ? "SAFETY STOP" : m.paused ? "paused" : "";
    flags.className = m.safety_stop ? "alert" : "";

    if (ui.switchPending === 0) {
      SWITCHES.forEach((name) => { $(`sw-${name}`).checked = Boolean(m.switches[name]); });
    }
    ui.paused = m.paused;
    ui.playing = m.playing;
    $("btn-pause").textContent = m.paused ? "resume" : "pause";
    $("btn-play").textContent = m.playing ? "stop trajectory" : "play trajectory";
    if (m.recording !== ui.recording) {
      ui.recording = m.recording;
      showRecording();
      refreshRuns();
    }
    showEvents(m.events);
    if (!ui.enabled) setEnabled(true);
  }

  function showEvents(events) {
    const fresh = events.filter((e) => e.t_wall > ui.lastEvent);
    if (!fresh.length) return;
    ui.lastEvent = fresh[fresh.length - 1].t_wall;
    const list = $("events");
    if (list.firstElementChild && list.firstElementChild.classList.contains("muted")) list.innerHTML = "";
    fresh.forEach((e) => {
      const li = document.createElement("li");
      const kind = document.createElement("span");
      kind.className = "kind";
      kind.textContent = e.kind;
      li.appendChild(kind);
      li.appendChild(document.createTextNode(`t=${fmt(e.sim_t_s, 1)} s · ${e.message}`));
      list.insertBefore(li, list.firstChild);
    });
    while (list.children.length > 30) list.removeChild(list.lastChild);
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
    $("btn-play").addEventListener("click", () => control(ui.playing ? "stop" : "play"));
    $("btn-reset").addEventListener("click", () => control("reset"));
  }

  async function control(action) {
    try {
      const r = await api("POST", "/api/control", { action });
      ui.paused = r.paused;
      ui.playing = r.playing;
      say(`${action}: done`, "ok");
    } catch (err) {
      say(`${action} refused: ${err.message}`, "error");
    }
  }

  function wirePush() {
    $("push-form").addEventListener("submit", async (ev) => {
      ev.preventDefault();
      const f = ev.target.elements;
      const num = (el) => Number(el.value);
      const body = {
        arm: f.arm.value,
        direction: [num(f.dx), num(f.dy), num(f.dz)],
        peak_n: num(f.peak_n),
        start_s: num(f.start_s),
        duration_s: num(f.duration_s),
      };
      try {
        const r = await api("POST", "/api/push", body);
        say(`push on the ${r.arm} arm: ${fmt(r.peak_n, 1)} N over ${fmt(r.duration_s, 2)} s`, "ok");
      } catch (err) {
        say(`push refused: ${err.message}`, "error");
      }
    });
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
          const r = await api("POST", "/api/runs/start", {
            decimation: Math.round(Number(f.decimation.value)),
            note: f.note.value,
          });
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

  async function refreshRuns() {
    let r;
    try {
      r = await api("GET", "/api/runs");
    } catch (_) {
      return;
    }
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
      if (run.run_id === r.recording) tr.className = "live";
      const cells = [
        run.run_id,
        (run.started_utc || "").replace("T", " ").replace("+00:00", ""),
        run.rows ?? "",
        run.decimation ?? "",
        run.note || "",
      ];
      cells.forEach((text, i) => {
        const td = document.createElement("td");
        td.textContent = String(text);
        if (i === 4) { td.className = "note"; td.title = String(text); }
        tr.appendChild(td);
      });
      const td = document.createElement("td");
      const a = document.createElement("a");
      a.href = run.csv_url;
      a.textContent = "CSV";
      a.setAttribute("download", `${run.run_id}.csv`);
      td.appendChild(a);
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
    poll();
    every(RUNS_MS, async () => { if (ui.ready) await refreshRuns(); });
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

  document.addEventListener("DOMContentLoaded", start);
})();
