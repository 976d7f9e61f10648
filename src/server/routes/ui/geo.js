// Positions for the page: @east@north@zone@band@lat@lon@ file names, and UTM to WGS84
// latitude/longitude for map tiles (the inverse Krüger series of src/synth/utm.rs, on the
// WGS84 ellipsoid; well under a metre inside a zone).
'use strict';

const vglocGeo = (() => {
  const A_AXIS = 6378137.0;
  const FLATTENING = 1 / 298.257223563;
  const K0 = 0.9996;
  const FALSE_EASTING = 500000.0;
  const FALSE_NORTHING_SOUTH = 10000000.0;

  // The position a file name carries, or null: fields 1 and 2 (east, north) must be
  // finite numbers; zone, band, lat and lon are optional.
  function parseName(name) {
    const base = String(name).split(/[\\/]/).pop();
    const f = base.split('@');
    if (f.length < 4 || f[0] !== '') return null;
    const num = (s) => (s === undefined || s.trim() === '' ? NaN : Number(s));
    const east = num(f[1]);
    const north = num(f[2]);
    if (!Number.isFinite(east) || !Number.isFinite(north)) return null;
    const lat = num(f[5]);
    const lon = num(f[6]);
    return {
      east,
      north,
      zone: f[3] ? f[3] + (f[4] || '') : null,
      lat: Number.isFinite(lat) ? lat : null,
      lon: Number.isFinite(lon) ? lon : null,
    };
  }

  // "33T" -> {number: 33, north: true}; null when the zone or its band is missing.
  function parseZone(zone) {
    const m = /^(\d{1,2})([C-HJ-NP-Xc-hj-np-x])$/.exec(String(zone || '').trim());
    if (!m || Number(m[1]) < 1 || Number(m[1]) > 60) return null;
    return { number: Number(m[1]), north: m[2].toUpperCase() >= 'N' };
  }

  // [lat, lon] in degrees of a UTM position in `zone` (from parseZone).
  function utmToLatLon(east, north, zone) {
    const n = FLATTENING / (2 - FLATTENING);
    const a = (A_AXIS / (1 + n)) * (1 + (n * n) / 4 + n ** 4 / 64);
    const [n2, n3] = [n * n, n * n * n];
    const beta = [n / 2 - (2 * n2) / 3 + (37 * n3) / 96, n2 / 48 + n3 / 15, (17 * n3) / 480];
    const delta = [2 * n - (2 * n2) / 3 - 2 * n3, (7 * n2) / 3 - (8 * n3) / 5, (56 * n3) / 15];
    const xi = (north - (zone.north ? 0 : FALSE_NORTHING_SOUTH)) / (K0 * a);
    const eta = (east - FALSE_EASTING) / (K0 * a);
    let [xiP, etaP] = [xi, eta];
    beta.forEach((b, j) => {
      const k = 2 * (j + 1);
      xiP -= b * Math.sin(k * xi) * Math.cosh(k * eta);
      etaP -= b * Math.cos(k * xi) * Math.sinh(k * eta);
    });
    const chi = Math.asin(Math.sin(xiP) / Math.cosh(etaP));
    let phi = chi;
    delta.forEach((d, j) => {
      phi += d * Math.sin(2 * (j + 1) * chi);
    });
    const lon0 = zone.number * 6 - 183;
    const deg = 180 / Math.PI;
    return [phi * deg, lon0 + Math.atan2(Math.sinh(etaP), Math.cos(xiP)) * deg];
  }

  return { parseName, parseZone, utmToLatLon };
})();

if (typeof module !== 'undefined') module.exports = vglocGeo;
