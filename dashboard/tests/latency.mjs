// Telemetry latency as the dashboard sees it: simulator publish time of a frame's tick -> the page's
// WebSocket handler, in headless Chromium. Waits 2 s for the page to settle, then measures for
// SECONDS and prints one JSON line. Used by `brace bench gateway --browser`.
//
//   node dashboard/tests/latency.mjs URL SECONDS
import { launchChromium, openDashboard } from "./browser.mjs";

const [url, seconds = "8"] = process.argv.slice(2);
const browser = await launchChromium();
try {
  const page = await openDashboard(browser, url, 10);
  await page.waitForTimeout(2000);
  await page.evaluate(() => { window.brace.latencyMs.length = 0; });
  await page.waitForTimeout(parseFloat(seconds) * 1000);
  const r = await page.evaluate(() => {
    const lat = [...window.brace.latencyMs].sort((a, b) => a - b);
    const q = (p) => lat[Math.min(lat.length - 1, Math.round(p * (lat.length - 1)))];
    return { samples: lat.length, p50: q(0.5), p99: q(0.99), max: lat[lat.length - 1] };
  });
  console.log(JSON.stringify({ ...r, seconds: parseFloat(seconds) }));
} finally {
  await browser.close();
}
