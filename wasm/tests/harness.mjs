// Shared by the browser test and the latency benchmark: `pthink serve --web wasm/web` on a free
// port, and Debian's Chromium driven headless by playwright-core.
import { spawn } from "node:child_process";
import { existsSync } from "node:fs";
import { dirname, join, resolve } from "node:path";
import { fileURLToPath } from "node:url";
import { chromium } from "playwright-core";

export const root = resolve(dirname(fileURLToPath(import.meta.url)), "..", "..");
export const pthinkBin = process.env.PTHINK_BIN || join(root, "target", "release", "pthink");

export function fail(msg) {
  console.error(`error: ${msg}`);
  process.exit(1);
}

export function checkBuilt() {
  if (!existsSync(join(root, "wasm/web/pkg/pthink_wasm_bg.wasm")))
    fail("wasm/web/pkg is missing: run `bash wasm/build.sh` first");
  if (!existsSync(pthinkBin))
    fail(`${pthinkBin} is missing: run \`cargo build --release\` (or set PTHINK_BIN)`);
}

/** Starts the server; resolves to { url, stop }. */
export function startServer() {
  return new Promise((ok, err) => {
    const p = spawn(pthinkBin, ["serve", "--web", "wasm/web", "--addr", "127.0.0.1:0", "--workers", "1"],
      { cwd: root, stdio: ["ignore", "ignore", "pipe"] });
    let log = "";
    const timer = setTimeout(() => { p.kill(); err(new Error(`pthink serve did not start in 60 s:\n${log}`)); }, 60000);
    p.stderr.on("data", (d) => {
      log += d;
      const m = /browser demo: (http:\/\/[^/\s]+)\//.exec(log);
      if (m) { clearTimeout(timer); ok({ url: m[1], stop: () => p.kill("SIGTERM") }); }
    });
    p.on("exit", (code) => { clearTimeout(timer); err(new Error(`pthink serve exited (${code}):\n${log}`)); });
  });
}

export async function launch() {
  const executablePath = process.env.CHROMIUM || "/usr/bin/chromium";
  if (!existsSync(executablePath)) fail(`${executablePath} not found (Debian: apt install chromium; or set CHROMIUM)`);
  return chromium.launch({
    executablePath,
    headless: true,
    args: ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
      "--disable-component-update", "--no-first-run", "--disable-dev-shm-usage"],
  });
}

/** Opens the demo; collects console errors, page errors and failed requests in `problems`. */
export async function openDemo(browser, url, query) {
  const page = await browser.newPage({ viewport: { width: 1200, height: 1000 } });
  const problems = [];
  page.on("console", (m) => { if (m.type() === "error") problems.push(`console: ${m.text()}`); });
  page.on("pageerror", (e) => problems.push(`page error: ${e.message}`));
  page.on("response", (r) => { if (r.status() >= 400) problems.push(`HTTP ${r.status()} ${r.url()}`); });
  await page.goto(`${url}/${query}`);
  await page.waitForFunction(() => window.pthink && (window.pthink.ready || window.pthink.error),
    null, { timeout: 180000 });
  const error = await page.evaluate(() => window.pthink.error);
  if (error) throw new Error(`the demo did not start: ${error}\n${problems.join("\n")}`);
  return { page, problems };
}

/** Clicks Benchmark for the first `n` episodes and resolves to the page's result object. */
export async function benchmark(page, n, timeoutMs) {
  await page.fill("#bench-n", String(n));
  await page.click("#bench");
  await page.waitForFunction(() => window.pthink.bench || window.pthink.error, null, { timeout: timeoutMs });
  const r = await page.evaluate(() => ({ bench: window.pthink.bench, error: window.pthink.error }));
  if (r.error) throw new Error(r.error);
  return r.bench;
}
