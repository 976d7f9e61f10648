//! Query-string parameters of the localization routes. Unknown parameters are refused, so
//! that a typo (`K=5`, `test-metod=...`) does not go unnoticed.

use crate::index::SearchParams;
use crate::query::test_time::{TestMethod, TestTimeOptions};
use crate::server::config::{Limits, Search};
use crate::server::http::errors::ApiError;
use crate::server::state::near::{self, Near};
use axum::http::StatusCode;

/// What `POST /localize` takes in its query string.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LocalizeParams {
    /// Candidates to return.
    pub k: usize,
    /// Test-time method and majority weight (those of `vgloc eval --test-method`).
    pub test: TestTimeOptions,
    /// `nprobe` and `ef_search` (the server's `[search]` defaults unless given).
    pub search: SearchParams,
    /// The geographic prior `near=LAT,LON&radius_m=R`, when given.
    pub near: Option<Near>,
}

/// Largest `majority_weight`: a vote then outweighs any distance of unit descriptors (at
/// most 4), so larger weights rank alike; beyond f32's range they would be infinite.
pub const MAX_MAJORITY_WEIGHT: f64 = 1000.0;

/// Which route's parameters are parsed: `/localize-seq` takes no test method.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Route {
    /// `POST /localize`: k, nprobe, ef_search, test_method, majority_weight.
    Image,
    /// `POST /localize-seq`: k, nprobe, ef_search.
    Sequence,
}

/// A search knob of a request: an integer between 1 and its configured maximum.
fn knob(key: &str, value: &str, max: usize) -> Result<usize, ApiError> {
    value
        .parse::<usize>()
        .ok()
        .filter(|v| (1..=max).contains(v))
        .ok_or_else(|| {
            ApiError::bad_param(format!(
                "{key} must be an integer between 1 and {max} (search.max_{key}); got {:?}",
                shown(value)
            ))
        })
}

/// The `key=value` pairs of `query`, percent- and `+`-decoded as any HTTP client encodes
/// them (`k=%31` is `k=1`; a key without `=` has an empty value).
pub(super) fn pairs(query: Option<&str>) -> impl Iterator<Item = (String, String)> + '_ {
    form_urlencoded::parse(query.unwrap_or("").as_bytes())
        .map(|(k, v)| (k.into_owned(), v.into_owned()))
}

/// At most 40 characters of client text, for messages.
pub(super) fn shown(s: &str) -> String {
    s.chars().take(40).collect()
}

/// 400 `unknown_parameter` for `key`; `known` lists the route's parameters.
pub(super) fn unknown(key: &str, known: &str) -> ApiError {
    ApiError::new(
        StatusCode::BAD_REQUEST,
        "unknown_parameter",
        format!("unknown query parameter {:?}; {known}", shown(key)),
    )
}

/// 400 when `key` was already given (`slot` is set).
pub(super) fn once<T>(slot: &Option<T>, key: &str) -> Result<(), ApiError> {
    if slot.is_some() {
        return Err(ApiError::bad_param(format!(
            "{key} is given more than once"
        )));
    }
    Ok(())
}

/// One `k` value: 0, not a number or above `max_k` → 400.
fn k_value(value: &str, limits: &Limits) -> Result<usize, ApiError> {
    let range = || format!("k must be an integer between 1 and {}", limits.max_k);
    let v: u64 = value
        .parse()
        .map_err(|_| ApiError::bad_param(format!("{}; got {:?}", range(), shown(value))))?;
    if v == 0 {
        return Err(ApiError::bad_param(format!("{}; got 0", range())));
    }
    if v > limits.max_k as u64 {
        return Err(ApiError::bad_param(format!(
            "k={v} exceeds the maximum k of {} (limits.max_k)",
            limits.max_k
        )));
    }
    Ok(v as usize)
}

/// `k`, `nprobe` and `ef_search` (defaults from `[search]`, at most its maxima) and, for
/// [`Route::Image`], `test_method` (default `hard_resize`; the names of `vgloc eval
/// --test-method`) and `majority_weight` (≥ 0, used by `majority_voting` only; default that
/// of `vgloc eval`).
pub fn parse_localize(
    query: Option<&str>,
    limits: &Limits,
    search: &Search,
    route: Route,
) -> Result<LocalizeParams, ApiError> {
    let (mut k, mut method, mut weight) = (None, None, None);
    let (mut nprobe, mut ef) = (None, None);
    let (mut point, mut radius) = (None, None);
    for (key, value) in pairs(query) {
        let (key, value) = (key.as_str(), value.as_str());
        match key {
            "k" => {
                once(&k, key)?;
                k = Some(k_value(value, limits)?);
            }
            "nprobe" => {
                once(&nprobe, key)?;
                nprobe = Some(knob(key, value, search.max_nprobe)?);
            }
            "ef_search" => {
                once(&ef, key)?;
                ef = Some(knob(key, value, search.max_ef_search)?);
            }
            "near" => {
                once(&point, key)?;
                point = Some(near::parse_point(value)?);
            }
            "radius_m" => {
                once(&radius, key)?;
                radius = Some(near::parse_radius(value)?);
            }
            "test_method" if route == Route::Image => {
                once(&method, key)?;
                let m: TestMethod = value.parse().map_err(|e: anyhow::Error| {
                    ApiError::bad_param(if value.chars().count() <= 40 {
                        format!("test_method: {e}")
                    } else {
                        format!(
                            "test_method: {:?}... is not a test method: expected one of {}",
                            shown(value),
                            TestMethod::ALL.map(TestMethod::name).join(", ")
                        )
                    })
                })?;
                method = Some(m);
            }
            "majority_weight" if route == Route::Image => {
                once(&weight, key)?;
                let w = value
                    .parse::<f64>()
                    .ok()
                    .filter(|w| (0.0..=MAX_MAJORITY_WEIGHT).contains(w))
                    .ok_or_else(|| {
                        ApiError::bad_param(format!(
                            "majority_weight must be a number ≥ 0 and ≤ {MAX_MAJORITY_WEIGHT}; got {:?}",
                            shown(value)
                        ))
                    })?;
                weight = Some(w as f32);
            }
            _ => return Err(unknown(
                key,
                match route {
                    Route::Image => {
                        "the parameters are k, nprobe, ef_search, near, radius_m, test_method and \
                         majority_weight"
                    }
                    Route::Sequence => "the parameters are k, nprobe, ef_search, near and radius_m",
                },
            )),
        }
    }
    // A majority_weight beside another method is checked but has no effect, as nprobe has
    // none on an index without inverted lists: every parameter at its documented default
    // (majority_weight=0.01 with test_method=hard_resize) must be a valid request.
    let defaults = TestTimeOptions::default();
    let method = method.unwrap_or(defaults.method);
    Ok(LocalizeParams {
        k: k.unwrap_or(limits.default_k),
        test: TestTimeOptions {
            method,
            majority_weight: weight.unwrap_or(defaults.majority_weight),
        },
        search: SearchParams {
            nprobe: nprobe.unwrap_or(search.nprobe),
            ef_search: ef.unwrap_or(search.ef_search),
        },
        near: near::combine(point, radius)?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn k_is_defaulted_capped_and_checked() {
        let l = Limits::default();
        let parse_k = |q: Option<&str>, l: &Limits| {
            parse_localize(q, l, &Search::default(), Route::Sequence).map(|p| p.k)
        };
        assert_eq!(parse_k(None, &l).unwrap(), l.default_k);
        assert_eq!(parse_k(Some("k=3"), &l).unwrap(), 3);
        assert_eq!(parse_k(Some("k=100"), &l).unwrap(), 100);
        for (q, code, needle) in [
            ("k=0", "invalid_parameter", "between 1 and 100"),
            ("k=101", "invalid_parameter", "maximum k of 100"),
            ("k=-1", "invalid_parameter", "between 1 and 100"),
            ("k=99999999999999999999999", "invalid_parameter", "between"),
            ("k=", "invalid_parameter", "between"),
            ("k=2&k=3", "invalid_parameter", "more than once"),
            ("K=3", "unknown_parameter", "\"K\""),
        ] {
            let e = parse_k(Some(q), &l).unwrap_err();
            assert_eq!((e.status, e.code), (StatusCode::BAD_REQUEST, code), "{q}");
            assert!(e.message.contains(needle), "{q}: {}", e.message);
        }
    }

    #[test]
    fn query_strings_are_percent_decoded() {
        let (l, s) = (Limits::default(), Search::default());
        let p = |q| parse_localize(Some(q), &l, &s, Route::Image);
        assert_eq!(p("k=%31").unwrap().k, 1);
        assert_eq!(p("%6B=2&test_method=five%5Fcrops").unwrap().k, 2);
        let m = p("test_method=majority_voting&majority_weight=%2B0.5").unwrap();
        assert_eq!(m.test.majority_weight, 0.5);
        let near = p("near=45.5%2C9&radius_m=10").unwrap().near.unwrap();
        assert_eq!((near.lat, near.lon, near.radius_m), (45.5, 9.0, 10.0));
        assert_eq!(p("k=1%").unwrap_err().code, "invalid_parameter");
    }

    #[test]
    fn test_methods_are_parsed_like_the_cli() {
        let l = Limits::default();
        let (q, search) = (Search::default(), Search::default());
        let p = parse_localize(None, &l, &Search::default(), Route::Image).unwrap();
        assert_eq!((p.k, p.test), (l.default_k, TestTimeOptions::default()));
        for m in TestMethod::ALL {
            let p = parse_localize(Some(&format!("test_method={m}&k=4")), &l, &q, Route::Image)
                .unwrap();
            assert_eq!((p.k, p.test.method), (4, m));
        }
        let p = parse_localize(
            Some("test_method=majority_voting&majority_weight=0.5"),
            &l,
            &q,
            Route::Image,
        );
        assert_eq!(p.unwrap().test.majority_weight, 0.5);
        // Beside another method the weight is checked, and has no effect.
        let p = parse_localize(Some("majority_weight=0.25"), &l, &q, Route::Image).unwrap();
        assert_eq!(p.test.method, TestMethod::HardResize);
        for (q, code, needle) in [
            (
                "test_method=ten_crops",
                "invalid_parameter",
                "majority_voting",
            ),
            (
                "test_method=five_crops&test_method=x",
                "invalid_parameter",
                "more than once",
            ),
            ("majority_weight=-0.1", "invalid_parameter", "≥ 0"),
            (
                "test_method=majority_voting&majority_weight=-1",
                "invalid_parameter",
                "≥ 0",
            ),
            (
                "test_method=majority_voting&majority_weight=NaN",
                "invalid_parameter",
                "≥ 0",
            ),
            ("k=0&test_method=five_crops", "invalid_parameter", "between"),
            ("testmethod=five_crops", "unknown_parameter", "test_method"),
        ] {
            let e = parse_localize(Some(q), &l, &search, Route::Image).unwrap_err();
            assert_eq!((e.status, e.code), (StatusCode::BAD_REQUEST, code), "{q}");
            assert!(e.message.contains(needle), "{q}: {}", e.message);
        }
        let e = parse_localize(Some("test_method=five_crops"), &l, &search, Route::Sequence)
            .unwrap_err();
        assert_eq!(e.code, "unknown_parameter");
    }

    #[test]
    fn search_knobs_default_to_the_config_and_are_bounded() {
        let l = Limits::default();
        let search = Search {
            nprobe: 8,
            ef_search: 32,
            max_nprobe: 64,
            max_ef_search: 128,
        };
        let p = parse_localize(None, &l, &search, Route::Sequence).unwrap();
        assert_eq!((p.search.nprobe, p.search.ef_search), (8, 32));
        let p = parse_localize(Some("nprobe=64&ef_search=5&k=2"), &l, &search, Route::Image);
        let p = p.unwrap();
        assert_eq!((p.k, p.search.nprobe, p.search.ef_search), (2, 64, 5));
        for (q, needle) in [
            ("nprobe=0", "between 1 and 64"),
            ("nprobe=65", "search.max_nprobe"),
            ("ef_search=abc", "between 1 and 128"),
            ("nprobe=2&nprobe=3", "more than once"),
        ] {
            let e = parse_localize(Some(q), &l, &search, Route::Image).unwrap_err();
            assert_eq!(e.code, "invalid_parameter", "{q}");
            assert!(e.message.contains(needle), "{q}: {}", e.message);
        }
        // The sequence route has no test method.
        let e = parse_localize(Some("test_method=five_crops"), &l, &search, Route::Sequence);
        assert_eq!(e.unwrap_err().code, "unknown_parameter");
    }
}
