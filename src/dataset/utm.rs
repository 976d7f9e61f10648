//! UTM ↔ latitude/longitude on the WGS84 ellipsoid (Krüger n-series, as in the
//! standard UTM formulas; accurate to well under a millimetre inside a zone).

use serde::{Deserialize, Serialize};

/// WGS84 semi-major axis in metres.
const A_AXIS: f64 = 6_378_137.0;
/// WGS84 flattening.
const FLATTENING: f64 = 1.0 / 298.257_223_563;
/// UTM scale factor on the central meridian.
const K0: f64 = 0.9996;
/// False easting of every zone.
const FALSE_EASTING: f64 = 500_000.0;
/// False northing of southern-hemisphere bands.
const FALSE_NORTHING_SOUTH: f64 = 10_000_000.0;

/// A position in UTM coordinates (WGS84): metres east/north inside a zone.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Utm {
    /// Easting in metres (500 000 on the central meridian).
    pub easting: f64,
    /// Northing in metres (from the equator; +10 000 km in the south).
    pub northing: f64,
    /// Zone number, 1..=60.
    pub zone: u8,
    /// Latitude band letter (`C`..=`X`, no `I`/`O`); `N` and above are north.
    pub letter: char,
}

/// Third flattening and the rectifying radius `A` shared by both directions.
fn series_base() -> (f64, f64) {
    let n = FLATTENING / (2.0 - FLATTENING);
    let a = A_AXIS / (1.0 + n) * (1.0 + n * n / 4.0 + n.powi(4) / 64.0);
    (n, a)
}

impl Utm {
    /// Planar distance in metres to another position (both assumed in the same zone).
    pub fn distance(&self, other: &Utm) -> f64 {
        (self.easting - other.easting).hypot(self.northing - other.northing)
    }

    /// Latitude and longitude in degrees (WGS84), by the inverse Krüger series.
    pub fn to_lat_lon(&self) -> (f64, f64) {
        let (n, a) = series_base();
        let (n2, n3) = (n * n, n * n * n);
        let beta = [
            n / 2.0 - 2.0 * n2 / 3.0 + 37.0 * n3 / 96.0,
            n2 / 48.0 + n3 / 15.0,
            17.0 * n3 / 480.0,
        ];
        let delta = [
            2.0 * n - 2.0 * n2 / 3.0 - 2.0 * n3,
            7.0 * n2 / 3.0 - 8.0 * n3 / 5.0,
            56.0 * n3 / 15.0,
        ];
        let north0 = if self.letter.to_ascii_uppercase() >= 'N' {
            0.0
        } else {
            FALSE_NORTHING_SOUTH
        };
        let xi = (self.northing - north0) / (K0 * a);
        let eta = (self.easting - FALSE_EASTING) / (K0 * a);
        let (mut xi_p, mut eta_p) = (xi, eta);
        for (j, b) in beta.iter().enumerate() {
            let k = 2.0 * (j + 1) as f64;
            xi_p -= b * (k * xi).sin() * (k * eta).cosh();
            eta_p -= b * (k * xi).cos() * (k * eta).sinh();
        }
        let chi = (xi_p.sin() / eta_p.cosh()).asin();
        let mut phi = chi;
        for (j, d) in delta.iter().enumerate() {
            phi += d * (2.0 * (j + 1) as f64 * chi).sin();
        }
        let lon0 = f64::from(self.zone) * 6.0 - 183.0;
        let lon = lon0 + eta_p.sinh().atan2(xi_p.cos()).to_degrees();
        (phi.to_degrees(), lon)
    }

    /// Forward transform in a given zone (the band letter follows the latitude); the
    /// inverse of [`Utm::to_lat_lon`].
    pub fn from_lat_lon(lat: f64, lon: f64, zone: u8) -> Utm {
        let (n, a) = series_base();
        let (n2, n3) = (n * n, n * n * n);
        let alpha = [
            n / 2.0 - 2.0 * n2 / 3.0 + 5.0 * n3 / 16.0,
            13.0 * n2 / 48.0 - 3.0 * n3 / 5.0,
            61.0 * n3 / 240.0,
        ];
        let phi = lat.to_radians();
        let dlon = (lon - (f64::from(zone) * 6.0 - 183.0)).to_radians();
        let c = 2.0 * n.sqrt() / (1.0 + n);
        let t = (phi.sin().atanh() - c * (c * phi.sin()).atanh()).sinh();
        let xi_p = t.atan2(dlon.cos());
        let eta_p = (dlon.sin() / (1.0 + t * t).sqrt()).atanh();
        let (mut xi, mut eta) = (xi_p, eta_p);
        for (j, al) in alpha.iter().enumerate() {
            let k = 2.0 * (j + 1) as f64;
            xi += al * (k * xi_p).sin() * (k * eta_p).cosh();
            eta += al * (k * xi_p).cos() * (k * eta_p).sinh();
        }
        let north0 = if lat >= 0.0 {
            0.0
        } else {
            FALSE_NORTHING_SOUTH
        };
        Utm {
            easting: FALSE_EASTING + K0 * a * eta,
            northing: north0 + K0 * a * xi,
            zone,
            letter: band_letter(lat),
        }
    }
}

/// The UTM latitude band letter of a latitude (clamped to the C..X bands).
pub fn band_letter(lat: f64) -> char {
    const BANDS: &[u8] = b"CDEFGHJKLMNPQRSTUVWX";
    let i = ((lat + 80.0) / 8.0)
        .floor()
        .clamp(0.0, (BANDS.len() - 1) as f64) as usize;
    BANDS[i] as char
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inverse_utm_matches_a_published_point() {
        // Wikipedia's UTM article: the CN Tower (43°38′33.24″N 79°23′13.7″W) is at
        // 17T 630084 m E, 4833438 m N (grid metres rounded, hence the 2e-5° slack).
        let p = Utm {
            easting: 630_084.0,
            northing: 4_833_438.0,
            zone: 17,
            letter: 'T',
        };
        let (lat, lon) = p.to_lat_lon();
        let (want_lat, want_lon) = (
            43.0 + 38.0 / 60.0 + 33.24 / 3600.0,
            -(79.0 + 23.0 / 60.0 + 13.7 / 3600.0),
        );
        assert!((lat - want_lat).abs() < 2e-5, "lat {lat} vs {want_lat}");
        assert!((lon - want_lon).abs() < 2e-5, "lon {lon} vs {want_lon}");
        // The central meridian at the equator is exact.
        let c = Utm {
            easting: FALSE_EASTING,
            northing: 0.0,
            zone: 33,
            letter: 'N',
        };
        let (lat, lon) = c.to_lat_lon();
        assert!(lat.abs() < 1e-12 && (lon - 15.0).abs() < 1e-12);
    }

    #[test]
    fn forward_and_inverse_round_trip() {
        for &(lat, lon) in &[
            (41.9f64, 12.5f64),
            (41.89, 12.49),
            (45.0, 17.9),
            (-33.9, 18.4),
            (60.0, 14.0),
        ] {
            let zone = ((lon + 180.0) / 6.0).floor() as u8 + 1;
            let u = Utm::from_lat_lon(lat, lon, zone);
            let (la, lo) = u.to_lat_lon();
            assert!(
                (la - lat).abs() < 1e-8 && (lo - lon).abs() < 1e-8,
                "{lat},{lon} -> {u:?} -> {la},{lo}"
            );
        }
        assert_eq!(band_letter(41.9), 'T');
        assert_eq!(band_letter(-33.9), 'H');
    }
}
