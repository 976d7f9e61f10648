// Drives the page of a running `vgloc serve` in Debian's chromium (playwright-core, no
// downloaded browser) and checks what a person would look at against the API's own
// answers for the same files: the candidate list, the map markers, the estimate and its
// error, the timings, highlighting, and an API error shown as the API words it.
//
//   node page.mjs single URL QUERY_IMAGE SCREENSHOT.png
//   node page.mjs sequence URL FRAME1 FRAME2 ... SCREENSHOT.png
//   node page.mjs tiles URL QUERY_IMAGE SCREENSHOT.png   (a server with [ui] tile_url set
//     to http://127.0.0.1:9/tiles/{z}/{x}/{y}.png: the browser answers those tiles itself)
//
// Fails on any console error, any failed request, and any request to another host.
import { chromium } from 'playwright-core';
import { mkdtempSync, readFileSync, rmSync, writeFileSync } from 'node:fs';
import { tmpdir } from 'node:os';
import { basename, join } from 'node:path';
import { createRequire } from 'node:module';

const geo = createRequire(import.meta.url)('../../src/server/routes/ui/geo.js');
const [mode, base, ...rest] = process.argv.slice(2);
const shot = rest.pop();
const files = rest;
if (!['single', 'sequence', 'tiles'].includes(mode) || !base || !shot || files.length === 0) {
  console.error('usage: node page.mjs single|sequence|tiles URL FILE... SCREENSHOT.png');
  process.exit(2);
}
const origin = new URL(base).origin;
const TILE_ORIGIN = 'http://127.0.0.1:9';
// A 1×1 grey PNG: every tile of the tiles run.
const TILE_PNG = Buffer.from(
  'iVBORw0KGgoAAAANSUhEUgAAAAEAAAABCAIAAACQd1PeAAAADElEQVR4nGO4++gFAAVHAqgYKPyQAAAAAElFTkSuQmCC', 'base64');

function check(cond, what) {
  if (!cond) throw new Error(`check failed: ${what}`);
  console.log(`ok   ${what}`);
}

// The API's answer to the same request the page sends, straight from node.
async function api(path, fileList, field) {
  const form = new FormData();
  for (const f of fileList) form.append(field, new Blob([readFileSync(f)]), basename(f));
  const r = await fetch(origin + path, { method: 'POST', body: form });
  return { status: r.status, body: await r.json() };
}

const profile = mkdtempSync(join(tmpdir(), 'vgloc-chromium-'));
const browser = await chromium.launch({
  executablePath: process.env.CHROMIUM || '/usr/bin/chromium',
  headless: true,
  args: [
    '--headless', '--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run',
    '--disable-background-networking', '--disable-component-update', '--disable-sync',
    '--no-proxy-server',
  ], // launch() gives the browser a fresh temporary profile of its own

});
const problems = [];
try {
  const page = await browser.newPage({ viewport: { width: 1360, height: 820 } });
  let expectHttpError = false; // while the page sends the bad query on purpose
  page.on('console', (m) => {
    if (m.type() !== 'error') return;
    if (expectHttpError && m.text().startsWith('Failed to load resource')) return;
    problems.push(`console: ${m.text()} (${m.location().url})`);
  });
  page.on('pageerror', (e) => problems.push(`page error: ${e.message}`));
  page.on('requestfailed', (r) => problems.push(`request failed: ${r.url()} ${r.failure()?.errorText}`));
  page.on('request', (r) => {
    const u = new URL(r.url());
    const tile = mode === 'tiles' && u.origin === TILE_ORIGIN;
    if (!['blob:', 'data:'].includes(u.protocol) && u.origin !== origin && !tile) problems.push(`left the server: ${r.url()}`);
  });
  let tilesServed = 0;
  await page.route(`${TILE_ORIGIN}/tiles/**`, (route) => {
    tilesServed += 1;
    return route.fulfill({ status: 200, contentType: 'image/png', body: TILE_PNG });
  });

  await page.goto(base);
  await page.waitForSelector('body[data-ready="true"]', { timeout: 30000 });
  const info = await (await fetch(`${origin}/v1/info`)).json();
  const ui = await (await fetch(`${origin}/v1/ui`)).json();
  const positions = await (await fetch(`${origin}/v1/positions`)).json();
  const seq = mode === 'sequence';
  check(Boolean(info.sequence) === seq, `the server holds a ${mode} database`);
  check(await page.textContent('#db-info').then((t) => t.includes(info.index_type)), 'the header names the index');
  const points = Number(await page.getAttribute('body', 'data-db-points'));
  check(points === positions.east.length && points > 0, `all ${points} database positions are on the map`);
  check(await page.$$eval('.leaflet-overlay-pane canvas', (c) => c.length) >= 1, 'the database layer is one canvas');
  check(await page.isVisible('.leaflet-control-scale'), 'the map has a scale bar');
  if (mode === 'tiles') {
    check(ui.tile_url && ui.tile_url.startsWith(TILE_ORIGIN), `the server names tiles (${ui.tile_url})`);
    await page.waitForFunction(() => document.querySelectorAll('img.leaflet-tile-loaded').length > 0);
    check(tilesServed > 0, `the map drew on the configured tiles (${tilesServed} tiles)`);
  } else {
    check(await page.$$eval('img.leaflet-tile', (t) => t.length) === 0, 'no tiles without tile_url');
  }

  // An API error, shown as the API words it: a text file sent as an image.
  const bogus = join(profile, seq ? 'not-a-frame.jpg' : 'not-a-photo.jpg');
  writeFileSync(bogus, 'this is not an image');
  const bogusFiles = Array(files.length).fill(bogus);
  const bad = await api(seq ? '/localize-seq' : '/localize', bogusFiles, seq ? 'frame' : 'image');
  await page.setInputFiles('#files', bogusFiles);
  expectHttpError = true;
  await page.click('#go');
  await page.waitForSelector('#error:not([hidden])');
  expectHttpError = false;
  const shown = await page.textContent('#error');
  check(bad.status >= 400 && shown === `${bad.status} ${bad.body.error.code}: ${bad.body.error.message}`,
    `the error reads as the API's: "${shown}"`);

  // A knob out of range: the API's words again (the page does not second-guess it).
  const tooMany = info.limits.max_k + 1;
  await page.fill('#k', String(tooMany));
  // (Refused before the body is read, so node asks without one: the server closes early.)
  const badKReply = await fetch(`${origin}${seq ? '/localize-seq' : '/localize'}?k=${tooMany}`, { method: 'POST' });
  const badK = { status: badKReply.status, body: await badKReply.json() };
  expectHttpError = true;
  await page.click('#go');
  await page.waitForFunction((m) => document.querySelector('#error').textContent.includes(m), badK.body.error.message);
  expectHttpError = false;
  check(await page.textContent('#error') === `400 ${badK.body.error.code}: ${badK.body.error.message}`,
    `k=${tooMany} shows the API's "${badK.body.error.message}"`);

  // The real query: picked (single) or dropped onto the page (sequence).
  const k = 5;
  await page.fill('#k', String(k));
  if (seq) {
    const drop = await page.evaluateHandle((list) => {
      const dt = new DataTransfer();
      for (const [name, b64] of list) {
        const bytes = Uint8Array.from(atob(b64), (c) => c.charCodeAt(0));
        dt.items.add(new File([bytes], name, { type: 'image/jpeg' }));
      }
      return dt;
    }, [...files].reverse().map((f) => [basename(f), readFileSync(f).toString('base64')]));
    await page.dispatchEvent('#drop', 'drop', { dataTransfer: drop });
    const order = await page.$$eval('#previews figcaption', (c) => c.map((x) => x.textContent));
    check(order.every((t, i) => t === `${i + 1}. ${basename(files[i])}`), 'dropped frames are sent in file-name order');
    await page.selectOption('#frame-order', 'given');
    const given = await page.$$eval('#previews figcaption', (c) => c.map((x) => x.textContent));
    check(given[0] === `1. ${basename(files[files.length - 1])}`, 'or in the order they were dropped');
    await page.selectOption('#frame-order', 'name');
  } else {
    await page.setInputFiles('#files', files);
  }
  check(await page.$$eval('#previews img', (i) => i.length) === files.length, `${files.length} query preview(s)`);
  const params = seq ? `k=${k}` : `k=${k}&test_method=hard_resize`;
  const want = await api(`${seq ? '/localize-seq' : '/localize'}?${params}`, files, seq ? 'frame' : 'image');
  check(want.status === 200, `the API answers the query (${want.status})`);
  await page.click('#go');
  await page.waitForSelector('#answer:not([hidden]) .cand');
  check(await page.isHidden('#error'), 'no error after a good query');
  const items = await page.$$eval('.cand', (li) => li.map((l) => ({
    rank: Number(l.dataset.rank), name: l.querySelector('.name').textContent, text: l.textContent,
  })));
  const cands = want.body.candidates;
  check(items.length === cands.length && cands.length === k, `${k} candidates listed`);
  items.forEach((it, i) => {
    const c = cands[i];
    check(it.rank === c.rank && it.name === basename(c.path ?? c.centre_path) && it.text.includes(c.score.toFixed(4)),
      `rank ${c.rank}: ${it.name}, score ${c.score.toFixed(4)} as the API answers`);
  });
  const markers = await page.$$eval('.rank-icon', (m) => m.map((x) => Number(x.textContent)).sort((a, b) => a - b));
  check(JSON.stringify(markers) === JSON.stringify(cands.map((c) => c.rank)), `map markers numbered 1..${k}`);
  check(await page.$$eval('.est-icon', (m) => m.length) === 1, 'one estimate marker');
  if (seq) check(await page.$$eval('path.seq-frames', (p) => p.length) === k, `the frames of the ${k} sequences are drawn`);

  // The estimate and its error against the query's own @E@N@ name.
  const truth = geo.parseName(basename(files[Math.floor(files.length / 2)]));
  check(truth !== null, 'the query name carries a position');
  const est = want.body.estimate;
  const err = Math.hypot(est.utm_east - truth.east, est.utm_north - truth.north).toFixed(1);
  const errText = await page.textContent('[data-testid="error-m"]');
  check(errText.startsWith(`Error ${err} m`), `the error in metres is shown: "${errText}"`);
  check(await page.$$eval('.truth-icon', (m) => m.length) === 1, 'the true position is on the map');
  // The page's UTM -> WGS84 (for tiles) agrees with the lat/lon the names carry, which
  // Rust's synth wrote (src/synth/utm.rs).
  for (const name of [...files, ...cands.map((c) => c.path ?? c.centre_path)]) {
    const tag = geo.parseName(basename(name));
    const zone = geo.parseZone(tag && tag.zone);
    if (!tag || tag.lat === null || !zone) continue;
    const [lat, lon] = geo.utmToLatLon(tag.east, tag.north, zone);
    check(Math.abs(lat - tag.lat) < 2e-6 && Math.abs(lon - tag.lon) < 2e-6,
      `geo.js puts ${basename(name).slice(0, 24)}… at ${lat.toFixed(7)}, ${lon.toFixed(7)} as its name says`);
  }

  // Timings: the three stages with the API's milliseconds (to its rounding), in a bar.
  const legend = await page.$$eval('#timing-legend [data-stage]', (s) => s.map((x) => [x.dataset.stage, x.textContent]));
  const t = want.body.timings_ms;
  for (const stage of ['decode', 'extract', 'match']) {
    const item = legend.find(([s]) => s === stage);
    check(item && /\d+\.\d ms$/.test(item[1]), `timing ${stage} shown ("${item && item[1]}"; the API's own run: ${t[stage].toFixed(1)} ms)`);
  }
  const widths = await page.$$eval('#timing-bar span', (s) => s.map((x) => parseFloat(x.style.width)));
  check(widths.length === 4 && Math.abs(widths.reduce((a, b) => a + b, 0) - 100) < 0.5, 'the timing bar adds up to the total');

  // Thumbnails when served, placeholders when not.
  if (ui.serve_images) {
    await page.waitForFunction(() => [...document.querySelectorAll('.cand img')].every((i) => i.complete && i.naturalWidth > 0));
    check(await page.$$eval('.cand img', (i) => i.length) === k, `${k} thumbnails loaded`);
  } else {
    check(await page.$$eval('.cand .noimg', (i) => i.length) === k, 'placeholders without [ui] serve_images');
  }

  // A click highlights in both the list and the map.
  await page.click('.cand[data-rank="3"]');
  check(await page.getAttribute('.cand.selected', 'data-rank') === '3', 'list click selects rank 3 in the list');
  check(await page.textContent('.rank-icon.selected') === '3', 'list click selects rank 3 on the map');
  // Close candidates overlap at the answer's zoom (corridor rows are 10 m apart): zoom in on
  // rank 2 as a person would, click it, and come back.
  const view = await page.evaluate(() => {
    const v = { center: state.map.getCenter(), zoom: state.map.getZoom() };
    state.map.setView(state.markers.get(2).getLatLng(), state.maxFitZoom + 2, { animate: false });
    return v;
  });
  await page.click('.rank-icon[data-rank="2"]');
  check(await page.getAttribute('.cand.selected', 'data-rank') === '2', 'map click selects rank 2 in the list');
  check(await page.textContent('.rank-icon.selected') === '2', 'map click selects rank 2 on the map');
  await page.evaluate((v) => state.map.setView(v.center, v.zoom, { animate: false }), view);
  await page.click('.cand[data-rank="1"]');
  await page.evaluate(() => document.querySelector('#query-panel').scrollTo(0, 0));
  await page.waitForTimeout(400); // let the pan settle before the picture
  await page.screenshot({ path: shot });
  console.log(`screenshot ${shot}`);
} catch (e) {
  // What the page looked like when it went wrong, next to where the picture would go.
  const failed = shot.replace(/\.png$/, '') + '-failed.png';
  const pages = browser.contexts().flatMap((c) => c.pages());
  if (pages.length > 0) await pages[0].screenshot({ path: failed }).catch(() => {});
  console.error(`screenshot of the failure: ${failed}`);
  throw e;
} finally {
  await browser.close();
  rmSync(profile, { recursive: true, force: true });
}
if (problems.length > 0) {
  console.error(problems.join('\n'));
  process.exit(1);
}
console.log(`browser check (${mode}) passed`);
