// The demo's keys on the standalone scene page (/scene/, viser's page, which the server serves with this
// script and common.js added): the landing page's keys (common.js), sent to the same API. Inside the
// landing page's frame the page itself listens to this window, so here the script does nothing.
"use strict";

(() => {
  if (window.parent !== window) return;
  const { keyAction, request, enumOf } = window.demoCommon;
  let variants = [];

  async function call(method, path, body) {
    const { res, data } = await request(method, path, body);
    if (!res.ok) console.warn(`${method} ${path}: ${res.status}`, data);
    return res.ok ? data : null;
  }

  call("GET", "/openapi.json").then((schema) => {
    variants = enumOf((schema && schema.components && schema.components.schemas) || {}, "SwitchesRequest", "variant");
  });

  // One key's requests after the last key's have been answered: Space pressed twice at once reads the
  // state the first press left, so it resumes instead of pausing again.
  let keyChain = Promise.resolve();

  window.addEventListener("keydown", (ev) => {
    const action = keyAction(ev, false, variants.length);
    if (!action) return;
    ev.preventDefault();
    keyChain = keyChain.then(() => act(action)).catch((err) => console.warn("key:", err)); // the next key still acts
  });

  async function act(action) {
    if (action.control) {
      let asked = action.control;
      if (asked === "pause") { // Space: pause or resume what the loop does now (another client may have changed it)
        const state = await call("GET", "/api/state");
        if (state && state.paused) asked = "resume";
      }
      await call("POST", "/api/control", { action: asked });
    } else if (action.push) {
      await call("POST", "/api/push", {});
    } else {
      await call("POST", "/api/switches", { variant: variants[action.variant] });
    }
  }
})();
