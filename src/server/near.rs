//! The geographic prior of the localization routes: `near=LAT,LON&radius_m=R` (WGS84
//! degrees, metres) ranks only the database images within R of that point. The point is
//! placed in the database's UTM zone, the plane its geotags (and Recall@N) use.

use super::errors::ApiError;
use crate::index::{DescriptorStore, GeoPrior};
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

/// `LAT,LON` (`,` or its escape `%2C`): latitude within ±90, longitude within ±180.
pub fn parse_point(value: &str) -> Result<(f64, f64), ApiError> {
    let text = value.replace("%2C", ",").replace("%2c", ",");
    let bad = || {
        ApiError::bad_param(format!(
            "near must be LAT,LON in degrees (latitude within ±90, longitude within ±180); got {:?}",
            value.chars().take(40).collect::<String>()
        ))
    };
    let (a, b) = text.split_once(',').ok_or_else(bad)?;
    let lat: f64 = a.trim().parse().map_err(|_| bad())?;
    let lon: f64 = b.trim().parse().map_err(|_| bad())?;
    if !(lat.is_finite() && lon.is_finite() && lat.abs() <= 90.0 && lon.abs() <= 180.0) {
        return Err(bad());
    }
    Ok((lat, lon))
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

/// The prior in the UTM zone of `db`'s images; 400 `near_unplaceable` when they record
/// no zone (pseudo-UTM or zone-less names cannot be matched with a latitude/longitude).
pub fn place(near: &Near, db: &dyn DescriptorStore) -> Result<GeoPrior, ApiError> {
    let zone = db.zone().ok_or_else(|| {
        ApiError::new(
            StatusCode::BAD_REQUEST,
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
        assert_eq!(parse_point("45.5%2C9").unwrap(), (45.5, 9.0));
        for bad in ["", "45", "91,0", "0,181", "a,b", "NaN,0", "1,2,3"] {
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
