/* CRAM Teleop operator console.
 *
 * Streams twist jogs over the WebSocket /api/v1/stream while an enable (deadman) input is
 * held: the gamepad's LB button (teleop_twist_joy's enable_button), or any held jog key.
 * The socket and the 50 ms jog refresh live in a Web Worker (jog_worker.js), so the 3D
 * scene's rendering on this page's thread cannot starve a held jog; the page tells the
 * worker what to hold on each key event (and each gamepad poll). The server stops a jog
 * after 250 ms of silence and jogs expire in the controller by themselves. Releasing the
 * enable input, losing focus (blur) or visibility sends a zero twist at once.
 *
 * What the page shows is what the server does: "jogging" only while the jog is accepted;
 * a jog refused (another client holds control, not enabled) says so and why.
 *
 * Units: linear [m/s], angular [rad/s]; axes of the selected frame (base {1} or tool {13}).
 */
"use strict";

(() => {
  const API = "/api/v1";
  const TICK_MS = 50; // gamepad poll and liveness period (the worker refreshes the jog)
  // Each twist holds this long unless refreshed: four refresh periods (the stream allows at
  // most 0.2 s), so that late refreshes on a busy machine do not expire the
  // jog mid-hold; a release sends an explicit zero twist at once, not a lapse.
  const JOG_DURATION_S = 0.2;
  const DEADZONE = 0.1; // stick dead zone, as teleop_twist_joy's joy_node

  // Standard Gamepad mapping (https://w3c.github.io/gamepad/#remapping)
  const PAD = {
    enable: 4, // LB: hold to move (teleop_twist_joy enable_button)
    turbo: 5, // RB: turbo (enable_turbo_button)
    stop: 1, // B
    zDown: 6, // LT
    zUp: 7, // RT
    rollPlus: 14, // d-pad left
    rollMinus: 15, // d-pad right
    axisLinearY: 0, // left stick horizontal (left = +y)
    axisLinearX: 1, // left stick vertical (up = +x)
    axisYaw: 2, // right stick horizontal (left = +yaw)
    axisPitch: 3, // right stick vertical (up = +pitch)
  };

  // Keyboard: event.code -> [linear axis, angular axis, sign]
  const KEYS = {
    KeyW: [0, 1, +1],
    KeyS: [0, 1, -1],
    KeyA: [1, 2, +1],
    KeyD: [1, 2, -1],
    KeyQ: [2, 0, +1],
    KeyE: [2, 0, -1],
  };

  const $ = (id) => document.getElementById(id);

  // --- token and identity -----------------------------------------------------------------

  const params = new URLSearchParams(location.search);
  let token = params.get("token");
  if (token) {
    sessionStorage.setItem("cram-token", token);
    params.delete("token");
    const rest = params.toString();
    history.replaceState(null, "", location.pathname + (rest ? "?" + rest : "") + location.hash);
  } else {
    token = sessionStorage.getItem("cram-token");
  }
  const clientId =
    sessionStorage.getItem("cram-client-id") ||
    "console-" + Array.from(crypto.getRandomValues(new Uint8Array(3)), (b) =>
      b.toString(16).padStart(2, "0")).join("");
  sessionStorage.setItem("cram-client-id", clientId);

  // --- state ------------------------------------------------------------------------------

  const ui = {
    worker: null,
    connected: false,
    refusal: null, // why the server refused the held jog (cleared on release)
    keysPaused: false, // the 3D view has the keyboard
    lastState: null,
    moving: false, // a non-zero twist was sent and not yet released
    keys: new Set(),
    shift: false,
    padStopWasPressed: false,
    limits: { linear: 0.25, angular: 1.0 }, // ee_speed_max, ee_angular_speed_max
    sent: { twist: 0, heartbeat: 0, release: 0 },
    messageTimer: null,
    lastHold: null,
  };
  window.cramConsole = ui; // for debugging (and tests)

  function message(text) {
    $("message").textContent = text;
    clearTimeout(ui.messageTimer);
    ui.messageTimer = setTimeout(() => { $("message").textContent = ""; }, 4000);
  }

  // --- HTTP -------------------------------------------------------------------------------

  async function api(method, path, body) {
    const headers = { Authorization: "Bearer " + token, "X-Client-Id": clientId };
    const init = { method, headers };
    if (body !== undefined) {
      headers["Content-Type"] = "application/json";
      init.body = JSON.stringify(body);
    }
    const response = await fetch(API + path, init);
    let data = null;
    try { data = await response.json(); } catch (_) { data = null; }
    if (!response.ok) {
      const detail = data && (data.message || data.detail);
      throw new Error(`${response.status}: ${typeof detail === "string" ? detail : response.statusText}`);
    }
    return data;
  }

  async function action(method, path, label) {
    try {
      await api(method, path);
      message(label);
    } catch (err) {
      message(`${label} failed: ${err.message}`);
    }
  }

  // --- the stream -------------------------------------------------------------------------

  function connect() {
    const scheme = location.protocol === "https:" ? "wss:" : "ws:";
    const url = `${scheme}//${location.host}${API}/stream?rate=20&client_id=${encodeURIComponent(clientId)}`;
    const worker = new Worker("/assets/jog_worker.js");
    ui.worker = worker;
    worker.onmessage = (event) => {
      const m = event.data;
      if (m.type === "open") {
        ui.connected = true;
        setBadge("link", "online", "ok");
      } else if (m.type === "close") {
        ui.connected = false;
        ui.moving = false;
        setBadge("link", "offline", "bad");
        showJog();
      } else if (m.type === "sent") {
        ui.sent = m.sent;
      } else if (m.type === "dropped") {
        // The worker gave up on a page it did not hear from. If the key is still down when
        // the page runs again (a release would have been handled first), the next tick
        // holds the jog again instead of leaving the held key dead until it is pressed anew.
        ui.moving = false;
        ui.lastHold = null;
        message(m.reason);
        showJog();
      } else if (m.type === "message") {
        const msg = m.msg;
        if (msg.type === "state" && msg.state) showState(msg.state);
        else if (msg.type === "error") {
          if (ui.moving && msg.status === 409) {
            ui.refusal = msg.holder ? `jog refused: control held by ${msg.holder}` : `jog refused: ${msg.detail}`;
            showJog();
          }
          message(msg.detail);
        } else if (msg.type === "halted") message(msg.reason);
      }
    };
    worker.postMessage({ op: "connect", url, protocols: ["cram.v1", "bearer." + token] });
  }

  function send(msg) {
    if (!ui.worker || !ui.connected) return false;
    ui.worker.postMessage({ op: "send", msg });
    return true;
  }

  // --- inputs -> twist ---------------------------------------------------------------------

  function deadzone(v) {
    if (Math.abs(v) < DEADZONE) return 0;
    return (v - Math.sign(v) * DEADZONE) / (1 - DEADZONE);
  }

  function firstPad() {
    if (!navigator.getGamepads) return null;
    for (const pad of navigator.getGamepads()) if (pad && pad.connected) return pad;
    return null;
  }

  const pressed = (pad, i) => Boolean(pad.buttons[i] && pad.buttons[i].pressed);
  const value = (pad, i) => (pad.buttons[i] ? pad.buttons[i].value : 0);
  const axis = (pad, i) => deadzone(pad.axes[i] || 0);

  function scales(turbo) {
    const lin = Number($("linear-scale").value);
    const ang = Number($("angular-scale").value);
    if (turbo) return [ui.limits.linear, ui.limits.angular]; // bounded by the speed limits
    return [Math.min(lin, ui.limits.linear), Math.min(ang, ui.limits.angular)];
  }

  function padTwist(pad) {
    const stopNow = pressed(pad, PAD.stop);
    if (stopNow && !ui.padStopWasPressed) stop();
    ui.padStopWasPressed = stopNow;
    $("pad").textContent = `${pad.id.slice(0, 40)}: ${pressed(pad, PAD.enable) ? "ENABLE held" : "enable released"}`;
    if (!pressed(pad, PAD.enable)) return null;
    const [sl, sa] = scales(pressed(pad, PAD.turbo));
    const linear = [
      -axis(pad, PAD.axisLinearX) * sl,
      -axis(pad, PAD.axisLinearY) * sl,
      (value(pad, PAD.zUp) - value(pad, PAD.zDown)) * sl,
    ];
    const roll = (pressed(pad, PAD.rollPlus) ? 1 : 0) - (pressed(pad, PAD.rollMinus) ? 1 : 0);
    const angular = [roll * sa, -axis(pad, PAD.axisPitch) * sa, -axis(pad, PAD.axisYaw) * sa];
    return { linear, angular };
  }

  function keyTwist() {
    if (ui.keys.size === 0) return null;
    const [sl, sa] = scales(false);
    const linear = [0, 0, 0];
    const angular = [0, 0, 0];
    for (const code of ui.keys) {
      const [li, ai, sign] = KEYS[code];
      if (ui.shift) angular[ai] += sign * sa;
      else linear[li] += sign * sl;
    }
    return { linear, angular };
  }

  function canMove() {
    return ui.connected && document.visibilityState === "visible" && document.hasFocus();
  }

  function currentTwist() {
    const pad = firstPad();
    const fromPad = pad ? padTwist(pad) : null;
    if (!pad) $("pad").textContent = "no gamepad";
    return fromPad || keyTwist();
  }

  const isZero = (t) => t.linear.every((v) => v === 0) && t.angular.every((v) => v === 0);

  function release() {
    if (ui.moving && ui.worker) ui.worker.postMessage({ op: "release" });
    ui.moving = false;
    ui.refusal = null;
    ui.lastHold = null;
    showJog();
  }

  function hold(twist) {
    const jog = { type: "twist", ...twist, frame: $("frame").value, duration: JOG_DURATION_S };
    const key = JSON.stringify(jog);
    if (key !== ui.lastHold) ui.worker.postMessage({ op: "hold", jog });
    ui.lastHold = key;
    ui.moving = true;
    showJog();
  }

  function tick() {
    if (ui.worker) ui.worker.postMessage({ op: "alive" });
    const twist = canMove() ? currentTwist() : null;
    if (twist && !isZero(twist)) hold(twist);
    else release();
  }

  /* The jog line tells the truth: refused (and why) beats "jogging". */
  function showJog() {
    const el = $("jogging");
    let text = "idle";
    let kind = null;
    if (ui.moving) {
      const s = ui.lastState;
      const holder = s && s.lease_holder;
      if (ui.refusal) text = ui.refusal;
      else if (holder && holder !== clientId) text = `jog refused: control held by ${holder}`;
      else if (s && !s.enabled) text = `jog refused: not enabled (${s.code}): press Enable`;
      else text = "jogging";
      kind = text === "jogging" ? "active" : "refused";
    }
    if (el.textContent !== text) el.textContent = text;
    el.classList.toggle("active", kind === "active");
    el.classList.toggle("refused", kind === "refused");
  }

  function stop() {
    send({ type: "stop" });
    ui.keys.clear();
    release();
    action("POST", "/stop", "stopped (latched): press Enable to continue");
  }

  // --- events ------------------------------------------------------------------------------

  function typing(event) {
    const t = event.target;
    return t && (t.tagName === "INPUT" || t.tagName === "SELECT" || t.tagName === "TEXTAREA") &&
      t.type !== "range";
  }

  document.addEventListener("keydown", (event) => {
    ui.shift = event.shiftKey;
    if (event.code === "Escape") { stop(); return; }
    if (!(event.code in KEYS) || typing(event)) return;
    event.preventDefault();
    if (!ui.keys.has(event.code)) {
      ui.keys.add(event.code);
      tick(); // respond at once, not at the next poll
    }
  });
  document.addEventListener("keyup", (event) => {
    ui.shift = event.shiftKey;
    if (!(event.code in KEYS)) return;
    ui.keys.delete(event.code);
    if (ui.keys.size === 0) release();
    else tick();
  });
  const letGo = () => { ui.keys.clear(); ui.shift = false; release(); };

  /* A click in the 3D view gives the (cross-origin) scene the keyboard: its keys then move
   * the camera and never reach this page. Say so plainly until the focus is back. */
  function showKeysPaused() {
    const inScene = document.activeElement === $("scene");
    ui.keysPaused = inScene;
    $("keys-paused").hidden = !inScene;
  }
  window.addEventListener("blur", () => { letGo(); setTimeout(showKeysPaused, 0); });
  window.addEventListener("focus", showKeysPaused);
  $("keys-paused").addEventListener("click", () => { window.focus(); $("stop").focus(); showKeysPaused(); });
  document.addEventListener("visibilitychange", () => {
    if (document.visibilityState !== "visible") letGo();
  });
  window.addEventListener("pagehide", letGo);

  $("stop").addEventListener("click", stop);
  $("enable").addEventListener("click", () => action("POST", "/enable", "enabled"));
  $("take-control").addEventListener("click", () => action("POST", "/lease", "you have control"));
  $("release-control").addEventListener("click", () => action("DELETE", "/lease", "control released"));
  for (const [input, out, digits] of [["linear-scale", "linear-out", 3], ["angular-scale", "angular-out", 2]]) {
    $(input).addEventListener("input", () => { $(out).textContent = Number($(input).value).toFixed(digits); });
  }

  // --- display -----------------------------------------------------------------------------

  function setBadge(id, text, kind) {
    const el = $(id);
    el.textContent = text;
    el.classList.remove("ok", "warn", "bad");
    if (kind) el.classList.add(kind);
  }

  const fmt = (v, d = 3) => (typeof v === "number" ? v.toFixed(d) : "–");

  function showState(s) {
    ui.lastState = s;
    const bad = ["ESTOP", "DRIVE_LOST", "DRIVE_FAULT", "CONTROLLER_LOST", "INVALID_INPUT",
      "COLLISION_STOP"];
    const warn = ["HALTED_STALE_INPUT", "JOINT_LIMIT", "NEAR_SINGULAR", "NEAR_COLLISION",
      "UNREACHABLE"];
    setBadge("code", s.code, bad.includes(s.code) ? "bad" : warn.includes(s.code) ? "warn" : "ok");
    $("code").title = [s.activity, ...(s.conditions || [])].filter(Boolean).join(" · ");
    setBadge("mode", s.mode);
    setBadge("drive", s.drive_connected ? "drive ok" : "drive lost", s.drive_connected ? "ok" : "bad");
    const holder = s.lease_holder;
    const held = "control: " + (holder ? (holder === clientId ? "you" : holder) : "free");
    setBadge("lease", held, holder && holder !== clientId ? "warn" : null);
    $("lease").title = "who has control (the lease): " + (holder || "nobody");
    showJog();
    $("ee-position").textContent = s.ee.position.map((v) => fmt(v)).join(", ");
    $("errors").textContent = `${fmt(s.error_position, 4)}, ${fmt(s.error_rotation, 4)}`;
    $("lambda").textContent = fmt(s.lambda, 4);
    $("measures").textContent = s.measures ? `${fmt(s.measures.whim)} / ${fmt(s.measures.harmonic_isotropy)}` : "–";
    $("loop").textContent = s.loop ? `${fmt(s.loop.rate_hz, 1)} Hz` : "–";
    $("tick").textContent = String(s.tick);
  }

  // --- start -------------------------------------------------------------------------------

  async function start() {
    if (!token) {
      message("No token: open the console URL printed by `cram-teleop serve` (…/?token=…).");
      setBadge("link", "no token", "bad");
      return;
    }
    try {
      const info = await api("GET", "/info");
      if (info.viser_url) {
        const scene = new URL(info.viser_url);
        if (["0.0.0.0", "[::]"].includes(scene.hostname)) scene.hostname = location.hostname;
        $("scene").src = scene.href;
        $("scene").hidden = false;
      } else {
        $("headless").hidden = false;
      }
      const config = await api("GET", "/config");
      ui.limits = { linear: config.ee_speed_max, angular: config.ee_angular_speed_max };
    } catch (err) {
      message(`cannot reach the API: ${err.message}`);
    }
    connect();
    setInterval(tick, TICK_MS);
  }

  start();
})();
