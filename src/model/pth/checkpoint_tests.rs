//! [`super::load_checkpoint`] on files written here: safetensors by the crate's serializer and
//! by hand (headers that lie), torch zips as `torch.save` and Lightning lay them out (a
//! protocol-2 pickle with `_rebuild_tensor_v2` calls and persistent storage ids, stored
//! uncompressed beside one `data/<key>` entry per storage).

use super::*;
use ::safetensors::{serialize, tensor::TensorView, Dtype};

/// A value of the pickles written here.
pub(crate) enum V {
    Int(i32),
    Str(&'static str),
    /// Storage key, storage type (`FloatStorage`, `HalfStorage`), shape (contiguous).
    T(String, &'static str, Vec<usize>),
    Dict(Vec<(String, V)>),
    List(Vec<V>),
}

fn pickle(v: &V, out: &mut Vec<u8>) {
    let s = |out: &mut Vec<u8>, s: &str| {
        out.push(b'X');
        out.extend((s.len() as u32).to_le_bytes());
        out.extend(s.as_bytes());
    };
    let int = |out: &mut Vec<u8>, i: i32| {
        out.push(b'J');
        out.extend(i.to_le_bytes());
    };
    let global = |out: &mut Vec<u8>, m: &str, n: &str| out.extend(format!("c{m}\n{n}\n").bytes());
    match v {
        V::Int(i) => int(out, *i),
        V::Str(x) => s(out, x),
        V::T(key, dtype, shape) => {
            global(out, "torch._utils", "_rebuild_tensor_v2");
            out.push(b'(');
            out.push(b'(');
            s(out, "storage");
            global(out, "torch", dtype);
            s(out, key);
            s(out, "cpu");
            int(out, shape.iter().product::<usize>() as i32);
            out.extend(b"tQ");
            int(out, 0);
            let strides: Vec<usize> = (0..shape.len())
                .map(|d| shape[d + 1..].iter().product())
                .collect();
            for dims in [shape, &strides] {
                out.push(b'(');
                dims.iter().for_each(|&d| int(out, d as i32));
                out.push(b't');
            }
            out.push(0x89);
            global(out, "collections", "OrderedDict");
            out.extend(b")Rt");
            out.push(b'R');
        }
        V::Dict(items) => {
            out.extend(b"}(");
            for (k, v) in items {
                s(out, k);
                pickle(v, out);
            }
            out.push(b'u');
        }
        V::List(items) => {
            out.extend(b"](");
            items.iter().for_each(|v| pickle(v, out));
            out.push(b'e');
        }
    }
}

/// A zip archive of `entries`, stored (method 0), as `torch.save` writes it.
pub(crate) fn zip(entries: &[(String, Vec<u8>)]) -> Vec<u8> {
    let (mut out, mut central) = (Vec::new(), Vec::new());
    let u16s = |v: &mut Vec<u8>, xs: &[u16]| xs.iter().for_each(|x| v.extend(x.to_le_bytes()));
    for (name, data) in entries {
        let (offset, n) = (out.len() as u32, data.len() as u32);
        out.extend(b"PK\x03\x04");
        u16s(&mut out, &[20, 0, 0, 0, 0]);
        out.extend(0u32.to_le_bytes()); // CRC: not checked by the reader
        out.extend(n.to_le_bytes());
        out.extend(n.to_le_bytes());
        u16s(&mut out, &[name.len() as u16, 0]);
        out.extend(name.as_bytes());
        out.extend(data);
        central.extend(b"PK\x01\x02");
        u16s(&mut central, &[20, 20, 0, 0, 0, 0]);
        central.extend(0u32.to_le_bytes());
        central.extend(n.to_le_bytes());
        central.extend(n.to_le_bytes());
        u16s(&mut central, &[name.len() as u16, 0, 0, 0, 0]);
        central.extend(0u32.to_le_bytes());
        central.extend(offset.to_le_bytes());
        central.extend(name.as_bytes());
    }
    let (cd_at, cd_len) = (out.len() as u32, central.len() as u32);
    out.extend(central);
    out.extend(b"PK\x05\x06");
    let count = entries.len() as u16;
    u16s(&mut out, &[0, 0, count, count]);
    out.extend(cd_len.to_le_bytes());
    out.extend(cd_at.to_le_bytes());
    u16s(&mut out, &[0]);
    out
}

/// A torch zip checkpoint of the pickle `root`, whose tensors' storages are in `storages`
/// (key → raw little-endian bytes).
pub(crate) fn torch_zip(root: &V, storages: &[(String, Vec<u8>)]) -> Vec<u8> {
    let mut pkl = b"\x80\x02".to_vec();
    pickle(root, &mut pkl);
    pkl.push(b'.');
    let mut entries = vec![("archive/data.pkl".to_string(), pkl)];
    for (k, d) in storages {
        entries.push((format!("archive/data/{k}"), d.clone()));
    }
    entries.push(("archive/version".into(), b"3\n".to_vec()));
    zip(&entries)
}

/// A flat state dict as a torch zip: `(name, shape, values)` as FloatStorage, under
/// `wrapper` (plus an epoch and optimizer state, as Lightning writes) when given.
pub(crate) fn state_dict_zip(tensors: &[(String, Vec<usize>, Vec<f32>)], wrapper: &str) -> Vec<u8> {
    let mut items = Vec::new();
    let mut storages = Vec::new();
    for (i, (name, shape, data)) in tensors.iter().enumerate() {
        items.push((
            name.clone(),
            V::T(i.to_string(), "FloatStorage", shape.clone()),
        ));
        storages.push((
            i.to_string(),
            data.iter().flat_map(|v| v.to_le_bytes()).collect(),
        ));
    }
    if wrapper.is_empty() {
        return torch_zip(&V::Dict(items), &storages);
    }
    let root = V::Dict(vec![
        ("epoch".into(), V::Int(3)),
        (wrapper.into(), V::Dict(items)),
        ("optimizer_states".into(), V::List(vec![V::Dict(vec![])])),
    ]);
    torch_zip(&root, &storages)
}

fn temp_file(name: &str, bytes: &[u8]) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("vgloc-ckpt-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

fn err(name: &str, bytes: &[u8]) -> String {
    let p = temp_file(name, bytes);
    let e = format!("{:#}", load_checkpoint(&p).unwrap_err());
    assert!(e.contains(&p.display().to_string()), "{e}");
    e
}

#[test]
fn safetensors_files_read_with_f16_and_bf16_converted() {
    let f32s: Vec<u8> = [1.5f32, -2.0, 0.25, 8.0, 0.0, -0.5]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    let f16s: Vec<u8> = [1.0f32, -3.5, 65504.0]
        .iter()
        .flat_map(|v| half::f16::from_f32(*v).to_le_bytes())
        .collect();
    let bf16s: Vec<u8> = [0.15625f32, -256.0]
        .iter()
        .flat_map(|v| half::bf16::from_f32(*v).to_le_bytes())
        .collect();
    let views = vec![
        (
            "backbone.w",
            TensorView::new(Dtype::F32, vec![2, 3], &f32s).unwrap(),
        ),
        ("h", TensorView::new(Dtype::F16, vec![3], &f16s).unwrap()),
        (
            "b",
            TensorView::new(Dtype::BF16, vec![1, 2], &bf16s).unwrap(),
        ),
    ];
    let bytes = serialize(views, None).unwrap();
    assert_eq!(detect(&bytes).unwrap(), CheckpointFormat::Safetensors);
    let sd = load_checkpoint(&temp_file("ok.safetensors", &bytes)).unwrap();
    let w = &sd["backbone.w"];
    assert_eq!(
        (w.shape.clone(), w.data[3], w.is_float()),
        (vec![2, 3], 8.0, true)
    );
    assert_eq!(sd["h"].data, vec![1.0, -3.5, 65504.0]);
    assert_eq!(sd["h"].dtype, "HalfStorage");
    assert_eq!(
        (sd["b"].shape.clone(), sd["b"].data.clone()),
        (vec![1, 2], vec![0.15625, -256.0])
    );
    let e = err("cut.safetensors", &bytes[..bytes.len() - 3]);
    assert!(e.contains("not a valid safetensors file"), "{e}");
}

/// A safetensors file with the JSON header `header` and `data` bytes after it.
fn by_hand(header: &str, data: &[u8]) -> Vec<u8> {
    let mut b = (header.len() as u64).to_le_bytes().to_vec();
    b.extend(header.as_bytes());
    b.extend(data);
    b
}

#[test]
fn safetensors_headers_that_lie_are_errors() {
    let ok = by_hand(
        r#"{"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]}}"#,
        &[0; 8],
    );
    assert_eq!(parse_checkpoint(&ok).unwrap().0["a"].data, vec![0.0, 0.0]);
    // Offsets past the data, a shape that does not fill its offsets, an unknown dtype,
    // a dtype vgloc does not read.
    let past = by_hand(
        r#"{"a":{"dtype":"F32","shape":[4],"data_offsets":[0,16]}}"#,
        &[0; 8],
    );
    let e = err("past.safetensors", &past);
    assert!(e.contains("not a valid safetensors file"), "{e}");
    let shape = by_hand(
        r#"{"a":{"dtype":"F32","shape":[3],"data_offsets":[0,8]}}"#,
        &[0; 8],
    );
    assert!(err("shape.safetensors", &shape).contains("safetensors"));
    let unknown = by_hand(
        r#"{"a":{"dtype":"Q4","shape":[2],"data_offsets":[0,8]}}"#,
        &[0; 8],
    );
    assert!(err("q4.safetensors", &unknown).contains("safetensors"));
    let c64 = by_hand(
        r#"{"t":{"dtype":"C64","shape":[1],"data_offsets":[0,8]}}"#,
        &[0; 8],
    );
    let e = err("c64.safetensors", &c64);
    assert!(e.contains("tensor t has dtype C64"), "{e}");
    // A header length larger than the file: not taken for safetensors at all.
    let mut long = ok.clone();
    long[..8].copy_from_slice(&1000u64.to_le_bytes());
    assert!(err("long.safetensors", &long).contains("not a checkpoint"));
}

#[test]
fn lightning_ckpt_and_wrapped_pth_give_the_inner_state_dict() {
    let half: Vec<u8> = [0.5f32, -1.0]
        .iter()
        .flat_map(|v| half::f16::from_f32(*v).to_le_bytes())
        .collect();
    let inner = V::Dict(vec![
        (
            "backbone.model.cls_token".into(),
            V::T("0".into(), "FloatStorage", vec![1, 1, 2]),
        ),
        (
            "aggregator.dust_bin".into(),
            V::T("1".into(), "HalfStorage", vec![2]),
        ),
    ]);
    let root = V::Dict(vec![
        ("epoch".into(), V::Int(3)),
        ("global_step".into(), V::Int(1200)),
        ("pytorch-lightning_version".into(), V::Str("2.1.0")),
        ("state_dict".into(), inner),
        (
            "optimizer_states".into(),
            V::List(vec![V::Dict(vec![(
                "state".into(),
                V::Dict(vec![(
                    "exp_avg".into(),
                    V::T("2".into(), "FloatStorage", vec![1]),
                )]),
            )])]),
        ),
        (
            "loops".into(),
            V::Dict(vec![("fit_loop".into(), V::Dict(vec![]))]),
        ),
        (
            "hyper_parameters".into(),
            V::Dict(vec![("lr".into(), V::Int(6))]),
        ),
    ]);
    let storages = [
        (
            "0".to_string(),
            [2.0f32, 3.0].iter().flat_map(|v| v.to_le_bytes()).collect(),
        ),
        ("1".to_string(), half),
        ("2".to_string(), 7.0f32.to_le_bytes().to_vec()),
    ];
    let bytes = torch_zip(&root, &storages);
    let sd = load_checkpoint(&temp_file("dino_salad.ckpt", &bytes)).unwrap();
    let keys: Vec<&str> = sd.keys().map(String::as_str).collect();
    assert_eq!(keys, ["aggregator.dust_bin", "backbone.model.cls_token"]);
    assert_eq!(sd["aggregator.dust_bin"].data, vec![0.5, -1.0]);
    assert_eq!(sd["backbone.model.cls_token"].shape, vec![1, 1, 2]);
    // A training script's .pth: weights under model_state_dict, optimizer tensors beside.
    let t = |n: &str| (n.to_string(), vec![2], vec![1.0, 2.0]);
    let bytes = state_dict_zip(&[t("conv1.weight"), t("fc.bias")], "model_state_dict");
    let sd = parse_checkpoint(&bytes).unwrap().0;
    assert_eq!(sd.keys().collect::<Vec<_>>(), ["conv1.weight", "fc.bias"]);
    // A bare state dict is returned as it is.
    let bare = parse_checkpoint(&state_dict_zip(&[t("state.x")], "")).unwrap();
    assert_eq!(
        (bare.0.keys().next().unwrap().as_str(), bare.1),
        ("state.x", CheckpointFormat::TorchZip)
    );
}

#[test]
fn truncated_foreign_and_empty_files_are_errors_naming_the_file() {
    let t = ("w".to_string(), vec![4], vec![1.0; 4]);
    let bytes = state_dict_zip(&[t], "state_dict");
    assert!(parse_checkpoint(&bytes).is_ok());
    let e = err("cut.ckpt", &bytes[..bytes.len() - 30]);
    assert!(e.contains("zip"), "{e}");
    // Its data entry cut short: the tensor reaches past its storage.
    let e = err(
        "short.ckpt",
        &bytes
            .iter()
            .copied()
            .take(bytes.len() / 2)
            .collect::<Vec<_>>(),
    );
    assert!(e.contains("reading checkpoint"), "{e}");
    let e = err("notes.pth", b"hello, this is not a checkpoint");
    assert!(
        e.contains("not a checkpoint") && e.contains("68 65 6c 6c"),
        "{e}"
    );
    assert!(err("empty.safetensors", b"").contains("empty file"));
    let e = err("other.zip", &zip(&[("readme.txt".into(), b"hi".to_vec())]));
    assert!(e.contains("without data.pkl"), "{e}");
}
