//! The service tests' fixture (`tests/server*.rs`): a small synthetic city indexed once
//! with the tiny random-weights model, and in-process servers on 127.0.0.1 over it.

use super::http::{form, get, post_with, Part, Reply};
use super::spec::conforms;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use std::time::Duration;
use vgloc::aggregate::{AggregatorKind, AggregatorSpec};
use vgloc::dataset::{load_images, LoadOptions, Role};
use vgloc::index::{Database, IndexOptions, IndexSpec, Metric};
use vgloc::model::zoo::{build_to, Arch, BuildOptions as ModelOptions};
use vgloc::model::ModelCard;
use vgloc::query::build::{build_database, BuildOptions};
use vgloc::query::extract::ExtractOptions;
use vgloc::sequence::{build_sequence_database, build_sequences};
use vgloc::sequence::{FrameOrder, SeqAggregator, SeqDatabase, WindowOptions};
use vgloc::server::config::Secret;
use vgloc::server::{Server, ServerConfig};
use vgloc::synth::{generate, SynthConfig};

/// Body limit of the test servers: small, so that "oversize" is cheap to send.
pub const MAX_BODY: usize = 256 * 1024;

/// The city, its database and the model, built once per test binary.
pub struct Fixture {
    /// The database file (never changed by the tests: servers that write copy it first).
    pub db_path: PathBuf,
    /// The database, as built.
    pub db: Database,
    /// Database image paths, in row order.
    pub db_images: Vec<PathBuf>,
    /// Query image paths.
    pub queries: Vec<PathBuf>,
    /// Folder of this fixture (removed by the next run once this process is gone).
    pub dir: PathBuf,
    /// The ONNX model.
    pub model: PathBuf,
    /// Its card, at the fixture's input size.
    pub card: ModelCard,
}

const PREFIX: &str = "vgloc-srvfix-";

/// GeM per image, inner product, no PCA: how every fixture database is described.
pub fn gem_options() -> BuildOptions {
    BuildOptions {
        aggregator: AggregatorSpec {
            kind: AggregatorKind::Gem,
            ..Default::default()
        },
        pca_dim: None,
        metric: Metric::InnerProduct,
        extract: ExtractOptions::default(),
    }
}

/// A sequence database of `len`-frame windows (ordered by name field 7, split at gaps
/// over 40 m) over the fixture's city, saved as `city-{kind}{len}.vgdb` in the fixture.
pub fn seq_database(kind: SeqAggregator, len: usize) -> (PathBuf, SeqDatabase) {
    let f = fixture();
    let frames = load_images(&f.dir.join("city"), Role::Database, &LoadOptions::default()).unwrap();
    let window = WindowOptions {
        len,
        stride: 1,
        order: FrameOrder::Field(7),
        group_field: None,
        max_gap_m: Some(40.0),
    };
    let seqs = build_sequences(frames, &window).unwrap();
    let sdb = build_sequence_database(
        &f.model,
        f.card.clone(),
        seqs,
        vgloc::sequence::descriptors::SeqHead {
            aggregator: kind,
            layer: None,
            db_order: None,
        },
        &window,
        &gem_options(),
    )
    .unwrap();
    let path = f.dir.join(format!("city-{kind}{len}.vgdb"));
    sdb.save(&path).unwrap();
    (path, sdb)
}

/// The fixture of this test binary.
pub fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| {
        // Statics are never dropped, so each run removes what finished runs left behind.
        let tmp = std::env::temp_dir();
        for e in std::fs::read_dir(&tmp).into_iter().flatten().flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if let Some(pid) = name.strip_prefix(PREFIX).and_then(|r| r.rsplit('-').next()) {
                if !Path::new(&format!("/proc/{pid}")).exists() {
                    let _ = std::fs::remove_dir_all(e.path());
                }
            }
        }
        let dir = tmp.join(format!(
            "{PREFIX}{}-{}",
            env!("CARGO_CRATE_NAME"),
            std::process::id()
        ));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let city = dir.join("city");
        let synth = SynthConfig {
            places: 30,
            height: 96,
            width: 128,
            seed: 3,
            ..Default::default()
        };
        generate(&synth, &city, true).unwrap();
        let model = build_to(Arch::Tiny, &ModelOptions::default(), &dir.join("models")).unwrap();
        let mut card = ModelCard::load_for(&model).unwrap().unwrap();
        (card.preprocess.height, card.preprocess.width) = (96, 128);
        let records = load_images(&city, Role::Database, &LoadOptions::default()).unwrap();
        let db_images = records.iter().map(|r| r.path.clone()).collect();
        let db = build_database(&model, card.clone(), records, &gem_options()).unwrap();
        let db_path = dir.join("city.vgdb");
        db.save(&db_path).unwrap();
        let queries = load_images(&city, Role::Queries, &LoadOptions::default())
            .unwrap()
            .into_iter()
            .map(|r| r.path)
            .collect();
        Fixture {
            db_path,
            db,
            db_images,
            queries,
            dir,
            model,
            card,
        }
    })
}

/// A configuration on a free port over `db` (default: the fixture's database), with the
/// small body limit and 2 concurrent extractions.
pub fn test_config_for(db: &Path) -> ServerConfig {
    let mut cfg = ServerConfig {
        bind: "127.0.0.1:0".into(),
        db: Some(db.to_path_buf()),
        ..Default::default()
    };
    cfg.limits.max_body_bytes = MAX_BODY;
    cfg.limits.max_concurrent = 2;
    cfg
}

/// [`test_config_for`] the fixture's database.
pub fn test_config() -> ServerConfig {
    test_config_for(&fixture().db_path)
}

/// Starts an in-process server with `cfg` on its own runtime thread; returns once ready.
pub fn start(cfg: ServerConfig) -> SocketAddr {
    let server = Server::bind(cfg).unwrap();
    let addr = server.local_addr();
    std::thread::spawn(move || {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .unwrap();
        rt.block_on(server.run(std::future::pending())).unwrap();
    });
    wait_ready(addr);
    addr
}

/// Waits (bounded) until `/readyz` answers 200.
pub fn wait_ready(addr: SocketAddr) {
    for _ in 0..600 {
        if get(addr, "/readyz").status == 200 {
            return;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    panic!("server at {addr} never became ready");
}

/// The server most tests of a binary share (default limits but a small body limit).
pub fn main_server() -> SocketAddr {
    static S: OnceLock<SocketAddr> = OnceLock::new();
    *S.get_or_init(|| start(test_config()))
}

// ---------------------------------------------------------------- admin endpoints

/// The admin token of [`admin_server`].
pub const TOKEN: &str = "s3cret-admin-token-for-tests";

/// A copy of the fixture's database in a folder of its own (`name`), optionally under
/// another index, so that a test's adds and snapshots touch nothing else.
pub fn db_copy(name: &str, index: Option<&str>) -> PathBuf {
    let f = fixture();
    let dir = f.dir.join(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("city.vgdb");
    match index {
        None => {
            std::fs::copy(&f.db_path, &path).unwrap();
        }
        Some(spec) => {
            let spec: IndexSpec = spec.parse().unwrap();
            let db = f.db.clone().with_index(&IndexOptions::from(spec)).unwrap();
            db.save(&path).unwrap();
        }
    }
    path
}

/// A server with the admin token over `db`.
pub fn admin_server(db: &Path) -> SocketAddr {
    let mut cfg = test_config_for(db);
    cfg.admin.token = Some(Secret::new(TOKEN));
    start(cfg)
}

/// `Bearer TOKEN`.
pub fn bearer() -> String {
    format!("Bearer {TOKEN}")
}

/// `POST /v1/images` of `parts` with the token; checked against the spec.
pub fn add(addr: SocketAddr, parts: &[Part]) -> Reply {
    let (ct, body) = form(parts);
    let auth = bearer();
    let r = post_with(
        addr,
        "/v1/images",
        &[("Content-Type", &ct), ("Authorization", &auth)],
        &body,
    );
    conforms("post", Some("/v1/images"), &r);
    r
}

/// `database_images` of `/v1/info`.
pub fn images(addr: SocketAddr) -> u64 {
    get(addr, "/v1/info").json()["database_images"]
        .as_u64()
        .unwrap()
}

/// The fixture's UTM zone as `33T`, `None` for zone-less names.
pub fn zone() -> Option<String> {
    fixture().db.meta.records[0].tag.zone.map(|z| z.to_string())
}

/// Text parts of a position with the fixture's zone.
pub fn position<'a>(east: &'a str, north: &'a str, zone: &'a Option<String>) -> Vec<Part<'a>> {
    let mut v = vec![Part::Text("utm_east", east), Part::Text("utm_north", north)];
    if let Some(z) = zone {
        v.push(Part::Text("utm_zone", z));
    }
    v
}
