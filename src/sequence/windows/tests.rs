use super::*;
use crate::dataset::GeoTag;

fn rec(dir: &str, name: &str) -> ImageRecord {
    ImageRecord {
        path: Path::new(dir).join(name),
        tag: GeoTag::parse_file_name(name).unwrap(),
    }
}

fn paths(s: &Sequences, w: usize) -> Vec<String> {
    s.windows[w]
        .iter()
        .map(|&i| {
            s.frames[i]
                .path
                .file_name()
                .unwrap()
                .to_str()
                .unwrap()
                .to_string()
        })
        .collect()
}

/// Frames along two routes (field 8), ordered by field 7, shuffled on input.
fn two_routes() -> Vec<ImageRecord> {
    let mut v = Vec::new();
    for (route, n) in [("a", 5), ("b", 4)] {
        for f in 0..n {
            v.push(rec(
                "d",
                &format!("@{}@0@33@T@@@{f:03}@{route}@.jpg", 500_000 + f * 10),
            ));
        }
    }
    crate::rng::Rng::new(4).shuffle(&mut v);
    v
}

#[test]
fn centred_windows_with_stride_never_cross_routes() {
    let opts = WindowOptions {
        len: 3,
        stride: 1,
        order: FrameOrder::Field(7),
        group_field: Some(8),
        max_gap_m: None,
    };
    let s = build_sequences(two_routes(), &opts).unwrap();
    // Route a: 5 frames → centres 1,2,3; route b: 4 frames → centres 1,2.
    assert_eq!((s.windows.len(), s.routes), (5, 2));
    assert_eq!(paths(&s, 0)[0], "@500000@0@33@T@@@000@a@.jpg");
    assert_eq!(s.centre(0).tag.field(7), Some("001"));
    for w in 0..s.windows.len() {
        let routes: Vec<_> = s.windows[w]
            .iter()
            .map(|&i| s.frames[i].tag.field(8).unwrap().to_string())
            .collect();
        assert!(routes.iter().all(|r| *r == routes[0]), "{routes:?}");
        let idx: Vec<u32> = s.windows[w]
            .iter()
            .map(|&i| s.frames[i].tag.field(7).unwrap().parse().unwrap())
            .collect();
        assert_eq!(idx[1], idx[0] + 1);
        assert_eq!(idx[2], idx[1] + 1);
    }
    // Stride 2, F=5: route a gives centre 2 only, route b (4 frames) is too short.
    let s5 = build_sequences(
        two_routes(),
        &WindowOptions {
            len: 5,
            stride: 2,
            ..opts.clone()
        },
    )
    .unwrap();
    assert_eq!((s5.windows.len(), s5.short_routes), (1, 1));
    let s1 = build_sequences(
        two_routes(),
        &WindowOptions {
            len: 3,
            stride: 2,
            ..opts.clone()
        },
    )
    .unwrap();
    // Route a centres 1,3; route b centre 1.
    assert_eq!(s1.windows.len(), 3);
    // A gap split: one folder, ids 0..6, a 80 m jump after the third frame.
    let jump: Vec<_> = [0, 10, 20, 100, 110, 120]
        .iter()
        .enumerate()
        .map(|(i, e)| rec("d", &format!("@{}@0@33@T@@@{i:03}@@.jpg", 500_000 + e)))
        .collect();
    let by_id = WindowOptions {
        group_field: None,
        ..opts.clone()
    };
    assert_eq!(
        build_sequences(jump.clone(), &by_id).unwrap().windows.len(),
        4
    );
    let gap = WindowOptions {
        max_gap_m: Some(15.0),
        ..by_id
    };
    let s_gap = build_sequences(jump, &gap).unwrap();
    assert_eq!((s_gap.routes, s_gap.windows.len()), (2, 2));
}

#[test]
fn even_or_zero_lengths_are_refused_and_f1_is_every_frame() {
    for len in [0, 2, 4] {
        let e = build_sequences(
            two_routes(),
            &WindowOptions {
                len,
                ..Default::default()
            },
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("odd"), "{e}");
    }
    let s = build_sequences(
        two_routes(),
        &WindowOptions {
            len: 1,
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!(s.windows.len(), 9);
    // Name order: file names sorted within the folder.
    let names: Vec<_> = s.frames.iter().map(|f| f.path.clone()).collect();
    let mut sorted = names.clone();
    sorted.sort();
    assert_eq!(names, sorted);
}

#[test]
fn folders_are_routes_by_default_and_lists_set_the_order() {
    let recs = vec![
        rec("x", "@0@0@@@@@.jpg"),
        rec("x", "@1@0@@@@@.jpg"),
        rec("x", "@2@0@@@@@.jpg"),
        rec("y", "@3@0@@@@@.jpg"),
        rec("y", "@4@0@@@@@.jpg"),
    ];
    let s = build_sequences(recs.clone(), &WindowOptions::default()).unwrap();
    assert_eq!((s.windows.len(), s.routes, s.short_routes), (1, 2, 1));
    let dir = std::env::temp_dir().join(format!("vgloc-seqlist-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let list = dir.join("order.csv");
    std::fs::write(
        &list,
        "path,group\nx/@2@0@@@@@.jpg,r\n@4@0@@@@@.jpg,r\n@0@0@@@@@.jpg,r\ny/@3@0@@@@@.jpg,q\n",
    )
    .unwrap();
    let opts = WindowOptions {
        order: FrameOrder::List(list.clone()),
        ..Default::default()
    };
    let s = build_sequences(recs.clone(), &opts).unwrap();
    assert_eq!(s.windows.len(), 1);
    assert_eq!(
        paths(&s, 0),
        ["@2@0@@@@@.jpg", "@4@0@@@@@.jpg", "@0@0@@@@@.jpg"]
    );
    std::fs::write(&list, "nope.jpg\n").unwrap();
    let e = build_sequences(recs, &opts).unwrap_err().to_string();
    assert!(e.contains("nope.jpg") && e.contains("line 1"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}
