//! The built-in explanations, drawn: each stage's attention over the 72
//! visual tokens as a heat map on the original camera frame, with what the
//! model said written on the picture (the paper's Fig. 4–5).
//!
//! Owns the mapping from a token back to camera pixels ([`cell_box`]): the
//! backbone's 4 × 18 feature map covers the model's 200 × 88 input in equal
//! cells (token `h * 18 + w`, row-major, as the exporter flattens it), and
//! that input is the camera's crop box resized, so cell `(h, w)` is the
//! crop box's `(h, w)` cell of a 4 × 18 grid. The heat ([`heat`]) is the
//! map scaled from its smallest to its largest value, upsampled bilinearly between the
//! cells' centres (clamped at the crop box's edge; nothing outside it: the
//! model never saw it), coloured with the perceptual `inferno` map
//! (colorous) and blended with alpha rising with the heat, so that the
//! frame shows through where the model does not look. The text is an
//! 8 × 8 bitmap font (font8x8) scaled ×2: no font file to ship.
//!
//! Explanations are drawn off the tick, from a copy of the frame and the
//! policy's output: this module allocates its picture and never runs on
//! the vehicle's tick; it does no I/O (the caller writes the PNG) and never
//! panics on any input (a non-finite or negative attention is drawn as no
//! heat).

use crate::model::contract::{Command, TOKENS};
use crate::model::policy::PolicyOutput;

/// Rows of the backbone's feature map.
pub const GRID_ROWS: usize = 4;
/// Columns of the backbone's feature map.
pub const GRID_COLS: usize = 18;
const _: () = assert!(GRID_ROWS * GRID_COLS == TOKENS);

/// The largest alpha of the heat's colour over the frame.
const ALPHA: f32 = 0.65;
/// Text scale: 8 × 8 glyphs drawn `SCALE` pixels a dot.
const SCALE: usize = 2;

/// Which stage's map.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stage {
    /// Stage 1, the stop/go stage (the state token's attention there).
    StopGo,
    /// Stage 2, the command stage.
    Command,
}

impl Stage {
    /// The stage's name on the picture.
    pub const fn label(self) -> &'static str {
        match self {
            Stage::StopGo => "stage 1 (stop/go)",
            Stage::Command => "stage 2 (command)",
        }
    }

    /// The stage's map in a policy output.
    pub fn map(self, out: &PolicyOutput) -> &[f32; TOKENS] {
        match self {
            Stage::StopGo => &out.attention1,
            Stage::Command => &out.attention2,
        }
    }
}

/// The camera pixels token `token` covers: `[left, top, right, bottom)` in
/// frame pixels (fractional), inside `crop` (`[left, top, right, bottom)`).
pub fn cell_box(crop: [usize; 4], token: usize) -> [f64; 4] {
    let (h, w) = (token / GRID_COLS, token % GRID_COLS);
    let [l, t, r, b] = crop.map(|v| v as f64);
    let (cw, ch) = ((r - l) / GRID_COLS as f64, (b - t) / GRID_ROWS as f64);
    [
        l + w as f64 * cw,
        t + h as f64 * ch,
        l + (w + 1) as f64 * cw,
        t + (h + 1) as f64 * ch,
    ]
}

/// The heat at every pixel of a `width × height` frame, row by row, in
/// `[0, 1]`: the map from its smallest to its largest value (a softmax's
/// weights all sit near 1/72; what matters is where they are higher),
/// bilinear between the cells' centres inside `crop`, 0 outside it. A
/// non-finite or negative weight counts as 0; a flat map gives no heat.
pub fn heat(map: &[f32; TOKENS], crop: [usize; 4], width: usize, height: usize) -> Vec<f32> {
    let clean = map.map(|v| if v.is_finite() && v > 0.0 { v } else { 0.0 });
    let top = clean.iter().copied().fold(0.0f32, f32::max);
    let low = clean.iter().copied().fold(top, f32::min);
    let mut out = vec![0.0f32; width.saturating_mul(height)];
    if top <= low {
        return out;
    }
    let clean = clean.map(|v| v - low);
    let top = top - low;
    let [l, t, r, b] = crop;
    let (cw, ch) = (
        (r.saturating_sub(l)) as f32 / GRID_COLS as f32,
        (b.saturating_sub(t)) as f32 / GRID_ROWS as f32,
    );
    let at = |h: usize, w: usize| clean[h * GRID_COLS + w] / top;
    for y in t..b.min(height) {
        // The position in cell units, from the first cell's centre.
        let fy = ((y as f32 + 0.5 - t as f32) / ch - 0.5).clamp(0.0, (GRID_ROWS - 1) as f32);
        let (h0, dy) = (fy.floor() as usize, fy.fract());
        let h1 = (h0 + 1).min(GRID_ROWS - 1);
        for x in l..r.min(width) {
            let fx = ((x as f32 + 0.5 - l as f32) / cw - 0.5).clamp(0.0, (GRID_COLS - 1) as f32);
            let (w0, dx) = (fx.floor() as usize, fx.fract());
            let w1 = (w0 + 1).min(GRID_COLS - 1);
            let v = (at(h0, w0) * (1.0 - dx) + at(h0, w1) * dx) * (1.0 - dy)
                + (at(h1, w0) * (1.0 - dx) + at(h1, w1) * dx) * dy;
            out[y * width + x] = v.clamp(0.0, 1.0);
        }
    }
    out
}

/// `rgb` (a `width × height` RGB24 frame) with `heat` blended over it.
fn blend(rgb: &[u8], heat: &[f32]) -> Vec<u8> {
    let mut out = rgb.to_vec();
    for (px, &v) in out.chunks_exact_mut(3).zip(heat) {
        if v <= 0.0 {
            continue;
        }
        let c = colorous::INFERNO.eval_continuous(f64::from(v));
        let a = ALPHA * v;
        for (p, c) in px.iter_mut().zip([c.r, c.g, c.b]) {
            *p = (f32::from(*p) * (1.0 - a) + f32::from(c) * a).round() as u8;
        }
    }
    out
}

/// Write `text` into `rgb` (`width` wide) at `(x, y)`, white on a dark band.
fn write(rgb: &mut [u8], width: usize, x: usize, y: usize, text: &str) {
    let height = rgb.len() / 3 / width.max(1);
    let glyph = 8 * SCALE;
    // The band behind the line, for contrast on any frame.
    let band_w = (text.chars().count() * glyph + 2 * SCALE).min(width.saturating_sub(x));
    for yy in y..(y + glyph + 2 * SCALE).min(height) {
        for xx in x..x + band_w {
            let i = 3 * (yy * width + xx);
            for p in &mut rgb[i..i + 3] {
                *p /= 3;
            }
        }
    }
    for (k, ch) in text.chars().enumerate() {
        let code = ch as usize;
        let Some(rows) = font8x8::legacy::BASIC_LEGACY.get(code) else {
            continue;
        };
        for (ry, bits) in rows.iter().enumerate() {
            for rx in 0..8 {
                if bits >> rx & 1 == 0 {
                    continue;
                }
                for sy in 0..SCALE {
                    for sx in 0..SCALE {
                        let px = x + SCALE + k * glyph + rx * SCALE + sx;
                        let py = y + SCALE + ry * SCALE + sy;
                        if px < width && py < height {
                            let i = 3 * (py * width + px);
                            rgb[i..i + 3].copy_from_slice(&[255, 255, 255]);
                        }
                    }
                }
            }
        }
    }
}

/// One stage's explanation: `rgb` (the original `width × height` frame,
/// whose crop box is `crop`) with the stage's attention over it and, on
/// top, the stage, the command and what the model said.
pub fn draw(
    rgb: &[u8],
    (width, height): (usize, usize),
    crop: [usize; 4],
    out: &PolicyOutput,
    command: Command,
    stage: Stage,
) -> Vec<u8> {
    let h = heat(stage.map(out), crop, width, height);
    let mut pic = blend(rgb, &h);
    let lines = [
        format!("{}, command {}", stage.label(), command.name()),
        format!(
            "stop: light {:.2}, pedestrian {:.2}, vehicle {:.2}",
            out.stop[0], out.stop[1], out.stop[2]
        ),
        format!(
            "steer {:+.2}, throttle {:.2}, brake {:.2}",
            out.steer, out.throttle, out.brake
        ),
    ];
    let line_h = 8 * SCALE + 3 * SCALE;
    for (k, line) in lines.iter().enumerate() {
        write(&mut pic, width, 4, 4 + k * line_h, line);
    }
    pic
}

/// Both stages side by side (stage 1 left, stage 2 right): a
/// `2·width × height` RGB24 picture.
pub fn draw_both(
    rgb: &[u8],
    (width, height): (usize, usize),
    crop: [usize; 4],
    out: &PolicyOutput,
    command: Command,
) -> Vec<u8> {
    let a = draw(rgb, (width, height), crop, out, command, Stage::StopGo);
    let b = draw(rgb, (width, height), crop, out, command, Stage::Command);
    let mut pic = Vec::with_capacity(a.len() + b.len());
    for y in 0..height {
        pic.extend_from_slice(&a[3 * y * width..3 * (y + 1) * width]);
        pic.extend_from_slice(&b[3 * y * width..3 * (y + 1) * width]);
    }
    pic
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::manifest::PreprocessingSpec;
    use crate::model::preprocess::Preprocessor;

    fn crop_for(width: usize, height: usize) -> [usize; 4] {
        // The paper's preprocessing: CARLA100's crop of an 800 × 600 frame.
        Preprocessor::new(&PreprocessingSpec::carla100(), width, height)
            .unwrap()
            .crop_box()
    }

    fn one_hot(token: usize) -> [f32; TOKENS] {
        let mut m = [0.0; TOKENS];
        m[token] = 1.0;
        m
    }

    /// The hottest pixel, `(x, y)`.
    fn hottest(h: &[f32], width: usize) -> (usize, usize) {
        let (i, _) = h.iter().enumerate().fold(
            (0, -1.0),
            |(bi, bv), (i, &v)| if v > bv { (i, v) } else { (bi, bv) },
        );
        (i % width, i / width)
    }

    #[test]
    fn one_hot_cell_lights_its_region_of_the_original_frame_for_two_camera_sizes() {
        for (width, height) in [(800, 600), (1280, 720)] {
            let crop = crop_for(width, height);
            for token in [0, 17, 23, 40, 71] {
                let h = heat(&one_hot(token), crop, width, height);
                let [l, t, r, b] = cell_box(crop, token);
                let (x, y) = hottest(&h, width);
                assert!(
                    (l..r).contains(&(x as f64 + 0.5)) && (t..b).contains(&(y as f64 + 0.5)),
                    "{width}x{height} token {token}: hottest ({x}, {y}) outside {:?}",
                    [l, t, r, b]
                );
                // The heat stays within one cell of the token's own cell.
                let (cw, ch) = (r - l, b - t);
                for (i, &v) in h.iter().enumerate() {
                    if v > 0.0 {
                        let (px, py) = ((i % width) as f64 + 0.5, (i / width) as f64 + 0.5);
                        assert!(
                            px > l - cw && px < r + cw && py > t - ch && py < b + ch,
                            "{width}x{height} token {token}: heat at ({px}, {py})"
                        );
                    }
                }
            }
            // Nothing outside the crop box: the model never saw it.
            let mut all = [1.0; TOKENS];
            all[0] = 0.0;
            let h = heat(&all, crop, width, height);
            assert!(h[..crop[1] * width].iter().all(|&v| v == 0.0));
            assert!(h[crop[3] * width..].iter().all(|&v| v == 0.0));
            let bottom = &h[(crop[3] - 1) * width..crop[3] * width];
            assert!(bottom.iter().all(|&v| v > 0.99));
        }
    }

    #[test]
    fn the_cells_tile_the_crop_box_in_row_major_order() {
        let crop = crop_for(800, 600);
        assert_eq!(crop, [0, 90, 800, 485]);
        assert_eq!(cell_box(crop, 0)[..2], [0.0, 90.0]);
        let last = cell_box(crop, TOKENS - 1);
        assert!((last[2] - 800.0).abs() < 1e-9 && (last[3] - 485.0).abs() < 1e-9);
        // Token 18 is the second row's first cell.
        let second = cell_box(crop, GRID_COLS);
        assert_eq!(second[0], 0.0);
        assert!((second[1] - (90.0 + 395.0 / 4.0)).abs() < 1e-9);
    }

    #[test]
    fn bad_maps_draw_no_heat_and_never_panic() {
        let crop = crop_for(800, 600);
        for map in [
            [f32::NAN; TOKENS],
            [-1.0; TOKENS],
            [0.0; TOKENS],
            [f32::INFINITY; TOKENS],
            [1.0 / 72.0; TOKENS],
        ] {
            assert!(heat(&map, crop, 800, 600).iter().all(|&v| v == 0.0));
        }
        let rgb = vec![128u8; 800 * 600 * 3];
        let out = PolicyOutput {
            attention1: [f32::NAN; TOKENS],
            steer: f32::NAN,
            ..PolicyOutput::default()
        };
        let pic = draw_both(&rgb, (800, 600), crop, &out, Command::Left);
        assert_eq!(pic.len(), 2 * rgb.len());
        // A tiny frame: the text is clipped, not a panic.
        let small = vec![0u8; 5 * 3 * 3];
        assert_eq!(
            draw(
                &small,
                (5, 3),
                [0, 0, 5, 3],
                &out,
                Command::Left,
                Stage::StopGo
            )
            .len(),
            small.len()
        );
    }

    #[test]
    fn the_text_is_written_and_the_heat_coloured_where_the_model_looks() {
        let crop = crop_for(800, 600);
        let rgb = vec![100u8; 800 * 600 * 3];
        let out = PolicyOutput {
            attention2: one_hot(40),
            ..PolicyOutput::default()
        };
        let pic = draw(
            &rgb,
            (800, 600),
            crop,
            &out,
            Command::Straight,
            Stage::Command,
        );
        // White text pixels in the top band.
        assert!(
            pic[..3 * 800 * 60]
                .chunks_exact(3)
                .any(|p| p == [255, 255, 255])
        );
        // The token's cell centre is recoloured; a far corner of the crop is not.
        let [l, t, r, b] = cell_box(crop, 40);
        let (cx, cy) = (((l + r) / 2.0) as usize, ((t + b) / 2.0) as usize);
        let i = 3 * (cy * 800 + cx);
        assert_ne!(&pic[i..i + 3], &[100, 100, 100]);
        let j = 3 * (480 * 800 + 5);
        assert_eq!(&pic[j..j + 3], &[100, 100, 100]);
    }
}
