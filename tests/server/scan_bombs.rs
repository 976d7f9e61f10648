//! Progressive JPEG scan bombs against the real `vgloc serve` binary (issue 35): a flat
//! 2048 × 2048 progressive JPEG with its last scan repeated 20,000 times (about 1 MB)
//! took 45 s of a core to decode to the end, and three of them starved every other
//! request until the 30 s timeout. Now the scans are counted before decoding
//! (`limits.max_jpeg_scans`, 422 `too_many_scans`), a request that times out stops its
//! decode, and heavy decodes leave an extraction slot to ordinary photos.

use crate::common;

use common::child::ChildServer;
use common::jpeg_scans::{libjpeg_encode, scan_bomb, scan_count, with_scans};
use common::{http::*, server::*, spec::*};
use std::net::SocketAddr;

fn localize_jpeg(addr: SocketAddr, body: &[u8]) -> Reply {
    post(addr, "/localize", Some("image/jpeg"), body)
}

/// A fixture query re-encoded by libjpeg, progressive (its standard progression) or
/// baseline: the same coefficients either way.
fn reencoded_query(i: usize, progressive: bool) -> Vec<u8> {
    let img = image::open(&fixture().queries[i]).unwrap().into_rgb8();
    let (w, h) = img.dimensions();
    let pixel = |x: usize, y: usize| img.get_pixel(x as u32, y as u32).0;
    libjpeg_encode(w as usize, h as usize, pixel, progressive)
}

fn assert_too_many_scans(r: &Reply, route: &str, scans: usize, max: u32) {
    assert_eq!(
        (r.status, r.code().as_str()),
        (422, "too_many_scans"),
        "{}",
        r.text()
    );
    let msg = r.json()["error"]["message"].as_str().unwrap().to_string();
    assert!(
        msg.contains(&format!("{scans} scans")) && msg.contains(&format!("limit of {max}")),
        "{msg}"
    );
    assert!(msg.contains("limits.max_jpeg_scans"), "{msg}");
    conforms("post", Some(route), r);
}

#[test]
fn scan_bombs_are_refused_before_decoding_and_real_progressive_photos_still_localize() {
    let f = fixture();
    let bomb = scan_bomb(2048, 2048, 20_000);
    assert_eq!(scan_count(&bomb), 20_000);
    assert!(bomb.len() < 2 << 20, "{} bytes", bomb.len());
    let env = [
        ("VGLOC_ADMIN_TOKEN", TOKEN),
        ("VGLOC_MAX_BODY_BYTES", "4000000"),
    ];
    let db = db_copy("scan-bombs", None);
    let mut s = ChildServer::start(&db, &env, &f.dir.join("scan-bombs.log"));
    let r = localize_jpeg(s.addr, &bomb);
    assert_too_many_scans(&r, "/localize", 20_000, 100);

    // The same file as a database image: refused, nothing added.
    let n = f.db.len() as u64;
    let zone = zone();
    let mut parts = position("500100", "4000005", &zone);
    parts.push(Part::File("image", "bomb.jpg", &bomb));
    let r = add(s.addr, &parts);
    assert_too_many_scans(&r, "/v1/images", 20_000, 100);
    assert_eq!(get(s.addr, "/v1/info").json()["database_images"], n);

    // A real progressive photo (libjpeg's progression: about 10 scans) localizes as the
    // baseline file of the same coefficients does: same candidates, same scores.
    let photo = reencoded_query(3, true);
    let scans = scan_count(&photo);
    assert!((6..=12).contains(&scans), "{scans} scans");
    let baseline = reencoded_query(3, false);
    assert_eq!(scan_count(&baseline), 1);
    let want = localize_ok(s.addr, "?k=5", "image/jpeg", &baseline)["candidates"].clone();
    let got = localize_ok(s.addr, "?k=5", "image/jpeg", &photo)["candidates"].clone();
    assert_eq!(got, want);
    // Just over the limit is refused, at the limit accepted.
    let r = localize_jpeg(s.addr, &with_scans(&photo, 101));
    assert_too_many_scans(&r, "/localize", 101, 100);
    assert_eq!(localize_jpeg(s.addr, &with_scans(&photo, 100)).status, 200);
    assert!(s.running(), "the server died");
    drop(s);

    // The limit is a setting: at 5, the progressive photo is refused, and it shows in
    // /v1/info.
    let env = [("VGLOC_MAX_JPEG_SCANS", "5")];
    let s = ChildServer::start(&db, &env, &f.dir.join("scan-bombs-5.log"));
    assert_too_many_scans(&localize_jpeg(s.addr, &photo), "/localize", scans, 5);
    let info = get(s.addr, "/v1/info").json();
    assert_eq!(info["limits"]["max_jpeg_scans"], 5, "{info}");
    // A baseline JPEG has one scan.
    assert_eq!(localize_jpeg(s.addr, &read(&f.queries[3])).status, 200);
}

#[test]
fn a_timed_out_bomb_frees_its_slot_and_photos_are_answered_beside_three_of_them() {
    let f = fixture();
    // As if an operator had raised the limit far above the bomb: what the decoder's own
    // checks (its progress monitor, the heavy lane) must then hold. 20,000 refinement
    // scans of a 2048² image decode for about 45 s on one core; the requests time out
    // after 3 s.
    // Alone: three decodes of 3 s each and a photo that must finish within its timeout.
    let _alone = common::alone();
    let bomb = scan_bomb(2048, 2048, 20_000);
    let env = [
        ("VGLOC_MAX_JPEG_SCANS", "1000000"),
        ("VGLOC_REQUEST_TIMEOUT_MS", "3000"),
        ("VGLOC_MAX_CONCURRENT", "2"),
        ("VGLOC_MAX_BODY_BYTES", "4000000"),
    ];
    let db = db_copy("scan-bombs-load", None);
    let mut s = ChildServer::start(&db, &env, &f.dir.join("scan-bombs-load.log"));
    let addr = s.addr;
    let photo = read(&f.queries[1]);
    let idle = localize_ok(addr, "?k=3", "image/jpeg", &photo);
    let bombs: Vec<_> = (0..3)
        .map(|_| {
            let bomb = bomb.clone();
            std::thread::spawn(move || localize_jpeg(addr, &bomb))
        })
        .collect();
    // Once the three are in (one decoding, two waiting for the heavy lane), an ordinary
    // photo still finds a slot: before, two bombs held both and it waited for the 504.
    wait_metric(addr, "vgloc_localize_admitted", 3.0);
    let r = post(addr, "/localize?k=3", Some("image/jpeg"), &photo);
    assert_eq!(r.status, 200, "{}", r.text());
    assert_eq!(ids(&r.json()), ids(&idle));
    for b in bombs {
        let r = b.join().unwrap();
        assert_eq!(
            (r.status, r.code().as_str()),
            (504, "timeout"),
            "{}",
            r.text()
        );
    }
    // The decodes stopped with their requests: no slot is still held (before, each ran on
    // for about 40 s more with its extraction slot).
    wait_metric(addr, "vgloc_extractions_running", 0.0);
    assert!(s.running(), "the server died");
}

#[test]
fn a_scan_bomb_in_a_database_folder_is_an_error_naming_the_file() {
    let root = common::tmp("scan-bomb-index");
    let city = root.join("city");
    common::synth(&city, "4", ["64", "96"], "7");
    let models = root.join("models");
    common::build_tiny(&models);
    let folder = city.join("images/test/database");
    let first = std::fs::read_dir(&folder)
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.extension().is_some_and(|e| e == "jpg"))
        .unwrap();
    // A database image replaced by a bomb: its name is a real geotag, only the image is bad.
    let name_ok = first.file_name().unwrap().to_str().unwrap().to_string();
    std::fs::write(&first, scan_bomb(512, 512, 20_000)).unwrap();
    let out = root.join("db.vgdb");
    let model = models.join("tiny.onnx");
    let err = common::fails(&[
        "index",
        "--model",
        common::s(&model),
        "--database",
        common::s(&city),
        "--aggregator",
        "gem",
        "--out",
        common::s(&out),
    ]);
    assert!(
        err.contains(&name_ok) && err.contains("20000 scans"),
        "{err}"
    );
    assert!(!out.exists(), "a database was written");
}
