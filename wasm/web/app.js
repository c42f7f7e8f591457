// The browser demo: loads the int8 agent and a split into the wasm module, then plays
// episodes call by call (drawing each view, the map, the progress and the chunk) or
// benchmarks N episodes without drawing. State for tests is on window.pthink.
import init, { WebAgent, WebSim, Navigation, summarize, version } from "./pkg/pthink_wasm.js";

const $ = (id) => document.getElementById(id);
const params = new URLSearchParams(location.search);
const EPISODES = Math.max(1, Number(params.get("episodes") || 50));
const MODEL = params.get("model") || "model/";

const state = { agent: null, sims: {}, running: false, stop: false };
window.pthink = { ready: false, error: null, lastEpisode: null, bench: null };

function setStatus(text, error = false) {
  $("status").textContent = text;
  $("status").classList.toggle("error", error);
  if (error) window.pthink.error = text;
}

async function fetchBytes(name) {
  const url = MODEL + name;
  const resp = await fetch(url);
  if (!resp.ok) throw new Error(`fetching ${url}: HTTP ${resp.status} (did you run bash wasm/build.sh?)`);
  return new Uint8Array(await resp.arrayBuffer());
}

function sim(split) {
  if (!state.sims[split]) state.sims[split] = new WebSim(split, EPISODES);
  return state.sims[split];
}

function fillEpisodes() {
  const list = JSON.parse(sim($("split").value).episodes());
  $("episode").replaceChildren(...list.map((e) => {
    const o = document.createElement("option");
    o.value = e.index;
    const words = e.instruction.split(/\s+/);
    o.textContent = `#${e.episode_id} (${e.geodesic_distance.toFixed(1)} m) ${words.slice(0, 8).join(" ")}${words.length > 8 ? "…" : ""}`;
    return o;
  }));
}

function draw(canvas, rgba, w, h) {
  const off = new OffscreenCanvas(w, h);
  off.getContext("2d").putImageData(new ImageData(new Uint8ClampedArray(rgba), w, h), 0, 0);
  const scale = Math.max(1, Math.floor(Math.min(canvas.parentElement.clientWidth - 28, 400) / w));
  if (canvas.id === "view") { canvas.width = w * Math.max(scale, 4); canvas.height = h * Math.max(scale, 4); }
  else { canvas.width = w; canvas.height = h; }
  const ctx = canvas.getContext("2d");
  ctx.imageSmoothingEnabled = false;
  ctx.drawImage(off, 0, 0, canvas.width, canvas.height);
}

function drawNav(nav) {
  const s = nav.frameSize();
  draw($("view"), nav.frameRgba(), s, s);
  $("view-size").textContent = `what the agent sees: ${s}×${s}`;
  const map = nav.mapRgba();
  draw($("map"), map, nav.mapWidth(), nav.mapHeight());
}

function showInstruction(text, end) {
  const el = $("instruction");
  const mark = document.createElement("mark");
  mark.textContent = text.slice(0, end);
  el.replaceChildren(mark, document.createTextNode(text.slice(end)));
}

function showChunk(call) {
  $("chunk").replaceChildren(...call.chunk.map((a, i) => {
    const li = document.createElement("li");
    li.textContent = `${a.name}  p=${a.prob.toFixed(2)}`;
    if (i >= call.executed.length) { li.classList.add("skipped"); li.textContent += "  (not executed)"; }
    return li;
  }));
}

const fmt = (x, d = 2) => Number(x).toFixed(d);
const sleep = (ms) => new Promise((r) => setTimeout(r, ms));

function showMetrics(el, m) {
  el.textContent = `NE ${fmt(m.ne)} m · ${m.success ? "success" : "failure"} · oracle success ${m.oracle_success ? "yes" : "no"} · SPL ${fmt(m.spl)} · path ${fmt(m.path_length)} m · ${m.steps} actions`;
}

function buttons(busy) {
  state.running = busy;
  for (const id of ["run", "bench", "split", "episode"]) $(id).disabled = busy;
  $("stop").disabled = !busy;
}

async function runEpisode() {
  buttons(true);
  state.stop = false;
  $("metrics").textContent = "";
  $("outcome").textContent = "running";
  try {
    const split = $("split").value, index = Number($("episode").value);
    const nav = new Navigation(sim(split), index, state.agent);
    const text = nav.instruction();
    showInstruction(text, 0);
    $("progress").textContent = "";
    drawNav(nav);
    const t0 = performance.now();
    let calls = 0, callMs = 0, last = null;
    while (!nav.done() && !state.stop) {
      const c0 = performance.now();
      last = JSON.parse(nav.step());
      const ms = performance.now() - c0;
      calls += 1; callMs += ms;
      showInstruction(text, last.prefix_end);
      $("progress").textContent = last.progress;
      showChunk(last);
      drawNav(nav);
      const t = last.timings;
      $("calls").textContent = calls;
      $("steps").textContent = last.steps;
      $("dist").textContent = `${fmt(last.distance_to_goal)} m`;
      $("call-ms").textContent = `${fmt(ms, 1)} ms`;
      $("split-ms").textContent = `${fmt(t.vision_ms, 1)} / ${fmt(t.prm_ms, 1)} / ${fmt(t.pgvla_ms, 1)} ms`;
      $("episode-s").textContent = `${fmt((performance.now() - t0) / 1000)} s`;
      $("mean-ms").textContent = `${fmt(callMs / calls, 1)} ms`;
      await sleep(Number($("delay").value) || 0);
    }
    const m = JSON.parse(nav.metrics());
    const seconds = (performance.now() - t0) / 1000;
    $("outcome").textContent = state.stop ? "stopped" : m.success ? "success" : "failure";
    showMetrics($("metrics"), m);
    window.pthink.lastEpisode = { split, index, calls, seconds, ms_per_call: callMs / Math.max(calls, 1), metrics: m, stopped: state.stop, wasm_memory_bytes: state.memory() };
    nav.free();
  } catch (e) {
    setStatus(`episode failed: ${e.message || e}`, true);
  } finally {
    buttons(false);
  }
}

async function benchmark() {
  buttons(true);
  state.stop = false;
  const split = $("split").value;
  const n = Math.min(Math.max(1, Number($("bench-n").value) || 1), EPISODES);
  const metrics = [];
  let calls = 0, callMs = 0;
  const t0 = performance.now();
  try {
    for (let i = 0; i < n && !state.stop; i++) {
      $("bench-status").textContent = `episode ${i + 1} / ${n}…`;
      await sleep(0);
      const nav = new Navigation(sim(split), i, state.agent);
      while (!nav.done()) {
        const c0 = performance.now();
        nav.step();
        callMs += performance.now() - c0; calls += 1;
      }
      metrics.push(JSON.parse(nav.metrics()));
      nav.free();
    }
    const seconds = (performance.now() - t0) / 1000;
    const s = JSON.parse(summarize(JSON.stringify(metrics)));
    const result = { split, episodes: metrics.length, NE: s.NE, OSR: s.OSR, SR: s.SR, SPL: s.SPL,
      seconds_per_episode: seconds / Math.max(metrics.length, 1), ms_per_call: callMs / Math.max(calls, 1),
      calls_per_episode: calls / Math.max(metrics.length, 1), precision: JSON.parse(state.agent.describe()).precision };
    window.pthink.bench = result;
    $("bench-status").textContent = `${result.episodes} episodes of ${split}${state.stop ? " (stopped early)" : ""}, ${fmt(seconds, 1)} s in all.`;
    const head = ["episodes", "NE (m)", "OSR %", "SR %", "SPL %", "s / episode", "ms / call", "calls / episode"];
    const row = [result.episodes, fmt(s.NE), fmt(s.OSR, 1), fmt(s.SR, 1), fmt(s.SPL, 1), fmt(result.seconds_per_episode, 3), fmt(result.ms_per_call, 1), fmt(result.calls_per_episode, 1)];
    const tr = (cells, tag) => { const r = document.createElement("tr"); r.replaceChildren(...cells.map((c) => { const x = document.createElement(tag); x.textContent = c; return x; })); return r; };
    $("bench-table").replaceChildren(tr(head, "th"), tr(row, "td"));
  } catch (e) {
    setStatus(`benchmark failed: ${e.message || e}`, true);
  } finally {
    buttons(false);
  }
}

async function main() {
  try {
    const t0 = performance.now();
    const wasm = await init();
    $("version").textContent = `pthink-wasm ${version()}`;
    setStatus("fetching the model…");
    const [config, tokenizer, prm, pgvla] = await Promise.all(
      ["config.json", "tokenizer.json", "prm.int8.safetensors", "pgvla.int8.safetensors"].map(fetchBytes));
    state.agent = new WebAgent(config, tokenizer, prm, pgvla, "int8");
    setStatus("generating the episodes…");
    await sleep(0);
    fillEpisodes();
    const d = JSON.parse(state.agent.describe());
    const mb = ((prm.length + pgvla.length) / 1e6).toFixed(1);
    state.memory = () => wasm.memory.buffer.byteLength;
    setStatus(`ready: ${d.preset} model, ${d.precision} (${mb} MB of weights), ${d.image_size}×${d.image_size} frames, ${d.executed} of ${d.chunk} actions executed per call; loaded in ${fmt((performance.now() - t0) / 1000)} s; wasm memory ${(state.memory() / 1048576).toFixed(1)} MiB`);
    $("split").addEventListener("change", fillEpisodes);
    $("run").addEventListener("click", runEpisode);
    $("bench").addEventListener("click", benchmark);
    $("stop").addEventListener("click", () => { state.stop = true; });
    buttons(false);
    window.pthink.ready = true;
  } catch (e) {
    setStatus(`could not start: ${e.message || e}`, true);
    console.error(e);
  }
}

main();
