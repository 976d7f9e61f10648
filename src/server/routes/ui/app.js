// The page of `vgloc serve`: picks the route from /v1/info (a sequence database takes
// frames on /localize-seq, any other one photo on /localize), shows the answer as a list
// and on a Leaflet map. Text from the API or from file names is only ever set as text.
'use strict';

const $ = (sel) => document.querySelector(sel);
const RECALL_RADIUS_M = 25; // the thesis's "correct within 25 m"

const state = {
  info: null, // GET /v1/info
  ui: null, // GET /v1/ui
  picked: [], // File objects as picked or dropped
  files: [], // the ones sent, in the order they are sent
  map: null,
  toLatLng: null, // (east, north) -> L.LatLng
  maxFitZoom: 4, // closest zoom a fitBounds may choose
  dots: null, // the database positions (PointsRenderer)
  answerLayer: null,
  markers: new Map(), // rank -> L.Marker
  selected: null,
};

// An element with `cls` and text content.
function el(tag, cls, text) {
  const e = document.createElement(tag);
  if (cls) e.className = cls;
  if (text !== undefined) e.textContent = text;
  return e;
}

const fmt = (x, d = 1) => Number(x).toFixed(d);
const baseName = (p) => String(p).split(/[\\/]/).pop();

// The API's error, as the API words it: "STATUS code: message".
class ApiError extends Error {}

async function fetchJson(url, options) {
  let r;
  try {
    r = await fetch(url, options);
  } catch (e) {
    throw new ApiError(`the server did not answer (${e.message})`);
  }
  const text = await r.text();
  let body = null;
  try {
    body = JSON.parse(text);
  } catch (_) {
    /* not JSON: reported below */
  }
  if (!r.ok) {
    const e = body && body.error;
    throw new ApiError(e ? `${r.status} ${e.code}: ${e.message}` : `${r.status} ${text.slice(0, 300)}`);
  }
  if (body === null) throw new ApiError(`${url}: the answer is not JSON`);
  return body;
}

function showError(message) {
  const box = $('#error');
  box.textContent = message;
  box.hidden = !message;
}

// ------------------------------------------------------------------ start-up

async function start() {
  for (;;) {
    try {
      state.info = await fetchJson('/v1/info');
      break;
    } catch (e) {
      // 503 while the model and database load: say so and try again.
      $('#db-info').textContent = e.message;
      await new Promise((res) => setTimeout(res, 1000));
    }
  }
  const [ui, positions] = await Promise.all([fetchJson('/v1/ui'), fetchJson('/v1/positions')]);
  state.ui = ui;
  describeDatabase(state.info, positions);
  setUpForm(state.info, ui);
  setUpMap(positions, ui);
  document.body.dataset.ready = 'true';
}

function describeDatabase(info, positions) {
  const parts = [
    `${info.model} · ${info.aggregator}${info.pca_dim ? ` · PCA ${info.pca_dim}` : ''}`,
    `${info.index_type} · ${info.database_images} ${info.sequence ? 'sequences' : 'images'}`,
  ];
  if (info.sequence) {
    const s = info.sequence;
    parts.push(`sequence database (${s.aggregator}, ${s.frames_per_sequence} frames per sequence)`);
  }
  if (positions.utm_zone) parts.push(`UTM ${positions.utm_zone}`);
  $('#db-info').textContent = parts.join('  ·  ');
}

function setUpForm(info, ui) {
  const seq = Boolean(info.sequence);
  // No `max` on the inputs: a value out of range gets the API's own message.
  const k = $('#k');
  k.value = info.limits.default_k;
  k.title = `1 to ${info.limits.max_k} (limits.max_k)`;
  const methods = $('#test-method');
  for (const m of seq ? ['hard_resize'] : ui.test_methods) methods.append(el('option', '', m));
  methods.disabled = seq;
  const idx = info.index_type;
  if (/IVF|IMI/.test(idx)) {
    $('#nprobe-label').hidden = false;
    Object.assign($('#nprobe'), { value: info.search.nprobe, title: `1 to ${info.search.max_nprobe}` });
  }
  if (/HNSW/.test(idx)) {
    $('#ef-label').hidden = false;
    Object.assign($('#ef-search'), { value: info.search.ef_search, title: `1 to ${info.search.max_ef_search}` });
  }
  const input = $('#files');
  if (seq) {
    input.multiple = true;
    $('#drop-text').textContent = `Drop frames here (${info.sequence.query_frames}), or click to pick them`;
    $('#order-label').hidden = false;
    $('#frame-order').addEventListener('change', () => chooseFiles(state.picked));
    $('#route-note').textContent =
      `Frames go to POST /localize-seq in the order shown (at most ${info.limits.max_seq_frames}).`;
  } else {
    $('#route-note').textContent = 'The photo goes to POST /localize.';
  }
  input.addEventListener('change', () => chooseFiles(input.files));
  const drop = $('#drop');
  drop.addEventListener('dragover', (e) => {
    e.preventDefault();
    drop.classList.add('over');
  });
  drop.addEventListener('dragleave', () => drop.classList.remove('over'));
  drop.addEventListener('drop', (e) => {
    e.preventDefault();
    drop.classList.remove('over');
    chooseFiles(e.dataTransfer.files);
  });
  $('#query-form').addEventListener('submit', (e) => {
    e.preventDefault();
    localize();
  });
}

function chooseFiles(list) {
  state.picked = Array.from(list || []);
  let files = [...state.picked];
  const seq = Boolean(state.info.sequence);
  if (seq && $('#frame-order').value === 'name') {
    files.sort((a, b) => a.name.localeCompare(b.name, undefined, { numeric: true }));
  } else if (!seq && files.length > 1) {
    files = files.slice(0, 1);
  }
  state.files = files;
  const box = $('#previews');
  box.replaceChildren();
  files.forEach((f, i) => {
    const fig = el('figure');
    const img = el('img');
    img.src = URL.createObjectURL(f);
    img.alt = f.name;
    fig.append(img, el('figcaption', '', seq ? `${i + 1}. ${f.name}` : f.name));
    box.append(fig);
  });
  $('#go').disabled = files.length === 0;
}

// ------------------------------------------------------------------ the query

function queryString(seq) {
  const q = new URLSearchParams({ k: $('#k').value });
  if (!seq) q.set('test_method', $('#test-method').value);
  if (!$('#nprobe-label').hidden) q.set('nprobe', $('#nprobe').value);
  if (!$('#ef-label').hidden) q.set('ef_search', $('#ef-search').value);
  return q.toString();
}

// The position the query's file name carries (a sequence: its centre frame's), or null.
function truePosition(files) {
  if (files.length === 0) return null;
  return vglocGeo.parseName(files[Math.floor(files.length / 2)].name);
}

async function localize() {
  const seq = Boolean(state.info.sequence);
  const form = new FormData();
  for (const f of state.files) form.append(seq ? 'frame' : 'image', f, f.name);
  const url = `${seq ? '/localize-seq' : '/localize'}?${queryString(seq)}`;
  const button = $('#go');
  button.disabled = true;
  button.textContent = 'Localizing…';
  showError('');
  try {
    const answer = await fetchJson(url, { method: 'POST', body: form });
    showAnswer(answer, truePosition(state.files));
  } catch (e) {
    $('#answer').hidden = true;
    clearAnswerLayer();
    showError(e.message);
  } finally {
    button.disabled = state.files.length === 0;
    button.textContent = 'Localize';
  }
}

// ------------------------------------------------------------------ the answer

function showAnswer(answer, truth) {
  $('#answer').hidden = false;
  showEstimate(answer, truth);
  showTimings(answer.timings_ms);
  const list = $('#candidates');
  list.replaceChildren();
  for (const c of answer.candidates) list.append(candidateItem(c, truth));
  drawAnswer(answer, truth);
  if (answer.candidates.length > 0) select(1, false);
}

function showEstimate(answer, truth) {
  const box = $('#estimate');
  box.replaceChildren();
  const est = answer.estimate;
  if (!est) {
    box.textContent = 'No estimate: the database is empty.';
    return;
  }
  const method = answer.test_method ? ` (${answer.test_method})` : '';
  box.append(el('div', '', `Estimate${method}: E ${fmt(est.utm_east)} m, N ${fmt(est.utm_north)} m`));
  if (truth) {
    const err = Math.hypot(est.utm_east - truth.east, est.utm_north - truth.north);
    const ok = err <= RECALL_RADIUS_M;
    box.append(el('div', '', `True position (file name): E ${fmt(truth.east)} m, N ${fmt(truth.north)} m`));
    const line = el('div', `err ${ok ? 'within' : 'outside'}`,
      `Error ${fmt(err)} m — ${ok ? 'within' : 'beyond'} ${RECALL_RADIUS_M} m`);
    line.dataset.testid = 'error-m';
    box.append(line);
  }
}

function showTimings(t) {
  const stages = [
    ['decode', t.decode],
    ['extract', t.extract],
    ['match', t.match],
    ['other', Math.max(0, t.total - t.decode - t.extract - t.match)],
  ];
  const bar = $('#timing-bar');
  const legend = $('#timing-legend');
  bar.replaceChildren();
  legend.replaceChildren();
  const total = Math.max(t.total, 1e-9);
  for (const [name, ms] of stages) {
    const seg = el('span', `t-${name}`);
    seg.style.width = `${(100 * ms) / total}%`;
    seg.title = `${name} ${fmt(ms, 2)} ms`;
    bar.append(seg);
    const item = el('span', '', `${name === 'other' ? 'upload, wait' : name} ${fmt(ms, 1)} ms`);
    item.prepend(el('i', `t-${name}`));
    item.dataset.stage = name;
    legend.append(item);
  }
  legend.append(el('span', '', `total ${fmt(t.total, 1)} ms`));
}

function candidateItem(c, truth) {
  const li = el('li', 'cand');
  li.dataset.rank = c.rank;
  li.tabIndex = 0;
  li.append(el('span', 'rank', String(c.rank)));
  const path = c.path !== undefined ? c.path : c.centre_path;
  if (state.ui.serve_images) {
    const img = el('img');
    img.loading = 'lazy';
    img.alt = baseName(path);
    img.src = `/v1/images/${c.id}?max_side=192`;
    li.append(img);
  } else {
    li.append(el('span', 'noimg', 'images not served ([ui] serve_images)'));
  }
  const meta = el('div', 'meta');
  meta.append(el('div', 'name', baseName(path)));
  meta.append(el('div', '', `score ${fmt(c.score, 4)} · row ${c.id}`));
  meta.append(el('div', '', `E ${fmt(c.utm_east)} N ${fmt(c.utm_north)}${c.utm_zone ? ` (${c.utm_zone})` : ''}`));
  if (c.frames) meta.append(el('div', '', `${c.frames.length} frames`));
  if (truth) {
    const d = Math.hypot(c.utm_east - truth.east, c.utm_north - truth.north);
    meta.append(el('div', d <= RECALL_RADIUS_M ? 'within' : 'outside', `${fmt(d)} m from the true position`));
  }
  li.append(meta);
  li.addEventListener('click', () => select(c.rank, true));
  li.addEventListener('keydown', (e) => {
    if (e.key === 'Enter' || e.key === ' ') {
      e.preventDefault();
      select(c.rank, true);
    }
  });
  return li;
}

// Highlights candidate `rank` in the list and on the map.
function select(rank, pan) {
  state.selected = rank;
  for (const li of document.querySelectorAll('.cand')) {
    li.classList.toggle('selected', Number(li.dataset.rank) === rank);
  }
  for (const [r, m] of state.markers) {
    const icon = m.getElement();
    if (icon) icon.classList.toggle('selected', r === rank);
    m.setZIndexOffset(r === rank ? 1000 : -r);
  }
  const li = document.querySelector(`.cand[data-rank="${rank}"]`);
  if (pan && li) li.scrollIntoView({ block: 'nearest' });
  const m = state.markers.get(rank);
  if (pan && m && !state.map.getBounds().contains(m.getLatLng())) state.map.panTo(m.getLatLng());
}

start().catch((e) => showError(e.message));
