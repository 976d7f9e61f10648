//! The geographic prior of the localization routes: `near=LAT,LON&radius_m=R` (WGS84
//! degrees, metres) ranks only the database images within R of that point. The point is
//! placed in the database's UTM zone, the plane its geotags (and Recall@N) use.

use crate::index::{DescriptorStore, GeoPrior};
use crate::server::http::errors::ApiError;
use crate::synth::Utm;
use axum::http::StatusCode;

/// A prior as the request gave it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Near {
    /// Latitude in degrees.
    pub lat: f64,
    /// Longitude in degrees.
    pub lon: f64,
    /// Radius in metres.
    pub radius_m: f64,
}

/// `LAT,LON` in decimal degrees (the query string is already percent-decoded, so `%2C`
/// works as the comma): latitude within ±90, longitude within ±180. Exactly the grammar
/// of the `near` pattern in `openapi.yaml`: no exponent, `+`, `inf` or spaces.
pub fn parse_point(value: &str) -> Result<(f64, f64), ApiError> {
    let bad = || {
        ApiError::bad_param(format!(
            "near must be LAT,LON in decimal degrees (latitude within ±90, longitude within \
             ±180, e.g. near=41.89,12.47); got {:?}",
            value.chars().take(40).collect::<String>()
        ))
    };
    let (a, b) = value.split_once(',').ok_or_else(bad)?;
    let lat = degrees(a, 90).ok_or_else(bad)?;
    let lon = degrees(b, 180).ok_or_else(bad)?;
    Ok((lat, lon))
}

/// `-?DIGITS(.DIGITS)?` whose magnitude is at most `limit`, compared on the digits (so
/// that `90.000000000000000001`, which rounds to 90, is out of range as its text is).
fn degrees(text: &str, limit: u32) -> Option<f64> {
    let unsigned = text.strip_prefix('-').unwrap_or(text);
    let (whole, fraction) = match unsigned.split_once('.') {
        Some((w, f)) => (w, Some(f)),
        None => (unsigned, None),
    };
    let digits = |t: &str| !t.is_empty() && t.bytes().all(|b| b.is_ascii_digit());
    if !digits(whole) || !fraction.is_none_or(digits) {
        return None;
    }
    let significant = whole.trim_start_matches('0');
    if significant.len() > 3 {
        return None;
    }
    let whole: u32 = if significant.is_empty() {
        0
    } else {
        significant.parse().ok()?
    };
    let zero_fraction = fraction.is_none_or(|f| f.bytes().all(|b| b == b'0'));
    if whole > limit || (whole == limit && !zero_fraction) {
        return None;
    }
    text.parse().ok()
}

/// A radius: a finite number of metres > 0.
pub fn parse_radius(value: &str) -> Result<f64, ApiError> {
    value
        .parse::<f64>()
        .ok()
        .filter(|r| r.is_finite() && *r > 0.0)
        .ok_or_else(|| {
            ApiError::bad_param(format!(
                "radius_m must be a positive number of metres; got {:?}",
                value.chars().take(40).collect::<String>()
            ))
        })
}

/// `near` and `radius_m` come together or not at all.
pub fn combine(point: Option<(f64, f64)>, radius: Option<f64>) -> Result<Option<Near>, ApiError> {
    match (point, radius) {
        (None, None) => Ok(None),
        (Some((lat, lon)), Some(radius_m)) => Ok(Some(Near { lat, lon, radius_m })),
        (Some(_), None) => Err(ApiError::bad_param(
            "near needs radius_m (metres) as well".to_string(),
        )),
        (None, Some(_)) => Err(ApiError::bad_param(
            "radius_m needs near=LAT,LON as well".to_string(),
        )),
    }
}

/// The prior in the UTM zone of `db`'s images; 409 `near_unplaceable` when they record
/// no zone (pseudo-UTM or zone-less names cannot be matched with a latitude/longitude): the
/// request is valid, the loaded database cannot take it, as for the other 409s of the API.
pub fn place(near: &Near, db: &dyn DescriptorStore) -> Result<GeoPrior, ApiError> {
    let zone = db.zone().ok_or_else(|| {
        ApiError::new(
            StatusCode::CONFLICT,
            "near_unplaceable",
            "the database's geotags carry no UTM zone, so near=LAT,LON cannot be placed on \
             them; this database cannot take a geographic prior",
        )
    })?;
    let utm = Utm::from_lat_lon(near.lat, near.lon, zone.number);
    Ok(GeoPrior {
        east: utm.easting,
        north: utm.northing,
        radius_m: near.radius_m,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn points_and_radii_are_checked() {
        assert_eq!(parse_point("45.5,-73.25").unwrap(), (45.5, -73.25));
        assert_eq!(parse_point("-90,180.000").unwrap(), (-90.0, 180.0));
        assert_eq!(parse_point("007.5,0").unwrap(), (7.5, 0.0));
        for bad in [
            "",
            "45",
            "91,0",
            "0,181",
            "a,b",
            "NaN,0",
            "1,2,3",
            "1e1,2",
            "+1,2",
            " 1,2",
            "1.,2",
            ".5,2",
            "inf,0",
            "90.0000000000000000001,0",
            "45.5%2C9",
        ] {
            assert!(parse_point(bad).is_err(), "{bad}");
        }
        assert_eq!(parse_radius("25").unwrap(), 25.0);
        for bad in ["0", "-3", "inf", "x"] {
            assert!(parse_radius(bad).is_err(), "{bad}");
        }
        assert!(combine(Some((1.0, 2.0)), None).is_err());
        assert!(combine(None, Some(5.0)).is_err());
        assert_eq!(combine(None, None).unwrap(), None);
    }
}
