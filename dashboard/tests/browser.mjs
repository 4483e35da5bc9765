// Shared by the dashboard's browser scripts: Debian's Chromium, headless, and the dashboard opened
// until it has shown `minFrames` telemetry frames.
import { chromium } from "playwright-core";

export function launchChromium() {
  return chromium.launch({
    executablePath: process.env.BRACE_CHROMIUM || "/usr/bin/chromium",
    headless: true,
    args: ["--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage"],
  });
}

export async function openDashboard(browser, url, minFrames, onPageError = null) {
  const page = await browser.newPage({ viewport: { width: 1400, height: 1000 } });
  if (onPageError) page.on("pageerror", onPageError);
  await page.goto(url, { waitUntil: "load" });
  await page.waitForFunction((n) => window.brace && window.brace.frames > n, minFrames, { timeout: 20000 });
  return page;
}
