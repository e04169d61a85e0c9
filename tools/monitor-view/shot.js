// node shot.js URL OUT.png SECONDS [WIDTH,HEIGHT]
// Opens URL in Debian's chromium-headless-shell, waits SECONDS while the page runs, and writes a
// screenshot through the browser's DevTools protocol (over the `ws` package's WebSocket).
"use strict";
const { spawn } = require("child_process");
const fs = require("fs");
const http = require("http");
const WebSocket = require("ws");

const [url, out, seconds, size] = process.argv.slice(2);
if (!url || !out || !seconds) {
  console.error("usage: node shot.js URL OUT.png SECONDS [WIDTH,HEIGHT]");
  process.exit(2);
}
const port = 20000 + (process.pid % 20000);
const browser = spawn("chromium-headless-shell", ["--no-sandbox", "--disable-gpu", "--allow-file-access-from-files",
  `--window-size=${size || "1280,620"}`, `--remote-debugging-port=${port}`, url], { stdio: "ignore", detached: true });
// Debian's chromium-headless-shell is a wrapper script: end the browser's whole process group.
const quit = () => { try { process.kill(-browser.pid, "SIGTERM"); } catch (e) { /* gone already */ } };
const pages = () => new Promise((ok, no) => http.get({ host: "127.0.0.1", port, path: "/json/list" }, (r) => {
  let b = "";
  r.on("data", (d) => (b += d));
  r.on("end", () => ok(JSON.parse(b).filter((t) => t.type === "page")));
}).on("error", no));
const sleep = (ms) => new Promise((r) => setTimeout(r, ms));

(async () => {
  let page;
  for (let i = 0; i < 100 && !page; i++) {
    page = await pages().then((p) => p[0], () => undefined);
    if (!page) await sleep(100);
  }
  if (!page) throw new Error("chromium-headless-shell did not open the page");
  await sleep(Number(seconds) * 1000);
  const ws = new WebSocket(page.webSocketDebuggerUrl);
  await new Promise((ok) => ws.on("open", ok));
  ws.send(JSON.stringify({ id: 1, method: "Page.captureScreenshot", params: { format: "png" } }));
  const reply = await new Promise((ok) => ws.on("message", (m) => { const r = JSON.parse(m); if (r.id === 1) ok(r); }));
  fs.writeFileSync(out, Buffer.from(reply.result.data, "base64"));
  ws.close();
})().then(quit, (e) => { console.error(`shot.js: ${e.message}`); quit(); process.exitCode = 1; });
