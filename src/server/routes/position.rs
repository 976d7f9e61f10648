//! The position of a `POST /v1/images` form: the geotag fields, `lat`/`lon` alone, or the
//! geotag in the `@east@north@...@` file name (read by [`GeoTag::parse_file_name`], the
//! datasets' parser), every one judged by [`GeoTag::check`].

use super::upload::{check_name, invalid, AddForm};
use crate::dataset::{check_lat_lon, GeoTag, GeoTagError};
use crate::server::http::errors::ApiError;
pub use crate::server::state::updates::Position;
use axum::http::StatusCode;
use std::collections::BTreeMap;

/// 422 `invalid_geotag`: the fields parse as a form but give no position a database may hold.
fn invalid_geotag(message: impl Into<String>) -> ApiError {
    ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, "invalid_geotag", message)
}

/// A finite number from field `key`, `None` when absent.
fn number(fields: &BTreeMap<String, String>, key: &str) -> Result<Option<f64>, ApiError> {
    let Some(text) = fields.get(key) else {
        return Ok(None);
    };
    match text.trim().parse::<f64>() {
        Ok(v) if v.is_finite() => Ok(Some(v)),
        _ => Err(invalid_geotag(format!(
            "{key} = {:?}: must be a finite number",
            text.chars().take(40).collect::<String>()
        ))),
    }
}

/// The position and recorded name of an upload: from the fields `utm_east`, `utm_north`
/// (both required together), `utm_zone` (`33T` or `33`), `lat` and `lon` (which must agree
/// with the UTM position); or `lat` and `lon` alone; or, when no position field is given,
/// from the `@east@north@zone@band@lat@lon@...` convention of `name` or of the image part's
/// file name, read by the dataset parser. Every rule of [`GeoTag::check`] applies (422).
pub fn geotag_and_name(form: &AddForm) -> Result<(Position, Option<String>), ApiError> {
    let f = &form.fields;
    let name = f.get("name").cloned();
    if let Some(n) = &name {
        check_name(n)?;
    }
    let (east, north) = (number(f, "utm_east")?, number(f, "utm_north")?);
    let (lat, lon) = (number(f, "lat")?, number(f, "lon")?);
    let zone = f.get("utm_zone").map(|z| z.trim().to_string());
    let position = match (east, north, lat, lon) {
        (None, None, None, None) if zone.is_none() => return from_file_name(form, name),
        (None, None, Some(lat), Some(lon)) if zone.is_none() => {
            // The range rules here; the position is made from lat/lon when it is added.
            check_lat_lon(lat, lon).map_err(|e| invalid_geotag(e.to_string()))?;
            Position::LatLon { lat, lon }
        }
        (None, None, Some(_), Some(_)) => {
            return Err(invalid(
                "utm_zone goes with utm_east and utm_north; with lat and lon alone the \
                 database's zone is used",
            ))
        }
        (Some(east), Some(north), lat, lon) => {
            Position::Tag(with_fields(east, north, zone.as_deref(), lat, lon)?)
        }
        (None, None, _, _) => return Err(invalid("lat and lon come together")),
        _ => {
            return Err(invalid(
                "utm_east and utm_north are both required (UTM metres), or neither when lat \
                 and lon are given alone or the name follows @utm_east@utm_north@zone@band@lat@lon@.jpg",
            ))
        }
    };
    Ok((position, name))
}

/// The geotag of the fields, checked by [`GeoTag::check`]. A `utm_zone` that is given must
/// be a zone (`""` is not "no zone").
fn with_fields(
    east: f64,
    north: f64,
    zone: Option<&str>,
    lat: Option<f64>,
    lon: Option<f64>,
) -> Result<GeoTag, ApiError> {
    let zone = match zone {
        None => None,
        Some(z) => Some(z.parse().map_err(|_| {
            let shown: String = z.chars().take(20).collect();
            invalid_geotag(format!(
                "utm_zone = {shown:?}: must look like 33T or 33 (number 1 to 60, band C to X \
                 without I and O)"
            ))
        })?),
    };
    let tag = GeoTag {
        east,
        north,
        zone,
        lat,
        lon,
        extra: Vec::new(),
    };
    tag.check().map_err(|e| invalid_geotag(e.to_string()))?;
    Ok(tag)
}

/// The geotag in the `@...@` file name of `name`, else of the image part.
fn from_file_name(
    form: &AddForm,
    name: Option<String>,
) -> Result<(Position, Option<String>), ApiError> {
    let missing = || {
        invalid(
            "no position: give utm_east and utm_north (UTM metres; optional utm_zone, lat, lon), \
             lat and lon alone, or a name (or image file name) following \
             @utm_east@utm_north@zone@band@lat@lon@.jpg",
        )
    };
    let (source, name) = match name {
        Some(n) => (n.clone(), Some(n)),
        None => {
            let file = form.filename.clone().ok_or_else(missing)?;
            // Only the last component of a client's file name is kept, and checked.
            let base = file.rsplit(['/', '\\']).next().unwrap_or("").to_string();
            check_name(&base)?;
            (base.clone(), Some(base))
        }
    };
    let tag = GeoTag::parse_file_name(&source).map_err(|e| match e {
        GeoTagError::Rule(rule) => invalid_geotag(format!("the name's geotag: {rule}")),
        e => {
            let mut err = missing();
            err.message = format!("{} (the name does not parse: {e})", err.message);
            err
        }
    })?;
    Ok((Position::Tag(tag), name))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn form(pairs: &[(&str, &str)], filename: Option<&str>) -> AddForm {
        AddForm {
            image: None,
            filename: filename.map(str::to_string),
            fields: pairs
                .iter()
                .map(|(k, v)| (k.to_string(), v.to_string()))
                .collect(),
        }
    }

    fn tag_of(pairs: &[(&str, &str)], filename: Option<&str>) -> (GeoTag, Option<String>) {
        match geotag_and_name(&form(pairs, filename)).unwrap() {
            (Position::Tag(t), n) => (t, n),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn geotags_from_fields_or_from_the_name() {
        let (t, n) = tag_of(
            &[
                ("utm_east", "292526.46"),
                ("utm_north", "4641835.94"),
                ("utm_zone", "33T"),
                ("lat", "41.9012345"),
                ("lon", "12.4987654"),
                ("name", "a.jpg"),
            ],
            None,
        );
        assert_eq!(
            (t.east, t.north, t.lat),
            (292526.46, 4641835.94, Some(41.9012345))
        );
        assert_eq!(t.zone.unwrap().to_string(), "33T");
        assert_eq!(n.as_deref(), Some("a.jpg"));
        let (t, n) = tag_of(&[], Some("dir/@500010@4000020@33@T@@@x.jpg"));
        assert_eq!((t.east, t.north), (500010.0, 4000020.0));
        assert_eq!(n.as_deref(), Some("@500010@4000020@33@T@@@x.jpg"));
        let (t, _) = tag_of(&[("name", "@1@2@.png")], None);
        assert_eq!((t.east, t.north, t.zone), (1.0, 2.0, None));
        let (p, _) = geotag_and_name(&form(&[("lat", "41.9"), ("lon", "12.5")], None)).unwrap();
        assert_eq!(
            p,
            Position::LatLon {
                lat: 41.9,
                lon: 12.5
            }
        );
    }

    #[test]
    fn structural_mistakes_are_400() {
        for (pairs, file, needle) in [
            (vec![("utm_east", "1")], None, "both required"),
            (vec![("lat", "1")], None, "together"),
            (
                vec![("lat", "1"), ("lon", "2"), ("utm_zone", "33T")],
                None,
                "utm_zone goes with",
            ),
            (
                vec![("utm_east", "1"), ("utm_north", "2"), ("name", "../x.jpg")],
                None,
                "separator",
            ),
            (
                vec![("utm_east", "1"), ("utm_north", "2"), ("name", "a..jpg")],
                None,
                "..",
            ),
            (
                vec![
                    ("utm_east", "1"),
                    ("utm_north", "2"),
                    ("name", "a\u{7}.jpg"),
                ],
                None,
                "control",
            ),
            (vec![], None, "no position"),
            (vec![], Some("plain.jpg"), "does not parse"),
        ] {
            let e = geotag_and_name(&form(&pairs, file)).unwrap_err();
            assert_eq!(
                (e.status, e.code),
                (StatusCode::BAD_REQUEST, "invalid_field"),
                "{pairs:?}"
            );
            assert!(e.message.contains(needle), "{pairs:?}: {}", e.message);
        }
    }

    /// The rows, and each rule, refused with the field and the rule.
    #[test]
    fn impossible_geotags_are_422_naming_field_and_rule() {
        for (pairs, file, needle) in [
            (
                vec![("utm_east", "NaN"), ("utm_north", "1")],
                None,
                "utm_east = \"NaN\": must be a finite",
            ),
            (
                vec![("utm_east", "1"), ("utm_north", "inf")],
                None,
                "utm_north = \"inf\": must be a finite",
            ),
            (
                vec![
                    ("utm_east", "-6.01e16"),
                    ("utm_north", "1.7976931348623157e308"),
                    ("lat", "1.4e-45"),
                    ("lon", "37.5"),
                ],
                None,
                "utm_east = -60100000000000000: a zone-less easting",
            ),
            (
                vec![("utm_east", "1"), ("utm_north", "2"), ("utm_zone", "")],
                None,
                "utm_zone = \"\": must look like 33T",
            ),
            (
                vec![("utm_east", "1"), ("utm_north", "2"), ("utm_zone", "99")],
                None,
                "utm_zone = \"99\"",
            ),
            (
                vec![("utm_east", "1"), ("utm_north", "2"), ("utm_zone", "33TT")],
                None,
                "utm_zone",
            ),
            (
                vec![("utm_east", "1"), ("utm_north", "2"), ("utm_zone", "33T")],
                None,
                "utm_east = 1: a UTM easting lies in 100000..=900000",
            ),
            (
                vec![
                    ("utm_east", "500000"),
                    ("utm_north", "-2"),
                    ("utm_zone", "33T"),
                ],
                None,
                "utm_north = -2",
            ),
            (
                vec![
                    ("utm_east", "1"),
                    ("utm_north", "2"),
                    ("lat", "91"),
                    ("lon", "0"),
                ],
                None,
                "lat = 91",
            ),
            (
                vec![("lat", "85"), ("lon", "0")],
                None,
                "lat = 85: a latitude where UTM applies",
            ),
            (vec![("lat", "45"), ("lon", "-181")], None, "lon = -181"),
            (
                vec![
                    ("utm_east", "292526.46"),
                    ("utm_north", "4641835.94"),
                    ("utm_zone", "33T"),
                    ("lat", "0"),
                    ("lon", "0"),
                ],
                None,
                "must agree within 25 m",
            ),
            (
                vec![],
                Some("@1@2@33@T@@@x.jpg"),
                "the name's geotag: utm_east = 1",
            ),
            (
                vec![("name", "@500000@2@33@T@0@0@.jpg")],
                None,
                "the name's geotag: lat = 0",
            ),
        ] {
            let e = geotag_and_name(&form(&pairs, file)).unwrap_err();
            assert_eq!(
                (e.status, e.code),
                (StatusCode::UNPROCESSABLE_ENTITY, "invalid_geotag"),
                "{pairs:?}: {}",
                e.message
            );
            assert!(e.message.contains(needle), "{pairs:?}: {}", e.message);
        }
    }
}
