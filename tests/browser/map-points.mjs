// How the page's map copes with many database positions, side by side with Leaflet's own
// circle markers on its canvas renderer (what one would otherwise write): /v1/positions is
// answered by the browser with N points spread over 4 × 3 km, and chromium times the page
// becoming ready and four zoom steps (until two animation frames later) with each drawing.
//   node map-points.mjs URL N1 N2 ...     (against any running `vgloc serve`)
import { chromium } from 'playwright-core';

const [base, ...counts] = process.argv.slice(2);
const browser = await chromium.launch({
  executablePath: process.env.CHROMIUM || '/usr/bin/chromium',
  headless: true,
  args: ['--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run',
    '--disable-background-networking', '--disable-component-update', '--disable-sync', '--no-proxy-server'],
});

// Zoom in twice and out twice without animation; ms until the frame after each step.
const zoomSteps = () => async () => {
  const frame = () => new Promise((r) => requestAnimationFrame(() => requestAnimationFrame(r)));
  const times = [];
  for (const dz of [1, 1, -1, -1]) {
    const t = performance.now();
    state.map.setZoom(state.map.getZoom() + dz, { animate: false });
    await frame();
    times.push(performance.now() - t);
  }
  return times;
};
const show = (t) => t.map((x) => x.toFixed(0)).join(', ');

try {
  for (const n of counts.map(Number)) {
    const page = await browser.newPage({ viewport: { width: 1360, height: 820 } });
    let seed = 1;
    const rnd = () => ((seed = (seed * 1103515245 + 12345) % 2147483648) / 2147483648);
    const east = Array.from({ length: n }, () => 290000 + 4000 * rnd());
    const north = Array.from({ length: n }, () => 4640000 + 3000 * rnd());
    await page.route('**/v1/positions', (r) => r.fulfill({
      contentType: 'application/json',
      body: JSON.stringify({ total: n, stride: 1, utm_zone: '33T', east, north }),
    }));
    const t0 = Date.now();
    await page.goto(base);
    await page.waitForSelector('body[data-ready="true"]', { timeout: 120000 });
    const ready = Date.now() - t0;
    const ours = await page.evaluate(zoomSteps());
    // The same points as Leaflet circle markers on one L.canvas, instead of the page's layer.
    const markers = await page.evaluate(async ({ e, no }) => {
      const t = performance.now();
      state.map.removeLayer(state.dots);
      const renderer = L.canvas({ padding: 0.3 });
      const group = L.layerGroup();
      e.forEach((x, i) => L.circleMarker(state.toLatLng(x, no[i]), {
        renderer, radius: 2.5, stroke: false, fillColor: '#8a94a6', fillOpacity: 0.75, interactive: false,
      }).addTo(group));
      group.addTo(state.map);
      await new Promise((r) => requestAnimationFrame(() => requestAnimationFrame(r)));
      return performance.now() - t;
    }, { e: east, no: north });
    const theirs = await page.evaluate(zoomSteps());
    console.log(`${n} points: page ready ${ready} ms; zoom steps ${show(ours)} ms | ` +
      `L.circleMarker: drawn in ${markers.toFixed(0)} ms; zoom steps ${show(theirs)} ms`);
    await page.close();
  }
} finally {
  await browser.close();
}
