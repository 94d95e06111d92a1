// The console page (web/app built by scripts/build-web.sh into web/dist, served as the static
// folder): the 3D view renders real pixels in WebGL2 and in WebGPU, the state and the live
// maps arrive, a dome pressed in the sim shows in its depth panel, the e-stop key engages the
// e-stop, the grasp and experiments pages answer with data or a clear "not available", a small
// experiment's success rates are plotted.
import assert from "node:assert/strict";
import { test } from "node:test";
import { api, pixelStats, readableSelector, screenshot, server, shownAsImage, waitFor, withPage } from "./lib.mjs";

// The sensor this spec presses (the calibration spec uses "middle").
const SENSOR = "index";
const SENSOR_INDEX = 1;
const BACKGROUND = [9, 11, 14]; // the 3D view's clear colour, sRGB

/** Opens the console and waits for its first 3D frames (or fails with the page's reason). */
async function openConsole(page) {
  const { url } = server();
  const response = await page.goto(`${url}/`);
  assert.equal(response.status(), 200);
  const wasm = await fetch(`${url}/pkg/pptac_web_bg.wasm`);
  assert.equal(wasm.status, 200, "no pkg/pptac_web_bg.wasm: serve web/dist (scripts/build-web.sh) as the static folder");
  await page.waitForFunction(() => {
    const canvas = document.querySelector("#scene");
    return canvas && (Number(canvas.dataset.frames || 0) >= 1 || canvas.dataset.error);
  });
  const error = await page.getAttribute("#scene", "data-error");
  assert.equal(error, null, `3D view failed: ${error}`);
  return page.getAttribute("#scene", "data-backend");
}

/** Pixel statistics of the 3D canvas as shown (a WebGL/WebGPU canvas has no 2D context to read,
 *  so its on-screen pixels go through a screenshot decoded by the page). */
async function sceneStats(page) {
  return pixelStats(page, await shownAsImage(page, "#scene"), { background: BACKGROUND }, 12);
}

/** The RGBA pixels of a canvas or image (`element`), read in the page. */
function pixelsOf(element) {
  let canvas = element;
  if (element instanceof HTMLImageElement) {
    canvas = document.createElement("canvas");
    canvas.width = element.naturalWidth;
    canvas.height = element.naturalHeight;
    canvas.getContext("2d").drawImage(element, 0, 0);
  }
  return canvas.getContext("2d").getImageData(0, 0, canvas.width, canvas.height).data;
}

/** Keeps a copy of what a panel shows (for `changedPixels`; the panels paint in a worker,
 *  so their pixels are read from a screenshot). */
async function keepPixels(page, selector) {
  const shown = await readableSelector(page, selector);
  await page.$eval(shown, (element, pixelsOf) => {
    window.keptPixels = window.keptPixels || {};
    window.keptPixels[element.id] = new Function(`return (${pixelsOf})`)()(element);
  }, pixelsOf.toString());
  return shown;
}

/** Pixels of what a panel shows that differ by more than 30 levels in a channel from `keepPixels`. */
async function changedPixels(page, selector) {
  const shown = await readableSelector(page, selector);
  return page.$eval(shown, (element, pixelsOf) => {
    const now = new Function(`return (${pixelsOf})`)()(element);
    const kept = window.keptPixels[element.id];
    if (!kept || kept.length !== now.length) return -1;
    let changed = 0;
    for (let i = 0; i < now.length; i += 4) {
      if (Math.abs(now[i] - kept[i]) > 30 || Math.abs(now[i + 1] - kept[i + 1]) > 30 || Math.abs(now[i + 2] - kept[i + 2]) > 30) changed++;
    }
    return changed;
  }, pixelsOf.toString());
}

function assertSceneDrawn(stats, backend) {
  const pixels = stats.width * stats.height;
  assert.ok(pixels > 10_000, `canvas is ${stats.width}x${stats.height}`);
  const drawn = pixels - stats.counts.background;
  assert.ok(drawn > pixels * 0.05, `${backend}: only ${drawn} of ${pixels} pixels differ from the background`);
  assert.ok(stats.lumaStd > 10, `${backend}: flat image (luma std ${stats.lumaStd.toFixed(1)})`);
}

test("WebGL2: the 3D view renders and the panels follow the state and the maps", { timeout: 120_000 }, async (t) => {
  await withPage(t, async (page) => {
    const backend = await openConsole(page);
    assert.equal(backend, "WebGL2");
    assertSceneDrawn(await sceneStats(page), backend);

    await page.waitForFunction(() => document.querySelector("#link").textContent === "live");
    const loop1 = await page.textContent("#loop");
    assert.match(loop1, /loop \d+\.\d+ ms \/ \d+\.\d+ ms/);
    assert.notEqual(await page.textContent("#controller-name"), "—");
    await page.waitForFunction(() => document.querySelectorAll("#devices li b.ok").length >= 6);
    // Units on the sensor readouts.
    assert.match(await page.textContent(`#s${SENSOR_INDEX}-force`), /^\d+\.\d+ N$/);
    assert.match(await page.textContent(`#s${SENSOR_INDEX}-fps`), /^\d+ fps$/);

    // The live maps fill the depth and normal panels: the whole dome, at 0 mm (elastomer
    // white) where nothing presses.
    await waitFor("map rate", () => page.textContent(`#s${SENSOR_INDEX}-maps`), (text) => /^\d+ fps$/.test(text), 15_000);
    const normalsBefore = await pixelStats(page, `#s${SENSOR_INDEX}-normal`);
    assert.ok(normalsBefore.opaque > 0, "the normal panel is drawn");
    await keepPixels(page, `#s${SENSOR_INDEX}-normal`);
    const deepColours = { blue: [162, 211, 250], green: [108, 232, 180], yellow: [253, 239, 91], red: [244, 95, 79] };
    const before = await pixelStats(page, `#s${SENSOR_INDEX}-depth`, deepColours, 60);
    const idle = await pixelStats(page, `#s${SENSOR_INDEX}-depth`, { elastomer: [246, 246, 239] }, 12);
    assert.ok(idle.counts.elastomer > idle.width * idle.height * 0.3, `the idle dome shows at 0 mm: ${JSON.stringify(idle)}`);
    await screenshot(page, "console-webgl2");

    await api("POST", `/api/sim/sensors/${SENSOR}/indenter`, { kind: "ball", radius_mm: 5, depth_mm: 1.5 });
    try {
      await page.waitForFunction((i) => document.querySelector(`#s${i}-contact`).textContent === "contact", SENSOR_INDEX);
      const pressed = await waitFor(
        "the press in the depth panel",
        () => pixelStats(page, `#s${SENSOR_INDEX}-depth`, deepColours, 60),
        (stats) => Object.values(stats.counts).reduce((a, b) => a + b, 0) > Object.values(before.counts).reduce((a, b) => a + b, 0) + 100,
        10_000,
      );
      assert.ok(pressed.opaque > 0);
      const changed = await changedPixels(page, `#s${SENSOR_INDEX}-normal`);
      assert.ok(changed > 50, `the normal panel shows the press (${changed} pixels changed)`);
      assert.match(await page.textContent(`#s${SENSOR_INDEX}-dtac`), /^[1-9]\d*\.\d+ mm$|^0\.[1-9]\d* mm$/);
      assertSceneDrawn(await sceneStats(page), backend);
      await screenshot(page, "console-pressed");
    } finally {
      await api("POST", `/api/sim/sensors/${SENSOR}/indenter`, { kind: "none" });
    }
  });
});

test("WebGPU: the 3D view renders", { timeout: 120_000 }, async (t) => {
  await withPage(t, async (page) => {
    const backend = await openConsole(page);
    assert.equal(backend, "WebGPU");
    assertSceneDrawn(await sceneStats(page), backend);
  }, { webgpu: true });
});

test("orbit and reset change the view; Esc engages the e-stop", { timeout: 120_000 }, async (t) => {
  await withPage(t, async (page) => {
    await openConsole(page);
    const canvas = page.locator("#scene");
    const front = await canvas.screenshot();
    await page.click('[data-camera="top"]');
    await page.waitForTimeout(300);
    const top = await canvas.screenshot();
    assert.ok(!front.equals(top), "the top preset changes the view");
    const box = await canvas.boundingBox();
    await page.mouse.move(box.x + box.width / 2, box.y + box.height / 2);
    await page.mouse.down();
    await page.mouse.move(box.x + box.width / 2 + 120, box.y + box.height / 2 + 30, { steps: 5 });
    await page.mouse.up();
    await page.waitForTimeout(300);
    assert.ok(!top.equals(await canvas.screenshot()), "dragging orbits");

    try {
      await page.keyboard.press("Escape");
      await waitFor("e-stop", () => api("GET", "/api/state"), (state) => state.estop === true, 5_000);
      await page.waitForFunction(() => document.querySelector("#estop").classList.contains("engaged"));
      assert.equal(await page.isVisible("#release"), true);
      await screenshot(page, "console-estop");
    } finally {
      await api("POST", "/api/estop/release");
    }
    await waitFor("e-stop released", () => api("GET", "/api/state"), (state) => state.estop === false, 5_000);
  });
});

test("grasp and experiments pages show data or a clear 'not available'", { timeout: 60_000 }, async (t) => {
  await withPage(t, async (page) => {
    await openConsole(page);
    await page.click('nav a[data-page="grasp"]');
    await page.waitForSelector("#page-grasp:not([hidden])");
    await page.fill("#token", server().token);
    await page.dispatchEvent("#token", "change");
    const grasp = await fetch(`${server().url}/api/grasp`, { method: "POST", headers: { Authorization: `Bearer ${server().token}`, "Content-Type": "application/json" }, body: "{}" });
    await page.click("#grasp-start");
    const result = await waitFor("grasp answer", () => page.textContent("#grasp-result"), (text) => text.length > 0);
    if (grasp.status === 404) {
      assert.match(result, /not available/);
      assert.equal(await page.isVisible("#grasp-unavailable"), true);
    } else {
      assert.doesNotMatch(result, /unreachable/);
    }
    await screenshot(page, "console-grasp");

    await page.click('nav a[data-page="experiments"]');
    await page.waitForSelector("#page-experiments:not([hidden])");
    const answer = await waitFor(
      "experiments answer",
      () => page.evaluate(() => ({ empty: document.querySelector("#experiments-empty").hidden ? "" : document.querySelector("#experiments-empty").textContent, rows: document.querySelectorAll("#experiments-table tbody tr").length })),
      (a) => a.rows > 0 || (a.empty && !a.empty.startsWith("Loading")),
    );
    assert.ok(answer.rows > 0 || /not available|No experiments/.test(answer.empty), JSON.stringify(answer));
    await screenshot(page, "console-experiments");

    await page.click('nav a[data-page="calibration"]');
    await page.waitForSelector("#page-calibration:not([hidden])");
    assert.equal(await page.getAttribute("#calibration-frame", "src"), "calibration.html");
  });
});

/** What the experiments page shows: its empty state (or ""), status line, plot attributes. */
function experimentsPage(page) {
  return page.evaluate(() => {
    const empty = document.querySelector("#experiments-empty");
    const plot = (id) => {
      const canvas = document.querySelector(id);
      return { groups: canvas.dataset.groups || "", series: canvas.dataset.series || "", bars: Number(canvas.dataset.bars || 0) };
    };
    return {
      empty: empty.hidden ? "" : empty.textContent,
      status: document.querySelector("#experiments-status").textContent,
      plotsShown: !document.querySelector("#experiments-plots").hidden,
      material: plot("#plot-0"),
      terrain: plot("#plot-1"),
      rows: document.querySelectorAll("#experiments-table tbody tr").length,
    };
  });
}

test("experiments page: a clear empty state, then a small experiment's success rates plotted", { timeout: 280_000 }, async (t) => {
  await withPage(t, async (page) => {
    const before = await api("GET", "/api/experiments");
    const response = await page.goto(`${server().url}/#experiments`);
    assert.equal(response.status(), 200);
    await page.waitForSelector("#page-experiments:not([hidden])");
    if (!before.some((experiment) => experiment.cells.some((cell) => cell.trials > 0))) {
      const empty = await waitFor("the empty state", () => experimentsPage(page), (shown) => shown.empty && !shown.empty.startsWith("Loading"));
      assert.match(empty.empty, /No experiments with results yet/);
      assert.equal(empty.plotsShown, false);
    }

    // Two controllers, two materials x two terrains, one trial each: eight trials (open loop
    // applies on both: the plane and the slope are surfaces it can be planned on).
    const started = await api("POST", "/api/experiments", {
      controllers: ["force_tracking", "open_loop"],
      materials: ["paper", "cloth"],
      terrains: [{ kind: "plane" }, { kind: "slope" }],
      trials_per_cell: 1,
    });
    assert.equal(started.total_trials, 8);
    // The page is not reloaded: it polls while the experiment runs.
    const done = await waitFor("the experiment", () => api("GET", `/api/experiments/${started.id}`), (record) => record.status !== "running", 240_000, 1000);
    assert.equal(done.status, "done", JSON.stringify(done));
    const shown = await waitFor(
      "the finished experiment on the page",
      () => experimentsPage(page),
      (s) => s.status.includes(started.id) && s.status.includes("done") && s.material.bars === 4 && s.rows === 8,
      15_000,
    );
    assert.equal(shown.material.groups, "paper,cloth");
    assert.equal(shown.terrain.groups, "plane,slope");
    assert.equal(shown.material.series, "force_tracking,open_loop");
    assert.equal(shown.terrain.bars, 4);

    // Pixels, not just elements: each controller's bars (force_tracking green, open_loop
    // yellow), their area growing with the successes, and the paper's dashed reference line
    // are drawn on both canvases.
    const colours = { force_tracking: [62, 207, 142], open_loop: [242, 193, 78], paper: [255, 126, 182], background: [11, 14, 19] };
    const successesOf = (controller) => done.cells.filter((cell) => cell.controller === controller).reduce((sum, cell) => sum + cell.successes, 0);
    for (const id of ["#plot-0", "#plot-1"]) {
      const stats = await pixelStats(page, id, colours, 24);
      assert.equal(stats.opaque, stats.width * stats.height, `${id} is painted`);
      for (const controller of ["force_tracking", "open_loop"]) {
        // Legend square + two bars ~95 px wide: at least 2 px high each at 0 %, ~50 px per
        // 25 % of a 4-trial bar.
        const successes = successesOf(controller);
        const least = successes > 0 ? 2_000 * successes : 200;
        assert.ok(stats.counts[controller] > least, `${id}: ${stats.counts[controller]} ${controller} pixels for ${successes} successes`);
      }
      assert.ok(stats.counts.paper > 300, `${id}: ${stats.counts.paper} pixels of the paper's line`);
      assert.ok(stats.counts.background < stats.width * stats.height * 0.97, `${id}: nearly blank`);
    }
    const legend = await page.textContent("#experiments-plots");
    assert.match(legend, /87\.5 %/);
    const firstRow = await page.$$eval("#experiments-table tbody tr:first-child td", (cells) => cells.map((cell) => cell.textContent));
    assert.equal(firstRow[0], "force_tracking");
    assert.match(firstRow[4], /^[01] \/ 1$/);
    assert.match(firstRow[5], /^(0|100) %$/);
    await screenshot(page, "console-experiments-plots");
  });
});
