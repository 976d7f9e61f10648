// The map of the page: the database positions, the answer's candidates, estimate and true
// position, in local UTM metres (Leaflet's L.CRS.Simple) or on `[ui] tile_url` tiles.
// Uses `state`, `el`, `fmt` and `select` of app.js (loaded after it; called once all are).
'use strict';

function setUpMap(positions, ui) {
  const zone = vglocGeo.parseZone(positions.utm_zone);
  const tiles = Boolean(ui.tile_url) && zone !== null;
  let map;
  if (tiles) {
    map = L.map('map', { preferCanvas: true });
    L.tileLayer(ui.tile_url, { maxZoom: 19, attribution: ui.tile_attribution || '' }).addTo(map);
    state.toLatLng = (e, n) => L.latLng(vglocGeo.utmToLatLon(e, n, zone));
    state.maxFitZoom = 18;
  } else {
    // Local metric coordinates: one map unit is one metre, around the database's centre.
    const mean = (a) => (a.length ? a.reduce((s, x) => s + x, 0) / a.length : 0);
    const [e0, n0] = [Math.round(mean(positions.east)), Math.round(mean(positions.north))];
    map = L.map('map', { crs: L.CRS.Simple, minZoom: -14, maxZoom: 8, zoomSnap: 0.25 });
    state.toLatLng = (e, n) => L.latLng(n - n0, e - e0);
    map.attributionControl.addAttribution(
      ui.tile_url ? 'UTM metres (tile_url set, but the database has no UTM zone with a band)' : 'UTM metres (no tile_url)');
    addReadout(map, e0, n0);
  }
  L.control.scale({ imperial: false }).addTo(map);
  state.map = map;
  const pts = positions.east.map((e, i) => state.toLatLng(e, positions.north[i]));
  if (pts.length > 0) map.fitBounds(L.latLngBounds(pts), { padding: [30, 30], maxZoom: state.maxFitZoom - 1 });
  else map.setView([0, 0], 0);
  const dots = new PointsRenderer({ padding: 0.3 });
  dots.setPoints(pts);
  map.addLayer(dots); // after the view is set: a renderer needs one
  state.dots = dots;
  document.body.dataset.dbPoints = String(pts.length);
  state.answerLayer = L.layerGroup().addTo(map);
}

// The database positions, up to hundreds of thousands of dots, written straight into the
// pixels of one canvas: vector arcs (or Leaflet's circle markers, an object each) take
// seconds per zoom step at 200 000 points, because the browser rasterizes every arc. It
// extends Leaflet 1.9.4's L.Canvas renderer, which moves, resizes and animates the canvas
// and calls `_draw` after each move; that hook is private, which is safe only because
// Leaflet is vendored and pinned. The canvas holds nothing else (putImageData replaces it).
const PointsRenderer = L.Canvas.extend({
  setPoints(latlngs) {
    this._latlngs = latlngs;
    this._projected = null;
    if (this._map) this._redraw();
  },

  _draw() {
    const map = this._map;
    if (!map || !this._latlngs || this._latlngs.length === 0) return;
    if (!this._projected || this._projectedFor !== map) {
      // Pixels at zoom 0 once; every zoom is a scale of them (both CRSs are linear there).
      this._projected = new Float64Array(2 * this._latlngs.length);
      this._latlngs.forEach((ll, i) => {
        const p = map.project(ll, 0);
        this._projected[2 * i] = p.x;
        this._projected[2 * i + 1] = p.y;
      });
      this._projectedFor = map;
    }
    const canvas = this._container;
    const [w, h] = [canvas.width, canvas.height];
    const b = this._bounds;
    const m = w / Math.max(1, b.getSize().x); // device pixels per CSS pixel
    const scale = map.getZoomScale(map.getZoom(), 0) * m;
    const ox = (map.getPixelOrigin().x + b.min.x) * m;
    const oy = (map.getPixelOrigin().y + b.min.y) * m;
    const img = this._ctx.createImageData(w, h);
    const px = new Uint32Array(img.data.buffer);
    const colour = ((0xc0 << 24) | (0xa6 << 16) | (0x94 << 8) | 0x8a) >>> 0; // #8a94a6, RGBA little-endian
    const r = Math.max(1, Math.round(2.5 * m));
    const disc = [];
    for (let dy = -r; dy <= r; dy++) {
      for (let dx = -r; dx <= r; dx++) if (dx * dx + dy * dy <= r * r + r) disc.push(dy * w + dx, dx, dy);
    }
    const xy = this._projected;
    for (let i = 0; i < xy.length; i += 2) {
      const cx = Math.round(xy[i] * scale - ox);
      const cy = Math.round(xy[i + 1] * scale - oy);
      if (cx < -r || cy < -r || cx >= w + r || cy >= h + r) continue;
      const at = cy * w + cx;
      const inside = cx >= r && cy >= r && cx < w - r && cy < h - r;
      for (let j = 0; j < disc.length; j += 3) {
        if (inside) px[at + disc[j]] = colour;
        else {
          const x = cx + disc[j + 1];
          const y = cy + disc[j + 2];
          if (x >= 0 && y >= 0 && x < w && y < h) px[y * w + x] = colour;
        }
      }
    }
    this._ctx.putImageData(img, 0, 0);
  },
});

// The cursor's UTM position, for the metric map.
function addReadout(map, e0, n0) {
  const Readout = L.Control.extend({
    onAdd() {
      this.div = el('div', 'readout', 'E — N —');
      return this.div;
    },
  });
  const r = new Readout({ position: 'bottomright' }).addTo(map);
  map.on('mousemove', (ev) => {
    r.div.textContent = `E ${fmt(ev.latlng.lng + e0)} N ${fmt(ev.latlng.lat + n0)}`;
  });
}

function clearAnswerLayer() {
  if (state.answerLayer) state.answerLayer.clearLayers();
  state.markers.clear();
}

function drawAnswer(answer, truth) {
  clearAnswerLayer();
  const layer = state.answerLayer;
  const P = state.toLatLng;
  const bounds = [];
  // Draw worst first so that rank 1 ends on top.
  for (const c of [...answer.candidates].reverse()) {
    if (c.frames && c.frames.length > 1) {
      L.polyline(c.frames.map((f) => P(f.utm_east, f.utm_north)), {
        color: '#2563eb', weight: 2, opacity: 0.5, interactive: false, className: 'seq-frames',
      }).addTo(layer);
    }
    const p = P(c.utm_east, c.utm_north);
    bounds.push(p);
    const icon = L.divIcon({ className: 'rank-icon', html: '', iconSize: [22, 22] });
    const m = L.marker(p, { icon, title: `rank ${c.rank}`, zIndexOffset: -c.rank }).addTo(layer);
    m.getElement().textContent = String(c.rank);
    m.getElement().dataset.rank = c.rank;
    m.on('click', () => select(c.rank, true));
    state.markers.set(c.rank, m);
  }
  if (answer.estimate) {
    const p = P(answer.estimate.utm_east, answer.estimate.utm_north);
    L.marker(p, {
      icon: L.divIcon({ className: 'est-icon', iconSize: [34, 34] }), interactive: false, zIndexOffset: -2000,
    }).addTo(layer);
    if (truth) {
      const t = P(truth.east, truth.north);
      bounds.push(t);
      const err = Math.hypot(answer.estimate.utm_east - truth.east, answer.estimate.utm_north - truth.north);
      L.polyline([p, t], { color: '#16a34a', weight: 2, dashArray: '5 5' })
        .bindTooltip(`error ${fmt(err)} m`, { permanent: true, direction: 'top', offset: [0, -12] })
        .addTo(layer);
      L.marker(t, { icon: L.divIcon({ className: 'truth-icon', html: '<span></span>', iconSize: [14, 14] }), title: 'true position' })
        .addTo(layer);
    }
  }
  if (bounds.length > 0) state.map.fitBounds(L.latLngBounds(bounds), { padding: [60, 60], maxZoom: state.maxFitZoom });
}
