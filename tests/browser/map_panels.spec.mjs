// The console's four sensor panels keep up with the map stream: the panels' worker
// (web/app/src/app/map_worker.rs) asks /ws/maps for the rate it can draw, paints the newest
// map of each sensor once per animation frame, and measures its own capture-to-paint latency
// (web/app/src/map_paint.rs), published on #sensors as data-map-stats. This spec prints the figures (it is also the benchmark of the
// panels: PPTAC_MAP_BENCH_SECONDS=60 scripts/browser-tests.sh tests/browser/map_panels.spec.mjs)
// and asserts what does not depend on the machine's speed: every panel keeps painting new maps
// and the latency is measured. The rate against its 30 maps/s goal is a figure, not an
// assertion (docs/figures.md).
import assert from "node:assert/strict";
import { test } from "node:test";
import os from "node:os";
import { server, withPage } from "./lib.mjs";

const SECONDS = Number(process.env.PPTAC_MAP_BENCH_SECONDS || 10);
const GOAL_FPS = 30;
const SENSORS = ["thumb", "index", "middle", "ring"];

async function mapStats(page) {
  const text = await page.getAttribute("#sensors", "data-map-stats");
  return text ? JSON.parse(text) : null;
}

test("the four map panels keep painting the stream, with their rate and capture-to-paint latency", { timeout: 60_000 + SECONDS * 2_000 }, async (t) => {
  await withPage(t, async (page) => {
    const { url } = server();
    const response = await page.goto(`${url}/`);
    assert.equal(response.status(), 200);
    // Warm up: the first maps and the first statistics (published every second).
    await page.waitForFunction(() => {
      const text = document.querySelector("#sensors")?.dataset.mapStats;
      return text && JSON.parse(text).painted.every((count) => count > 0);
    }, null, { timeout: 30_000 });
    // Steady state: the page asks for less at first and more while it keeps up; wait (up
    // to 15 s) until it asks for the rate it wants.
    await page.waitForFunction(() => {
      const stats = JSON.parse(document.querySelector("#sensors").dataset.mapStats);
      return stats.rate_hz >= 40;
    }, null, { timeout: 15_000 }).catch(() => {});
    const first = await mapStats(page);
    await page.waitForTimeout(SECONDS * 1_000);
    const last = await mapStats(page);
    const seconds = (last.page_ms - first.page_ms) / 1_000;
    const fps = last.painted.map((count, sensor) => (count - first.painted[sensor]) / seconds);
    const replaced = last.replaced.map((count, sensor) => count - first.replaced[sensor]);
    const [load1] = os.loadavg();
    console.log(
      `map panels over ${seconds.toFixed(1)} s (load ${load1.toFixed(2)}, ${os.cpus().length} CPUs): ` +
        SENSORS.map((name, i) => `${name} ${fps[i].toFixed(1)} fps`).join(", ") +
        `; maps replaced unpainted ${replaced.join("/")}; capture-to-paint over the last 10 s: ` +
        `p50 ${last.latency_p50_ms?.toFixed(1)} ms, p99 ${last.latency_p99_ms?.toFixed(1)} ms, ` +
        `max ${last.latency_max_ms?.toFixed(1)} ms (${last.latency_samples} paints; goal >= ${GOAL_FPS} fps, p99 <= 50 ms); ` +
        `of which the server (capture to send) p50 ${last.server_latency_p50_ms?.toFixed(1)} ms, p99 ${last.server_latency_p99_ms?.toFixed(1)} ms; ` +
        `asking ${first.rate_hz} Hz at the start, ${last.rate_hz} Hz at the end`,
    );
    for (const [i, name] of SENSORS.entries()) {
      assert.ok(last.painted[i] > first.painted[i], `${name}: no map painted in ${seconds.toFixed(1)} s`);
    }
    assert.ok(last.latency_samples > 0, "no latency measured");
    assert.ok(Number.isFinite(last.latency_p99_ms), `latency p99 ${last.latency_p99_ms}`);
  });
});
