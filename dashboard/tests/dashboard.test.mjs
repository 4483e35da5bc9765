// Headless-browser test of the dashboard against a running stack (driven by tests/test_gateway.py):
// opens the page, waits for telemetry, presses Push (a lateral push on the standing robot), and checks that the lateral
// velocity spike arrives in the velocity chart's data. Saves a screenshot; prints one JSON line.
//
//   node dashboard/tests/dashboard.test.mjs URL OUT_DIR
import { launchChromium, openDashboard } from "./browser.mjs";
import { mkdirSync } from "node:fs";
import path from "node:path";

const [url, outDir] = process.argv.slice(2);
if (!url || !outDir) { console.error("usage: dashboard.test.mjs URL OUT_DIR"); process.exit(2); }
mkdirSync(outDir, { recursive: true });
const fail = (msg) => { throw new Error(msg); };

const browser = await launchChromium();
try {
  const errors = [];
  const page = await openDashboard(browser, url, 25, (e) => errors.push(String(e)));
  // A 30 N push from the right (toward +y), at the CoM, for 0.2 s: about 0.3 m/s of lateral velocity.
  await page.evaluate(() => {
    for (const [id, v] of [["push-dir", 90], ["push-force", 30]]) {
      const el = document.getElementById(id); el.value = v; el.dispatchEvent(new Event("input"));
    }
  });
  await page.fill("#push-height", "0");
  await page.fill("#push-duration", "0.2");
  await page.click("#push");
  await page.waitForFunction(() => /push-\d+ from tick/.test(document.getElementById("push-result").textContent), null, { timeout: 5000 });
  const pushText = await page.textContent("#push-result");
  const startT = parseFloat(/t = ([\d.]+) s/.exec(pushText)[1]);
  await page.waitForFunction((t0) => window.brace.lastFrame && window.brace.lastFrame.t_s > t0 + 1.2, startT, { timeout: 10000 });
  const r = await page.evaluate((t0) => {
    const [t, , vy] = window.brace.charts.velocity.data;
    let before = 0, after = 0, nAfter = 0;
    for (let i = 0; i < t.length; i++) {
      if (t[i] < t0 && t[i] > t0 - 1.0) before = Math.max(before, Math.abs(vy[i]));
      if (t[i] >= t0 && t[i] < t0 + 1.2) { after = Math.max(after, vy[i]); nAfter++; }
    }
    const lat = [...window.brace.latencyMs].sort((a, b) => a - b);
    const q = (p) => lat[Math.min(lat.length - 1, Math.floor(p * lat.length))];
    return { before, after, nAfter, frames: window.brace.frames, latency_p50_ms: q(0.5), latency_p99_ms: q(0.99), latency_samples: lat.length };
  }, startT);
  const health = await page.evaluate(async () => (await fetch("/api/v1/health")).json());
  r.deadline_misses = health.deadline_misses;
  const shot = path.join(outDir, "dashboard.png");
  await page.screenshot({ path: shot, fullPage: true });
  console.log(JSON.stringify({ ...r, push: pushText, screenshot: shot, page_errors: errors }));
  if (errors.length) fail(`page errors: ${errors.join("; ")}`);
  if (r.nAfter < 20) fail(`too few chart points after the push: ${r.nAfter}`);
  if (!(r.after > r.before + 0.1)) fail(`no lateral velocity spike in the chart data: before ${r.before}, after ${r.after}`);
} finally {
  await browser.close();
}
