// The console's four sensor panels keep up with the map stream: the panels' worker
// (web/app/src/app/map_worker.rs) asks /ws/maps for the rate it can draw, paints the newest
// map of each sensor once per animation frame, and measures its own capture-to-paint latency
// (web/app/src/map_paint.rs), published on #sensors as data-map-stats. This spec prints the
// figures, on the idle lab and then with policy grasp trials running (the slip and policy
// workers busy), where it also prints the control loop's overruns and period p99 over the
// window: the browser benchmark of the panels and the loop with the console open
// (PPTAC_MAP_BENCH_SECONDS=60 scripts/browser-tests.sh tests/browser/map_panels.spec.mjs).
// It asserts what does not depend on the machine's speed: every panel keeps painting new
// maps and the latency is measured. The rate against its 30 maps/s goal is a figure, not an
// assertion (docs/figures.md).
import assert from "node:assert/strict";
import { test } from "node:test";
import os from "node:os";
import { api, server, withPage } from "./lib.mjs";

const SECONDS = Number(process.env.PPTAC_MAP_BENCH_SECONDS || 10);
const GOAL_FPS = 30;
const SENSORS = ["thumb", "index", "middle", "ring"];

async function mapStats(page) {
  const text = await page.getAttribute("#sensors", "data-map-stats");
  return text ? JSON.parse(text) : null;
}

/** The control loop's cumulative ticks and overruns and its period p99 (last 1024 ticks). */
async function loopTiming() {
  const state = await api("GET", "/api/state");
  return state.loop;
}

/** Paints per second per sensor and the latency over `seconds`, printed as `what`; the
 *  loop's overruns, worst period p99 and worst work time over the same window. */
async function measure(page, what, seconds) {
  const first = await mapStats(page);
  const loopFirst = await loopTiming();
  let periodP99 = 0;
  let workMax = 0;
  const deadline = Date.now() + seconds * 1_000;
  while (Date.now() < deadline) {
    await page.waitForTimeout(Math.min(2_000, Math.max(0, deadline - Date.now())));
    const timing = await loopTiming();
    periodP99 = Math.max(periodP99, timing.period_p99_ms);
    workMax = Math.max(workMax, timing.work_max_ms);
  }
  const last = await mapStats(page);
  const loopLast = await loopTiming();
  const window = (last.page_ms - first.page_ms) / 1_000;
  const fps = last.painted.map((count, sensor) => (count - first.painted[sensor]) / window);
  const replaced = last.replaced.map((count, sensor) => count - first.replaced[sensor]);
  const [load1] = os.loadavg();
  console.log(
    `${what}: map panels over ${window.toFixed(1)} s (load ${load1.toFixed(2)}, ${os.cpus().length} CPUs): ` +
      SENSORS.map((name, i) => `${name} ${fps[i].toFixed(1)} fps`).join(", ") +
      `; maps replaced unpainted ${replaced.join("/")}; capture-to-paint over the last 10 s: ` +
      `p50 ${last.latency_p50_ms?.toFixed(1)} ms, p99 ${last.latency_p99_ms?.toFixed(1)} ms, ` +
      `max ${last.latency_max_ms?.toFixed(1)} ms (${last.latency_samples} paints; goal >= ${GOAL_FPS} fps, p99 <= 50 ms); ` +
      `of which the server (capture to send) p50 ${last.server_latency_p50_ms?.toFixed(1)} ms, p99 ${last.server_latency_p99_ms?.toFixed(1)} ms; ` +
      `asking ${first.rate_hz} Hz at the start, ${last.rate_hz} Hz at the end; ` +
      `control loop: ${loopLast.overruns - loopFirst.overruns} overruns in ${loopLast.ticks - loopFirst.ticks} ticks, period p99 up to ${periodP99.toFixed(2)} ms, work max up to ${workMax.toFixed(2)} ms`,
  );
  for (const [i, name] of SENSORS.entries()) {
    assert.ok(last.painted[i] > first.painted[i], `${what}: ${name}: no map painted in ${window.toFixed(1)} s`);
  }
  assert.ok(last.latency_samples > 0, `${what}: no latency measured`);
  assert.ok(Number.isFinite(last.latency_p99_ms), `${what}: latency p99 ${last.latency_p99_ms}`);
}

test("the four map panels keep painting the stream, idle and with policy trials running", { timeout: 90_000 + SECONDS * 4_000 }, async (t) => {
  await withPage(t, async (page) => {
    const { url } = server();
    const response = await page.goto(`${url}/`);
    assert.equal(response.status(), 200);
    // Warm up: the first maps and the first statistics (published every second).
    await page.waitForFunction(() => {
      const text = document.querySelector("#sensors")?.dataset.mapStats;
      return text && JSON.parse(text).painted.every((count) => count > 0);
    }, null, { timeout: 30_000 });
    // Steady state: the worker asks for less at first and more while it keeps up; wait (up
    // to 15 s) until it asks for the rate it wants.
    await page.waitForFunction(() => {
      const stats = JSON.parse(document.querySelector("#sensors").dataset.mapStats);
      return stats.rate_hz >= 40;
    }, null, { timeout: 15_000 }).catch(() => {});
    await measure(page, "idle lab", SECONDS);

    // Policy trials back to back (unrecorded) while the console shows.
    let trials = 0;
    let running = true;
    const starter = (async () => {
      while (running) {
        const state = await api("GET", "/api/state");
        if (state.controller.trial === null && running) {
          await api("POST", "/api/grasp", { controller: "policy", record: false });
          trials++;
        }
        await new Promise((resolve) => setTimeout(resolve, 300));
      }
    })();
    try {
      await page.waitForTimeout(2_000);
      await measure(page, "policy trials", SECONDS);
    } finally {
      running = false;
      await starter;
      await api("POST", "/api/grasp/abort").catch(() => {});
    }
    console.log(`${trials} policy trial(s) started`);
  });
});
