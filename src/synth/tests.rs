//! Tests of the synthetic city: determinism, file names, positives and difficulty.

use super::*;

fn small(seed: u64, places: usize) -> SynthConfig {
    SynthConfig {
        seed,
        places,
        height: 120,
        width: 160,
        ..SynthConfig::default()
    }
}

/// Local parser of the standard file name (the dataset module has the real one).
fn parse(name: &str) -> (f64, f64, u8, char, f64, f64, String) {
    let f: Vec<&str> = name.split('@').collect();
    assert_eq!(f.len(), 15, "{name}");
    assert_eq!(f[14], ".jpg");
    (
        f[1].parse().unwrap(),
        f[2].parse().unwrap(),
        f[3].parse().unwrap(),
        f[4].chars().next().unwrap(),
        f[5].parse().unwrap(),
        f[6].parse().unwrap(),
        f[7].to_string(),
    )
}

#[test]
fn rendering_is_deterministic_and_seeded() {
    let cfg = small(3, 12);
    let (a, pa) = render_place(&cfg, 5, None);
    let (b, pb) = render_place(&cfg, 5, None);
    assert_eq!(a.as_raw(), b.as_raw());
    assert_eq!(pa, pb);
    let (q1, _) = render_place(&cfg, 5, Some(0));
    let (q2, _) = render_place(&cfg, 5, Some(0));
    assert_eq!(q1.as_raw(), q2.as_raw());
    assert_ne!(a.as_raw(), q1.as_raw());
    let (c, _) = render_place(&small(4, 12), 5, None);
    assert_ne!(a.as_raw(), c.as_raw());
    // The image size follows the config.
    assert_eq!((a.width(), a.height()), (160, 120));
}

#[test]
fn config_is_validated() {
    assert!(SynthConfig::default().validate().is_ok());
    let bad = [
        SynthConfig {
            places: 0,
            ..small(0, 1)
        },
        SynthConfig {
            width: 31,
            ..small(0, 1)
        },
        SynthConfig {
            height: 5000,
            ..small(0, 1)
        },
        SynthConfig {
            distractor_fraction: -0.1,
            ..small(0, 1)
        },
        SynthConfig {
            distractor_fraction: f32::NAN,
            ..small(0, 1)
        },
        SynthConfig {
            jpeg_quality: 0,
            ..small(0, 1)
        },
    ];
    for c in bad {
        let e = c.validate().unwrap_err().to_string();
        assert!(e.starts_with("synth: "), "{e}");
    }
    assert!(try_render_place(&small(0, 4), 4 + small(0, 4).distractors(), None).is_err());
    assert!(try_render_place(&small(0, 4), 4, Some(0)).is_err());
}

#[test]
fn generate_writes_a_parseable_city_with_positives() {
    let dir = std::env::temp_dir().join(format!("vgloc-synth-test-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let cfg = SynthConfig {
        queries_per_place: 2,
        width: 64,
        height: 48,
        ..small(11, 30)
    };
    let sum = generate(&cfg, &dir, false).unwrap();
    assert_eq!(sum.database, cfg.database_size());
    assert_eq!(sum.database, 30 + 9);
    assert_eq!(sum.queries, 60);
    let read = |sub: &str| -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(dir.join("images/test").join(sub))
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .collect();
        v.sort();
        v
    };
    let (db, q) = (read("database"), read("queries"));
    assert_eq!((db.len(), q.len()), (sum.database, sum.queries));
    let meta: SynthConfig =
        serde_json::from_str(&std::fs::read_to_string(dir.join("synth.json")).unwrap()).unwrap();
    assert_eq!(meta, cfg);

    let pos = |name: &String| {
        let (e, n, zone, letter, lat, lon, id) = parse(name);
        assert_eq!((zone, letter), (33, 'T'));
        let (la, lo) = Utm {
            easting: e,
            northing: n,
            zone,
            letter,
        }
        .to_lat_lon();
        assert!((la - lat).abs() < 1e-6 && (lo - lon).abs() < 1e-6, "{name}");
        assert!(
            (41.8..42.0).contains(&lat) && (12.4..12.6).contains(&lon),
            "{name}"
        );
        (e, n, id)
    };
    let dbp: Vec<_> = db.iter().map(pos).collect();
    for name in &q {
        let (e, n, id) = pos(name);
        let place: usize = id[1..id.find('q').unwrap()].parse().unwrap();
        let variant: usize = id[id.find('q').unwrap() + 1..].parse().unwrap();
        // The name carries the query's own position, as render_place reports it.
        let (_, truth) = render_place(&cfg, place, Some(variant));
        assert!((truth.easting - e).abs() < 0.006 && (truth.northing - n).abs() < 0.006);
        let near: Vec<&(f64, f64, String)> = dbp
            .iter()
            .filter(|d| (d.0 - e).hypot(d.1 - n) <= 25.0)
            .collect();
        assert!(!near.is_empty(), "{name} has no database image within 25 m");
        // Distractor places (ids >= places) are never positives.
        assert!(
            near.iter()
                .all(|d| d.2[1..].parse::<usize>().unwrap() < cfg.places),
            "{name}"
        );
        assert!(near.iter().any(|d| d.2 == format!("p{place:04}")));
    }
    // The database file names match the in-memory rendering's positions too.
    let (_, p0) = render_place(&cfg, 0, None);
    assert!(db.contains(&file_name(&p0, "p0000")));
    // Existing images are protected unless overwriting.
    assert!(generate(&cfg, &dir, false).is_err());
    let again = generate(
        &SynthConfig {
            places: 5,
            queries_per_place: 1,
            ..cfg.clone()
        },
        &dir,
        true,
    )
    .unwrap();
    assert_eq!(read("database").len(), again.database);
    assert_eq!(read("queries").len(), 5);
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Recall@1 of nearest-neighbour search with a given descriptor; also the chance level.
fn recall_at_1(
    cfg: &SynthConfig,
    describe: impl Fn(&image::RgbImage) -> Vec<f32> + Sync,
) -> (f64, f64) {
    let db: Vec<(Vec<f32>, Utm)> = (0..cfg.database_size())
        .into_par_iter()
        .map(|p| {
            let (img, u) = render_place(cfg, p, None);
            (describe(&img), u)
        })
        .collect();
    let queries: Vec<(usize, usize)> = (0..cfg.places)
        .flat_map(|p| (0..cfg.queries_per_place).map(move |v| (p, v)))
        .collect();
    let hits: Vec<(bool, f64)> = queries
        .into_par_iter()
        .map(|(p, v)| {
            let (img, u) = render_place(cfg, p, Some(v));
            let d = describe(&img);
            let dist = |x: &[f32]| {
                x.iter()
                    .zip(&d)
                    .map(|(a, b)| (a - b) * (a - b))
                    .sum::<f32>()
            };
            let best = db
                .iter()
                .min_by(|a, b| dist(&a.0).total_cmp(&dist(&b.0)))
                .unwrap();
            let positives = db.iter().filter(|x| x.1.distance(&u) <= 25.0).count();
            (
                best.1.distance(&u) <= 25.0,
                positives as f64 / db.len() as f64,
            )
        })
        .collect();
    let n = hits.len() as f64;
    (
        hits.iter().filter(|h| h.0).count() as f64 / n,
        hits.iter().map(|h| h.1).sum::<f64>() / n,
    )
}

/// Grayscale `gw × gh` block means, in [0, 1].
fn thumbnail(img: &image::RgbImage, gw: u32, gh: u32) -> Vec<f32> {
    let mut out = vec![0.0f32; (gw * gh) as usize];
    let (w, h) = img.dimensions();
    for (x, y, p) in img.enumerate_pixels() {
        let cell = (y * gh / h * gw + x * gw / w) as usize;
        out[cell] += (0.299 * p[0] as f32 + 0.587 * p[1] as f32 + 0.114 * p[2] as f32) / 255.0;
    }
    let per = (w * h / (gw * gh)) as f32;
    out.iter().map(|v| v / per).collect()
}

/// Normalised 4×4×4 RGB histogram.
fn histogram(img: &image::RgbImage) -> Vec<f32> {
    let mut out = vec![0.0f32; 64];
    for p in img.pixels() {
        out[(p[0] as usize / 64) * 16 + (p[1] as usize / 64) * 4 + p[2] as usize / 64] += 1.0;
    }
    let n = (img.width() * img.height()) as f32;
    out.iter().map(|v| v / n).collect()
}

#[test]
fn raw_thumbnail_baseline_is_not_trivial() {
    // 60 places, 2 queries each: 78 database images, 120 queries (chance is ~6%).
    let cfg = SynthConfig {
        queries_per_place: 2,
        ..small(2024, 60)
    };
    let (thumb, chance) = recall_at_1(&cfg, |i| thumbnail(i, 8, 6));
    let (hist, _) = recall_at_1(&cfg, histogram);
    eprintln!("synth baselines: 8x6 thumbnail R@1 {thumb:.3}, colour histogram R@1 {hist:.3}, chance {chance:.3}");
    assert!(
        thumb > chance * 1.5,
        "thumbnail R@1 {thumb} is not above chance {chance}"
    );
    assert!(thumb < 0.9, "thumbnail R@1 {thumb}: the city is too easy");
    assert!(hist < 0.9, "histogram R@1 {hist}: the city is too easy");
}
