//! Each transform against torchvision's output for the same picture and parameters
//! (tests/fixtures/train/make_augment_fixtures.py wrote them down), and `--augment`'s parsing.

use super::*;
use serde_json::Value;

const FIXTURE: &str = include_str!("../../../tests/fixtures/train/augment_torchvision.json");

fn fixture() -> Value {
    serde_json::from_str(FIXTURE).unwrap()
}

/// The fixture's picture: channel c of pixel (x, y).
fn picture() -> Picture {
    let (w, h) = (9usize, 7usize);
    let mut data = Vec::new();
    for y in 0..h {
        for x in 0..w {
            for c in 0..3 {
                let v = (37 * x + 11 * y * y + 90 * c + (x * y) % 5 * 13) % 256;
                data.push(v as f32 / 255.0);
            }
        }
    }
    Picture {
        width: w,
        height: h,
        data,
    }
}

/// torchvision's CHW values as our interleaved layout.
fn expected(name: &str) -> Vec<f32> {
    let doc = fixture();
    let chw: Vec<f32> = doc["cases"][name]
        .as_array()
        .unwrap_or_else(|| panic!("no case {name}"))
        .iter()
        .map(|v| v.as_f64().unwrap() as f32)
        .collect();
    let hw = chw.len() / 3;
    (0..hw)
        .flat_map(|i| (0..3).map(move |c| (i, c)))
        .map(|(i, c)| chw[c * hw + i])
        .collect()
}

fn max_diff(a: &Picture, name: &str) -> f32 {
    let want = expected(name);
    assert_eq!(a.data.len(), want.len(), "{name}");
    a.data
        .iter()
        .zip(&want)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

#[test]
fn colour_operations_match_torchvision_within_a_255th() {
    type Op = fn(&mut Picture, f32);
    let cases: [(&str, Op, f32); 8] = [
        ("brightness_1.3", color::brightness, 1.3),
        ("brightness_0.4", color::brightness, 0.4),
        ("contrast_0.6", color::contrast, 0.6),
        ("contrast_1.7", color::contrast, 1.7),
        ("saturation_0.4", color::saturation, 0.4),
        ("saturation_1.8", color::saturation, 1.8),
        ("hue_0.2", color::hue, 0.2),
        ("hue_-0.35", color::hue, -0.35),
    ];
    for (name, op, factor) in cases {
        let mut p = picture();
        op(&mut p, factor);
        let d = max_diff(&p, name);
        // Float against float: far inside the 1/255 the issue allows.
        assert!(d <= 1e-5, "{name}: max difference {d}");
        // What training feeds the backbone is rounded to 8 bits: still within 1/255.
        let rounded = Picture::from_rgb(&p.to_rgb());
        assert!(max_diff(&rounded, name) <= 1.0 / 255.0, "{name} rounded");
    }
}

#[test]
fn geometric_transforms_match_torchvision() {
    let mut p = picture();
    geometry::hflip(&mut p);
    // The fixture keeps 7 decimals.
    assert!(max_diff(&p, "hflip") <= 1e-6);
    for (name, degrees) in [("rotate_17", 17.0), ("rotate_-40", -40.0)] {
        assert!(
            max_diff(&geometry::rotate(&picture(), degrees), name) <= 1e-6,
            "{name}"
        );
    }
    let doc = fixture();
    let corners = |key: &str| -> [[f64; 2]; 4] {
        let v = doc[key].as_array().unwrap();
        std::array::from_fn(|i| std::array::from_fn(|j| v[i][j].as_f64().unwrap()))
    };
    let (start, end) = (corners("perspective_start"), corners("perspective_end"));
    let coeffs = geometry::perspective_coeffs(start, end);
    for (i, want) in doc["perspective_coeffs"]
        .as_array()
        .unwrap()
        .iter()
        .enumerate()
    {
        let want = want.as_f64().unwrap();
        assert!(
            (coeffs[i] - want).abs() <= 1e-6 * want.abs().max(1.0),
            "coeff {i}"
        );
    }
    let d = max_diff(
        &geometry::perspective(&picture(), start, end),
        "perspective",
    );
    assert!(d <= 1e-5, "perspective: {d}");
    // Crop + resize back: our resizer's fixed-point rounding against torchvision's
    // antialiased bilinear on the same 8-bit picture.
    let window = geometry::crop(&picture(), 1, 2, 5, 6).to_rgb();
    let resized = Picture::from_rgb(&resize_rgb(&window, 9, 7));
    let d = max_diff(&resized, "resized_crop_1_2_5_6");
    assert!(d <= 2.0 / 255.0, "resized crop: {d}");
}

#[test]
fn random_parameters_stay_in_torchvisions_ranges() {
    let mut rng = Rng::new(4);
    for _ in 0..200 {
        let (top, left, h, w) = crop_window(320, 240, 0.6, &mut rng);
        assert!(top + h <= 240 && left + w <= 320 && h > 0 && w > 0);
        let area = (h * w) as f32 / (320.0 * 240.0);
        assert!((0.59..=1.0).contains(&area), "area {area}");
        let (start, end) = perspective_points(320, 240, 0.5, &mut rng);
        assert_eq!(start[2], [319.0, 239.0]);
        for (s, e) in start.iter().zip(&end) {
            assert!(
                (s[0] - e[0]).abs() <= 81.0 && (s[1] - e[1]).abs() <= 61.0,
                "{e:?}"
            );
            assert!(e[0] >= 0.0 && e[0] < 320.0 && e[1] >= 0.0 && e[1] < 240.0);
        }
    }
    // The query transform ends at the network's size, with the crop or without it.
    let img = picture().to_rgb();
    for spec in [
        "contrast=0.5,rotation=10,perspective=0.3,crop=0.4",
        "hue=0.1",
    ] {
        let a: Augment = spec.parse().unwrap();
        let out = a.query(&img, 9, 7, &mut rng);
        assert_eq!(out.dimensions(), (9, 7), "{spec}");
    }
}

#[test]
fn augment_flags_parse_and_bad_ones_say_why() {
    let a: Augment = "contrast=2, hflip=0.5".parse().unwrap();
    assert_eq!((a.contrast, a.hflip, a.brightness), (2.0, 0.5, 0.0));
    assert!(a.changes_queries());
    let flip_only: Augment = "hflip=1".parse().unwrap();
    assert!(!flip_only.changes_queries());
    for (bad, says) in [
        ("blur=1", "unknown transform"),
        ("contrast", "not name=value"),
        ("hue=0.7", "at most 0.5"),
        ("crop=1", "empty crop"),
        ("rotation=-3", "≥ 0"),
        ("hflip=x", "not a number"),
    ] {
        let err = bad.parse::<Augment>().unwrap_err().to_string();
        assert!(err.contains(says), "{bad}: {err}");
    }
}
