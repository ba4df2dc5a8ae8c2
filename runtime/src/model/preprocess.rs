//! Camera frame → model input: crop, area resize and scale, exactly as the
//! manifest's `preprocessing` says and as `statedrive_export.preprocess`
//! computes it.
//!
//! Owns [`Preprocessor`], built once for a camera size at start (the crop box
//! scaled to the frame, the filter taps and a row buffer are allocated then),
//! and run on every frame into a caller's preallocated `[3, 88, 200]` slice.
//! On the tick it never allocates, reads no clock, does no I/O and never
//! panics; a frame of another size is an error.
//!
//! The rule (the exporter's module doc has the reasoning):
//!
//! 1. crop box scaled from the reference frame with integers,
//!    `x' = (2·x·W + W_ref) / (2·W_ref)` (round half up);
//! 2. "area" resize: output pixel i averages the source interval
//!    `[i·s, (i+1)·s)`, `s = n_in / n_out`, weighted by overlap; rows then
//!    columns (separable);
//! 3. multiply by `scale` (1/255); RGB planes, NCHW.
//!
//! The exporter computes in float64; here the taps are computed in f64 and the
//! sums run in f32, which differs by about 1e-7 (the parity test bounds it).

use crate::model::contract::{IMAGE_HEIGHT, IMAGE_LEN, IMAGE_WIDTH};
use crate::model::manifest::PreprocessingSpec;

/// A frame or camera size that the preprocessor cannot take.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum PreprocessError {
    /// The frame is not the size this preprocessor was built for.
    #[error("camera frame is {got_width}x{got_height}, expected {width}x{height}")]
    FrameSize {
        /// Configured width.
        width: usize,
        /// Configured height.
        height: usize,
        /// The frame's width.
        got_width: usize,
        /// The frame's height.
        got_height: usize,
    },
    /// The RGB24 buffer does not hold width × height × 3 bytes.
    #[error("camera frame holds {got} bytes, a {width}x{height} RGB24 frame has {expected}")]
    FrameLength {
        /// Width.
        width: usize,
        /// Height.
        height: usize,
        /// Bytes expected.
        expected: usize,
        /// Bytes given.
        got: usize,
    },
    /// The crop box is empty for this camera size.
    #[error("a {width}x{height} camera leaves an empty crop box")]
    EmptyCrop {
        /// Width.
        width: usize,
        /// Height.
        height: usize,
    },
    /// The output slice is not `[3, 88, 200]`.
    #[error("output buffer holds {got} values, expected {IMAGE_LEN}")]
    OutputLength {
        /// Values given.
        got: usize,
    },
}

/// A borrowed RGB24 frame: `height` rows of `width` pixels, 3 bytes each.
#[derive(Debug, Clone, Copy)]
pub struct Frame<'a> {
    /// Pixels per row.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// `width * height * 3` bytes, row-major, R G B.
    pub rgb: &'a [u8],
}

/// Sparse rows of an area-filter matrix: for each output index, the first
/// source index and its weights.
#[derive(Debug, Clone)]
struct Taps {
    first: Vec<usize>,
    offsets: Vec<usize>,
    weights: Vec<f32>,
}

impl Taps {
    fn area(n_in: usize, n_out: usize) -> Taps {
        let s = n_in as f64 / n_out as f64;
        let mut taps = Taps {
            first: Vec::with_capacity(n_out),
            offsets: Vec::with_capacity(n_out + 1),
            weights: Vec::new(),
        };
        taps.offsets.push(0);
        for i in 0..n_out {
            let lo = i as f64 * s;
            let hi = (i + 1) as f64 * s;
            let k0 = lo.floor() as usize;
            let k1 = (hi.ceil() as usize).min(n_in);
            let mut first = None;
            for k in k0..k1 {
                let overlap = hi.min((k + 1) as f64) - lo.max(k as f64);
                if overlap > 0.0 {
                    first.get_or_insert(k);
                    taps.weights.push((overlap / s) as f32);
                } else if first.is_some() {
                    // Keep taps contiguous: a zero inside the span keeps its slot.
                    taps.weights.push(0.0);
                }
            }
            taps.first.push(first.unwrap_or(k0.min(n_in - 1)));
            taps.offsets.push(taps.weights.len());
        }
        taps
    }

    fn row(&self, i: usize) -> (usize, &[f32]) {
        (
            self.first[i],
            &self.weights[self.offsets[i]..self.offsets[i + 1]],
        )
    }
}

/// Crop, resize and scale for one camera size; buffers allocated at build.
#[derive(Debug, Clone)]
pub struct Preprocessor {
    width: usize,
    height: usize,
    crop: [usize; 4],
    rows: Taps,
    cols: Taps,
    scale: f32,
    /// Vertically filtered rows: `IMAGE_HEIGHT × crop_width × 3`.
    tmp: Vec<f32>,
}

fn scale_coord(v: u32, size: usize, reference: u32) -> usize {
    let (v, size, reference) = (u64::from(v), size as u64, u64::from(reference));
    ((2 * v * size + reference) / (2 * reference)) as usize
}

impl Preprocessor {
    /// A preprocessor for `width × height` frames (the one allocation point).
    pub fn new(
        spec: &PreprocessingSpec,
        width: usize,
        height: usize,
    ) -> Result<Preprocessor, PreprocessError> {
        let [rw, rh] = spec.reference_size;
        let [l, t, r, b] = spec.crop_box;
        let crop = [
            scale_coord(l, width, rw),
            scale_coord(t, height, rh),
            scale_coord(r, width, rw),
            scale_coord(b, height, rh),
        ];
        if crop[2] <= crop[0] || crop[3] <= crop[1] || crop[2] > width || crop[3] > height {
            return Err(PreprocessError::EmptyCrop { width, height });
        }
        let crop_w = crop[2] - crop[0];
        let crop_h = crop[3] - crop[1];
        Ok(Preprocessor {
            width,
            height,
            crop,
            rows: Taps::area(crop_h, IMAGE_HEIGHT),
            cols: Taps::area(crop_w, IMAGE_WIDTH),
            scale: spec.scale,
            tmp: vec![0.0; IMAGE_HEIGHT * crop_w * 3],
        })
    }

    /// The camera size this preprocessor takes.
    pub fn frame_size(&self) -> (usize, usize) {
        (self.width, self.height)
    }

    /// The crop box in frame pixels, `[left, top, right, bottom)`.
    pub fn crop_box(&self) -> [usize; 4] {
        self.crop
    }

    /// Preprocess `frame` into `out` (`[3, 88, 200]`, planar RGB). No allocation.
    pub fn run(&mut self, frame: Frame<'_>, out: &mut [f32]) -> Result<(), PreprocessError> {
        if (frame.width, frame.height) != (self.width, self.height) {
            return Err(PreprocessError::FrameSize {
                width: self.width,
                height: self.height,
                got_width: frame.width,
                got_height: frame.height,
            });
        }
        let expected = self.width * self.height * 3;
        if frame.rgb.len() != expected {
            return Err(PreprocessError::FrameLength {
                width: self.width,
                height: self.height,
                expected,
                got: frame.rgb.len(),
            });
        }
        if out.len() != IMAGE_LEN {
            return Err(PreprocessError::OutputLength { got: out.len() });
        }
        let [left, top, right, _] = self.crop;
        let row_len = (right - left) * 3;
        let stride = self.width * 3;
        // Vertical pass: each output row is a weighted sum of source rows.
        for i in 0..IMAGE_HEIGHT {
            let (first, weights) = self.rows.row(i);
            let acc = &mut self.tmp[i * row_len..(i + 1) * row_len];
            acc.fill(0.0);
            for (k, &w) in weights.iter().enumerate() {
                let start = (top + first + k) * stride + left * 3;
                let src = &frame.rgb[start..start + row_len];
                for (a, &p) in acc.iter_mut().zip(src) {
                    *a += w * f32::from(p);
                }
            }
        }
        // Horizontal pass into planar output, then scale.
        let plane = IMAGE_HEIGHT * IMAGE_WIDTH;
        for i in 0..IMAGE_HEIGHT {
            let row = &self.tmp[i * row_len..(i + 1) * row_len];
            for j in 0..IMAGE_WIDTH {
                let (first, weights) = self.cols.row(j);
                let mut rgb = [0.0f32; 3];
                for (k, &w) in weights.iter().enumerate() {
                    let px = &row[(first + k) * 3..(first + k) * 3 + 3];
                    rgb[0] += w * px[0];
                    rgb[1] += w * px[1];
                    rgb[2] += w * px[2];
                }
                let o = i * IMAGE_WIDTH + j;
                out[o] = rgb[0] * self.scale;
                out[plane + o] = rgb[1] * self.scale;
                out[2 * plane + o] = rgb[2] * self.scale;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(crop_box: [u32; 4]) -> PreprocessingSpec {
        PreprocessingSpec {
            crop_box,
            ..PreprocessingSpec::carla100()
        }
    }

    #[test]
    fn crop_box_scales_like_the_exporter() {
        let s = spec([0, 90, 800, 485]);
        assert_eq!(
            Preprocessor::new(&s, 800, 600).unwrap().crop_box(),
            [0, 90, 800, 485]
        );
        assert_eq!(
            Preprocessor::new(&s, 1600, 1200).unwrap().crop_box(),
            [0, 180, 1600, 970]
        );
        assert_eq!(
            Preprocessor::new(&s, 640, 480).unwrap().crop_box(),
            [0, 72, 640, 388]
        );
        assert_eq!(
            Preprocessor::new(&s, 0, 600).unwrap_err(),
            PreprocessError::EmptyCrop {
                width: 0,
                height: 600
            }
        );
    }

    #[test]
    fn taps_sum_to_one() {
        for (n_in, n_out) in [(395, 88), (800, 200), (50, 88), (88, 88), (1, 200)] {
            let taps = Taps::area(n_in, n_out);
            for i in 0..n_out {
                let (first, w) = taps.row(i);
                let sum: f32 = w.iter().sum();
                assert!((sum - 1.0).abs() < 1e-5, "{n_in}->{n_out} row {i}: {sum}");
                assert!(first + w.len() <= n_in);
            }
        }
    }

    #[test]
    fn integer_factor_is_the_block_mean() {
        // Crop 800 x 352 shrinks by exactly 4 in both directions.
        let mut p = Preprocessor::new(&spec([0, 100, 800, 452]), 800, 600).unwrap();
        let rgb: Vec<u8> = (0..800 * 600 * 3).map(|i| (i * 7 % 251) as u8).collect();
        let mut out = vec![0.0; IMAGE_LEN];
        p.run(
            Frame {
                width: 800,
                height: 600,
                rgb: &rgb,
            },
            &mut out,
        )
        .unwrap();
        for (c, i, j) in [(0, 0, 0), (1, 40, 77), (2, 87, 199)] {
            let mut sum = 0.0f64;
            for y in 0..4 {
                for x in 0..4 {
                    sum += f64::from(rgb[((100 + 4 * i + y) * 800 + 4 * j + x) * 3 + c]);
                }
            }
            let want = sum / 16.0 / 255.0;
            let got = f64::from(out[c * IMAGE_HEIGHT * IMAGE_WIDTH + i * IMAGE_WIDTH + j]);
            assert!((got - want).abs() < 1e-6, "({c},{i},{j}): {got} vs {want}");
        }
    }

    #[test]
    fn an_applied_spec_only_scales_a_compact_frame() {
        let spec = PreprocessingSpec::carla100().applied();
        let mut p = Preprocessor::new(&spec, IMAGE_WIDTH, IMAGE_HEIGHT).unwrap();
        assert_eq!(p.crop_box(), [0, 0, IMAGE_WIDTH, IMAGE_HEIGHT]);
        let rgb: Vec<u8> = (0..IMAGE_LEN).map(|i| (i * 7 % 251) as u8).collect();
        let mut out = vec![0.0; IMAGE_LEN];
        p.run(
            Frame {
                width: IMAGE_WIDTH,
                height: IMAGE_HEIGHT,
                rgb: &rgb,
            },
            &mut out,
        )
        .unwrap();
        for c in 0..3 {
            for i in 0..IMAGE_HEIGHT * IMAGE_WIDTH {
                let want = f32::from(rgb[i * 3 + c]) * spec.scale;
                assert_eq!(out[c * IMAGE_HEIGHT * IMAGE_WIDTH + i], want, "({c},{i})");
            }
        }
    }

    #[test]
    fn wrong_frames_are_errors_not_panics() {
        let mut p = Preprocessor::new(&spec([0, 90, 800, 485]), 800, 600).unwrap();
        let mut out = vec![0.0; IMAGE_LEN];
        let small = vec![0u8; 10];
        let frame = |w, h, rgb| Frame {
            width: w,
            height: h,
            rgb,
        };
        assert!(matches!(
            p.run(frame(640, 480, &small), &mut out),
            Err(PreprocessError::FrameSize { .. })
        ));
        assert!(matches!(
            p.run(frame(800, 600, &small), &mut out),
            Err(PreprocessError::FrameLength { .. })
        ));
        let full = vec![0u8; 800 * 600 * 3];
        assert!(matches!(
            p.run(frame(800, 600, &full), &mut out[..10]),
            Err(PreprocessError::OutputLength { got: 10 })
        ));
    }
}
