use super::*;

#[test]
fn a_sequence_is_positive_when_any_frame_pair_is() {
    // Database frames 0..6 in rows of 3 (centres 1..4); query frame 0 sees db frame 5,
    // query frame 1 sees nothing.
    let rows: Vec<Vec<usize>> = (0..4).map(|c| vec![c, c + 1, c + 2]).collect();
    let fpos = vec![vec![5], vec![]];
    let pos = unit_positives(&fpos, &[vec![0, 1], vec![1]], &rows, 6);
    assert_eq!(pos, vec![vec![3], vec![]]);
    let pos = unit_positives(&[vec![2]], &[vec![0]], &rows, 6);
    assert_eq!(pos, vec![vec![0, 1, 2]]);
}

#[test]
fn reorders_and_parses() {
    assert_eq!(reorder(&[1, 2, 3], Reorder::Reverse, 0, 0), [3, 2, 1]);
    let s = reorder(&[1, 2, 3, 4, 5, 6], Reorder::Shuffle, 7, 3);
    assert_eq!(s, reorder(&[1, 2, 3, 4, 5, 6], Reorder::Shuffle, 7, 3));
    let mut sorted = s.clone();
    sorted.sort();
    assert_eq!(sorted, [1, 2, 3, 4, 5, 6]);
    assert_eq!("im2seq".parse::<EvalMode>().unwrap(), EvalMode::Im2Seq);
    let e = "seq".parse::<EvalMode>().unwrap_err().to_string();
    assert!(e.contains("seq2seq, im2seq, seq2im"), "{e}");
    assert!("sideways".parse::<Reorder>().is_err());
}

#[test]
fn ground_truth_lists_map_by_file_name() {
    let rec = |p: &str| ImageRecord {
        path: p.into(),
        tag: crate::dataset::GeoTag::parse_file_name("@0@0@.jpg").unwrap(),
    };
    let db = [rec("ref/0.jpg"), rec("ref/1.jpg"), rec("ref/2.jpg")];
    let q = [rec("query/0.jpg")];
    let lists = BTreeMap::from([("0.jpg".to_string(), vec!["2.jpg".into(), "9.jpg".into()])]);
    let p = frame_positives(&db, &q, &Truth::Lists(lists)).unwrap();
    assert_eq!(p, vec![vec![2]]);
    let e = frame_positives(&db, &[rec("query/5.jpg")], &Truth::Lists(BTreeMap::new()))
        .unwrap_err()
        .to_string();
    assert!(e.contains("5.jpg"), "{e}");
}
