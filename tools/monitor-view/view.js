// The page of tools/monitor-view: a live view of `afc monitor` in a browser, through the Foxglove
// WebSocket protocol's own client (@foxglove/ws-protocol's FoxgloveClient over the browser's
// WebSocket). It subscribes to every advertised channel, decodes the protobuf messages with the
// schemas the server sent (each a FileDescriptorSet: field names and numbers come from there), and
// draws the last 8 s of /state.x[0] against /command.yd, the command's parts, and the /monitor
// counters. Bundled by esbuild (see `figure`); opened as view.html?ws=ws://HOST:PORT.
import { FoxgloveClient } from "@foxglove/ws-protocol";

const WINDOW_NS = 8e9;
const url = new URLSearchParams(location.search).get("ws") || "ws://127.0.0.1:8765";

// --- protobuf: the wire format, and the one message of a FileDescriptorSet ---
function reader(bytes) {
  let at = 0;
  const view = new DataView(bytes.buffer, bytes.byteOffset, bytes.byteLength);
  const varint = () => {
    let v = 0n;
    for (let shift = 0n; ; shift += 7n) {
      const b = bytes[at++];
      v |= BigInt(b & 0x7f) << shift;
      if (b < 0x80) return v;
    }
  };
  return {
    done: () => at >= bytes.length,
    // [field number, wire type, value]: a BigInt (varint), a Number (fixed64 double), bytes (length-delimited)
    next() {
      const tag = Number(varint());
      const number = tag >> 3, wire = tag & 7;
      if (wire === 0) return [number, wire, varint()];
      if (wire === 1) { const d = view.getFloat64(at, true); at += 8; return [number, wire, d]; }
      if (wire === 2) { const n = Number(varint()); const b = bytes.subarray(at, at + n); at += n; return [number, wire, b]; }
      if (wire === 5) { const f = view.getFloat32(at, true); at += 4; return [number, wire, f]; }
      throw new Error(`wire type ${wire}`);
    },
  };
}

const text = (b) => new TextDecoder().decode(b);

// FileDescriptorSet.file(1) -> FileDescriptorProto.message_type(4) -> DescriptorProto.field(2)
// -> FieldDescriptorProto name(1), number(3), label(4): {number: {name, repeated}}
function schemaFields(schemaBytes) {
  const fields = {};
  const set = reader(schemaBytes);
  while (!set.done()) {
    const [n1, , file] = set.next();
    if (n1 !== 1) continue;
    const f = reader(file);
    while (!f.done()) {
      const [n2, , msg] = f.next();
      if (n2 !== 4) continue;
      const m = reader(msg);
      while (!m.done()) {
        const [n3, , field] = m.next();
        if (n3 !== 2) continue;
        const d = reader(field);
        let name = "", number = 0, repeated = false;
        while (!d.done()) {
          const [k, , v] = d.next();
          if (k === 1) name = text(v);
          if (k === 3) number = Number(v);
          if (k === 4) repeated = Number(v) === 3;
        }
        fields[number] = { name, repeated };
      }
    }
  }
  return fields;
}

function decode(fields, bytes) {
  const out = {};
  const r = reader(bytes);
  while (!r.done()) {
    const [number, wire, v] = r.next();
    const f = fields[number];
    if (!f) continue;
    if (f.repeated && wire === 2) {
      const dv = new DataView(v.buffer, v.byteOffset, v.byteLength);
      out[f.name] = Array.from({ length: v.byteLength / 8 }, (_, i) => dv.getFloat64(8 * i, true));
    } else {
      out[f.name] = typeof v === "bigint" ? Number(v) : v;
    }
  }
  return out;
}

// --- what arrived ---
const series = { y: [], yd: [], u: [], u_fcmac: [], u_r: [] };
const counts = {};
let info = null, channels = [], counters = null, newest = 0n;
const bySubscription = new Map();

const client = new FoxgloveClient({ ws: new WebSocket(url, [FoxgloveClient.SUPPORTED_SUBPROTOCOL]) });
client.on("serverInfo", (i) => { info = i; });
client.on("error", (e) => { document.getElementById("status").textContent = `error: ${e && e.message ? e.message : e}`; });
client.on("advertise", (chs) => {
  channels = chs;
  for (const ch of chs) {
    const fields = ch.encoding === "protobuf" ? schemaFields(Uint8Array.from(atob(ch.schema), (c) => c.charCodeAt(0))) : null;
    bySubscription.set(client.subscribe(ch.id), { ch, fields });
  }
});
client.on("message", ({ subscriptionId, timestamp, data }) => {
  const s = bySubscription.get(subscriptionId);
  if (!s) return;
  const bytes = new Uint8Array(data.buffer, data.byteOffset, data.byteLength);
  counts[s.ch.topic] = (counts[s.ch.topic] || 0) + 1;
  if (timestamp > newest) newest = timestamp;
  const t = Number(timestamp);
  if (s.ch.topic === "/monitor") {
    counters = JSON.parse(text(bytes));
  } else if (s.ch.topic === "/state") {
    const m = decode(s.fields, bytes);
    series.y.push([t, (m.x || [0])[0]]);
  } else if (s.ch.topic === "/command") {
    const m = decode(s.fields, bytes);
    for (const k of ["yd", "u", "u_fcmac", "u_r"]) series[k].push([t, m[k] || 0]);
  }
});

// --- drawing ---
function plot(canvas, lines, title) {
  const g = canvas.getContext("2d");
  const W = canvas.width, H = canvas.height, L = 60, R = 10, T = 24, B = 24;
  g.fillStyle = "#fff"; g.fillRect(0, 0, W, H);
  g.fillStyle = "#000"; g.font = "14px DejaVu Sans, sans-serif"; g.fillText(title, L, 16);
  const t1 = Number(newest), t0 = t1 - WINDOW_NS;
  const pts = lines.flatMap((l) => l.data.filter(([t]) => t >= t0).map(([, v]) => v));
  if (!pts.length) { g.fillText("no messages yet", L + 10, H / 2); return; }
  let lo = Math.min(...pts), hi = Math.max(...pts);
  if (hi - lo < 1e-9) { lo -= 1; hi += 1; }
  const pad = 0.08 * (hi - lo); lo -= pad; hi += pad;
  const X = (t) => L + ((t - t0) / WINDOW_NS) * (W - L - R), Y = (v) => T + (1 - (v - lo) / (hi - lo)) * (H - T - B);
  g.strokeStyle = "#ccc"; g.strokeRect(L, T, W - L - R, H - T - B);
  g.fillStyle = "#444"; g.font = "12px DejaVu Sans, sans-serif";
  for (const v of [lo + pad, (lo + hi) / 2, hi - pad]) g.fillText(v.toPrecision(3), 4, Y(v) + 4);
  for (let s = 0; s <= 8; s += 2) g.fillText(`${s - 8} s`, X(t0 + s * 1e9) - 10, H - 6);
  lines.forEach((l, i) => {
    g.strokeStyle = l.color; g.lineWidth = 1.5; g.beginPath();
    let first = true;
    for (const [t, v] of l.data) { if (t < t0) continue; first ? g.moveTo(X(t), Y(v)) : g.lineTo(X(t), Y(v)); first = false; }
    g.stroke();
    g.fillStyle = l.color; g.fillRect(W - R - 150 * (lines.length - i), 8, 14, 3); g.fillText(l.label, W - R - 150 * (lines.length - i) + 18, 14);
  });
}

function frame() {
  const cutoff = Number(newest) - WINDOW_NS - 1e9;
  for (const k in series) { const a = series[k]; while (a.length && a[0][0] < cutoff) a.shift(); }
  document.getElementById("status").textContent = info
    ? `connected to ${url}: serverInfo "${info.name}", ${channels.length} channels advertised, messages received: ${JSON.stringify(counts)}`
    : `connecting to ${url} ...`;
  document.getElementById("channels").textContent = channels.map((c) => `${c.topic}  ${c.schemaName}  (${c.encoding})`).join("\n");
  document.getElementById("counters").textContent = counters ? JSON.stringify(counters, null, 1) : "(no /monitor message yet)";
  plot(document.getElementById("response"), [
    { data: series.y, color: "#1f77b4", label: "/state.x[0]  y" },
    { data: series.yd, color: "#d62728", label: "/command.yd" },
  ], "y and the reference model's yd, rad");
  plot(document.getElementById("control"), [
    { data: series.u, color: "#000", label: "/command.u" },
    { data: series.u_fcmac, color: "#2ca02c", label: "u_fcmac" },
    { data: series.u_r, color: "#ff7f0e", label: "u_r" },
  ], "the command and its parts, N m");
  requestAnimationFrame(frame);
}
requestAnimationFrame(frame);
