//! The online updates of the loaded database: adding one described image (no rebuild; a
//! new copy-on-write version of an in-RAM database) and writing the database back to disk
//! (the version current when the snapshot starts). Neither holds up a search.

use super::service::Service;
use crate::dataset::utm::Utm;
use crate::dataset::{standard_zone, GeoTag, ImageRecord, UtmZone};
use crate::query::test_time::TestMethod;
use crate::query::{decode_image_for, DecodeLimits};
use crate::server::http::errors::ApiError;
use axum::http::StatusCode;
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Where an upload was taken, as the form gives it.
#[derive(Debug, Clone, PartialEq)]
pub enum Position {
    /// A UTM position (from the fields or the file-name convention), checked.
    Tag(GeoTag),
    /// Only `lat` and `lon`: converted into the database's zone when it is added.
    LatLon {
        /// WGS84 latitude, within [`crate::dataset::UTM_LAT`].
        lat: f64,
        /// WGS84 longitude.
        lon: f64,
    },
}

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
    /// The name of the file written (replaced atomically); not its folder.
    pub path: String,
    /// Images in the file.
    pub images: usize,
    /// Size of the file in bytes.
    pub bytes: u64,
    /// Time taken, in milliseconds.
    pub ms: f64,
}

fn zone_conflict(message: String) -> ApiError {
    ApiError::new(StatusCode::CONFLICT, "zone_mismatch", message)
}

/// The UTM position of `lat`/`lon` in the database's zone (an empty database takes the zone
/// of the longitude). 409 where the database has no zone, or the zone cannot hold the place:
/// the request is well formed, the database decides.
fn tag_of_lat_lon(
    lat: f64,
    lon: f64,
    zone: Option<UtmZone>,
    empty: bool,
) -> Result<GeoTag, ApiError> {
    let number =
        match zone {
            Some(z) => z.number,
            None if empty => standard_zone(lon),
            None => return Err(zone_conflict(
                "the database's images carry no UTM zone (a local frame or zone-less UTM): give \
                 the position as utm_east and utm_north, not lat and lon"
                    .into(),
            )),
        };
    let p = Utm::from_lat_lon(lat, lon, number);
    let tag = GeoTag {
        east: p.easting,
        north: p.northing,
        zone: Some(UtmZone {
            number,
            band: Some(p.letter),
        }),
        lat: Some(lat),
        lon: Some(lon),
        extra: Vec::new(),
    };
    tag.check().map_err(|e| {
        zone_conflict(format!(
            "lat {lat}, lon {lon} in the database's zone {number}: {e}; the place is outside \
             what the zone holds"
        ))
    })?;
    Ok(tag)
}

impl Service {
    /// Describes `bytes` (within `limits`, hard-resized as the database images were)
    /// and adds it to the database with geotag `tag`, recorded as `uploaded/NAME` (default
    /// name: `ROW.EXT`). CPU-heavy; adds run one at a time, searches never wait for them.
    /// 409 on a sequence database, 409 `zone_mismatch` when the UTM zone differs from the
    /// database's.
    pub fn add_image(
        &self,
        position: Position,
        name: Option<String>,
        bytes: &[u8],
        limits: DecodeLimits,
    ) -> Result<Added, ApiError> {
        self.check_addable()?;
        let target = Some(self.decode_target(TestMethod::HardResize));
        let img = decode_image_for(bytes, limits, target)?;
        // An add that timed out while decoding stores nothing.
        crate::query::cancel::check()?;
        let ext = match image::guess_format(bytes) {
            Ok(image::ImageFormat::Png) => "png",
            Ok(image::ImageFormat::WebP) => "webp",
            _ => "jpg",
        };
        let d = self
            .pipeline
            .describe_image(&img)
            .map_err(|e| ApiError::internal(format!("describing the image: {e:#}")))?;
        // Adds one at a time, each on the version the previous one stored; searches
        // and snapshots meanwhile read the version they loaded.
        let mut standby = self.standby.lock().unwrap_or_else(|e| e.into_inner());
        let db = self.db();
        let row = db.count().map_err(super::service::search_error)?;
        let name = name.unwrap_or_else(|| format!("{row}.{ext}"));
        let tag = match position {
            Position::Tag(tag) => tag,
            Position::LatLon { lat, lon } => tag_of_lat_lon(lat, lon, db.zone(), row == 0)?,
        };
        let record = ImageRecord {
            path: PathBuf::from("uploaded").join(name),
            tag,
        };
        db.check_zone(&record)
            // 409: the request is well formed but conflicts with the database's state (its
            // zone), which no schema of the request can know.
            .map_err(|e| {
                // The store's reason names a database image's path: log it, answer zones.
                tracing::info!("add refused: {e:#}");
                let zone = |z: Option<crate::dataset::UtmZone>| {
                    z.map_or("no zone".to_string(), |z| z.to_string())
                };
                ApiError::new(
                    StatusCode::CONFLICT,
                    "zone_mismatch",
                    format!(
                        "the image is in {}, the database's images are in {}: distances across \
                         UTM zones or hemispheres are not metres",
                        zone(record.tag.zone),
                        zone(db.zone())
                    ),
                )
            })?;
        let added = Added {
            id: 0,
            path: record.path.display().to_string(),
            utm_east: record.tag.east,
            utm_north: record.tag.north,
            utm_zone: record.tag.zone.map(|z| z.to_string()),
            database_images: 0,
            database_memory_bytes: 0,
        };
        let failed = |e: anyhow::Error| {
            if crate::index::backend::is_unavailable(&e) {
                super::service::search_error(e)
            } else {
                ApiError::internal(format!("adding to the database: {e:#}"))
            }
        };
        let (ids, now) = match db.add_shared(vec![record.clone()], &d) {
            // An engine holds the data: the store in use takes the insert.
            Some(ids) => (ids.map_err(failed)?, db),
            // In RAM: the standby copy takes the image and becomes the current version;
            // searches never wait for it.
            None => standby.add(&self.db, vec![record], &d).map_err(failed)?,
        };
        Ok(Added {
            id: ids.first().copied().unwrap_or_default() as usize,
            database_images: now.count().unwrap_or(row + 1),
            database_memory_bytes: now.memory_bytes(),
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

    /// Writes the version of the database current when it starts atomically to `path`
    /// (temporary file, then rename), without any lock that searches or adds take: both go
    /// on meanwhile (an add makes a new version; this one is written whole). Snapshots run
    /// one at a time.
    pub fn snapshot(&self, path: &Path) -> Result<Snapshot, ApiError> {
        let _one = self.snapshot_lock.lock().unwrap_or_else(|e| e.into_inner());
        let t = Instant::now();
        let version = self.db();
        let db = version.as_in_ram().ok_or_else(|| {
            ApiError::new(
                StatusCode::CONFLICT,
                "engine_database",
                "the database lives in Milvus, which persists every insert: there is no file to \
                 snapshot",
            )
        })?;
        // 500s carry no detail (it goes to the log); the answer names the file alone.
        db.save(path)
            .map_err(|e| ApiError::internal(format!("snapshot: {e:#}")))?;
        let images = db.len();
        drop(version);
        let bytes = std::fs::metadata(path)
            .map_err(|e| ApiError::internal(format!("snapshot {}: {e}", path.display())))?
            .len();
        let file = super::public_path::file_name(path);
        Ok(Snapshot {
            path: file,
            images,
            bytes,
            ms: t.elapsed().as_secs_f64() * 1e3,
        })
    }
}
