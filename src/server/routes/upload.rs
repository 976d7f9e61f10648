//! The form of `POST /v1/images`: reading the `image` part and the text fields, and the
//! checks on a client-chosen name. The position the fields give: [`super::position`].

use crate::server::http::errors::ApiError;
use axum::body::Bytes;
use axum::extract::Request;
use axum::http::StatusCode;
use std::collections::BTreeMap;

/// Text fields `POST /v1/images` reads (besides the `image` part).
pub const ADD_FIELDS: [&str; 6] = ["utm_east", "utm_north", "utm_zone", "lat", "lon", "name"];

/// Longest accepted `name`, in characters (as JSON Schema's `maxLength` counts).
const MAX_NAME: usize = 200;

pub(super) fn invalid(message: impl Into<String>) -> ApiError {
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
    let bad = super::request_body::bad_multipart;
    let mut multipart = super::request_body::multipart_of(parts, bytes).await?;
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
