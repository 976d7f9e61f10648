//! The seed corpus, made with vgloc's own writers (database, `.npy`, sidecar), small
//! images re-encoded from the corridor data set, and the PyTorch and VPR-Bench fixtures.
//! `vgloc-fuzz seeds fuzz/corpus` rewrites `fuzz/corpus/<target>/`.

use crate::{BOUNDARY, TARGETS};
use anyhow::{Context, Result};
use image::{DynamicImage, ImageFormat};
use std::io::Cursor;
use std::path::Path;
use vgloc::aggregate::{Aggregator, Gem, L2Mode};
use vgloc::dataset::{GeoTag, ImageRecord};
use vgloc::index::{Database, DbMeta, IndexOptions, Metric};
use vgloc::model::{ModelCard, OutputKind, Preprocess};
use vgloc::query::{ModelRef, PipelineConfig};

/// A target's seed files: name, bytes.
type Files = Vec<(String, Vec<u8>)>;

/// Writes the seeds of every target under `out/<target>/`, reading the corridor images
/// and ground truth from `shared` (`../shared/data/corridor`) and the checkpoint fixtures
/// from `fixtures` (`tests/fixtures/zoo`).
pub fn write_all(out: &Path, shared: &Path, fixtures: &Path) -> Result<()> {
    let images = images(shared)?;
    let mut all: Vec<(&str, Files)> = vec![
        ("geotag", geotags()),
        ("multipart", multiparts(&images[0].1)),
        ("params", params()),
        ("vgdb", databases()?),
        ("npy", npys()?),
        ("modelcard", modelcards()),
    ];
    let gt = std::fs::read(shared.join("ground_truth_new.npy")).context("corridor ground truth")?;
    let rows = vgloc::sequence::vprbench::parse_ground_truth(&gt)?.len();
    let pickle = [&[rows as u8][..], &gt[npy_data_offset(&gt)..]].concat();
    all.push(("groundtruth", vec![("corridor.npy".into(), gt)]));
    all.push(("pickle", vec![("corridor".into(), pickle)]));
    let mut pth = Vec::new();
    for name in ["legacy.pth", "nested.pth", "zipped.pth"] {
        pth.push((name.into(), std::fs::read(fixtures.join(name))?));
    }
    all.push(("pth", pth));
    all.extend(checkpoints(fixtures)?);
    all.push(("decode", images));
    for (target, files) in all {
        assert!(TARGETS.iter().any(|(t, _)| *t == target), "{target}");
        let dir = out.join(target);
        std::fs::create_dir_all(&dir)?;
        for (name, bytes) in files {
            std::fs::write(dir.join(name), bytes)?;
        }
    }
    Ok(())
}

/// The seeds of the `checkpoint`, `safetensors` and `pthpickle` targets: the PyTorch and
/// Lightning fixtures, a safetensors file of four dtypes, and pickles asking for globals that
/// run code (which must be refused).
fn checkpoints(fixtures: &Path) -> Result<Vec<(&'static str, Files)>> {
    let mut files = Vec::new();
    for name in [
        "legacy.pth",
        "nested.pth",
        "zipped.pth",
        "torch_sd.pth",
        "lightning.ckpt",
    ] {
        files.push((name.to_string(), std::fs::read(fixtures.join(name))?));
    }
    let mut pickles = Vec::new();
    for (name, file) in &files {
        if let Some(pkl) = crate::torchzip::entry(file, "data.pkl") {
            pickles.push((format!("{name}.pkl"), pkl.to_vec()));
        }
    }
    pickles.push((
        "system-p2.pkl".into(),
        b"\x80\x02cposix\nsystem\nX\x02\x00\x00\x00ls\x85R.".to_vec(),
    ));
    let frame = b"\x8c\x08builtins\x94\x8c\x04eval\x94\x93\x94\x8c\x011\x94\x85\x94R\x94.";
    let mut p4 = b"\x80\x04\x95".to_vec();
    p4.extend((frame.len() as u64).to_le_bytes());
    p4.extend(frame);
    pickles.push(("eval-p4.pkl".into(), p4));
    let st = safetensors_file();
    files.push(("model.safetensors".into(), st.clone()));
    Ok(vec![
        ("checkpoint", files),
        ("safetensors", vec![("model.safetensors".into(), st)]),
        ("pthpickle", pickles),
    ])
}

/// A safetensors file written by hand: F32, F16, BF16 and an I64 scalar, with metadata.
fn safetensors_file() -> Vec<u8> {
    let header = r#"{"__metadata__":{"format":"pt"},"a":{"dtype":"F32","shape":[2,2],"data_offsets":[0,16]},"b":{"dtype":"F16","shape":[3],"data_offsets":[16,22]},"c":{"dtype":"BF16","shape":[1],"data_offsets":[22,24]},"n":{"dtype":"I64","shape":[],"data_offsets":[24,32]}}"#;
    let mut out = (header.len() as u64).to_le_bytes().to_vec();
    out.extend(header.as_bytes());
    for v in [1.0f32, -2.0, 0.5, 3.25] {
        out.extend(v.to_le_bytes());
    }
    out.extend([0x00, 0x3c, 0x00, 0xc0, 0x00, 0x38]); // f16 1, -2, 0.5
    out.extend([0x80, 0x3f]); // bf16 1
    out.extend(7i64.to_le_bytes());
    out
}

fn npy_data_offset(b: &[u8]) -> usize {
    10 + u16::from_le_bytes([b[8], b[9]]) as usize
}

fn encode(img: &DynamicImage, format: ImageFormat) -> Result<Vec<u8>> {
    let mut out = Vec::new();
    img.write_to(&mut Cursor::new(&mut out), format)?;
    Ok(out)
}

/// A corridor query shrunk to 32×24, as JPEG, PNG (8-bit RGB, grey, 16-bit RGBA) and WebP.
fn images(shared: &Path) -> Result<Vec<(String, Vec<u8>)>> {
    let path = shared.join("query/0000000.jpg");
    let full = image::open(&path).with_context(|| path.display().to_string())?;
    let small = DynamicImage::ImageRgb8(image::imageops::thumbnail(&full.to_rgb8(), 32, 24));
    let mut jpeg = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 60)
        .encode_image(&small)
        .context("encoding a JPEG")?;
    Ok(vec![
        ("query.jpg".into(), jpeg),
        ("query.png".into(), encode(&small, ImageFormat::Png)?),
        (
            "grey.png".into(),
            encode(&small.grayscale(), ImageFormat::Png)?,
        ),
        (
            "rgba16.png".into(),
            encode(
                &DynamicImage::ImageRgba16(small.to_rgba16()),
                ImageFormat::Png,
            )?,
        ),
        ("query.webp".into(), encode(&small, ImageFormat::WebP)?),
    ])
}

fn geotags() -> Vec<(String, Vec<u8>)> {
    [
        "@500000.5@4649776@33@T@41.9999980@15.0000060@pano1@2019-05@.jpg",
        "@1@2@.png",
        "dir/sub/@0@0@@@@@x@y@z@.jpg",
        "@-1e3@7.25@33@@@@.jpg",
        "query/@0.0@12.0@@@@@0000007@.jpg",
        "not-a-geotag.jpg",
    ]
    .iter()
    .enumerate()
    .map(|(i, n)| (format!("name{i}"), n.as_bytes().to_vec()))
    .collect()
}

fn part(name: &str, filename: Option<&str>, data: &[u8]) -> Vec<u8> {
    let file = filename.map_or(String::new(), |f| format!("; filename=\"{f}\""));
    let head = format!(
        "--{BOUNDARY}\r\nContent-Disposition: form-data; name=\"{name}\"{file}\r\n\
         Content-Type: application/octet-stream\r\n\r\n"
    );
    [head.as_bytes(), data, b"\r\n"].concat()
}

/// One seed per reader: the first byte picks it (0 image, 1 frames, 2 add form).
fn multiparts(jpeg: &[u8]) -> Vec<(String, Vec<u8>)> {
    let end = format!("--{BOUNDARY}--\r\n").into_bytes();
    let tiny = b"\xff\xd8\xff\xd9";
    let fields: Vec<u8> = [
        ("utm_east", "500000.5"),
        ("utm_north", "4649776"),
        ("utm_zone", "33T"),
        ("lat", "41.9"),
        ("lon", "12.5"),
        ("name", "corridor.jpg"),
    ]
    .iter()
    .flat_map(|(k, v)| part(k, None, v.as_bytes()))
    .collect();
    vec![
        (
            "image".into(),
            [&[0u8][..], &part("image", Some("q.jpg"), jpeg), &end].concat(),
        ),
        (
            "frames".into(),
            [
                &[1u8][..],
                &part("frame", None, tiny),
                &part("frame", None, tiny),
                &part("note", None, b"x"),
                &end,
            ]
            .concat(),
        ),
        (
            "add".into(),
            [
                &[2u8][..],
                &part("image", Some("a.jpg"), tiny),
                &fields,
                &end,
            ]
            .concat(),
        ),
        (
            "add-name".into(),
            [
                &[2u8][..],
                &part("image", Some("dir/@500010@4000020@33@T@@@x.jpg"), tiny),
                &end,
            ]
            .concat(),
        ),
    ]
}

fn params() -> Vec<(String, Vec<u8>)> {
    [
        "\x00k=5&nprobe=8&ef_search=32&test_method=majority_voting&majority_weight=0.1",
        "\x00test_method=five_crops&k=100",
        "\x01k=3&nprobe=4096&ef_search=1",
        "\x00k=%31&&=&k",
    ]
    .iter()
    .enumerate()
    .map(|(i, q)| (format!("query{i}"), q.as_bytes().to_vec()))
    .collect()
}

fn meta(n: usize, dim: usize) -> DbMeta {
    let card = ModelCard {
        name: "fuzz".into(),
        preprocess: Preprocess::default(),
        output: OutputKind::FeatureMap,
        channels: Some(dim),
        stride: Some(16),
        provenance: Some("seed corpus".into()),
        weights_sha256: None,
        transformer: None,
    };
    let records = (0..n)
        .map(|i| {
            let name = format!("@{}@{}@33@T@@@{i:04}@.jpg", 500_000 + 3 * i, 4_649_000 + i);
            ImageRecord {
                path: name.clone().into(),
                tag: GeoTag::parse_file_name(&name).expect("a valid seed name"),
            }
        })
        .collect();
    DbMeta {
        vgloc_version: env!("CARGO_PKG_VERSION").into(),
        pipeline: PipelineConfig {
            model: ModelRef {
                path: "model.onnx".into(),
                sha256: "00".repeat(32),
                card,
            },
            aggregator: Some(Aggregator::Gem(Gem {
                p: 3.0,
                l2: L2Mode::BeforePool,
                fc: None,
            })),
            pca: None,
        }
        .to_blob()
        .expect("a seed pipeline serializes"),
        metric: Metric::InnerProduct,
        dim,
        records,
    }
}

/// Small databases of every index kind, saved by [`Database::save`], without the checksum
/// trailer (the `vgdb` target appends it).
fn databases() -> Result<Vec<(String, Vec<u8>)>> {
    let dim = 8;
    let mut rng = crate::mutate::Rng::new(7);
    let dir = std::env::temp_dir().join(format!("vgloc-fuzz-seeds-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let mut out = Vec::new();
    for spec in [
        "Flat",
        "IVF4,Flat",
        "HNSW4",
        "PQ2",
        "IVF4,PQ2",
        "IMI2x2,PQ2",
    ] {
        // PQ trains 256 centroids per sub-space, so it needs 256 descriptors.
        let n = if spec.contains("PQ") { 256 } else { 24 };
        let desc: Vec<f32> = (0..n * dim)
            .map(|_| (rng.next() % 1000) as f32 / 1000.0 - 0.5)
            .collect();
        let opts = IndexOptions {
            spec: spec.parse()?,
            ..Default::default()
        };
        let db = Database::build(meta(n, dim), desc, &opts)?;
        let path = dir.join("seed.vgdb");
        db.save(&path)?;
        let mut bytes = std::fs::read(&path)?;
        bytes.truncate(bytes.len() - 32);
        out.push((spec.replace(',', "-") + ".vgdb", bytes));
    }
    std::fs::remove_dir_all(&dir)?;
    Ok(out)
}

fn npys() -> Result<Vec<(String, Vec<u8>)>> {
    let dir = std::env::temp_dir().join(format!("vgloc-fuzz-npy-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let (f, i) = (dir.join("f.npy"), dir.join("i.npy"));
    let data: Vec<f32> = (0..12).map(|v| v as f32 * 0.25).collect();
    vgloc::index::npy::write_f32(&f, &data, 3, 4)?;
    vgloc::index::npy::write_i64(&i, &[1, -2, 3, 4, 5, 6], 3, 2)?;
    let out = vec![
        ("f32.npy".into(), std::fs::read(&f)?),
        ("i64.npy".into(), std::fs::read(&i)?),
    ];
    std::fs::remove_dir_all(&dir)?;
    Ok(out)
}

fn modelcards() -> Vec<(String, Vec<u8>)> {
    let card = ModelCard {
        name: "resnet18".into(),
        preprocess: Preprocess::default(),
        output: OutputKind::Descriptor,
        channels: Some(512),
        stride: Some(32),
        provenance: Some("random weights, seed 1".into()),
        weights_sha256: Some("ab".repeat(32)),
        transformer: None,
    };
    let json = serde_json::to_vec_pretty(&card).expect("a card serialises");
    let bgr = String::from_utf8_lossy(&json).replace("\"rgb\"", "\"bgr\"");
    vec![
        ("card.json".into(), json),
        ("bgr.json".into(), bgr.into_bytes()),
    ]
}
