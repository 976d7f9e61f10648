//! The `[ui]` section of the configuration: the web page's map tiles and whether it may
//! show the database images.

use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};

/// `[ui]` of the configuration.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct UiConfig {
    /// Answer `GET /v1/images/{id}` (database images and thumbnails); off by default, as it
    /// hands out the files the database was built from.
    pub serve_images: bool,
    /// Map tiles, a URL with `{z}`, `{x}` and `{y}` (and optionally `{s}`); without one the
    /// page draws in local UTM metres.
    pub tile_url: Option<String>,
    /// Attribution shown on the map for `tile_url` (most tile sources require one).
    pub tile_attribution: Option<String>,
}

impl UiConfig {
    /// Checks `tile_url`: http(s) or a path on this server, with `{z}`, `{x}` and `{y}`.
    pub fn validate(&self) -> Result<()> {
        if let Some(url) = &self.tile_url {
            let scheme_ok = ["http://", "https://", "/"]
                .iter()
                .any(|p| url.starts_with(p));
            if !scheme_ok || !["{z}", "{x}", "{y}"].iter().all(|p| url.contains(p)) {
                bail!(
                    "ui.tile_url = {url:?} must start with http://, https:// or / and contain \
                     {{z}}, {{x}} and {{y}}"
                );
            }
        }
        Ok(())
    }

    /// The origin (`scheme://host[:port]`) of an absolute `tile_url`, for the page's
    /// Content-Security-Policy.
    pub(crate) fn tile_origin(&self) -> Option<&str> {
        let url = self.tile_url.as_deref()?;
        let rest = url.split_once("://")?.1;
        let host_end = rest.find('/').unwrap_or(rest.len());
        Some(&url[..url.len() - rest.len() + host_end])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tile_urls_are_checked_and_their_origin_found() {
        let ui = |u: &str| UiConfig {
            tile_url: Some(u.into()),
            ..Default::default()
        };
        let ok = ui("https://tiles.example:8443/{z}/{x}/{y}.png");
        ok.validate().unwrap();
        assert_eq!(ok.tile_origin(), Some("https://tiles.example:8443"));
        ui("/tiles/{z}/{x}/{y}.png").validate().unwrap();
        assert_eq!(ui("/tiles/{z}/{x}/{y}.png").tile_origin(), None);
        for bad in [
            "ftp://x/{z}/{x}/{y}",
            "https://x/{z}/{x}.png",
            "javascript:{z}{x}{y}",
        ] {
            let e = ui(bad).validate().unwrap_err().to_string();
            assert!(e.contains("ui.tile_url"), "{bad}: {e}");
        }
    }
}
