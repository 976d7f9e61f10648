//! The `@UTM_east@UTM_north@UTM_zone_number@UTM_zone_letter@lat@lon@...@.ext` file-name
//! convention of the VG benchmarks: a position in UTM metres, optional zone, optional lat/lon
//! and free fields after them (pano id, timestamp, heading...).

use super::geotag_rules::GeoRuleError;
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// A UTM zone, e.g. 33T.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct UtmZone {
    /// Zone number 1..=60.
    pub number: u8,
    /// Latitude band letter (C..X without I and O), if given.
    pub band: Option<char>,
}

impl UtmZone {
    /// Whether the zone is north of the equator (bands N..X), `None` without a band.
    /// Northings of the two hemispheres have different origins (10,000 km apart).
    pub fn is_north(&self) -> Option<bool> {
        self.band.map(|b| b.to_ascii_uppercase() >= 'N')
    }
}

impl std::str::FromStr for UtmZone {
    type Err = GeoTagError;

    /// `33T` or `33`: the number 1 to 60, then at most one band letter.
    fn from_str(text: &str) -> Result<Self, GeoTagError> {
        let digits = text
            .find(|c: char| !c.is_ascii_digit())
            .unwrap_or(text.len());
        let (number, band) = text.split_at(digits);
        if number.is_empty() || band.chars().count() > 1 {
            return Err(GeoTagError::Zone(text.to_string()));
        }
        GeoTag::parse_zone(number, band)?.ok_or_else(|| GeoTagError::Zone(text.to_string()))
    }
}

impl std::fmt::Display for UtmZone {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.band {
            Some(b) => write!(f, "{}{}", self.number, b),
            None => write!(f, "{}", self.number),
        }
    }
}

/// Everything a file name says about where its image was taken.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GeoTag {
    /// UTM easting in metres.
    pub east: f64,
    /// UTM northing in metres.
    pub north: f64,
    /// UTM zone, when the name has one.
    pub zone: Option<UtmZone>,
    /// WGS84 latitude, when the name has one.
    pub lat: Option<f64>,
    /// WGS84 longitude, when the name has one.
    pub lon: Option<f64>,
    /// Fields after the sixth (may be empty strings), kept for sequence ordering and notes.
    pub extra: Vec<String>,
}

/// Why a file name is not a geotag.
#[derive(Debug, Error, PartialEq)]
pub enum GeoTagError {
    /// The name does not start with `@` or has fewer than two fields.
    #[error("name does not follow @UTM_east@UTM_north@...@: {0}")]
    Layout(String),
    /// A numeric field does not parse or is not finite.
    #[error("field {field} ({name}) is not a valid number: {value:?}")]
    Number {
        /// 1-based field index.
        field: usize,
        /// What the field should hold.
        name: &'static str,
        /// The offending text.
        value: String,
    },
    /// A zone number outside 1..=60 or a bad band letter.
    #[error("invalid UTM zone {0:?}")]
    Zone(String),
    /// The fields parse but break a rule of [`GeoTag::check`] (a position no UTM zone
    /// holds, lat/lon that contradict it...).
    #[error("{0}")]
    Rule(#[from] GeoRuleError),
}

fn number(fields: &[&str], i: usize, name: &'static str) -> Result<Option<f64>, GeoTagError> {
    let Some(text) = fields.get(i).map(|s| s.trim()).filter(|s| !s.is_empty()) else {
        return Ok(None);
    };
    match text.parse::<f64>() {
        Ok(v) if v.is_finite() => Ok(Some(v)),
        _ => Err(GeoTagError::Number {
            field: i + 1,
            name,
            value: text.to_string(),
        }),
    }
}

impl GeoTag {
    /// Parses a file name (with or without directories and extension).
    pub fn parse_file_name(name: &str) -> Result<GeoTag, GeoTagError> {
        let base = name.rsplit(['/', '\\']).next().unwrap_or(name);
        let stem = match base.rfind('.') {
            Some(dot) if dot > base.rfind('@').unwrap_or(0) => &base[..dot],
            _ => base,
        };
        let Some(body) = stem.strip_prefix('@') else {
            return Err(GeoTagError::Layout(base.to_string()));
        };
        let fields: Vec<&str> = body.split('@').collect();
        let east = number(&fields, 0, "UTM east")?;
        let north = number(&fields, 1, "UTM north")?;
        let (Some(east), Some(north)) = (east, north) else {
            return Err(GeoTagError::Layout(base.to_string()));
        };
        let zone = Self::parse_zone(
            fields.get(2).copied().unwrap_or(""),
            fields.get(3).copied().unwrap_or(""),
        )?;
        let lat = number(&fields, 4, "latitude")?;
        let lon = number(&fields, 5, "longitude")?;
        // The trailing '@' before the extension leaves one empty field: drop it.
        let mut extra: Vec<String> = fields.iter().skip(6).map(|s| s.to_string()).collect();
        if extra.last().is_some_and(|s| s.is_empty()) {
            extra.pop();
        }
        let tag = GeoTag {
            east,
            north,
            zone,
            lat,
            lon,
            extra,
        };
        tag.check()?;
        Ok(tag)
    }

    fn parse_zone(number: &str, band: &str) -> Result<Option<UtmZone>, GeoTagError> {
        let (number, band) = (number.trim(), band.trim());
        if number.is_empty() {
            if band.is_empty() {
                return Ok(None);
            }
            return Err(GeoTagError::Zone(format!(
                "band {band} without a zone number"
            )));
        }
        let n: u8 = number
            .parse()
            .map_err(|_| GeoTagError::Zone(number.to_string()))?;
        if !(1..=60).contains(&n) {
            return Err(GeoTagError::Zone(number.to_string()));
        }
        let band = match band.chars().collect::<Vec<_>>().as_slice() {
            [] => None,
            [c] if c.is_ascii_alphabetic()
                && !matches!(c.to_ascii_uppercase(), 'I' | 'O' | 'A' | 'B' | 'Y' | 'Z') =>
            {
                Some(c.to_ascii_uppercase())
            }
            _ => return Err(GeoTagError::Zone(format!("{number}{band}"))),
        };
        Ok(Some(UtmZone { number: n, band }))
    }

    /// Euclidean distance in metres (valid within one UTM zone).
    pub fn distance(&self, other: &GeoTag) -> f64 {
        ((self.east - other.east).powi(2) + (self.north - other.north).powi(2)).sqrt()
    }

    /// Field `i` (1-based, as in the naming convention) as text, if present and non-empty.
    pub fn field(&self, i: usize) -> Option<&str> {
        i.checked_sub(7)
            .and_then(|j| self.extra.get(j))
            .map(String::as_str)
            .filter(|s| !s.is_empty())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_full_and_minimal_names() {
        let t = GeoTag::parse_file_name(
            "x/@292526.46@4641835.94@33@T@41.9012345@12.4987654@p0007@@.jpg",
        )
        .unwrap();
        assert_eq!((t.east, t.north), (292526.46, 4641835.94));
        assert_eq!(
            t.zone,
            Some(UtmZone {
                number: 33,
                band: Some('T')
            })
        );
        assert_eq!((t.lat, t.lon), (Some(41.9012345), Some(12.4987654)));
        assert_eq!(t.field(7), Some("p0007"));
        assert_eq!(t.field(8), None);
        let t = GeoTag::parse_file_name("@0000000.00@0010.00@@@@@0000001@@@@@@@@.jpg").unwrap();
        assert_eq!((t.east, t.north, t.zone, t.lat), (0.0, 10.0, None, None));
        assert_eq!(t.field(7), Some("0000001"));
        let t = GeoTag::parse_file_name("@1.5@-2@").unwrap();
        assert_eq!((t.east, t.north), (1.5, -2.0));
        assert!(t.extra.is_empty());
    }

    #[test]
    fn rejects_bad_names_with_the_reason() {
        let bad = [
            ("photo.jpg", "does not follow"),
            ("@12@.jpg", "does not follow"),
            ("@abc@5@.jpg", "UTM east"),
            ("@1@inf@.jpg", "UTM north"),
            ("@1@2@61@T@@@.jpg", "zone"),
            ("@1@2@33@TT@@@.jpg", "zone"),
            ("@1@2@@T@@@.jpg", "band"),
            (
                "@1@2@33@T@@@.jpg",
                "utm_east = 1: a UTM easting lies in 100000..=900000",
            ),
            ("@500000@2@33@T@95@10@.jpg", "lat = 95"),
            ("@500000@2@33@T@45@@.jpg", "together"),
            ("@500000@2@33@T@0@0@.jpg", "agree"),
        ];
        for (name, why) in bad {
            let e = GeoTag::parse_file_name(name).unwrap_err().to_string();
            assert!(e.contains(why), "{name}: {e}");
        }
    }

    #[test]
    fn zones_parse_from_their_text() {
        let z: UtmZone = "33t".parse().unwrap();
        assert_eq!((z.number, z.band), (33, Some('T')));
        assert_eq!("7".parse::<UtmZone>().unwrap().band, None);
        for bad in ["", "T", "33TT", "61", "0", "33I", "33@"] {
            assert!(bad.parse::<UtmZone>().is_err(), "{bad:?}");
        }
    }

    #[test]
    fn distance_is_euclidean_metres() {
        let a = GeoTag::parse_file_name("@0@0@.jpg").unwrap();
        let b = GeoTag::parse_file_name("@3@4@.jpg").unwrap();
        assert_eq!(a.distance(&b), 5.0);
    }
}
