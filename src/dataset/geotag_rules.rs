//! The rules a geotag obeys before it enters a database, whatever the way in (a file name at
//! `index` / `add` / `train`, a `POST /v1/images` form, a Milvus row read back): finite
//! numbers, positions a UTM zone can hold, zones and bands that exist, latitudes where UTM
//! applies, and lat/lon that agree with the UTM position. [`GeoTag::check`] applies them;
//! the bounds are public so that `openapi.yaml` and the docs can state the same numbers.

use super::geotag::{GeoTag, UtmZone};
use super::utm::Utm;
use std::ops::RangeInclusive;
use thiserror::Error;

/// UTM easting with a zone, metres. A zone is 6° wide: at the equator its edges lie
/// ~334 km either side of the 500 000 m false easting (166 000–834 000 m), and the widened
/// Norway / Svalbard zones and the customary overlap reach a little further; 100–900 km
/// holds all of them and refuses what no zone holds.
pub const ZONED_EAST: RangeInclusive<f64> = 100_000.0..=900_000.0;
/// UTM northing with a zone, metres: 0 at the equator going north (9 330 km at 84° N), and
/// 10 000 000 m at the equator going south (1 100 km at 80° S).
pub const ZONED_NORTH: RangeInclusive<f64> = 0.0..=10_000_000.0;
/// Largest |easting| and |northing| of a zone-less position, metres. Zone-less positions are
/// UTM without its zone, or a local metric frame (VPR-Bench's pseudo-UTM starts at 0); no
/// frame on Earth puts a place farther than 10 000 km from its origin along one axis.
pub const PLAIN_LIMIT_M: f64 = 10_000_000.0;
/// Latitudes where UTM applies (the polar caps use UPS), degrees.
pub const UTM_LAT: RangeInclusive<f64> = -80.0..=84.0;
/// Largest distance, metres, between the UTM position and the one lat/lon give. It is the
/// positive radius of Recall@N: a disagreement under it cannot change which database images
/// count as positives, and it covers lat/lon rounded to 4 decimals (~11 m).
pub const AGREEMENT_M: f64 = 25.0;

/// A geotag field, named as `POST /v1/images` names it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GeoField {
    /// UTM easting.
    UtmEast,
    /// UTM northing.
    UtmNorth,
    /// UTM zone and band.
    UtmZone,
    /// WGS84 latitude.
    Lat,
    /// WGS84 longitude.
    Lon,
}

impl GeoField {
    /// The field's name in forms, CSVs and messages.
    pub fn name(self) -> &'static str {
        match self {
            GeoField::UtmEast => "utm_east",
            GeoField::UtmNorth => "utm_north",
            GeoField::UtmZone => "utm_zone",
            GeoField::Lat => "lat",
            GeoField::Lon => "lon",
        }
    }
}

impl std::fmt::Display for GeoField {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// A broken rule: which field, its value, and the rule in words.
#[derive(Debug, Clone, PartialEq, Error)]
#[error("{field} = {value}: {rule}")]
pub struct GeoRuleError {
    /// The field that breaks the rule.
    pub field: GeoField,
    /// Its value as given (or "none").
    pub value: String,
    /// The rule.
    pub rule: String,
}

fn broken(field: GeoField, value: impl std::fmt::Display, rule: impl Into<String>) -> GeoRuleError {
    GeoRuleError {
        field,
        value: value.to_string(),
        rule: rule.into(),
    }
}

fn within(
    field: GeoField,
    v: f64,
    range: &RangeInclusive<f64>,
    what: &str,
) -> Result<(), GeoRuleError> {
    if !v.is_finite() {
        return Err(broken(field, v, "must be a finite number"));
    }
    if !range.contains(&v) {
        return Err(broken(
            field,
            v,
            format!("{what} lies in {}..={}", range.start(), range.end()),
        ));
    }
    Ok(())
}

/// The zone that longitude `lon` falls in (the standard 6° grid).
pub fn standard_zone(lon: f64) -> u8 {
    (((lon + 180.0) / 6.0).floor() as i64 + 1).clamp(1, 60) as u8
}

fn check_zone(zone: &UtmZone) -> Result<(), GeoRuleError> {
    if !(1..=60).contains(&zone.number) {
        return Err(broken(
            GeoField::UtmZone,
            zone,
            "the zone number is 1 to 60",
        ));
    }
    if let Some(b) = zone.band {
        let b = b.to_ascii_uppercase();
        if !('C'..='X').contains(&b) || b == 'I' || b == 'O' {
            return Err(broken(
                GeoField::UtmZone,
                zone,
                "the band letter is C to X without I and O",
            ));
        }
    }
    Ok(())
}

/// The range rules of a latitude and longitude alone (the form's lat/lon-only position is
/// checked with them before it is converted into a database's zone).
pub fn check_lat_lon(lat: f64, lon: f64) -> Result<(), GeoRuleError> {
    within(GeoField::Lat, lat, &UTM_LAT, "a latitude where UTM applies")?;
    within(GeoField::Lon, lon, &(-180.0..=180.0), "a longitude")
}

impl GeoTag {
    /// Checks every rule of this module; the first one broken is the error.
    pub fn check(&self) -> Result<(), GeoRuleError> {
        match &self.zone {
            Some(zone) => {
                check_zone(zone)?;
                within(GeoField::UtmEast, self.east, &ZONED_EAST, "a UTM easting")?;
                within(
                    GeoField::UtmNorth,
                    self.north,
                    &ZONED_NORTH,
                    "a UTM northing",
                )?;
            }
            None => {
                let plain = -PLAIN_LIMIT_M..=PLAIN_LIMIT_M;
                let what = "a zone-less easting (UTM without its zone, or a local frame)";
                within(GeoField::UtmEast, self.east, &plain, what)?;
                let what = "a zone-less northing (UTM without its zone, or a local frame)";
                within(GeoField::UtmNorth, self.north, &plain, what)?;
            }
        }
        let (lat, lon) = match (self.lat, self.lon) {
            (None, None) => return Ok(()),
            (Some(lat), Some(lon)) => (lat, lon),
            (Some(lat), None) => {
                return Err(broken(GeoField::Lat, lat, "lat and lon come together"))
            }
            (None, Some(lon)) => {
                return Err(broken(GeoField::Lon, lon, "lat and lon come together"))
            }
        };
        check_lat_lon(lat, lon)?;
        self.check_agreement(lat, lon)
    }

    /// The UTM position and lat/lon name the same place (within [`AGREEMENT_M`]). Without a
    /// zone, the position must be UTM in the zone of `lon` or a neighbour (a position near a
    /// zone's edge is often given in the next one): lat/lon beside a local frame contradict it.
    fn check_agreement(&self, lat: f64, lon: f64) -> Result<(), GeoRuleError> {
        let zones: Vec<u8> = match self.zone {
            Some(z) => vec![z.number],
            None => {
                let z = standard_zone(lon);
                vec![
                    z,
                    if z == 1 { 60 } else { z - 1 },
                    if z == 60 { 1 } else { z + 1 },
                ]
            }
        };
        if let Some(north) = self.zone.and_then(|z| z.is_north()) {
            if north != (lat >= 0.0) {
                return Err(broken(
                    GeoField::Lat,
                    lat,
                    format!(
                        "contradicts the band of zone {}: a band N to X is north of the \
                         equator, C to M south",
                        self.zone.map(|z| z.to_string()).unwrap_or_default()
                    ),
                ));
            }
        }
        let mut nearest = f64::INFINITY;
        for zone in zones {
            let p = Utm::from_lat_lon(lat, lon, zone);
            let d = (p.easting - self.east).hypot(p.northing - self.north);
            if d <= AGREEMENT_M {
                return Ok(());
            }
            nearest = nearest.min(d);
        }
        let place = match self.zone {
            Some(z) => format!("zone {z}"),
            None => format!("zone {} or its neighbours", standard_zone(lon)),
        };
        Err(broken(
            GeoField::Lat,
            format!("{lat}, lon = {lon}"),
            format!(
                "lat/lon lie {} m from the UTM position ({}, {}) in {place}; they must agree \
                 within {AGREEMENT_M} m (leave lat/lon out for a local frame)",
                if nearest.is_finite() {
                    format!("{nearest:.0}")
                } else {
                    "inf".into()
                },
                self.east,
                self.north
            ),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tag(east: f64, north: f64, zone: &str, lat: Option<f64>, lon: Option<f64>) -> GeoTag {
        GeoTag {
            east,
            north,
            zone: (!zone.is_empty()).then(|| unchecked_zone(zone)),
            lat,
            lon,
            extra: Vec::new(),
        }
    }

    /// A zone as written, even one the rules refuse (61T, 33I), to test the rules.
    fn unchecked_zone(text: &str) -> UtmZone {
        let digits = text
            .find(|c: char| !c.is_ascii_digit())
            .unwrap_or(text.len());
        UtmZone {
            number: text[..digits].parse().unwrap(),
            band: text[digits..].chars().next(),
        }
    }

    fn broken_field(t: &GeoTag) -> (GeoField, String) {
        let e = t.check().unwrap_err();
        (e.field, e.to_string())
    }

    #[test]
    fn real_places_and_local_frames_pass() {
        // Rome's Colosseum, 33T, with its own lat/lon (from the project's UTM code).
        let p = Utm::from_lat_lon(41.8902, 12.4922, 33);
        tag(p.easting, p.northing, "33T", Some(41.8902), Some(12.4922))
            .check()
            .unwrap();
        // The same place without its zone: lat/lon agree in the zone of the longitude.
        tag(p.easting, p.northing, "", Some(41.8902), Some(12.4922))
            .check()
            .unwrap();
        // A local frame (VPR-Bench's corridor) and the southern hemisphere.
        tag(0.0, 1100.0, "", None, None).check().unwrap();
        tag(-250.0, -3.5, "", None, None).check().unwrap();
        let s = Utm::from_lat_lon(-33.8568, 151.2153, 56);
        tag(s.easting, s.northing, "56H", Some(-33.8568), Some(151.2153))
            .check()
            .unwrap();
        tag(500_000.0, 4_000_000.0, "33", None, None)
            .check()
            .unwrap();
    }

    /// A tag that breaks one rule, the field the error names and a phrase of its message.
    type Case = (GeoTag, GeoField, &'static str);

    /// Broken positions and zones.
    fn utm_cases() -> Vec<Case> {
        vec![
            (
                tag(f64::NAN, 1.0, "", None, None),
                GeoField::UtmEast,
                "finite",
            ),
            (
                tag(1.0, f64::INFINITY, "", None, None),
                GeoField::UtmNorth,
                "finite",
            ),
            (
                tag(-6.01e16, 1.0, "", None, None),
                GeoField::UtmEast,
                "zone-less easting",
            ),
            (
                tag(1.0, f64::MAX, "", None, None),
                GeoField::UtmNorth,
                "zone-less northing",
            ),
            (
                tag(50_000.0, 4e6, "33T", None, None),
                GeoField::UtmEast,
                "100000..=900000",
            ),
            (
                tag(950_000.0, 4e6, "33T", None, None),
                GeoField::UtmEast,
                "100000..=900000",
            ),
            (
                tag(5e5, -1.0, "33T", None, None),
                GeoField::UtmNorth,
                "0..=10000000",
            ),
            (
                tag(5e5, 1.1e7, "33", None, None),
                GeoField::UtmNorth,
                "0..=10000000",
            ),
            (
                tag(5e5, 4e6, "61T", None, None),
                GeoField::UtmZone,
                "1 to 60",
            ),
            (tag(5e5, 4e6, "0", None, None), GeoField::UtmZone, "1 to 60"),
            (
                tag(5e5, 4e6, "33I", None, None),
                GeoField::UtmZone,
                "band letter",
            ),
            (
                tag(5e5, 4e6, "33Z", None, None),
                GeoField::UtmZone,
                "band letter",
            ),
        ]
    }

    /// Broken latitudes and longitudes, beside the real position `p` (33T).
    fn lat_lon_cases(p: &Utm) -> Vec<Case> {
        vec![
            (
                tag(5e5, 4e6, "33T", Some(85.0), Some(12.0)),
                GeoField::Lat,
                "UTM applies",
            ),
            (
                tag(5e5, 4e6, "33T", Some(-81.0), Some(12.0)),
                GeoField::Lat,
                "UTM applies",
            ),
            (
                tag(5e5, 4e6, "33T", Some(41.0), Some(181.0)),
                GeoField::Lon,
                "longitude",
            ),
            (
                tag(5e5, 4e6, "33T", Some(41.0), None),
                GeoField::Lat,
                "together",
            ),
            (
                tag(5e5, 4e6, "33T", None, Some(12.0)),
                GeoField::Lon,
                "together",
            ),
            // The case: lat 0, lon 0 beside a 33T position.
            (
                tag(p.easting, p.northing, "33T", Some(0.0), Some(0.0)),
                GeoField::Lat,
                "agree",
            ),
            // A band in the south with a northern latitude.
            (
                tag(p.easting, p.northing, "33C", Some(41.8902), Some(12.4922)),
                GeoField::Lat,
                "band",
            ),
            // 1 km off.
            (
                tag(
                    p.easting + 1000.0,
                    p.northing,
                    "33T",
                    Some(41.8902),
                    Some(12.4922),
                ),
                GeoField::Lat,
                "1000 m",
            ),
            // lat/lon beside a local frame.
            (
                tag(0.0, 50.0, "", Some(45.0), Some(7.0)),
                GeoField::Lat,
                "local frame",
            ),
            // The first row: no zone, absurd numbers.
            (
                tag(
                    -6.01e16,
                    1.797_693_134_862_315_7e308,
                    "",
                    Some(1.4e-45),
                    Some(37.5),
                ),
                GeoField::UtmEast,
                "zone-less",
            ),
        ]
    }

    #[test]
    fn each_rule_names_its_field() {
        let p = Utm::from_lat_lon(41.8902, 12.4922, 33);
        let cases = utm_cases().into_iter().chain(lat_lon_cases(&p));
        for (t, field, needle) in cases {
            let (f, msg) = broken_field(&t);
            assert_eq!(f, field, "{t:?}: {msg}");
            assert!(msg.contains(needle), "{t:?}: {msg} lacks {needle:?}");
            assert!(msg.starts_with(field.name()), "{msg}");
        }
        // Just inside the tolerance passes, just outside fails.
        let near = |d: f64| {
            tag(
                p.easting + d,
                p.northing,
                "33T",
                Some(41.8902),
                Some(12.4922),
            )
        };
        near(AGREEMENT_M - 0.5).check().unwrap();
        assert!(near(AGREEMENT_M + 0.5).check().is_err());
    }

    #[test]
    fn zones_of_longitudes() {
        assert_eq!(standard_zone(-180.0), 1);
        assert_eq!(standard_zone(12.49), 33);
        assert_eq!(standard_zone(180.0), 60);
    }
}
