/* CRAM Teleop console: the stream WebSocket and the jog timer, in a Web Worker.
 *
 * The page's main thread also runs the embedded 3D scene (software WebGL on a machine
 * without a GPU can hold it for a few hundred ms per frame), so a timer there fires late
 * and a held jog starves. This worker owns the socket and re-sends the held jog every
 * TICK_MS on its own thread, whatever the page renders.
 *
 * Budget (docs/api.md, "Hold-to-run"): a refresh every 50 ms; the server stops a jog after
 * 250 ms without a message and each refresh expires in the controller after 0.1 s, so a lost
 * connection stops the arm within 300 ms. Key release and loss of focus are events of the
 * page: it posts "release" at once and the worker sends the zero jog on the spot. A page
 * that stops talking to the worker for MAIN_SILENT_MS (hung, not merely busy) has its held
 * jog dropped here as well.
 *
 * Page -> worker: {op: "connect", url, protocols} | {op: "hold", jog} | {op: "release"} |
 *                 {op: "send", msg} | {op: "alive"}
 * Worker -> page: {type: "open"} | {type: "close"} | {type: "message", msg} |
 *                 {type: "dropped", reason} | {type: "sent", sent}
 */
"use strict";

const TICK_MS = 50; // jog refresh / heartbeat period
const MAIN_SILENT_MS = 1000; // a page silent this long is hung: drop its held jog
const RECONNECT_MS = 1000;

let ws = null;
let url = null;
let protocols = [];
let held = null; // the jog message being held, or null
let pageHeardAt = performance.now();
const sent = { twist: 0, heartbeat: 0, release: 0 };

function open() {
  ws = new WebSocket(url, protocols);
  ws.onopen = () => postMessage({ type: "open" });
  ws.onclose = () => {
    held = null;
    postMessage({ type: "close" });
    setTimeout(open, RECONNECT_MS);
  };
  ws.onmessage = (event) => {
    let msg;
    try { msg = JSON.parse(event.data); } catch (_) { return; }
    postMessage({ type: "message", msg });
  };
}

function send(msg) {
  if (ws && ws.readyState === WebSocket.OPEN) {
    ws.send(JSON.stringify(msg));
    return true;
  }
  return false;
}

function release() {
  if (held !== null) {
    send({ type: held.type, linear: [0, 0, 0], angular: [0, 0, 0], frame: held.frame, duration: 0.05 });
    sent.release += 1;
  }
  held = null;
}

function refresh() {
  if (held !== null) {
    if (send(held)) sent.twist += 1;
  } else if (send({ type: "heartbeat" })) {
    sent.heartbeat += 1;
  }
}

onmessage = (event) => {
  const m = event.data;
  pageHeardAt = performance.now();
  if (m.op === "connect") {
    url = m.url;
    protocols = m.protocols;
    open();
  } else if (m.op === "hold") {
    const changed = held === null || JSON.stringify(held) !== JSON.stringify(m.jog);
    held = m.jog;
    if (changed) refresh(); // respond at once, not at the next period
  } else if (m.op === "release") {
    release();
  } else if (m.op === "send") {
    send(m.msg);
  }
};

setInterval(() => {
  if (held !== null && performance.now() - pageHeardAt > MAIN_SILENT_MS) {
    release();
    postMessage({ type: "dropped", reason: `page silent for ${MAIN_SILENT_MS / 1000} s: jog stopped` });
  }
  refresh();
  postMessage({ type: "sent", sent });
}, TICK_MS);
