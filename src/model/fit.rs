//! How an image reaches the network's input size, as the sidecar records it
//! (`preprocess.fit`), so that a model is fed the way its method evaluates it: SALAD's and
//! BoQ's evaluation resize straight to 322×322; MegaLoc's forward rounds each side of its
//! input to the nearest multiple of 14 (`round(h / 14) * 14`, Python's round) and resizes
//! again before its ViT.

use anyhow::{bail, Result};
use image::RgbImage;
use serde::{Deserialize, Serialize};
use std::borrow::Cow;

named_enum! {
    /// The `--fit` choice of `vgloc models build` for a DINOv2 backbone.
    #[derive(Default)]
    FitChoice("input fit") {
        /// Resize straight to the size given (which must then be a multiple of 14).
        #[default]
        Resize = "resize",
        /// Resize to the size given, then to the nearest multiple of 14 (MegaLoc).
        Round = "round",
    }
}

/// How an image reaches the sidecar's `height × width`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Fit {
    /// Resized straight to `height × width` (bilinear, antialiased), as torchvision's
    /// `Resize((h, w))`.
    #[default]
    Resize,
    /// Resized to `height × width` here (the evaluation's size), then each side to the
    /// nearest multiple of `multiple` (Python's `round(side / multiple) * multiple`, ties to
    /// even), which is the sidecar's input size: MegaLoc's forward.
    RoundToMultiple {
        /// Height of the first resize.
        height: usize,
        /// Width of the first resize.
        width: usize,
        /// The patch side the network needs (14).
        multiple: usize,
    },
}

/// `round(side / multiple) * multiple` with Python 3's `round` (half to even): 21 → 28
/// and 35 → 28 for 14.
pub fn round_to_multiple(side: usize, multiple: usize) -> usize {
    let (q, r) = (side / multiple, side % multiple);
    let up = match (2 * r).cmp(&multiple) {
        std::cmp::Ordering::Greater => true,
        std::cmp::Ordering::Less => false,
        std::cmp::Ordering::Equal => q % 2 == 1,
    };
    (q + up as usize) * multiple
}

impl Fit {
    /// The fit that resizes to `(h, w)` and then rounds to `multiple`, and the network's
    /// input size it gives; an error when a side rounds to 0.
    pub fn round((h, w): (usize, usize), multiple: usize) -> Result<(Fit, (usize, usize))> {
        if multiple == 0 {
            bail!("the multiple to round to must be positive");
        }
        let size = (
            round_to_multiple(h, multiple),
            round_to_multiple(w, multiple),
        );
        if size.0 == 0 || size.1 == 0 {
            bail!(
                "{h}×{w} rounds to {}×{} at multiples of {multiple}: too small an input",
                size.0,
                size.1
            );
        }
        let fit = Fit::RoundToMultiple {
            height: h,
            width: w,
            multiple,
        };
        Ok((fit, size))
    }

    /// Checks that a rounding fit gives `height × width` (a sidecar edited by hand).
    pub fn validate(&self, height: usize, width: usize) -> Result<()> {
        if let Fit::RoundToMultiple {
            height: h,
            width: w,
            multiple,
        } = *self
        {
            let (_, size) = Fit::round((h, w), multiple)?;
            if size != (height, width) {
                bail!(
                    "fit rounds {h}×{w} to multiples of {multiple}, which is {}×{}, but the \
                     input size is {height}×{width}",
                    size.0,
                    size.1
                );
            }
        }
        Ok(())
    }

    /// The size an image is first resized to: the rounding fit's, else the input's.
    pub fn source_size(&self, height: usize, width: usize) -> (usize, usize) {
        match *self {
            Fit::Resize => (height, width),
            Fit::RoundToMultiple { height, width, .. } => (height, width),
        }
    }

    /// `img` at `height × width` the way this fit gets there (a borrow when it is already
    /// at that size: a test-time crop, or an image this fit has already brought there).
    pub fn apply<'a>(&self, img: &'a RgbImage, height: usize, width: usize) -> Cow<'a, RgbImage> {
        let resize = super::resize::resize_rgb;
        let at = |i: &RgbImage, h: usize, w: usize| i.dimensions() == (w as u32, h as u32);
        if at(img, height, width) {
            return Cow::Borrowed(img);
        }
        let (sh, sw) = self.source_size(height, width);
        let first: Cow<RgbImage> = match at(img, sh, sw) {
            true => Cow::Borrowed(img),
            false => Cow::Owned(resize(img, sw as u32, sh as u32)),
        };
        match at(&first, height, width) {
            true => first,
            false => Cow::Owned(resize(&first, width as u32, height as u32)),
        }
    }

    /// One line for reports: `resize to 322×322`, or `resize to 240×320, then to the
    /// nearest multiples of 14: 238×322`.
    pub fn label(&self, height: usize, width: usize) -> String {
        match *self {
            Fit::Resize => format!("resize to {height}×{width}"),
            Fit::RoundToMultiple {
                height: h,
                width: w,
                multiple,
            } => format!(
                "resize to {h}×{w}, then to the nearest multiples of {multiple}: {height}×{width}"
            ),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rounding_is_pythons_half_to_even() {
        // round(h / 14) * 14 in Python 3: 7 → 0, 21 → 28, 35 → 28, 49 → 56, 240 → 238.
        let cases = [
            (7, 0),
            (8, 14),
            (21, 28),
            (35, 28),
            (49, 56),
            (240, 238),
            (320, 322),
        ];
        for (side, want) in cases {
            assert_eq!(round_to_multiple(side, 14), want, "{side}");
        }
        assert_eq!(Fit::round((240, 320), 14).unwrap().1, (238, 322));
        let e = Fit::round((7, 320), 14).unwrap_err().to_string();
        assert!(e.contains("7×320 rounds to 0×322"), "{e}");
    }

    #[test]
    fn a_fit_that_does_not_give_the_input_size_is_refused() {
        let (fit, (h, w)) = Fit::round((240, 320), 14).unwrap();
        assert!(fit.validate(h, w).is_ok());
        let e = fit.validate(224, 322).unwrap_err().to_string();
        assert!(e.contains("238×322") && e.contains("224×322"), "{e}");
        assert!(Fit::Resize.validate(17, 19).is_ok());
    }

    #[test]
    fn rounding_resizes_twice_and_reports_both_sizes() {
        let img = RgbImage::from_fn(64, 48, |x, y| image::Rgb([x as u8 * 4, y as u8 * 5, 99]));
        let (fit, (h, w)) = Fit::round((30, 40), 14).unwrap();
        assert_eq!((h, w), (28, 42));
        let out = fit.apply(&img, h, w);
        let by_hand = crate::model::resize::resize_rgb(
            &crate::model::resize::resize_rgb(&img, 40, 30),
            42,
            28,
        );
        assert_eq!(*out, by_hand);
        assert_ne!(*out, crate::model::resize::resize_rgb(&img, 42, 28));
        assert_eq!(
            fit.label(h, w),
            "resize to 30×40, then to the nearest multiples of 14: 28×42"
        );
        assert!(matches!(
            Fit::Resize.apply(&by_hand, 28, 42),
            Cow::Borrowed(_)
        ));
    }
}
