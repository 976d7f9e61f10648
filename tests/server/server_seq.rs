//! `POST /localize-seq` and single images on sequence databases (`cat` and `mean`, F = 3,
//! over the shared synthetic city).

use crate::common;

use common::{http::*, server::*, spec::*};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::OnceLock;

/// Frames per sequence of the sequence database.
const SEQ_LEN: usize = 3;
/// `limits.max_seq_frames` of the sequence server: small, so "too many" is cheap.
const SEQ_MAX_FRAMES: usize = 5;

/// A `cat` sequence database (GeM per frame, F = 3) over the fixture's city: the
/// aggregator whose descriptor grows with F, so serving it exercises the sequence warm-up
/// and the exact frame count.
fn seq_fixture() -> &'static (PathBuf, vgloc::sequence::SeqDatabase) {
    static S: OnceLock<(PathBuf, vgloc::sequence::SeqDatabase)> = OnceLock::new();
    S.get_or_init(|| seq_database(vgloc::sequence::SeqAggregator::Cat, SEQ_LEN))
}

/// A `mean` sequence database (F = 3) over the same city: any number of query frames.
fn mean_fixture() -> &'static (PathBuf, vgloc::sequence::SeqDatabase) {
    static S: OnceLock<(PathBuf, vgloc::sequence::SeqDatabase)> = OnceLock::new();
    S.get_or_init(|| seq_database(vgloc::sequence::SeqAggregator::Mean, SEQ_LEN))
}

fn seq_server() -> SocketAddr {
    static S: OnceLock<SocketAddr> = OnceLock::new();
    *S.get_or_init(|| {
        let mut cfg = test_config();
        cfg.db = Some(seq_fixture().0.clone());
        cfg.limits.max_seq_frames = SEQ_MAX_FRAMES;
        start(cfg)
    })
}

fn frames_form(frames: &[Vec<u8>]) -> (String, Vec<u8>) {
    let fields: Vec<(&str, &[u8])> = frames.iter().map(|b| ("frame", b.as_slice())).collect();
    multipart(&fields)
}

#[test]
fn a_database_sequence_comes_back_at_rank_1() {
    let (_, sdb) = seq_fixture();
    let addr = seq_server();
    let n = sdb.db.len();
    assert!(n > 5, "{n} sequences");
    for i in [0, n / 2, n - 1] {
        let frames = sdb.frames_of(i);
        let bytes: Vec<Vec<u8>> = frames.iter().map(|r| read(&r.path)).collect();
        let (ct, body) = frames_form(&bytes);
        let r = post(addr, "/localize-seq?k=3", Some(&ct), &body);
        assert_eq!(r.status, 200, "{}", r.text());
        conforms("post", Some("/localize-seq"), &r);
        let v = r.json();
        assert_eq!(v["candidates"].as_array().unwrap().len(), 3);
        let top = &v["candidates"][0];
        assert_eq!(
            (top["rank"].as_u64(), top["id"].as_u64()),
            (Some(1), Some(i as u64))
        );
        assert!(top["score"].as_f64().unwrap() > 0.999, "{top}");
        let centre = &sdb.db.meta.records[i];
        assert_eq!(top["centre_path"], public(&centre.path));
        assert_eq!(top["utm_east"].as_f64().unwrap(), centre.tag.east);
        assert_eq!(top["lat"].as_f64(), centre.tag.lat);
        assert_eq!(v["estimate"]["utm_north"], top["utm_north"]);
        let got: Vec<&str> = top["frames"]
            .as_array()
            .unwrap()
            .iter()
            .map(|f| f["path"].as_str().unwrap())
            .collect();
        let want: Vec<String> = frames.iter().map(|r| public(&r.path)).collect();
        assert_eq!(got, want);
        assert_eq!(top["frames"][1]["id"], sdb.seq.sequences[i][1]);
    }
    let v = get(addr, "/v1/info");
    conforms("get", Some("/v1/info"), &v);
    let v = v.json();
    assert_eq!(v["sequence"]["aggregator"], "cat");
    assert_eq!(v["sequence"]["frames_per_sequence"], SEQ_LEN);
    assert_eq!(v["descriptor_dim"], sdb.db.meta.dim);
    assert_eq!(v["limits"]["max_seq_frames"], SEQ_MAX_FRAMES);
    let m = get(addr, "/metrics").text();
    assert!(
        m.contains("vgloc_seq_stage_duration_seconds_count{stage=\"extract\"}"),
        "{m}"
    );
    assert!(m.contains("route=\"/localize-seq\",status=\"200\""), "{m}");
}

/// name, query string, Content-Type, body, status, code, words the message must contain.
type SeqBadCase<'a> = (
    &'a str,
    &'a str,
    Option<&'a str>,
    Vec<u8>,
    u16,
    &'a str,
    Vec<&'a str>,
);

/// The bad sequence requests, with `forms` the multipart bodies (content type, bytes): an
/// image but no frame, a frame and a `k` field, too many frames, two frames, a corrupt
/// frame, a frame that is no image.
fn seq_bad_cases<'a>(jpeg: &[u8], forms: &'a [(String, Vec<u8>); 6]) -> Vec<SeqBadCase<'a>> {
    let [none, extra, many, two, bad, garb] = forms;
    vec![
        (
            "no frames",
            "",
            Some(none.0.as_str()),
            none.1.clone(),
            400,
            "missing_frames",
            vec!["\"frame\""],
        ),
        (
            "a part other than frame",
            "",
            Some(extra.0.as_str()),
            extra.1.clone(),
            400,
            "invalid_field",
            vec!["\"k\"", "query string"],
        ),
        (
            "too many frames",
            "",
            Some(many.0.as_str()),
            many.1.clone(),
            400,
            "too_many_frames",
            vec!["at most 5", "got 7"],
        ),
        (
            "wrong count for cat",
            "",
            Some(two.0.as_str()),
            two.1.clone(),
            400,
            "wrong_frame_count",
            vec!["exactly 3", "got 2"],
        ),
        (
            "corrupt frame",
            "",
            Some(bad.0.as_str()),
            bad.1.clone(),
            422,
            "corrupt_image",
            vec!["frame 2 of 3"],
        ),
        (
            "not an image",
            "",
            Some(garb.0.as_str()),
            garb.1.clone(),
            415,
            "unsupported_image_format",
            vec!["frame 3 of 3"],
        ),
        (
            "raw image body",
            "",
            Some("image/jpeg"),
            jpeg.to_vec(),
            415,
            "unsupported_media_type",
            vec!["multipart"],
        ),
        (
            "no content type",
            "",
            None,
            jpeg.to_vec(),
            415,
            "unsupported_media_type",
            vec![],
        ),
        (
            "not multipart",
            "",
            Some(two.0.as_str()),
            b"just some text".to_vec(),
            400,
            "bad_multipart",
            vec![],
        ),
        (
            "k=0",
            "?k=0",
            Some(none.0.as_str()),
            vec![],
            400,
            "invalid_parameter",
            vec![],
        ),
    ]
}

#[test]
fn bad_sequences_get_the_documented_error_and_the_server_keeps_answering() {
    let (_, sdb) = seq_fixture();
    let addr = seq_server();
    let good: Vec<Vec<u8>> = sdb.frames_of(1).iter().map(|r| read(&r.path)).collect();
    let jpeg = good[0].clone();
    let mut corrupt = good.clone();
    corrupt[1] = jpeg[..jpeg.len() / 2].to_vec();
    let mut garbage = good.clone();
    garbage[2] = random_bytes(500);
    // Another part beside the frames is refused (it was ignored before).
    let forms = [
        multipart(&[("image", &jpeg)]),
        multipart(&[("frame", &jpeg), ("k", b"3")]),
        frames_form(&vec![jpeg.clone(); SEQ_MAX_FRAMES + 2]),
        frames_form(&good[..2]),
        frames_form(&corrupt),
        frames_form(&garbage),
    ];
    let cases = seq_bad_cases(&jpeg, &forms);
    for (name, query, ct, body, status, code, words) in cases {
        let r = post(addr, &format!("/localize-seq{query}"), ct, &body);
        assert_eq!(
            (r.status, r.code().as_str()),
            (status, code),
            "{name}: {}",
            r.text()
        );
        let msg = r.json()["error"]["message"].as_str().unwrap().to_string();
        for w in words {
            assert!(msg.contains(w), "{name}: {msg:?} lacks {w:?}");
        }
        conforms("post", Some("/localize-seq"), &r);
        assert_alive(addr);
    }
    // One image against a cat database of 3-frame sequences: refused, pointing to the route.
    let r = post(addr, "/localize", Some("image/jpeg"), &jpeg);
    assert_eq!(
        (r.status, r.code().as_str()),
        (409, "needs_sequence"),
        "{}",
        r.text()
    );
    assert!(r.text().contains("/localize-seq"));
    conforms("post", Some("/localize"), &r);
    // A single-image database has no sequences to match.
    let (ct, body) = frames_form(&good);
    let r = post(main_server(), "/localize-seq", Some(&ct), &body);
    assert_eq!(
        (r.status, r.code().as_str()),
        (409, "not_a_sequence_database"),
        "{}",
        r.text()
    );
    conforms("post", Some("/localize-seq"), &r);
    assert_alive(main_server());
    // Still answering real sequences.
    let r = post(addr, "/localize-seq", Some(&ct), &body);
    assert_eq!(r.status, 200, "{}", r.text());
    assert_eq!(r.json()["candidates"][0]["id"], 1);
}

#[test]
fn a_mean_sequence_database_takes_any_frame_count_mixed_sizes_and_single_images() {
    let (path, sdb) = mean_fixture();
    let mut cfg = test_config();
    cfg.db = Some(path.clone());
    let addr = start(cfg);
    let i = sdb.db.len() / 2;
    let frames = sdb.frames_of(i);
    let bytes: Vec<Vec<u8>> = frames.iter().map(|r| read(&r.path)).collect();
    // Mixed sizes are accepted: each frame is resized to the network input.
    let mut mixed = bytes.clone();
    let small = image::open(&frames[0].path).unwrap().thumbnail(64, 48);
    mixed[0].clear();
    small
        .write_to(
            &mut std::io::Cursor::new(&mut mixed[0]),
            image::ImageFormat::Png,
        )
        .unwrap();
    for (name, sent) in [
        ("F frames", bytes.clone()),
        ("mixed sizes", mixed),
        ("5 frames", {
            let mut v = bytes.clone();
            v.extend(bytes[..2].iter().cloned());
            v
        }),
    ] {
        let (ct, body) = frames_form(&sent);
        let r = post(addr, "/localize-seq", Some(&ct), &body);
        assert_eq!(r.status, 200, "{name}: {}", r.text());
        conforms("post", Some("/localize-seq"), &r);
        if name == "F frames" {
            assert_eq!(r.json()["candidates"][0]["id"], i);
        }
    }
    // One image on a mean sequence database: a one-frame sequence (im2seq) via /localize.
    let r = post(addr, "/localize", Some("image/jpeg"), &bytes[1]);
    assert_eq!(r.status, 200, "{}", r.text());
    conforms("post", Some("/localize"), &r);
    let v = r.json();
    assert!(v["candidates"][0]["id"].as_u64().unwrap() < sdb.db.len() as u64);
    assert_eq!(
        get(addr, "/v1/info").json()["sequence"]["query_frames"],
        "1 or more"
    );
    assert_alive(addr);
}
