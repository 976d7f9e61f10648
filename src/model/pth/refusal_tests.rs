//! The pickle machine refuses, by name, every global but tensors, storages and plain
//! containers (hand-written pickles asking for `posix.system` and `builtins.eval`), and
//! still reads what torch and Lightning really write (`tests/fixtures/zoo`, made by
//! `make_torch_fixtures.py`).

use super::checkpoint_tests::zip;
use super::*;

fn run(bytes: &[u8]) -> Result<Val> {
    unpickle(&mut Reader {
        b: bytes,
        pos: 0,
        elems: HashMap::new(),
    })
}

/// Protocol 2, `GLOBAL`: `posix.system(command)`, as `pickle.dumps` of an object whose
/// `__reduce__` returns `(os.system, (command,))` on Linux.
fn system_p2(command: &str) -> Vec<u8> {
    let mut p = b"\x80\x02cposix\nsystem\nq\x00X".to_vec();
    p.extend((command.len() as u32).to_le_bytes());
    p.extend(command.as_bytes());
    p.extend(b"q\x01\x85q\x02Rq\x03.");
    p
}

/// Protocol 4, `STACK_GLOBAL` inside a frame: `builtins.eval(source)`.
fn eval_p4(source: &str) -> Vec<u8> {
    let mut body = b"\x8c\x08builtins\x94\x8c\x04eval\x94\x93\x94".to_vec();
    body.push(0x8c);
    body.push(source.len() as u8);
    body.extend(source.as_bytes());
    body.extend(b"\x94\x85\x94R\x94.");
    let mut p = b"\x80\x04\x95".to_vec();
    p.extend((body.len() as u64).to_le_bytes());
    p.extend(body);
    p
}

fn fixture(name: &str) -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/zoo")
        .join(name)
}

#[test]
fn globals_that_run_code_are_refused_by_name() {
    let marker = std::env::temp_dir().join(format!("vgloc-pickle-ran-{}", std::process::id()));
    let command = format!("touch {}", marker.display());
    let e = format!("{:#}", run(&system_p2(&command)).unwrap_err());
    assert!(e.contains("refused") && e.contains("`posix.system`"), "{e}");
    assert!(e.contains("GLOBAL at byte 2"), "{e}");
    let e = format!("{:#}", run(&eval_p4("print(1)")).unwrap_err());
    assert!(
        e.contains("refused") && e.contains("`builtins.eval`"),
        "{e}"
    );
    assert!(e.contains("STACK_GLOBAL"), "{e}");
    // The same pickle as a checkpoint's data.pkl: the error names the file and the global.
    let file = zip(&[("archive/data.pkl".into(), system_p2(&command))]);
    let path = std::env::temp_dir().join(format!("vgloc-evil-{}.pth", std::process::id()));
    std::fs::write(&path, file).unwrap();
    let e = format!("{:#}", load_checkpoint(&path).unwrap_err());
    assert!(
        e.contains(&path.display().to_string()) && e.contains("`posix.system`"),
        "{e}"
    );
    assert!(!marker.exists(), "the pickle's command ran");
    let _ = std::fs::remove_file(&path);
}

#[test]
fn other_refused_names_say_what_they_are() {
    // A quantized tensor's rebuild and an unknown storage-like name.
    let e = format!(
        "{:#}",
        run(b"\x80\x02ctorch._utils\n_rebuild_qtensor\n.").unwrap_err()
    );
    assert!(
        e.contains("`torch._utils._rebuild_qtensor`") && e.contains("quantized"),
        "{e}"
    );
    let e = format!("{:#}", run(b"\x80\x02ctorch\nStorage\n.").unwrap_err());
    assert!(e.contains("`torch.Storage`"), "{e}");
    // An accepted name called in a way torch.save never writes.
    let e = format!(
        "{:#}",
        run(b"\x80\x02ccollections\nOrderedDict\nK\x01\x85R.").unwrap_err()
    );
    assert!(
        e.contains("collections.OrderedDict called with 1 argument"),
        "{e}"
    );
    let e = format!(
        "{:#}",
        run(b"\x80\x02ctorch\nFloatStorage\n)R.").unwrap_err()
    );
    assert!(e.contains("torch.FloatStorage is a storage type"), "{e}");
}

#[test]
fn a_whole_model_saved_by_torch_is_refused_naming_its_class() {
    let path = fixture("torch_model.pth");
    let e = format!("{:#}", load_checkpoint(&path).unwrap_err());
    assert!(e.contains("`torch.nn.modules.container.Sequential`"), "{e}");
    assert!(e.contains("save model.state_dict() instead"), "{e}");
}

/// The fixture's tensors as torch printed them: name → (shape, values).
fn expected(file: &str) -> BTreeMap<String, (Vec<usize>, Vec<f32>)> {
    let text = std::fs::read_to_string(fixture("torch_expected.json")).unwrap();
    let all: serde_json::Value = serde_json::from_str(&text).unwrap();
    let obj = all[file].as_object().unwrap();
    obj.iter()
        .map(|(k, v)| {
            let shape = serde_json::from_value(v["shape"].clone()).unwrap();
            let values = serde_json::from_value(v["values"].clone()).unwrap();
            (k.clone(), (shape, values))
        })
        .collect()
}

fn assert_same(sd: &StateDict, file: &str) {
    let want = expected(file);
    assert_eq!(
        sd.keys().collect::<Vec<_>>(),
        want.keys().collect::<Vec<_>>()
    );
    for (name, (shape, values)) in want {
        let t = &sd[&name];
        assert_eq!(t.shape, shape, "{name}");
        assert_eq!(t.data, values, "{name}");
    }
}

#[test]
fn real_torch_and_lightning_files_still_read() {
    // OrderedDict, _rebuild_tensor_v2, _rebuild_parameter, Float/Long/Half/BFloat16Storage,
    // a transposed view.
    let (sd, format) = parse_checkpoint(&std::fs::read(fixture("torch_sd.pth")).unwrap()).unwrap();
    assert_eq!(format, CheckpointFormat::TorchZip);
    assert_same(&sd, "torch_sd.pth");
    assert_eq!(sd["extra.half"].dtype, "HalfStorage");
    assert_eq!(sd["1.num_batches_tracked"].dtype, "LongStorage");
    // Trainer.save_checkpoint: Counter milestones, AttributeDict hyper-parameters, the
    // optimizer's and callbacks' tensors beside the state dict.
    let sd = load_checkpoint(&fixture("lightning.ckpt")).unwrap();
    assert_same(&sd, "lightning.ckpt");
}
