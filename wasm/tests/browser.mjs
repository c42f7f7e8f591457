// Headless Chromium test of the browser demo (needs no display): serves wasm/web, plays
// val_unseen episode 0 to its end, checks that the metrics, the latency and the progress
// highlight are shown and that the console has no errors, runs a 2-episode benchmark, and
// saves a screenshot to target/wasm-test/demo.png (or $SCREENSHOT).
import { mkdirSync } from "node:fs";
import { dirname, join } from "node:path";
import { benchmark, checkBuilt, launch, openDemo, root, startServer } from "./harness.mjs";

checkBuilt();
const shot = process.env.SCREENSHOT || join(root, "target", "wasm-test", "demo.png");
const server = await startServer();
const browser = await launch();
let failed = false;
const check = (ok, what) => { console.log(`${ok ? "ok  " : "FAIL"} ${what}`); if (!ok) failed = true; };
try {
  const { page, problems } = await openDemo(browser, server.url, "?episodes=5");
  check((await page.textContent("#status")).startsWith("ready"), "the model loads from fetched bytes");
  check(await page.$$eval("#episode option", (o) => o.length) === 5, "the episode picker lists 5 val_unseen episodes");

  await page.selectOption("#episode", "0");
  await page.fill("#delay", "0");
  await page.click("#run");
  await page.waitForFunction(() => window.pthink.lastEpisode || window.pthink.error, null, { timeout: 300000 });
  const ep = await page.evaluate(() => window.pthink.lastEpisode);
  check(ep && !ep.stopped && ep.calls > 0, `episode 0 ran to its end (${ep && ep.calls} calls, ${ep && ep.metrics.steps} actions)`);
  check(ep && (ep.metrics.called_stop || ep.metrics.steps === 500), "it ended by a stop or the 500-action cap");
  const metrics = await page.textContent("#metrics");
  check(/NE \d+\.\d+ m/.test(metrics) && /SPL/.test(metrics), `metrics are shown: "${metrics}"`);
  const perCall = await page.textContent("#mean-ms"), total = await page.textContent("#episode-s");
  check(/\d ms$/.test(perCall) && /\d s$/.test(total), `latency is shown: ${perCall} per call, ${total} for the episode`);
  check(/^(success|failure)$/.test(await page.textContent("#outcome")), "the outcome is shown");
  check(await page.$$eval("#chunk li", (l) => l.length) === 3, "the 3-action chunk is shown");
  check((await page.textContent("#instruction")).length > 10, "the instruction is shown (with its progress <mark>)");
  check(await page.$eval("#map", (c) => c.width > 100 && c.height > 100), "the map is drawn");

  mkdirSync(dirname(shot), { recursive: true });
  await page.screenshot({ path: shot, fullPage: true });
  console.log(`screenshot: ${shot}`);

  const b = await benchmark(page, 2, 600000);
  check(b.episodes === 2 && Number.isFinite(b.SR) && b.seconds_per_episode > 0,
    `benchmark: 2 episodes, NE ${b.NE.toFixed(2)}, SR ${b.SR}, ${b.seconds_per_episode.toFixed(3)} s/episode, ${b.ms_per_call.toFixed(1)} ms/call`);
  check(await page.$$eval("#bench-table tr", (r) => r.length) === 2, "the benchmark table is shown");
  await page.screenshot({ path: shot, fullPage: true });

  check(problems.length === 0, `no console errors, page errors or failed requests${problems.length ? ":\n  " + problems.join("\n  ") : ""}`);
  console.log(JSON.stringify({ episode: ep, benchmark: b }));
} catch (e) {
  console.error(e);
  failed = true;
} finally {
  await browser.close();
  server.stop();
}
if (failed) { console.error("browser test FAILED"); process.exit(1); }
console.log("browser test passed");
