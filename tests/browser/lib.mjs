// Helpers for the browser specs: the server under test (from the runner's environment), a
// headless Debian Chromium through playwright-core, a page that screenshots itself on failure,
// pixel statistics of canvases and images, and the REST API as a script would call it.
// Conventions: tests/browser/README.md.

import { mkdirSync } from "node:fs";
import path from "node:path";
import { chromium } from "playwright-core";

/** The server `scripts/browser-tests.sh` started: { url, token, dataDir }. */
export function server() {
  const url = process.env.PPTAC_URL;
  const token = process.env.PPTAC_TOKEN;
  if (!url || !token) {
    throw new Error("PPTAC_URL / PPTAC_TOKEN are not set: run the specs through scripts/browser-tests.sh");
  }
  return { url: url.replace(/\/$/, ""), token, dataDir: process.env.PPTAC_DATA_DIR };
}

/** Where screenshots go (the runner prints it at the end). */
export function artifactsDir() {
  const dir = process.env.PPTAC_ARTIFACTS || path.join(process.cwd(), "browser-artifacts");
  mkdirSync(dir, { recursive: true });
  return dir;
}

// Flags of docs/build.md: no network but loopback, no background traffic, fresh profile
// (playwright makes a new user-data-dir per launch).
const COMMON_FLAGS = [
  "--no-sandbox",
  "--disable-quic",
  "--no-first-run",
  "--disable-background-networking",
  "--disable-component-update",
  "--disable-sync",
  "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1",
];
/** WebGL2 through ANGLE/SwiftShader (wgpu's `webgl` backend); WebGPU is then unavailable. */
export const WEBGL_FLAGS = ["--disable-gpu"];
/** WebGPU on SwiftShader's Vulkan. Never together with --disable-gpu: the canvas stays blank. */
export const WEBGPU_FLAGS = [
  "--enable-unsafe-webgpu",
  "--enable-features=Vulkan",
  "--use-vulkan=swiftshader",
  "--use-angle=swiftshader",
];

/** Launches headless Chromium: WebGL2 by default, WebGPU with `{ webgpu: true }`. */
export async function launchBrowser({ webgpu = false, extraArgs = [] } = {}) {
  return chromium.launch({
    executablePath: process.env.PPTAC_CHROMIUM || "/usr/bin/chromium",
    headless: true,
    args: [...COMMON_FLAGS, ...(webgpu ? WEBGPU_FLAGS : WEBGL_FLAGS), ...extraArgs],
  });
}

function fileName(text) {
  return text.replace(/[^A-Za-z0-9._-]+/g, "_").slice(0, 100);
}

/** Saves a full-page screenshot as `<artifacts>/<name>.png`; returns its path. */
export async function screenshot(page, name) {
  const file = path.join(artifactsDir(), `${fileName(name)}.png`);
  await page.screenshot({ path: file, fullPage: true });
  return file;
}

/**
 * Runs `body(page)` in a fresh browser (options as for `launchBrowser`, plus `viewport`).
 * `page.problems` collects uncaught page errors, console errors and HTTP answers >= 400
 * (`{ kind: "pageerror" | "console" | "http", text }`); uncaught errors fail the
 * test after `body`. On any failure the page is saved as `<artifacts>/FAILED-<test name>.png`.
 */
export async function withPage(t, body, options = {}) {
  const browser = await launchBrowser(options);
  try {
    const context = await browser.newContext({ viewport: options.viewport || { width: 1400, height: 1000 } });
    const page = await context.newPage();
    page.setDefaultTimeout(options.timeoutMs || 20_000);
    const problems = [];
    page.problems = problems;
    page.on("pageerror", (error) => problems.push({ kind: "pageerror", text: String(error) }));
    page.on("response", (response) => {
      if (response.status() >= 400) problems.push({ kind: "http", text: `${response.status()} ${response.request().method()} ${response.url()}` });
    });
    page.on("console", (message) => {
      if (message.type() === "error") {
        const where = message.location() && message.location().url;
        problems.push({ kind: "console", text: where ? `${message.text()} (${where})` : message.text() });
      }
    });
    try {
      await body(page);
      const uncaught = problems.filter((p) => p.kind === "pageerror");
      if (uncaught.length) throw new Error(`uncaught errors in the page: ${uncaught.map((p) => p.text).join("; ")}`);
    } catch (error) {
      const file = await screenshot(page, `FAILED-${t.name}`).catch(() => null);
      if (file) console.error(`screenshot of the failure: ${file}`);
      if (problems.length) console.error(`page problems:\n  ${problems.map((p) => `${p.kind}: ${p.text}`).join("\n  ")}`);
      throw error;
    }
  } finally {
    await browser.close();
  }
}

/**
 * Pixel statistics of a `<canvas>` or a loaded `<img>` (drawn into a scratch canvas), as the
 * user sees them: { width, height, opaque, lumaMean, lumaStd, counts: { name: pixels within
 * `tolerance` of the colour } } for `colors = { name: [r, g, b] }`.
 */
export async function pixelStats(page, selector, colors = {}, tolerance = 40) {
  selector = await readableSelector(page, selector);
  return page.$eval(selector, (element, [colors, tolerance]) => {
    let canvas = element;
    if (element instanceof HTMLImageElement) {
      if (!element.complete || !element.naturalWidth) return { width: 0, height: 0, opaque: 0, lumaMean: 0, lumaStd: 0, counts: {} };
      canvas = document.createElement("canvas");
      canvas.width = element.naturalWidth;
      canvas.height = element.naturalHeight;
      canvas.getContext("2d").drawImage(element, 0, 0);
    }
    const { width, height } = canvas;
    const data = canvas.getContext("2d").getImageData(0, 0, width, height).data;
    const counts = Object.fromEntries(Object.keys(colors).map((name) => [name, 0]));
    let opaque = 0, sum = 0, sumSquares = 0;
    for (let i = 0; i < data.length; i += 4) {
      const [r, g, b, a] = [data[i], data[i + 1], data[i + 2], data[i + 3]];
      if (a > 0) opaque++;
      const luma = 0.299 * r + 0.587 * g + 0.114 * b;
      sum += luma;
      sumSquares += luma * luma;
      for (const [name, [cr, cg, cb]] of Object.entries(colors)) {
        if (a > 200 && Math.abs(r - cr) <= tolerance && Math.abs(g - cg) <= tolerance && Math.abs(b - cb) <= tolerance) counts[name]++;
      }
    }
    const n = width * height;
    const lumaMean = sum / n;
    return { width, height, opaque, lumaMean, lumaStd: Math.sqrt(Math.max(0, sumSquares / n - lumaMean * lumaMean)), counts };
  }, [colors, tolerance]);
}

/**
 * What `selector` shows on screen as a hidden <img> (a screenshot of the element), for a
 * canvas the page cannot read through a 2D context: WebGL/WebGPU, or one handed to a worker
 * (`data-offscreen`, the sensor panels). Answers the image's selector.
 */
export async function shownAsImage(page, selector) {
  const png = await page.locator(selector).screenshot();
  const id = `shown-${selector.replace(/[^A-Za-z0-9_-]/g, "_")}`;
  await page.evaluate(async ([id, base64]) => {
    let image = document.getElementById(id);
    if (!image) {
      image = document.createElement("img");
      image.id = id;
      image.style.display = "none";
      document.body.append(image);
    }
    image.src = `data:image/png;base64,${base64}`;
    await image.decode();
  }, [id, png.toString("base64")]);
  return `#${id}`;
}

/** `selector`, or the selector of what it shows when it is a canvas painted off the page. */
export async function readableSelector(page, selector) {
  const offscreen = await page.$eval(selector, (element) => element instanceof HTMLCanvasElement && element.dataset.offscreen === "true");
  return offscreen ? shownAsImage(page, selector) : selector;
}

/** Polls `probe()` until `accept(value)` holds; returns the value, or throws after `timeoutMs`. */
export async function waitFor(what, probe, accept, timeoutMs = 10_000, intervalMs = 100) {
  const deadline = Date.now() + timeoutMs;
  let last;
  for (;;) {
    last = await probe();
    if (accept(last)) return last;
    if (Date.now() > deadline) throw new Error(`timed out waiting for ${what}; last: ${JSON.stringify(last)}`);
    await new Promise((resolve) => setTimeout(resolve, intervalMs));
  }
}

/** Calls the REST API of `server()` with the token; returns the parsed JSON, throws on non-2xx. */
export async function api(method, apiPath, body) {
  const { url, token } = server();
  const headers = { Authorization: `Bearer ${token}` };
  if (body !== undefined) headers["Content-Type"] = "application/json";
  const response = await fetch(url + apiPath, { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
  const text = await response.text();
  if (!response.ok) throw new Error(`${method} ${apiPath}: ${response.status} ${text}`);
  return text ? JSON.parse(text) : null;
}
