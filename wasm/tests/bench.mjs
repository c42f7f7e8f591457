// Per-episode latency of the same model on the same episodes: in headless Chromium (wasm,
// one thread, simd128) against native `pthink demo` (all cores, and one thread). Prints a
// table, the ratios, and whether both played the episodes identically (same NE/SR/SPL).
//   node wasm/tests/bench.mjs [--episodes N] [--json]
// Needs `bash wasm/build.sh` and `cargo build --release` first.
import { execFileSync } from "node:child_process";
import { statSync } from "node:fs";
import { join } from "node:path";
import { benchmark, checkBuilt, launch, openDemo, pthinkBin, root, startServer } from "./harness.mjs";

const argv = process.argv.slice(2);
const n = Number(argv.includes("--episodes") ? argv[argv.indexOf("--episodes") + 1] : 10);
const asJson = argv.includes("--json");
if (!(n >= 1)) { console.error("--episodes must be a positive number"); process.exit(2); }
checkBuilt();

function native(threads) {
  const env = { ...process.env };
  if (threads) env.RAYON_NUM_THREADS = String(threads);
  const out = execFileSync(pthinkBin, ["demo", "--episodes", String(n), "--precision", "int8", "--json", "--out", join(root, "target", "wasm-bench-demo")],
    { cwd: root, env, stdio: ["ignore", "pipe", "ignore"], maxBuffer: 1 << 24 });
  return JSON.parse(out.toString()).summary;
}

const nativeAll = native(0);
const nativeOne = native(1);
const server = await startServer();
const browser = await launch();
let wasm;
try {
  const { page, problems } = await openDemo(browser, server.url, `?episodes=${n}`);
  wasm = await benchmark(page, n, 3600000);
  if (problems.length) throw new Error(problems.join("\n"));
} finally {
  await browser.close();
  server.stop();
}

const same = ["NE", "SR", "SPL", "OSR"].every((k) => Math.abs(wasm[k] - nativeAll[k]) < 1e-3);
const result = {
  episodes: n,
  model: "models/small (int8)",
  wasm_bytes: statSync(join(root, "wasm/web/pkg/pthink_wasm_bg.wasm")).size,
  wasm_s_per_episode: wasm.seconds_per_episode,
  native_s_per_episode: nativeAll.seconds_per_episode,
  native_1thread_s_per_episode: nativeOne.seconds_per_episode,
  ratio: wasm.seconds_per_episode / nativeAll.seconds_per_episode,
  ratio_1thread: wasm.seconds_per_episode / nativeOne.seconds_per_episode,
  wasm_ms_per_call: wasm.ms_per_call,
  calls_per_episode: wasm.calls_per_episode,
  same_metrics: same,
  metrics: { NE: wasm.NE, OSR: wasm.OSR, SR: wasm.SR, SPL: wasm.SPL },
};
if (asJson) {
  console.log(JSON.stringify(result));
} else {
  const f = (x) => x.toFixed(3);
  console.log(`${n} val_unseen episodes, models/small int8, ${result.calls_per_episode.toFixed(1)} calls an episode`);
  console.log(`  wasm (headless Chromium, 1 thread)  ${f(result.wasm_s_per_episode)} s/episode  (${result.wasm_ms_per_call.toFixed(1)} ms/call)`);
  console.log(`  native (all cores)                  ${f(result.native_s_per_episode)} s/episode`);
  console.log(`  native (RAYON_NUM_THREADS=1)        ${f(result.native_1thread_s_per_episode)} s/episode`);
  console.log(`  wasm / native: ${result.ratio.toFixed(2)}x (all cores), ${result.ratio_1thread.toFixed(2)}x (1 thread)`);
  console.log(`  .wasm: ${(result.wasm_bytes / 1e6).toFixed(2)} MB; same NE/OSR/SR/SPL as native: ${same ? "yes" : "NO"}`);
}
if (!same) process.exit(1);
