use super::npy::*;
use super::*;

/// The bytes `np.save` writes for `np.array([[0, [0, 1]], [1, [1, 2, 300]]], dtype=object)`
/// (built by hand from the corridor file's opcodes, with a BININT2 for 300).
fn sample_npy() -> Vec<u8> {
    let mut header = b"{'descr': '|O', 'fortran_order': False, 'shape': (2, 2), }".to_vec();
    while !(10 + header.len() + 1).is_multiple_of(64) {
        header.push(b' ');
    }
    header.push(b'\n');
    let mut b = b"\x93NUMPY\x01\x00".to_vec();
    b.extend((header.len() as u16).to_le_bytes());
    b.extend(header);
    b.extend_from_slice(
        b"\x80\x02cnumpy.core.multiarray\n_reconstruct\nq\x01cnumpy\nndarray\nq\x02K\x00\x85U\x01b\x87Rq\x03(K\x01K\x02K\x02\x86cnumpy\ndtype\nq\x04U\x02O8K\x00K\x01\x87Rq\x05(K\x03U\x01|NNNJ\xff\xff\xff\xffJ\xff\xff\xff\xffK?tb\x89]q\x06(K\x00]q\x07(K\x00K\x01eK\x01]q\x08(K\x01K\x02M\x2c\x01eetb.",
    );
    b
}

#[test]
fn parses_an_object_array_of_positive_lists() {
    let rows = parse_ground_truth(&sample_npy()).unwrap();
    assert_eq!(rows, vec![(0, vec![0, 1]), (1, vec![1, 2, 300])]);
}

#[test]
fn refuses_other_arrays_and_truncation() {
    let mut b = sample_npy();
    let e = parse_ground_truth(&b[..b.len() - 5])
        .unwrap_err()
        .to_string();
    assert!(e.contains("truncated"), "{e}");
    let at = b.windows(4).position(|w| w == b"'|O'").unwrap();
    b[at + 2] = b'f';
    let e = parse_ground_truth(&b).unwrap_err().to_string();
    assert!(e.contains("object array"), "{e}");
    assert!(parse_ground_truth(b"hello")
        .unwrap_err()
        .to_string()
        .contains("magic"));
}

#[test]
fn reads_the_corridor_ground_truth_when_present() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/corridor");
    if !is_vprbench(&root) {
        eprintln!("SKIP: {} is absent", root.display());
        return;
    }
    let d = VprBench::load(&root).unwrap();
    assert_eq!((d.refs.len(), d.queries.len()), (111, 111));
    // Positives are the refs within ±2 frames of the query index.
    for (q, pos) in d.positives.iter().enumerate() {
        let want: Vec<usize> = (q.saturating_sub(2)..=(q + 2).min(110)).collect();
        assert_eq!(pos, &want, "query {q}");
    }
}

/// `pickle` behind a valid header for a (1, 2) object array.
fn object_npy(pickle: &[u8]) -> Vec<u8> {
    let header = b"{'descr': '|O', 'fortran_order': False, 'shape': (1, 2), }\n";
    let mut b = b"\x93NUMPY\x01\x00".to_vec();
    b.extend((header.len() as u16).to_le_bytes());
    b.extend_from_slice(header);
    b.extend_from_slice(pickle);
    b
}

#[test]
fn deep_nesting_is_refused_not_a_stack_overflow() {
    // 200,000 nested empty lists (400 KB): dropping or formatting them overflowed the stack
    // (found with the `pickle` fuzz target; fuzz/regressions/pickle/).
    let n = 200_000;
    let pickle = [&b"\x80\x02"[..], &b"]".repeat(n), &b"a".repeat(n - 1), b"."].concat();
    let e = parse_ground_truth(&object_npy(&pickle))
        .unwrap_err()
        .to_string();
    assert!(e.contains("deeper than"), "{e}");
}

#[test]
fn memo_copies_cannot_grow_exponentially() {
    // A list, then 40 times "a list of two copies of the memo's list, put back in the
    // memo": 2^40 values from 300 bytes.
    let mut pickle = b"\x80\x02]q\x00".to_vec();
    for _ in 0..40 {
        pickle.extend_from_slice(b"(h\x00h\x00lq\x00");
    }
    pickle.push(b'.');
    let e = parse_ground_truth(&object_npy(&pickle))
        .unwrap_err()
        .to_string();
    assert!(e.contains("memo copies"), "{e}");
}
