use super::*;

fn run(bytes: &[u8]) -> Result<Val> {
    unpickle(&mut Reader {
        b: bytes,
        pos: 0,
        elems: HashMap::new(),
    })
}

#[test]
fn pickle_scalars_memo_and_containers() {
    // {"a": (-1, -2, 300), "b": memo[1]} with LONG1, BININT, BININT2 and BINGET.
    let p = b"\x80\x02}q\x00(X\x01\x00\x00\x00aq\x01J\xff\xff\xff\xff\x8a\x01\xfe\
              M,\x01\x87q\x02U\x01bh\x01u.";
    let Val::Dict(d) = run(p).unwrap() else {
        panic!("not a dict")
    };
    let d = d.borrow();
    let Val::Tuple(t) = &d[0].1 else {
        panic!("not a tuple")
    };
    assert!(matches!(
        t.as_slice(),
        [Val::Int(-1), Val::Int(-2), Val::Int(300)]
    ));
    assert!(matches!(&d[1].1, Val::Str(s) if s == "a"));
    assert!(run(b"\x80\x02h\x05.")
        .unwrap_err()
        .to_string()
        .contains("memo entry 5"));
    let e = |p: &[u8]| run(p).unwrap_err().to_string();
    assert!(e(b"\x80\x02t.").contains("missing MARK"));
    assert!(e(b"\x80\x02K\x01a.").contains("APPEND on a non-list"));
    assert!(e(b"\x80\x02s.").contains("stack underflow"));
}

#[test]
fn half_and_bfloat16_decode() {
    assert_eq!(half(&[0x00, 0x3c]), 1.0);
    assert_eq!(half(&[0x00, 0xc0]), -2.0);
    assert_eq!(half(&[0x01, 0x00]), 2f32.powi(-24));
    assert!(half(&[0x00, 0x7c]).is_infinite());
    assert_eq!(decoder("BFloat16Storage")(&[0x80, 0x3f]), 1.0);
    assert!(elem_size("ComplexFloatStorage").is_err());
}

#[test]
fn stride_zero_views_cannot_ask_for_more_than_the_file_holds() {
    // The fixture's conv.weight, sizes (2, 3, 2, 2) and strides (1, 2, 12, 6), patched to
    // sizes 255⁴ and strides 0: every element is storage element 0, so the bounds check
    // passed and a 972-byte file asked for 17 GB (found by the `pth` fuzz target's
    // memory guard; fuzz/regressions/pth/).
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/zoo/legacy.pth");
    let mut b = std::fs::read(path).unwrap();
    assert!(parse_pth(&b).is_ok());
    let patch = |b: &mut Vec<u8>, from: &[u8], to: &[u8]| {
        let at = b.windows(from.len()).position(|w| w == from).unwrap();
        b[at..at + to.len()].copy_from_slice(to);
    };
    patch(&mut b, b"(K\x02K\x03K\x02K\x02t", b"(K\xffK\xffK\xffK\xfft");
    patch(&mut b, b"(K\x01K\x02K\x0cK\x06t", b"(K\x00K\x00K\x00K\x00t");
    let e = format!("{:#}", parse_pth(&b).unwrap_err());
    assert!(
        e.contains("more than the checkpoint's data can hold"),
        "{e}"
    );
}

#[test]
fn a_list_that_holds_itself_is_an_error_not_a_stack_overflow() {
    // The legacy layout's magic-number pickle, then a protocol pickle that appends a list
    // to itself: formatting it for the error message recursed forever (found with the `pth`
    // fuzz target; fuzz/regressions/pth/cyclic-list.pth).
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/zoo/legacy.pth");
    let legacy = std::fs::read(path).unwrap();
    let bytes = [&legacy[..15], b"\x80\x02]q\x00h\x00a."].concat();
    let e = format!("{:#}", parse_pth(&bytes).unwrap_err());
    assert!(
        e.contains("unsupported legacy protocol version list"),
        "{e}"
    );
}

#[test]
fn nesting_depth_of_shared_values_is_not_exponential() {
    // Each level holds the level below twice (a pickle's memo makes this cheap to write):
    // a plain walk visits 2^70 lists; the check must answer from each list once (the
    // `pth` fuzz target's hang, fuzz/regressions/pth/depth-hang.pth).
    use super::pickle::MAX_DEPTH;
    use std::{cell::RefCell, rc::Rc};
    let mut v = Val::List(Rc::new(RefCell::new(Vec::new())));
    for _ in 0..70 {
        v = Val::List(Rc::new(RefCell::new(vec![v.clone(), v])));
    }
    assert_eq!(v.depth(MAX_DEPTH), MAX_DEPTH);
    assert_eq!(v.depth(100), 71);
}

#[test]
fn the_depth_hang_input_is_answered() {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/fuzz/regressions/pth/depth-hang.pth"
    );
    let bytes = std::fs::read(path).unwrap();
    // An error or a dict: either way an answer, not minutes of CPU.
    let _ = parse_pth(&bytes);
}
