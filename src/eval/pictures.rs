//! Prediction pictures, as VPR-methods-evaluation saves them: each chosen query beside its
//! top-k database images, each prediction framed green when it is a positive (within the
//! threshold) and red when not, and a text file of the paths and distances beside it.
//!
//! `DIR/NNNNN.jpg` and `DIR/NNNNN.txt` are named by the query's index in the evaluation's
//! order, so that a picture can be found from the predictions CSV. The text file holds
//! `query PATH EAST NORTH`, `positives COUNT`, then one line per rank:
//! `RANK PATH DISTANCE_M positive|wrong`.

use crate::dataset::ImageRecord;
use crate::index::Neighbor;
use crate::query::{decode::open_image_for, DecodeLimits, DecodeTarget};
use anyhow::{ensure, Context, Result};
use image::{Rgb, RgbImage};
use std::fmt::Write as _;
use std::path::Path;

/// Height of every tile in pixels (widths follow each image's aspect ratio).
pub const TILE_HEIGHT: u32 = 240;
/// Width of the coloured frame around a prediction, and of the gap between tiles.
const FRAME: u32 = 8;
const GREEN: Rgb<u8> = Rgb([0, 190, 60]);
const RED: Rgb<u8> = Rgb([220, 30, 30]);
const WHITE: Rgb<u8> = Rgb([255, 255, 255]);

/// Which queries get a picture, and how many predictions each shows.
#[derive(Debug, Clone, Copy)]
pub struct PictureOptions {
    /// Predictions beside each query.
    pub top_k: usize,
    /// At most this many pictures (the first queries, in order).
    pub limit: usize,
    /// Only queries whose first prediction is not a positive.
    pub only_wrong: bool,
}

/// Writes the pictures of the queries `opts` selects into `dir` (created); returns how many.
pub fn write_pictures(
    dir: &Path,
    queries: &[ImageRecord],
    database: &[ImageRecord],
    results: &[Vec<Neighbor>],
    positives: &[Vec<usize>],
    opts: PictureOptions,
) -> Result<usize> {
    ensure!(opts.top_k >= 1, "--pictures-top must be at least 1");
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let wrong = |i: usize| {
        results[i]
            .first()
            .is_none_or(|h| positives[i].binary_search(&h.index).is_err())
    };
    let chosen: Vec<usize> = (0..queries.len().min(results.len()))
        .filter(|&i| !opts.only_wrong || wrong(i))
        .take(opts.limit)
        .collect();
    for &i in &chosen {
        let q = &queries[i];
        let hits = &results[i][..results[i].len().min(opts.top_k)];
        let mut tiles = vec![(tile(&q.path)?, None)];
        let mut text = format!(
            "query {} {} {}\npositives {}\n",
            q.path.display(),
            q.tag.east,
            q.tag.north,
            positives[i].len()
        );
        for (rank, h) in hits.iter().enumerate() {
            let d = &database[h.index];
            let ok = positives[i].binary_search(&h.index).is_ok();
            tiles.push((tile(&d.path)?, Some(if ok { GREEN } else { RED })));
            let verdict = if ok { "positive" } else { "wrong" };
            let dist = d.tag.distance(&q.tag);
            writeln!(
                text,
                "{} {} {dist:.2} {verdict}",
                rank + 1,
                d.path.display()
            )?;
        }
        let picture = strip(&tiles);
        let base = dir.join(format!("{i:05}"));
        let jpg = base.with_extension("jpg");
        picture
            .save(&jpg)
            .with_context(|| format!("writing {}", jpg.display()))?;
        let txt = base.with_extension("txt");
        std::fs::write(&txt, text).with_context(|| format!("writing {}", txt.display()))?;
    }
    Ok(chosen.len())
}

/// `path` decoded (a large JPEG at reduced scale) and resized to [`TILE_HEIGHT`].
fn tile(path: &Path) -> Result<RgbImage> {
    let target = DecodeTarget {
        width: 1,
        height: TILE_HEIGHT,
    };
    let img = open_image_for(path, DecodeLimits::default(), Some(target))?;
    let (w, h) = img.dimensions();
    // Very wide or tall images are clamped so that one does not dwarf the strip.
    let width = (w as f64 * TILE_HEIGHT as f64 / h.max(1) as f64).round() as u32;
    let width = width.clamp(TILE_HEIGHT / 4, TILE_HEIGHT * 4);
    Ok(crate::model::resize::resize_rgb(&img, width, TILE_HEIGHT))
}

/// The tiles side by side on white, each inside a frame of its colour (none: white).
fn strip(tiles: &[(RgbImage, Option<Rgb<u8>>)]) -> RgbImage {
    let width: u32 = tiles
        .iter()
        .map(|(t, _)| t.width() + 3 * FRAME)
        .sum::<u32>()
        + FRAME;
    let height = TILE_HEIGHT + 4 * FRAME;
    let mut out = RgbImage::from_pixel(width, height, WHITE);
    let mut x0 = FRAME;
    for (t, colour) in tiles {
        let (fw, fh) = (t.width() + 2 * FRAME, t.height() + 2 * FRAME);
        if let Some(c) = colour {
            for y in FRAME..FRAME + fh {
                for x in x0..x0 + fw {
                    out.put_pixel(x, y, *c);
                }
            }
        }
        image::imageops::replace(&mut out, t, (x0 + FRAME).into(), (2 * FRAME).into());
        x0 += fw + FRAME;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_take_their_colour_and_tiles_keep_their_pixels() {
        let a = RgbImage::from_pixel(20, TILE_HEIGHT, Rgb([9, 9, 9]));
        let b = RgbImage::from_pixel(30, TILE_HEIGHT, Rgb([50, 60, 70]));
        let s = strip(&[(a, None), (b, Some(GREEN))]);
        assert_eq!(s.width(), (20 + 3 * FRAME) + (30 + 3 * FRAME) + FRAME);
        // The query's frame is white; the prediction's is green; pixels are copied.
        assert_eq!(*s.get_pixel(FRAME + 1, FRAME + 1), WHITE);
        let x1 = FRAME + 20 + 3 * FRAME;
        assert_eq!(*s.get_pixel(x1 + 1, FRAME + 1), GREEN);
        assert_eq!(
            *s.get_pixel(x1 + FRAME + 5, 2 * FRAME + 5),
            Rgb([50, 60, 70])
        );
        assert_eq!(*s.get_pixel(2 * FRAME + 3, 2 * FRAME + 3), Rgb([9, 9, 9]));
    }
}
