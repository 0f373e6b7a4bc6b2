// cohaptic /ws/device client (protocol version 1, docs/device-protocol.md), no dependencies.
//
//   const dev = new CohapticDevice({url, token, name, dof, workspace_m, max_force_n, rate_hz,
//                                   onForce, onState});
//   dev.connect();                       // hello -> welcome, then dev.send(position_m) per tick
//   dev.force_n                          // the force to render now ([0,0,0] after 50 ms silence)
//   dev.close();
//
// Everything is SI, VE frame. The client keeps the protocol's rules: seq counts up per
// sample, t_s is this page's clock, forces echo them (round trip = now - t_s), the force
// is clamped to the welcome's limit and zeroed by a 50 ms watchdog, and any close other
// than a refused token or hello reconnects with backoff (0.1 s doubling to 5 s).
"use strict";

const WATCHDOG_S = 0.05;
const FINAL_REASONS = ["wrong token", "bad hello", "the first message must be hello", "this site runs"];

class CohapticDevice {
  constructor(opts) {
    this.opts = Object.assign({name: "browser", dof: 2, max_force_n: 5.0, rate_hz: 250,
                               onForce: () => {}, onState: () => {}}, opts);
    this.ws = null;
    this.state = "idle";          // idle | connecting | connected | closed | refused
    this.welcome = null;
    this.seq = 0;
    this.force_n = [0, 0, 0];
    this.lastForceS = -Infinity;
    this.roundTripS = null;
    this.forces = 0;
    this.samples = 0;
    this.closeInfo = null;
    this.backoffS = 0.1;
    this._retry = null;
    this._stopped = false;
  }

  static now() { return performance.now() / 1000; }    // seconds, monotonic

  connect() {
    this._stopped = false;
    this._set("connecting");
    const ws = new WebSocket(this.opts.url);
    this.ws = ws;
    ws.onopen = () => {
      const o = this.opts;
      ws.send(JSON.stringify({type: "hello", token: o.token, name: o.name, dof: o.dof,
                              workspace_m: o.workspace_m, max_force_n: o.max_force_n,
                              rate_hz: o.rate_hz}));
    };
    ws.onmessage = (ev) => this._message(ev.data);
    ws.onclose = (ev) => this._closed(ev.code, ev.reason);
  }

  _message(text) {
    let msg;
    try { msg = JSON.parse(text); } catch (e) { return; }
    if (msg.type === "welcome") {
      this.welcome = msg;
      this.backoffS = 0.1;
      this._set("connected");
    } else if (msg.type === "force" && Array.isArray(msg.force_n) && msg.force_n.length === 3) {
      const f = msg.force_n.map(Number);
      if (!f.every(Number.isFinite)) return;
      const limit = Math.min(this.opts.max_force_n, this.welcome ? this.welcome.max_force_n : 0);
      const n = Math.hypot(f[0], f[1], f[2]);
      const k = n > limit ? limit / n : 1;          // our own clamp, never trust the wire alone
      this.force_n = f.map((c) => c * k);
      if (this.opts.dof === 2) this.force_n[2] = 0;
      this.lastForceS = CohapticDevice.now();
      this.roundTripS = this.lastForceS - msg.t_s;
      this.forces += 1;
      this.opts.onForce(this.force_n, msg);
    }
  }

  // Send one position (metres, VE frame); velocity is optional.
  send(position_m, velocity_m_per_s) {
    if (this.state !== "connected" || this.ws.readyState !== WebSocket.OPEN) return false;
    const p = [position_m[0], position_m[1], this.opts.dof === 2 ? 0 : position_m[2]];
    const msg = {type: "sample", seq: this.seq, t_s: CohapticDevice.now(), position_m: p};
    if (velocity_m_per_s) msg.velocity_m_per_s = velocity_m_per_s;
    this.seq += 1;
    this.ws.send(JSON.stringify(msg));
    this.samples += 1;
    return true;
  }

  // The force to render now: the newest, or zero once none arrived for 50 ms.
  renderForce() {
    if (CohapticDevice.now() - this.lastForceS > WATCHDOG_S) return [0, 0, 0];
    return this.force_n;
  }

  close() {
    this._stopped = true;
    clearTimeout(this._retry);
    if (this.ws) this.ws.close(1000, "done");
  }

  _closed(code, reason) {
    this.closeInfo = {code, reason};
    this.welcome = null;
    this.force_n = [0, 0, 0];
    const final = code === 1008 && FINAL_REASONS.some((r) => (reason || "").startsWith(r));
    this._set(final ? "refused" : "closed");
    if (final || this._stopped) return;
    this._retry = setTimeout(() => this.connect(), this.backoffS * 1000);
    this.backoffS = Math.min(5.0, this.backoffS * 2);
  }

  _set(state) {
    this.state = state;
    this.opts.onState(state, this.closeInfo);
  }
}

window.CohapticDevice = CohapticDevice;
