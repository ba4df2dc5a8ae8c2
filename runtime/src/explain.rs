//! The built-in explanations, drawn: each stage's attention over the 72
//! visual tokens as a heat map on the original camera frame, with what the
//! model said written on the picture (the paper's Fig. 4–5).
//!
//! Owns the mapping from a token back to camera pixels ([`View`]): the
//! model's 200 × 88 input is the camera's crop box resized, and token
//! `h * 18 + w` (row-major, as the exporter flattens the backbone's 4 × 18
//! map) is centred where the unpadded conv stack puts it in that input
//! ([`TokenGrid`]: the paper's backbone at `30.5 + 8 · (w, h)` pixels, each
//! token seeing 61). The heat ([`heat`]) is the map scaled from its least
//! to its largest weight, bilinear between the tokens' centres (constant
//! beyond the outermost ones, up to the crop box's edge; nothing outside
//! it: the model never saw it), coloured with the perceptual `inferno` map
//! (colorous) and blended with alpha rising with the heat, so that the
//! frame shows through where the model does not look. The text is an
//! 8 × 8 bitmap font (font8x8) scaled ×2: no font file to ship. A
//! single-stage model (no stop/go stage) gets its one map and no stop
//! intentions.
//!
//! Explanations are drawn off the tick, from a copy of the frame and the
//! policy's output: this module allocates its picture and never runs on
//! the vehicle's tick; it does no I/O (the caller writes the PNG) and never
//! panics on any input (a non-finite or negative attention is drawn as no
//! heat).

use crate::model::contract::{
    Command, GRID_COLS, GRID_ROWS, IMAGE_HEIGHT, IMAGE_WIDTH, TOKENS, TokenGrid,
};
use crate::model::policy::PolicyOutput;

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

/// How the model's input lies in a camera frame: the crop box it was
/// resized from and where its tokens are.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct View {
    /// The crop box, `[left, top, right, bottom)` in frame pixels.
    pub crop: [usize; 4],
    /// The tokens in the model's input.
    pub grid: TokenGrid,
}

impl View {
    /// Frame pixels per model-input pixel, across and down.
    fn scale(&self) -> (f64, f64) {
        let [l, t, r, b] = self.crop.map(|v| v as f64);
        ((r - l) / IMAGE_WIDTH as f64, (b - t) / IMAGE_HEIGHT as f64)
    }

    /// Token `token`'s centre in the frame, `(x, y)` pixels.
    pub fn centre(&self, token: usize) -> (f64, f64) {
        let (mx, my) = self.grid.centre(token);
        let (sx, sy) = self.scale();
        (self.crop[0] as f64 + mx * sx, self.crop[1] as f64 + my * sy)
    }

    /// The frame pixels closer to token `token`'s centre than to its
    /// neighbours' (one stride around it): `[left, top, right, bottom)`.
    pub fn cell_box(&self, token: usize) -> [f64; 4] {
        let (cx, cy) = self.centre(token);
        let (sx, sy) = self.scale();
        let (hx, hy) = (self.grid.stride * sx / 2.0, self.grid.stride * sy / 2.0);
        [cx - hx, cy - hy, cx + hx, cy + hy]
    }
}

/// The heat at every pixel of a `width × height` frame, row by row, in
/// `[0, 1]`: the map from its smallest to its largest value (a softmax's
/// weights all sit near 1/72; what matters is where they are higher),
/// bilinear between the tokens' centres inside the crop box, 0 outside it.
/// A non-finite or negative weight counts as 0; a flat map gives no heat.
pub fn heat(map: &[f32; TOKENS], view: &View, width: usize, height: usize) -> Vec<f32> {
    let clean = map.map(|v| if v.is_finite() && v > 0.0 { v } else { 0.0 });
    let top = clean.iter().copied().fold(0.0f32, f32::max);
    let low = clean.iter().copied().fold(top, f32::min);
    let mut out = vec![0.0f32; width.saturating_mul(height)];
    if top <= low {
        return out;
    }
    let at = |h: usize, w: usize| (clean[h * GRID_COLS + w] - low) / (top - low);
    let [l, t, r, b] = view.crop;
    let (sx, sy) = view.scale();
    let g = view.grid;
    // A frame pixel's position in token units, from token 0's centre.
    let unit = |p: usize, start: usize, s: f64, last: usize| -> (usize, f32) {
        let m = (p as f64 + 0.5 - start as f64) / s.max(f64::MIN_POSITIVE);
        let f = ((m - g.first) / g.stride).clamp(0.0, last as f64);
        (f.floor() as usize, f.fract() as f32)
    };
    for y in t..b.min(height) {
        let (h0, dy) = unit(y, t, sy, GRID_ROWS - 1);
        let h1 = (h0 + 1).min(GRID_ROWS - 1);
        for x in l..r.min(width) {
            let (w0, dx) = unit(x, l, sx, GRID_COLS - 1);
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
    view: &View,
    out: &PolicyOutput,
    command: Command,
    stage: Stage,
) -> Vec<u8> {
    let h = heat(stage.map(out), view, width, height);
    let mut pic = blend(rgb, &h);
    let lines = [
        format!("{}, command {}", stage.label(), command.name()),
        if out.stop.iter().all(|v| v.is_nan()) {
            "stop: none (single stage)".to_string()
        } else {
            format!(
                "stop: light {:.2}, pedestrian {:.2}, vehicle {:.2}",
                out.stop[0], out.stop[1], out.stop[2]
            )
        },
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
/// `2·width × height` RGB24 picture. A single-stage model (`two_stage`
/// false) has no stop/go stage: the left half is the frame with a note,
/// the right its one map without stop intentions. A frame shorter than
/// `width × height` RGB24 gives a black picture.
pub fn draw_both(
    rgb: &[u8],
    (width, height): (usize, usize),
    view: &View,
    out: &PolicyOutput,
    command: Command,
    two_stage: bool,
) -> Vec<u8> {
    let n = width.saturating_mul(height).saturating_mul(3);
    if rgb.len() < n {
        return vec![0; 2 * n];
    }
    let rgb = &rgb[..n];
    let (a, b) = if two_stage {
        (
            draw(rgb, (width, height), view, out, command, Stage::StopGo),
            draw(rgb, (width, height), view, out, command, Stage::Command),
        )
    } else {
        let mut a = rgb.to_vec();
        write(&mut a, width, 4, 4, "single-stage model: no stop/go stage");
        let no_stop = PolicyOutput {
            stop: [f32::NAN; 3],
            ..*out
        };
        let b = draw(
            rgb,
            (width, height),
            view,
            &no_stop,
            command,
            Stage::Command,
        );
        (a, b)
    };
    let mut pic = Vec::with_capacity(2 * n);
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

    fn view(width: usize, height: usize) -> View {
        View {
            crop: Preprocessor::new(&PreprocessingSpec::carla100(), width, height)
                .unwrap()
                .crop_box(),
            grid: TokenGrid::PAPER,
        }
    }

    fn one_hot(token: usize) -> [f32; TOKENS] {
        let mut m = [0.0; TOKENS];
        m[token] = 1.0;
        m
    }

    #[test]
    fn a_tokens_centre_is_where_the_backbone_looks_in_the_original_frame() {
        // 800 x 600, crop [0, 90, 800, 485]: 4 frame pixels a model pixel
        // across, 395 / 88 down; token (0, 0) at model (30.5, 30.5).
        let v = view(800, 600);
        assert_eq!(v.crop, [0, 90, 800, 485]);
        let (x, y) = v.centre(0);
        assert!((x - 122.0).abs() < 1e-9 && (y - (90.0 + 30.5 * 395.0 / 88.0)).abs() < 1e-9);
        let (x, y) = v.centre(TOKENS - 1);
        assert!((x - 666.0).abs() < 1e-9 && (y - (90.0 + 54.5 * 395.0 / 88.0)).abs() < 1e-9);
        // The bottom row looks at y 335, well above the bonnet's 436 that
        // equal cells over the crop box would say.
        assert!((y - 334.6).abs() < 0.1, "{y}");
    }

    #[test]
    fn one_hot_token_lights_its_own_cell_of_the_original_frame_for_two_camera_sizes() {
        for (width, height) in [(800, 600), (1280, 720)] {
            let v = view(width, height);
            for token in [0, 17, 23, 40, 71] {
                let h = heat(&one_hot(token), &v, width, height);
                let [l, t, r, b] = v.cell_box(token);
                // Full heat at the token's centre (and, for an edge token,
                // out to the crop box's edge beyond it).
                let (cx, cy) = v.centre(token);
                assert!(
                    h[cy as usize * width + cx as usize] > 0.95,
                    "{width}x{height} token {token}: {} at its centre",
                    h[cy as usize * width + cx as usize]
                );
                // None at a neighbour's centre.
                if token % GRID_COLS + 1 < GRID_COLS {
                    let (nx, ny) = v.centre(token + 1);
                    assert!(h[ny as usize * width + nx as usize] < 0.05);
                }
                // Within a stride of the centre the heat falls off; beyond
                // the neighbours' centres there is none.
                let (cw, ch) = (r - l, b - t);
                for (i, &val) in h.iter().enumerate() {
                    if val > 0.0 {
                        let (px, py) = ((i % width) as f64 + 0.5, (i / width) as f64 + 0.5);
                        let (cx, cy) = v.centre(token);
                        let edge_x = token % GRID_COLS == 0 || token % GRID_COLS == GRID_COLS - 1;
                        let edge_y = token / GRID_COLS == 0 || token / GRID_COLS == GRID_ROWS - 1;
                        assert!(
                            ((px - cx).abs() < cw || edge_x) && ((py - cy).abs() < ch || edge_y),
                            "{width}x{height} token {token}: heat at ({px}, {py})"
                        );
                    }
                }
            }
            // Nothing outside the crop box: the model never saw it.
            let mut all = [1.0; TOKENS];
            all[0] = 0.0;
            let h = heat(&all, &v, width, height);
            let [_, t, _, b] = v.crop;
            assert!(h[..t * width].iter().all(|&x| x == 0.0));
            assert!(h[b * width..].iter().all(|&x| x == 0.0));
            let bottom = &h[(b - 1) * width..b * width];
            assert!(bottom.iter().all(|&x| x > 0.99));
        }
    }

    #[test]
    fn bad_maps_and_short_frames_draw_no_heat_and_never_panic() {
        let v = view(800, 600);
        for map in [
            [f32::NAN; TOKENS],
            [-1.0; TOKENS],
            [0.0; TOKENS],
            [f32::INFINITY; TOKENS],
            [1.0 / 72.0; TOKENS],
        ] {
            assert!(heat(&map, &v, 800, 600).iter().all(|&x| x == 0.0));
        }
        let rgb = vec![128u8; 800 * 600 * 3];
        let out = PolicyOutput {
            attention1: [f32::NAN; TOKENS],
            steer: f32::NAN,
            ..PolicyOutput::default()
        };
        for two in [true, false] {
            let pic = draw_both(&rgb, (800, 600), &v, &out, Command::Left, two);
            assert_eq!(pic.len(), 2 * rgb.len());
            // A frame shorter than its size says: a black picture.
            let pic = draw_both(&rgb[..100], (800, 600), &v, &out, Command::Left, two);
            assert_eq!(pic.len(), 2 * rgb.len());
            assert!(pic.iter().all(|&p| p == 0));
        }
        // A tiny frame and a crop box beyond it: the text is clipped.
        let small = vec![0u8; 5 * 3 * 3];
        let tiny = View {
            crop: [0, 0, 50, 30],
            grid: TokenGrid::PAPER,
        };
        assert_eq!(
            draw(&small, (5, 3), &tiny, &out, Command::Left, Stage::StopGo).len(),
            small.len()
        );
    }

    #[test]
    fn the_text_is_written_and_the_heat_coloured_where_the_model_looks() {
        let v = view(800, 600);
        let rgb = vec![100u8; 800 * 600 * 3];
        let out = PolicyOutput {
            attention2: one_hot(40),
            ..PolicyOutput::default()
        };
        let pic = draw(
            &rgb,
            (800, 600),
            &v,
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
        // The token's centre is recoloured; a far corner of the crop is not.
        let (cx, cy) = v.centre(40);
        let i = 3 * (cy as usize * 800 + cx as usize);
        assert_ne!(&pic[i..i + 3], &[100, 100, 100]);
        let j = 3 * (480 * 800 + 5);
        assert_eq!(&pic[j..j + 3], &[100, 100, 100]);
    }

    #[test]
    fn a_single_stage_model_gets_one_map_and_no_stop_line() {
        let v = view(800, 600);
        let rgb = vec![100u8; 800 * 600 * 3];
        let out = PolicyOutput {
            attention2: one_hot(40),
            ..PolicyOutput::default()
        };
        let pic = draw_both(&rgb, (800, 600), &v, &out, Command::Left, false);
        // The left half: the frame, untouched below the note.
        for y in [200, 400] {
            let i = 3 * (y * 1600 + 300);
            assert_eq!(&pic[i..i + 3], &[100, 100, 100]);
        }
        // The right half: the map.
        let (cx, cy) = v.centre(40);
        let i = 3 * (cy as usize * 1600 + 800 + cx as usize);
        assert_ne!(&pic[i..i + 3], &[100, 100, 100]);
    }
}
