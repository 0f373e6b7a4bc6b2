// The browser as a haptic device: pointer or gamepad position -> samples on /ws/device,
// force drawn as an arrow at the hand and played as rumble where the gamepad has it.
// Uses only static/device.js (written from docs/device-protocol.md) and GET /api/state.
"use strict";

(function () {
  const HALF_M = 0.08;            // the pad spans the workspace centre +- 8 cm in x and y
  const RATE_HZ = 250;            // browsers run timers at ~4 ms at best
  const N_TO_PX = 25;             // arrow length per newton
  const pad = document.getElementById("pad");
  const ctx = pad.getContext("2d");
  const $ = (id) => document.getElementById(id);
  const page = {centre: [0, 0, 0], hand: null, device: null, input: "pointer", pointer: null,
                lastRumbleS: 0};
  window.cohapticPage = page;

  // pad pixels <-> VE metres (x right, y up), around the workspace centre
  page.toVe = (px, py) => [page.centre[0] + (px / pad.width - 0.5) * 2 * HALF_M,
                           page.centre[1] - (py / pad.height - 0.5) * 2 * HALF_M, page.centre[2]];
  page.toPixel = (p) => [(0.5 + (p[0] - page.centre[0]) / (2 * HALF_M)) * pad.width,
                         (0.5 - (p[1] - page.centre[1]) / (2 * HALF_M)) * pad.height];

  function setStatus(state, info) {
    const text = info && state !== "connected" ? `${state} (${info.code} ${info.reason || ""})` : state;
    $("status").textContent = text;
    $("dot").className = "dot " + (state === "connected" ? "ok" : state === "refused" ? "bad" : "");
  }

  pad.addEventListener("pointermove", (ev) => {
    const r = pad.getBoundingClientRect();
    page.pointer = [(ev.clientX - r.left) * pad.width / r.width, (ev.clientY - r.top) * pad.height / r.height];
  });

  function gamepadPosition() {
    const pads = navigator.getGamepads ? navigator.getGamepads() : [];
    for (const gp of pads) {
      if (!gp || gp.axes.length < 2) continue;
      const ax = gp.axes[0], ay = gp.axes[1];
      if (Math.hypot(ax, ay) < 0.08) continue;               // dead zone: the pointer drives
      page.gamepad = gp;
      return [page.centre[0] + ax * HALF_M, page.centre[1] - ay * HALF_M, page.centre[2]];
    }
    return null;
  }

  function rumble(f) {
    const gp = page.gamepad, act = gp && gp.vibrationActuator;
    const now = performance.now() / 1000;
    if (!act || now - page.lastRumbleS < 0.05) return;
    page.lastRumbleS = now;
    const k = Math.min(1, Math.hypot(f[0], f[1], f[2]) / (page.device.welcome ? page.device.welcome.max_force_n : 1));
    if (k > 0.02) act.playEffect("dual-rumble", {duration: 60, strongMagnitude: k, weakMagnitude: k});
  }

  function tick() {
    const dev = page.device;
    const g = gamepadPosition();
    page.input = g ? "gamepad" : "pointer";
    const hand = g || (page.pointer ? page.toVe(page.pointer[0], page.pointer[1]) : null);
    if (hand) page.hand = hand;
    if (dev && page.hand) dev.send(page.hand);
    const f = dev ? dev.renderForce() : [0, 0, 0];
    page.renderedForce = f;
    if (g) rumble(f);
  }

  function draw() {
    ctx.clearRect(0, 0, pad.width, pad.height);
    ctx.strokeStyle = "#e3e6ec";
    ctx.beginPath();
    ctx.moveTo(pad.width / 2, 0); ctx.lineTo(pad.width / 2, pad.height);
    ctx.moveTo(0, pad.height / 2); ctx.lineTo(pad.width, pad.height / 2);
    ctx.stroke();
    if (page.box) {
      const [bx, by] = page.toPixel(page.box);
      ctx.fillStyle = "#c9d6e8";
      const s = (page.boxHalf || 0.02) / (2 * HALF_M) * pad.width;
      ctx.fillRect(bx - s, by - s, 2 * s, 2 * s);
    }
    if (page.hand) {
      const [hx, hy] = page.toPixel(page.hand);
      ctx.fillStyle = "#1f77b4";
      ctx.beginPath(); ctx.arc(hx, hy, 7, 0, 2 * Math.PI); ctx.fill();
      const f = page.renderedForce || [0, 0, 0];
      const n = Math.hypot(f[0], f[1]);
      if (n > 1e-3) {                       // the force on the hand, as an arrow from it
        const ex = hx + f[0] * N_TO_PX, ey = hy - f[1] * N_TO_PX;
        const ux = (ex - hx) / (n * N_TO_PX), uy = (ey - hy) / (n * N_TO_PX);
        ctx.strokeStyle = ctx.fillStyle = "rgb(198, 40, 40)";
        ctx.lineWidth = 4;
        ctx.beginPath(); ctx.moveTo(hx, hy); ctx.lineTo(ex, ey); ctx.stroke();
        ctx.beginPath();
        ctx.moveTo(ex + ux * 10, ey + uy * 10);
        ctx.lineTo(ex - uy * 7, ey + ux * 7); ctx.lineTo(ex + uy * 7, ey - ux * 7);
        ctx.fill();
        ctx.lineWidth = 1;
      }
      $("pos").textContent = page.hand.map((c) => (c * 1000).toFixed(1)).join(", ") + " mm";
    }
    const f = page.renderedForce || [0, 0, 0];
    $("force").textContent = f.map((c) => c.toFixed(2)).join(", ") + " N";
    const dev = page.device;
    $("rtt").textContent = dev && dev.roundTripS !== null ? (dev.roundTripS * 1000).toFixed(1) + " ms" : "–";
    $("input").textContent = page.input;
    requestAnimationFrame(draw);
  }

  async function start(token) {
    // centre the workspace where the site holds the avatar before any device moves it
    try {
      const st = await (await fetch("/api/state")).json();
      page.centre = [st.hip_pos[0], st.hip_pos[1], 0];   // planar: z = 0 (the protocol's rule)
      page.box = st.box_pos;
    } catch (e) { /* keep the origin */ }
    const c = page.centre;
    $("workspace").textContent = `x ${((c[0] - HALF_M) * 1000).toFixed(0)}…${((c[0] + HALF_M) * 1000).toFixed(0)} mm, ` +
                                 `y ${((c[1] - HALF_M) * 1000).toFixed(0)}…${((c[1] + HALF_M) * 1000).toFixed(0)} mm`;
    if (page.device) page.device.close();
    const scheme = location.protocol === "https:" ? "wss:" : "ws:";
    page.device = new CohapticDevice({
      url: `${scheme}//${location.host}/ws/device`, token, name: "browser (" + navigator.userAgent.split(" ")[0] + ")",
      dof: 2, rate_hz: RATE_HZ, max_force_n: 5.0,
      workspace_m: [[c[0] - HALF_M, c[1] - HALF_M, c[2]], [c[0] + HALF_M, c[1] + HALF_M, c[2]]],
      onState: setStatus,
    });
    page.device.connect();
  }

  $("connect-form").addEventListener("submit", (ev) => {
    ev.preventDefault();
    start($("token").value.trim());
  });
  const m = /token=([^&]+)/.exec(location.hash);
  if (m) { $("token").value = decodeURIComponent(m[1]); start($("token").value); }
  setInterval(tick, 1000 / RATE_HZ);
  requestAnimationFrame(draw);
})();
