//! The online updates of the loaded database: adding one described image (under the
//! write lock, no rebuild) and writing the database back to disk (under the read lock).

use super::errors::ApiError;
use super::service::Service;
use crate::dataset::{GeoTag, ImageRecord};
use crate::query::decode_image;
use axum::http::StatusCode;
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// What `POST /v1/images` did.
#[derive(Debug, Clone, Serialize)]
pub struct Added {
    /// Row of the new image (what `/localize` reports as `id`).
    pub id: usize,
    /// The path recorded for it.
    pub path: String,
    /// UTM easting in metres.
    pub utm_east: f64,
    /// UTM northing in metres.
    pub utm_north: f64,
    /// UTM zone, when given.
    pub utm_zone: Option<String>,
    /// Images in the database now.
    pub database_images: usize,
    /// Descriptor bytes held in RAM now.
    pub database_memory_bytes: usize,
}

/// What `POST /v1/snapshot` wrote.
#[derive(Debug, Clone, Serialize)]
pub struct Snapshot {
    /// The file written (replaced atomically).
    pub path: String,
    /// Images in the file.
    pub images: usize,
    /// Size of the file in bytes.
    pub bytes: u64,
    /// Time taken, in milliseconds.
    pub ms: f64,
}

impl Service {
    /// Describes `bytes` (at most `max_pixels`, hard-resized as the database images were)
    /// and adds it to the database with geotag `tag`, recorded as `uploaded/NAME` (default
    /// name: `ROW.EXT`). CPU-heavy; the write lock is held only for the insertion. 409 on a
    /// sequence database, 409 `zone_mismatch` when the UTM zone differs from the database's.
    pub fn add_image(
        &self,
        tag: GeoTag,
        name: Option<String>,
        bytes: &[u8],
        max_pixels: u64,
    ) -> Result<Added, ApiError> {
        self.check_addable()?;
        let img = decode_image(bytes, max_pixels)?;
        let ext = match image::guess_format(bytes) {
            Ok(image::ImageFormat::Png) => "png",
            Ok(image::ImageFormat::WebP) => "webp",
            _ => "jpg",
        };
        let d = self
            .pipeline
            .describe_image(&img)
            .map_err(|e| ApiError::internal(format!("describing the image: {e:#}")))?;
        let mut db = self.db_mut();
        let row = db.count().map_err(super::service::search_error)?;
        let name = name.unwrap_or_else(|| format!("{row}.{ext}"));
        let record = ImageRecord {
            path: PathBuf::from("uploaded").join(name),
            tag,
        };
        db.check_zone(&record)
            // 409: the request is well formed but conflicts with the database's state (its
            // zone), which no schema of the request can know.
            .map_err(|e| ApiError::new(StatusCode::CONFLICT, "zone_mismatch", e.to_string()))?;
        let added = Added {
            id: 0,
            path: record.path.display().to_string(),
            utm_east: record.tag.east,
            utm_north: record.tag.north,
            utm_zone: record.tag.zone.map(|z| z.to_string()),
            database_images: 0,
            database_memory_bytes: 0,
        };
        let ids = db.add(vec![record], &d).map_err(|e| {
            if crate::index::backend::is_unavailable(&e) {
                super::service::search_error(e)
            } else {
                ApiError::internal(format!("adding to the database: {e:#}"))
            }
        })?;
        Ok(Added {
            id: ids.first().copied().unwrap_or_default() as usize,
            database_images: db.count().unwrap_or(row + 1),
            database_memory_bytes: db.memory_bytes(),
            ..added
        })
    }

    /// 409 `sequence_database` when images cannot be added (a sequence database).
    pub fn check_addable(&self) -> Result<(), ApiError> {
        if self.seq.is_some() {
            return Err(ApiError::new(
                StatusCode::CONFLICT,
                "sequence_database",
                "the loaded database is a sequence database: adding images (or sequences) to it \
                 is not supported; rebuild it with `vgloc index --seq-len F`",
            ));
        }
        Ok(())
    }

    /// Writes the database atomically to `path` (temporary file, then rename), holding the
    /// read lock meanwhile: adds wait, searches go on. Snapshots run one at a time.
    pub fn snapshot(&self, path: &Path) -> Result<Snapshot, ApiError> {
        let _one = self.snapshot_lock.lock().unwrap_or_else(|e| e.into_inner());
        let t = Instant::now();
        let guard = self.db();
        let db = guard.as_in_ram().ok_or_else(|| {
            ApiError::new(
                StatusCode::CONFLICT,
                "engine_database",
                "the database lives in Milvus, which persists every insert: there is no file to \
                 snapshot",
            )
        })?;
        db.save(path)
            .map_err(|e| ApiError::internal(format!("snapshot: {e:#}")))?;
        let images = db.len();
        drop(guard);
        let bytes = std::fs::metadata(path)
            .map_err(|e| ApiError::internal(format!("snapshot {}: {e}", path.display())))?
            .len();
        Ok(Snapshot {
            path: path.display().to_string(),
            images,
            bytes,
            ms: t.elapsed().as_secs_f64() * 1e3,
        })
    }
}
