//! Tests of the configuration: file, environment and flags in order, and the checks.

use super::*;
use crate::model::runtime::RuntimeChoice;
use std::collections::HashMap;

fn env_of(pairs: &[(&str, &str)]) -> impl Fn(&str) -> Option<String> {
    let map: HashMap<String, String> = pairs
        .iter()
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect();
    move |k| map.get(k).cloned()
}

#[test]
fn default_toml_parses_and_matches_the_built_in_defaults() {
    let text = include_str!("../../../config/default.toml");
    let cfg = ServerConfig::from_toml(text).unwrap();
    let expected = ServerConfig {
        db: cfg.db.clone(),
        model: cfg.model.clone(),
        ..Default::default()
    };
    assert_eq!(cfg, expected);
}

#[test]
fn file_then_env_then_flags() {
    let dir = std::env::temp_dir().join(format!("vgloc-srvcfg-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("c.toml");
    std::fs::write(
        &file,
        "bind = \"127.0.0.1:9000\"\ndb = \"a.vgdb\"\n[limits]\nmax_k = 50\nqueue = 3\n",
    )
    .unwrap();
    let env = env_of(&[
        ("VGLOC_DB", "b.vgdb"),
        ("VGLOC_QUEUE", "7"),
        ("VGLOC_MAX_SEQ_FRAMES", "5"),
        ("VGLOC_LOG_FORMAT", "json"),
    ]);
    let flags = Overrides {
        db: Some("c.vgdb".into()),
        ..Default::default()
    };
    let cfg = ServerConfig::resolve(Some(&file), &env, &flags).unwrap();
    assert_eq!(cfg.bind, "127.0.0.1:9000");
    assert_eq!(cfg.db.as_deref(), Some(Path::new("c.vgdb")));
    assert_eq!((cfg.limits.max_k, cfg.limits.queue), (50, 7));
    assert_eq!(cfg.logging.format, LogFormat::Json);
    assert_eq!(cfg.limits.max_seq_frames, 5);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn the_admin_token_comes_from_the_environment_before_the_file() {
    let dir = std::env::temp_dir().join(format!("vgloc-srvtok-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("token");
    std::fs::write(&file, "from-file\n").unwrap();
    private(&file);
    let toml = format!("db = \"a.vgdb\"\n[admin]\ntoken_file = {:?}\n", file);
    let mut cfg = ServerConfig::from_toml(&toml).unwrap();
    cfg.apply_env(&env_of(&[])).unwrap();
    cfg.admin.resolve_token().unwrap();
    assert_eq!(cfg.admin.token, Some(Secret::new("from-file")));
    assert!(!format!("{cfg:?}").contains("from-file"));
    let mut cfg = ServerConfig::from_toml(&toml).unwrap();
    cfg.apply_env(&env_of(&[("VGLOC_ADMIN_TOKEN", "from-env")]))
        .unwrap();
    cfg.admin.resolve_token().unwrap();
    assert_eq!(cfg.admin.token, Some(Secret::new("from-env")));
    std::fs::write(&file, " \n").unwrap();
    let mut cfg = ServerConfig::from_toml(&toml).unwrap();
    assert!(cfg.admin.resolve_token().is_err());
    cfg.admin.token_file = Some(dir.join("missing"));
    let e = cfg.admin.resolve_token().unwrap_err();
    assert!(format!("{e:#}").contains("token_file"), "{e:#}");
    std::fs::remove_dir_all(&dir).unwrap();
}

fn private(f: &std::path::Path) {
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(f, std::fs::Permissions::from_mode(0o600)).unwrap();
}

#[test]
fn a_token_file_others_can_read_is_refused_with_the_fix() {
    use std::os::unix::fs::PermissionsExt;
    let dir = std::env::temp_dir().join(format!("vgloc-srvperm-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("token");
    std::fs::write(&file, "t0ken\n").unwrap();
    for mode in [0o644, 0o640, 0o604, 0o620] {
        std::fs::set_permissions(&file, std::fs::Permissions::from_mode(mode)).unwrap();
        let mut a = super::Admin {
            token_file: Some(file.clone()),
            ..Default::default()
        };
        let e = format!("{:#}", a.resolve_token().unwrap_err());
        assert!(
            e.contains(&format!("chmod 600 {}", file.display())),
            "{mode:o}: {e}"
        );
        assert!(a.token.is_none());
    }
    for mode in [0o600, 0o400] {
        std::fs::set_permissions(&file, std::fs::Permissions::from_mode(mode)).unwrap();
        let mut a = super::Admin {
            token_file: Some(file.clone()),
            ..Default::default()
        };
        a.resolve_token().unwrap();
        assert_eq!(a.token, Some(Secret::new("t0ken")));
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bad_values_name_the_key() {
    let e = ServerConfig::from_toml("[limits]\nmax_kk = 3\n").unwrap_err();
    assert!(format!("{e:#}").contains("max_kk"), "{e:#}");
    let mut cfg = ServerConfig {
        db: Some("x".into()),
        ..Default::default()
    };
    let e = cfg
        .apply_env(&env_of(&[("VGLOC_MAX_K", "lots")]))
        .unwrap_err();
    assert!(e.to_string().contains("VGLOC_MAX_K"), "{e}");
    cfg.limits.default_k = 500;
    assert!(cfg
        .validate()
        .unwrap_err()
        .to_string()
        .contains("default_k"));
    cfg.limits.default_k = 10;
    cfg.bind = "localhost".into();
    assert!(cfg.validate().unwrap_err().to_string().contains("bind"));
    let none = ServerConfig::default();
    assert!(none.validate().unwrap_err().to_string().contains("--db"));
}

#[test]
fn search_knobs_come_from_file_and_environment_and_are_bounded() {
    let mut cfg = ServerConfig::from_toml("db = \"x\"\n[search]\nnprobe = 4\n").unwrap();
    assert_eq!((cfg.search.nprobe, cfg.search.ef_search), (4, 64));
    cfg.apply_env(&env_of(&[("VGLOC_EF_SEARCH", "200")]))
        .unwrap();
    assert_eq!(cfg.search.ef_search, 200);
    cfg.validate().unwrap();
    for (nprobe, max, needle) in [
        (0, 4096, "search.nprobe"),
        (5000, 4096, "search.nprobe"),
        (1, 0, "search.max_nprobe"),
    ] {
        let mut c = cfg.clone();
        (c.search.nprobe, c.search.max_nprobe) = (nprobe, max);
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains(needle), "{e}");
    }
    let e = ServerConfig::from_toml("[search]\nn_probe = 3\n").unwrap_err();
    assert!(format!("{e:#}").contains("n_probe"), "{e:#}");
}

#[test]
fn the_runtime_comes_from_file_then_env_then_flag_and_a_typo_is_named() {
    let cfg = ServerConfig::from_toml("db = \"a.vgdb\"\nruntime = \"tract\"\n").unwrap();
    assert_eq!(cfg.runtime, RuntimeChoice::Tract);
    let mut c = cfg.clone();
    c.apply_env(&env_of(&[("VGLOC_RUNTIME", "onnxruntime")]))
        .unwrap();
    assert_eq!(c.runtime, RuntimeChoice::Onnxruntime);
    c.apply_overrides(&Overrides {
        runtime: Some(RuntimeChoice::Auto),
        ..Default::default()
    });
    assert_eq!(c.runtime, RuntimeChoice::Auto);
    let e = cfg
        .clone()
        .apply_env(&env_of(&[("VGLOC_RUNTIME", "torch")]))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("VGLOC_RUNTIME") && e.contains("tract, onnxruntime or auto"),
        "{e}"
    );
    let e = ServerConfig::from_toml("runtime = \"fast\"\n")
        .unwrap_err()
        .to_string();
    assert!(e.contains("runtime"), "{e}");
    // max_concurrent extractions share the cores; a lone one gets them all.
    let mut c = cfg;
    c.limits.max_concurrent = 2;
    let t = c.runtime_options(8).threads;
    assert_eq!((t.per_run, t.solo), (4, 8));
}
