//! The form of `POST /v1/images`: the `image` part and the geotag fields, or the geotag in
//! the `@east@north@...@` file name (read by [`GeoTag::parse_file_name`], the datasets'
//! parser), and the checks on a client-chosen name.

use crate::dataset::GeoTag;
use crate::server::http::errors::ApiError;
use axum::body::Bytes;
use axum::extract::Request;
use axum::http::StatusCode;
use std::collections::BTreeMap;

/// Text fields `POST /v1/images` reads (besides the `image` part).
pub const ADD_FIELDS: [&str; 6] = ["utm_east", "utm_north", "utm_zone", "lat", "lon", "name"];

/// Longest accepted `name`, in characters (as JSON Schema's `maxLength` counts).
const MAX_NAME: usize = 200;

fn invalid(message: impl Into<String>) -> ApiError {
    ApiError::new(StatusCode::BAD_REQUEST, "invalid_field", message)
}

/// The parts of a `POST /v1/images` form.
#[derive(Debug, Default)]
pub struct AddForm {
    /// The `image` part.
    pub image: Option<Bytes>,
    /// The file name of the `image` part, when it has one.
    pub filename: Option<String>,
    /// The text fields, by name (each at most once, only [`ADD_FIELDS`]).
    pub fields: BTreeMap<String, String>,
}

/// Reads the multipart form (at most `max_body` bytes, 413 past it).
pub async fn read_add_form(req: Request, max_body: usize) -> Result<AddForm, ApiError> {
    let (parts, body) = req.into_parts();
    let bytes = super::limits::read_limited(body, max_body).await?;
    let bad = super::handlers::bad_multipart;
    let mut multipart = super::handlers::multipart_of(parts, bytes).await?;
    let mut form = AddForm::default();
    while let Some(field) = multipart
        .next_field()
        .await
        .map_err(|e| bad(format!("malformed multipart body: {}", e.body_text())))?
    {
        let name = field.name().unwrap_or("").to_string();
        if name == "image" {
            if form.image.is_some() {
                return Err(invalid("the form has more than one part named \"image\""));
            }
            form.filename = field.file_name().map(str::to_string);
            let data = field
                .bytes()
                .await
                .map_err(|e| bad(format!("reading part \"image\": {}", e.body_text())))?;
            form.image = Some(data);
        } else if ADD_FIELDS.contains(&name.as_str()) {
            let text = field.text().await.map_err(|e| {
                invalid(format!(
                    "field {name:?} is not UTF-8 text: {}",
                    e.body_text()
                ))
            })?;
            if form.fields.insert(name.clone(), text).is_some() {
                return Err(invalid(format!("field {name:?} is given more than once")));
            }
        } else {
            let shown: String = name.chars().take(40).collect();
            return Err(invalid(format!(
                "unknown field {shown:?}; the fields are image, {}",
                ADD_FIELDS.join(", ")
            )));
        }
    }
    Ok(form)
}

/// Checks a client-chosen file name: not empty, at most 200 characters, no path separator, no
/// `..`, no control character.
pub fn check_name(name: &str) -> Result<(), ApiError> {
    let bad = |why: &str| {
        let shown: String = name.chars().take(60).collect();
        invalid(format!("name {shown:?} {why}"))
    };
    if name.trim().is_empty() {
        return Err(bad("is empty"));
    }
    if name.chars().count() > MAX_NAME {
        return Err(bad(&format!("is longer than {MAX_NAME} characters")));
    }
    if name.contains(['/', '\\']) {
        return Err(bad("contains a path separator; give a plain file name"));
    }
    if name.contains("..") {
        return Err(bad("contains \"..\""));
    }
    // `.` would be recorded as the folder `uploaded/.` itself.
    if name.trim().trim_matches('.').is_empty() {
        return Err(bad("is only dots; give a file name"));
    }
    if name.chars().any(char::is_control) {
        return Err(bad("contains a control character"));
    }
    Ok(())
}

/// A finite number from field `key`, `None` when absent.
fn number(fields: &BTreeMap<String, String>, key: &str) -> Result<Option<f64>, ApiError> {
    let Some(text) = fields.get(key) else {
        return Ok(None);
    };
    match text.trim().parse::<f64>() {
        Ok(v) if v.is_finite() => Ok(Some(v)),
        _ => Err(invalid(format!(
            "{key} must be a finite number; got {:?}",
            text.chars().take(40).collect::<String>()
        ))),
    }
}

/// The geotag and recorded name of an upload: from the fields `utm_east`, `utm_north`
/// (both required together), `utm_zone` (`33T` or `33`), `lat` and `lon`; or, when no
/// `utm_*` field is given, from the `@east@north@zone@band@lat@lon@...` convention of
/// `name` or of the image part's file name, read by the dataset parser.
pub fn geotag_and_name(form: &AddForm) -> Result<(GeoTag, Option<String>), ApiError> {
    let f = &form.fields;
    let name = f.get("name").cloned();
    if let Some(n) = &name {
        check_name(n)?;
    }
    let (east, north) = (number(f, "utm_east")?, number(f, "utm_north")?);
    let (lat, lon) = (number(f, "lat")?, number(f, "lon")?);
    let Some(zone) = f.get("utm_zone").map(|z| z.trim().to_string()) else {
        if east.is_none() && north.is_none() {
            return from_file_name(form, name, lat.is_some() || lon.is_some());
        }
        return with_fields(east, north, "", lat, lon).map(|t| (t, name));
    };
    with_fields(east, north, &zone, lat, lon).map(|t| (t, name))
}

/// The geotag of the fields, validated by [`GeoTag::parse_file_name`] (zone, band, lat/lon).
fn with_fields(
    east: Option<f64>,
    north: Option<f64>,
    zone: &str,
    lat: Option<f64>,
    lon: Option<f64>,
) -> Result<GeoTag, ApiError> {
    let (Some(east), Some(north)) = (east, north) else {
        return Err(invalid(
            "utm_east and utm_north are both required (UTM metres), or neither when the name \
             follows @utm_east@utm_north@zone@band@lat@lon@.jpg",
        ));
    };
    if zone.contains('@') || zone.chars().any(char::is_control) {
        return Err(invalid("utm_zone must look like 33T or 33"));
    }
    let digits = zone
        .find(|c: char| !c.is_ascii_digit())
        .unwrap_or(zone.len());
    let (number, band) = zone.split_at(digits);
    let opt = |v: Option<f64>| v.map_or(String::new(), |v| v.to_string());
    let name = format!(
        "@{east}@{north}@{number}@{band}@{}@{}@.jpg",
        opt(lat),
        opt(lon)
    );
    GeoTag::parse_file_name(&name).map_err(|e| invalid(format!("bad geotag fields: {e}")))
}

/// The geotag in the `@...@` file name of `name`, else of the image part.
fn from_file_name(
    form: &AddForm,
    name: Option<String>,
    has_latlon: bool,
) -> Result<(GeoTag, Option<String>), ApiError> {
    if has_latlon {
        return Err(invalid("lat and lon need utm_east and utm_north"));
    }
    let missing = || {
        invalid(
            "no position: give utm_east and utm_north (UTM metres; optional utm_zone, lat, lon), \
             or a name (or image file name) following @utm_east@utm_north@zone@band@lat@lon@.jpg",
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
    let tag = GeoTag::parse_file_name(&source).map_err(|e| {
        let mut err = missing();
        err.message = format!("{} (the name does not parse: {e})", err.message);
        err
    })?;
    Ok((tag, name))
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

    #[test]
    fn geotags_from_fields_or_from_the_name() {
        let (t, n) = geotag_and_name(&form(
            &[
                ("utm_east", "500000.5"),
                ("utm_north", "4649776"),
                ("utm_zone", "33T"),
                ("lat", "41.9"),
                ("lon", "12.5"),
                ("name", "a.jpg"),
            ],
            None,
        ))
        .unwrap();
        assert_eq!((t.east, t.north, t.lat), (500000.5, 4649776.0, Some(41.9)));
        assert_eq!(t.zone.unwrap().to_string(), "33T");
        assert_eq!(n.as_deref(), Some("a.jpg"));
        let (t, n) = geotag_and_name(&form(&[], Some("dir/@10@20@33@T@@@x.jpg"))).unwrap();
        assert_eq!((t.east, t.north), (10.0, 20.0));
        assert_eq!(n.as_deref(), Some("@10@20@33@T@@@x.jpg"));
        let (t, _) = geotag_and_name(&form(&[("name", "@1@2@.png")], None)).unwrap();
        assert_eq!((t.east, t.north, t.zone), (1.0, 2.0, None));
        for (pairs, file, needle) in [
            (vec![("utm_east", "1")], None, "both required"),
            (
                vec![("utm_east", "NaN"), ("utm_north", "1")],
                None,
                "finite",
            ),
            (
                vec![("utm_east", "1"), ("utm_north", "inf")],
                None,
                "finite",
            ),
            (
                vec![("utm_east", "1"), ("utm_north", "2"), ("utm_zone", "99")],
                None,
                "zone",
            ),
            (
                vec![
                    ("utm_east", "1"),
                    ("utm_north", "2"),
                    ("lat", "91"),
                    ("lon", "0"),
                ],
                None,
                "lat",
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
                (StatusCode::BAD_REQUEST, "invalid_field")
            );
            assert!(e.message.contains(needle), "{pairs:?}: {}", e.message);
        }
    }
}
