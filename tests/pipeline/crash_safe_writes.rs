//! Database writes survive a kill: `vgloc add --out FILE` is killed with SIGKILL at random
//! moments (loading, describing, writing, renaming), and FILE must always load as the
//! complete old database or the complete new one, never a corrupt or missing file.

use crate::common;

use common::server::fixture;
use std::process::Command;
use std::time::Instant;
use vgloc::dataset::ImageRecord;
use vgloc::index::Database;

/// Rows added to the fixture's database so that writing it takes a while (about 13 MB).
const EXTRA_ROWS: usize = 50_000;
/// SIGKILLs.
const KILLS: usize = 24;

#[test]
fn sigkill_during_a_write_leaves_the_old_or_the_new_database() {
    let _alone = common::alone();
    let f = fixture();
    let dir = common::fresh_dir(f.dir.join("crash"));
    // The base: the fixture's database and many more rows (copies of its geotags).
    let mut base = f.db.clone();
    let dim = base.meta.dim;
    let records: Vec<ImageRecord> = (0..EXTRA_ROWS)
        .map(|i| {
            let r = &f.db.meta.records[i % f.db.len()];
            ImageRecord {
                path: format!("extra/{i}.jpg").into(),
                tag: r.tag.clone(),
            }
        })
        .collect();
    let desc: Vec<f32> = (0..EXTRA_ROWS * dim)
        .map(|i| ((i * 7919) % 1000) as f32 / 1000.0 - 0.5)
        .collect();
    base.add(records, &desc).unwrap();
    let base_path = dir.join("base.vgdb");
    base.save(&base_path).unwrap();
    // Two new images to add.
    let images = dir.join("new");
    std::fs::create_dir_all(&images).unwrap();
    for q in &f.queries[..2] {
        std::fs::copy(q, images.join(q.file_name().unwrap())).unwrap();
    }
    let (old_len, new_len) = (f.db.len(), base.len() + 2);
    let target = dir.join("target.vgdb");
    let writer = || {
        Command::new(env!("CARGO_BIN_EXE_vgloc"))
            .args(["add", "--db"])
            .arg(&base_path)
            .arg("--images")
            .arg(&images)
            .arg("--out")
            .arg(&target)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap()
    };
    // One uninterrupted run: how long a write takes, and the new database it makes.
    std::fs::copy(&f.db_path, &target).unwrap();
    let t = Instant::now();
    assert!(writer().wait().unwrap().success());
    let full = t.elapsed();
    assert_eq!(Database::load(&target).unwrap().len(), new_len);

    let mut x = 0x2545_F491_4F6C_DD1Du64 ^ std::process::id() as u64;
    let (mut saw_old, mut saw_new) = (0, 0);
    for i in 0..KILLS {
        std::fs::copy(&f.db_path, &target).unwrap();
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        // Uniform over the run and a little past it.
        let at = full.mul_f64((x % 1000) as f64 / 1000.0 * 1.1);
        let mut child = writer();
        std::thread::sleep(at);
        let _ = child.kill(); // SIGKILL
        let _ = child.wait();
        let db = Database::load(&target)
            .unwrap_or_else(|e| panic!("kill {i} at {at:?}: the file does not load: {e:#}"));
        match db.len() {
            n if n == old_len => saw_old += 1,
            n if n == new_len => saw_new += 1,
            n => panic!("kill {i} at {at:?}: {n} images, neither old nor new"),
        }
    }
    eprintln!(
        "{KILLS} SIGKILLs over a {} ms write: {saw_old} old, {saw_new} new, 0 corrupt",
        full.as_millis()
    );
}
