//! Fuzz targets for every parser of outside bytes in vgloc: each takes arbitrary bytes and
//! must answer `Ok` or an error, never panic, hang or ask for unbounded memory. The same
//! targets run under AFL++ (`cargo afl`) and under the replay and mutation driver of the
//! `vgloc-fuzz` binary (the CI pass).

pub mod guard;
pub mod mutate;
pub mod seeds;
pub mod torchzip;

use axum::body::Body;
use axum::extract::Request;
use axum::http::header::CONTENT_TYPE;
use sha2::{Digest, Sha256};
use vgloc::dataset::GeoTag;
use vgloc::server::config::{Limits, Search};
use vgloc::server::params::{parse_localize, Route};
use vgloc::server::position::geotag_and_name;
use vgloc::server::request_body::{read_image, BodyKind};
use vgloc::server::seq_route::read_frames;
use vgloc::server::upload::{check_name, read_add_form};

/// Pixel cap of the decode target. The decode logic is the same for any cap; a small one
/// keeps each run fast (the server's 40 MP cap makes a valid tiny input cost a second).
pub const DECODE_MAX_PIXELS: u64 = 1 << 22;

/// Body limit of the multipart targets (fuzz inputs are far smaller).
pub const MAX_BODY: usize = 1 << 20;

/// The boundary of the multipart targets' `Content-Type`.
pub const BOUNDARY: &str = "vglocfuzz";

/// The targets, by name: what each parses.
pub const TARGETS: [(&str, &str); 13] = [
    (
        "geotag",
        "the @east@north@zone@band@lat@lon@ file-name parser",
    ),
    ("decode", "image header check and decode (JPEG, PNG, WebP)"),
    (
        "multipart",
        "the server's multipart readers: image, frames, add form + geotag fields",
    ),
    ("params", "the query string of /localize and /localize-seq"),
    (
        "vgdb",
        "the .vgdb database loader (checksum made valid), then a search",
    ),
    ("npy", "the 2-D float32/float64/int64 .npy reader"),
    (
        "pth",
        "the PyTorch checkpoint reader (zip and legacy pickle layouts)",
    ),
    ("modelcard", "the model sidecar JSON"),
    (
        "groundtruth",
        "the VPR-Bench ground-truth .npy (object array pickle)",
    ),
    (
        "pickle",
        "the VPR-Bench ground truth's pickle, behind a valid .npy header",
    ),
    (
        "checkpoint",
        "load_checkpoint's parser: torch zip, legacy .pth, Lightning .ckpt, .safetensors",
    ),
    ("safetensors", "the .safetensors reader"),
    (
        "pthpickle",
        "a checkpoint's data.pkl (the pickle machine and its refusals), in a valid torch zip",
    ),
];

/// Runs target `name` on `data`; `false` for an unknown name.
pub fn run(name: &str, data: &[u8]) -> bool {
    match name {
        "geotag" => geotag(data),
        "decode" => decode(data),
        "multipart" => multipart(data),
        "params" => params(data),
        "vgdb" => vgdb(data),
        "npy" => npy(data),
        "pth" => state_dict(vgloc::model::pth::parse_pth(data)),
        "checkpoint" => state_dict(vgloc::model::pth::parse_checkpoint(data).map(|(sd, _)| sd)),
        "safetensors" => state_dict(vgloc::model::pth::parse_safetensors(data)),
        "pthpickle" => state_dict(vgloc::model::pth::parse_pth(&torchzip::with_pickle(data))),
        "modelcard" => {
            if let Ok(text) = std::str::from_utf8(data) {
                let _ = vgloc::model::ModelCard::parse(text);
            }
        }
        "groundtruth" => {
            let _ = vgloc::sequence::vprbench::parse_ground_truth(data);
        }
        "pickle" => {
            let _ = vgloc::sequence::vprbench::parse_ground_truth(&object_npy(data));
        }
        "selftest" => selftest(data),
        _ => return false,
    }
    true
}

/// Not a parser: proves the drivers catch what they look for (`panic`, `oom`, `hang`).
fn selftest(data: &[u8]) {
    match data {
        b"panic" => panic!("selftest panic"),
        b"oom" => {
            let big = vec![1u8; guard::DEFAULT_MEMORY_LIMIT + 1];
            std::hint::black_box(big);
        }
        // A parser stuck in a loop: it burns CPU time.
        b"hang" => loop {
            std::hint::spin_loop();
        },
        _ => {}
    }
}

/// Lowercase hex SHA-256 of `data` (names of saved findings and corpus files).
pub fn hex_digest(data: &[u8]) -> String {
    Sha256::digest(data)
        .iter()
        .take(12)
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// Whatever a checkpoint reader returns holds, for every tensor, as many values as its
/// shape says.
fn state_dict(sd: anyhow::Result<vgloc::model::pth::StateDict>) {
    for (name, t) in sd.iter().flatten() {
        assert_eq!(t.data.len(), t.shape.iter().product::<usize>(), "{name}");
    }
}

fn geotag(data: &[u8]) {
    let Ok(name) = std::str::from_utf8(data) else {
        return;
    };
    if let Ok(tag) = GeoTag::parse_file_name(name) {
        assert!(tag.east.is_finite() && tag.north.is_finite(), "{tag:?}");
        if let Some(z) = tag.zone {
            assert!((1..=60).contains(&z.number), "{tag:?}");
        }
        assert_eq!(tag.lat.is_some(), tag.lon.is_some(), "{tag:?}");
        // Whatever parses obeys every geotag rule (nothing impossible gets in).
        assert!(tag.check().is_ok(), "{tag:?}");
    }
}

fn decode(data: &[u8]) {
    if let Ok(img) = vgloc::query::decode::decode_image(data, DECODE_MAX_PIXELS) {
        let (w, h) = img.dimensions();
        assert!(w > 0 && h > 0 && w as u64 * h as u64 <= DECODE_MAX_PIXELS);
    }
}

thread_local! {
    static RUNTIME: tokio::runtime::Runtime = tokio::runtime::Builder::new_current_thread()
        .build()
        .expect("a current-thread tokio runtime");
}

fn multipart_request(body: &[u8]) -> Request {
    Request::builder()
        .method("POST")
        .uri("/")
        .header(
            CONTENT_TYPE,
            format!("multipart/form-data; boundary={BOUNDARY}"),
        )
        .body(Body::from(body.to_vec()))
        .expect("a valid request")
}

/// The first byte picks the reader (image, frames, add form); the rest is the body.
fn multipart(data: &[u8]) {
    let Some((&which, body)) = data.split_first() else {
        return;
    };
    let req = multipart_request(body);
    RUNTIME.with(|rt| {
        rt.block_on(async {
            match which % 3 {
                0 => {
                    let _ = read_image(req, BodyKind::Multipart, MAX_BODY).await;
                }
                1 => {
                    if let Ok(frames) = read_frames(req, MAX_BODY, 16).await {
                        assert!(!frames.is_empty() && frames.len() <= 16);
                    }
                }
                _ => {
                    if let Ok(form) = read_add_form(req, MAX_BODY).await {
                        if let Some(name) = form.fields.get("name") {
                            let _ = check_name(name);
                        }
                        let _ = geotag_and_name(&form);
                    }
                }
            }
        })
    });
}

fn params(data: &[u8]) {
    let Some((&which, rest)) = data.split_first() else {
        return;
    };
    let Ok(query) = std::str::from_utf8(rest) else {
        return;
    };
    let route = if which % 2 == 0 {
        Route::Image
    } else {
        Route::Sequence
    };
    let (limits, search) = (Limits::default(), Search::default());
    if let Ok(p) = parse_localize(Some(query), &limits, &search, route) {
        assert!(p.k >= 1 && p.k <= limits.max_k, "k = {}", p.k);
        assert!(p.search.nprobe <= search.max_nprobe && p.search.ef_search <= search.max_ef_search);
    }
}

/// The input is a database file without its SHA-256 trailer: the trailer is appended, so
/// that mutations reach the parser behind the checksum.
fn vgdb(data: &[u8]) {
    let file = [data, Sha256::digest(data).as_slice()].concat();
    let Ok(db) = vgloc::index::store::Database::from_bytes(&file) else {
        return;
    };
    let dim = db.meta.dim;
    if dim <= 4096 {
        let query: Vec<f32> = (0..dim).map(|i| 1.0 / (1 + i) as f32).collect();
        if let Ok(hits) = db.search(&query, 5) {
            assert!(hits.len() == 1 && hits[0].len() <= 5);
        }
    }
}

fn npy(data: &[u8]) {
    for array in [
        vgloc::index::npy::parse_f32(data).map(|a| (a.data.len(), a.rows, a.cols)),
        vgloc::index::npy::parse_i64(data).map(|a| (a.data.len(), a.rows, a.cols)),
    ]
    .into_iter()
    .flatten()
    {
        assert_eq!(array.0, array.1 * array.2);
    }
}

/// A `.npy` header for a (N, 2) object array in front of `pickle`, N the input's first
/// byte, so that mutations of the pickle are not stopped by the header.
pub fn object_npy(pickle: &[u8]) -> Vec<u8> {
    let rows = pickle.first().map_or(0, |b| *b as usize);
    let body = pickle.get(1..).unwrap_or_default();
    let dict = format!("{{'descr': '|O', 'fortran_order': False, 'shape': ({rows}, 2), }}\n");
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend_from_slice(&(dict.len() as u16).to_le_bytes());
    out.extend_from_slice(dict.as_bytes());
    out.extend_from_slice(body);
    out
}
