// node check.mjs ASSET SCREENSHOT.png
// Serves ASSET's folder (ASSET: a tileset.json, .gltf or .glb), this page and Cesium's build on a
// loopback port, opens the page in headless Chromium, waits until the scene is loaded and drawn,
// writes the screenshot, and exits non-zero on a console error, a failed or outside request, or
// a blank canvas. Prints one JSON line of what it measured.
import fs from "node:fs";
import http from "node:http";
import path from "node:path";
import { fileURLToPath } from "node:url";
import puppeteer from "puppeteer-core";

const HERE = path.dirname(fileURLToPath(import.meta.url));
const CESIUM = path.join(HERE, "node_modules", "cesium", "Build", "Cesium");
const CHROMIUM = process.env.CHROMIUM || "/usr/bin/chromium";
const TIMEOUT_MS = Number(process.env.VIEWER_TIMEOUT_MS || 80000);
// The blank-canvas thresholds: at least this share of the canvas shows the scene, and the
// scene's luminance varies by at least this much (0..255): a textured city does, a flat colour
// or a black frame does not.
const MIN_COVERAGE = 0.02;
const MIN_STD = 4;
const TYPES = {
  ".html": "text/html", ".js": "text/javascript", ".mjs": "text/javascript", ".css": "text/css",
  ".json": "application/json", ".gltf": "model/gltf+json", ".glb": "model/gltf-binary",
  ".bin": "application/octet-stream", ".png": "image/png", ".jpg": "image/jpeg",
  ".jpeg": "image/jpeg", ".ktx2": "image/ktx2", ".webp": "image/webp", ".wasm": "application/wasm",
  ".svg": "image/svg+xml", ".xml": "application/xml", ".b3dm": "application/octet-stream",
};

const [asset, screenshot] = process.argv.slice(2);
if (!asset || !screenshot) {
  console.error("usage: node check.mjs ASSET(tileset.json|.gltf|.glb) SCREENSHOT.png");
  process.exit(2);
}
const assetPath = path.resolve(asset);
const kind = path.basename(assetPath).endsWith(".json") ? "tileset" : "model";
const roots = { "/cesium/": CESIUM, "/data/": path.dirname(assetPath), "/": HERE };

// Maps a URL path under one of the roots to a file, refusing anything that climbs out of it.
function resolve(urlPath) {
  for (const [prefix, root] of Object.entries(roots)) {
    if (urlPath.startsWith(prefix)) {
      const file = path.join(root, decodeURIComponent(urlPath.slice(prefix.length)));
      return file.startsWith(root) ? file : null;
    }
  }
  return null;
}

const server = http.createServer((req, res) => {
  const urlPath = new URL(req.url, "http://127.0.0.1").pathname;
  if (urlPath === "/favicon.ico") {
    res.writeHead(204).end();
    return;
  }
  const file = resolve(urlPath === "/" ? "/index.html" : urlPath);
  fs.readFile(file ?? "", (err, body) => {
    if (err) {
      res.writeHead(404).end();
      return;
    }
    res.writeHead(200, { "content-type": TYPES[path.extname(file).toLowerCase()] ?? "application/octet-stream" });
    res.end(body);
  });
});
await new Promise((ok) => server.listen(0, "127.0.0.1", ok));
const origin = `http://127.0.0.1:${server.address().port}`;

const problems = [];
const browser = await puppeteer.launch({
  executablePath: CHROMIUM,
  headless: true,
  // WebGL on a CPU: SwiftShader through ANGLE. Root in a container has no sandbox to use.
  args: ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist", "--disable-dev-shm-usage"],
  defaultViewport: { width: 960, height: 640 },
});
let result = null;
try {
  const page = await browser.newPage();
  page.on("console", (msg) => {
    // The first lines say what failed; Cesium's stacks after them are of minified code.
    if (msg.type() === "error") problems.push(`console error: ${msg.text().split("\n").slice(0, 4).join(" | ")}`);
  });
  page.on("pageerror", (e) => problems.push(`page error: ${e.message}`));
  page.on("requestfailed", (r) => problems.push(`request failed: ${r.url()} (${r.failure()?.errorText})`));
  page.on("response", (r) => {
    if (r.status() >= 400) problems.push(`HTTP ${r.status()}: ${r.url()}`);
  });
  await page.setRequestInterception(true);
  page.on("request", (r) => {
    const url = r.url();
    if (url.startsWith(origin) || url.startsWith("data:") || url.startsWith("blob:")) {
      r.continue();
    } else {
      problems.push(`outside request: ${url}`);
      r.abort();
    }
  });
  const query = `${kind}=${encodeURIComponent(`/data/${path.basename(assetPath)}`)}`;
  await page.goto(`${origin}/index.html?${query}`, { waitUntil: "load", timeout: TIMEOUT_MS });
  const deadline = Date.now() + TIMEOUT_MS;
  while (!(result = await page.evaluate(() => window.viewerResult ?? null))) {
    // A failed load may leave the page waiting for ever: the first problem ends the wait.
    if (problems.length) throw new Error("stopped at the first problem");
    if (Date.now() > deadline) throw new Error(`nothing loaded in ${TIMEOUT_MS} ms`);
    await new Promise((ok) => setTimeout(ok, 250));
  }
  fs.mkdirSync(path.dirname(path.resolve(screenshot)), { recursive: true });
  await page.screenshot({ path: screenshot });
} catch (e) {
  problems.push(`viewer: ${e.message}`);
} finally {
  await browser.close();
  server.close();
}
if (result?.error) {
  problems.push(`viewer: ${result.error}`);
} else if (result) {
  if (result.coverage < MIN_COVERAGE || result.std < MIN_STD) {
    problems.push(`blank canvas: coverage ${result.coverage.toFixed(4)} (min ${MIN_COVERAGE}), luminance std ${result.std.toFixed(2)} (min ${MIN_STD})`);
  }
}
console.log(JSON.stringify({ asset: assetPath, kind, screenshot, ...result, problems }));
for (const p of problems) console.error(p);
process.exit(problems.length ? 1 : 0);
