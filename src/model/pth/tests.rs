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
