//! What a camera frame may be: its sides, its bytes of RGB, its rate.
//!
//! Owns the limits every frame source and reader shares (the live camera
//! sources, CARLA100 episodes, the simulator's generated frames), so that
//! none of them imports another for a constant. Pure: no I/O, no
//! allocation but an error's text, no panic.

/// A frame size written `WxH` (e.g. `320x240`).
pub fn parse_size(text: &str) -> Option<(usize, usize)> {
    let (w, h) = text.split_once('x')?;
    Some((w.parse().ok()?, h.parse().ok()?))
}

/// Frame rates a source may have, frames per second.
pub const FPS_RANGE: core::ops::RangeInclusive<f64> = 0.1..=1000.0;

/// The longest side of a frame or image, pixels.
pub const MAX_SIDE: usize = 8192;

/// The largest frame a camera stream holds, bytes of RGB (64 MiB: 4096 ×
/// 4096 fits, 8192 × 8192 does not). The stream keeps three of them.
pub const MAX_FRAME_BYTES: usize = 64 << 20;

/// The RGB bytes of a `width` × `height` frame, or why a camera cannot take
/// it: a side outside 1..=[`MAX_SIDE`], or more than [`MAX_FRAME_BYTES`].
pub fn frame_bytes(width: usize, height: usize) -> Result<usize, String> {
    let sides = 1..=MAX_SIDE;
    if !(sides.contains(&width) && sides.contains(&height)) {
        return Err(format!(
            "frame size {width}x{height}: each side must be 1 to {MAX_SIDE} pixels"
        ));
    }
    let bytes = width * height * 3;
    if bytes > MAX_FRAME_BYTES {
        return Err(format!(
            "frame size {width}x{height}: {bytes} bytes of RGB, more than the {MAX_FRAME_BYTES} (64 MiB) a camera frame may have"
        ));
    }
    Ok(bytes)
}

/// A frame rate in [`FPS_RANGE`], or what is wrong with it.
pub fn check_fps(fps: f64) -> Result<f64, String> {
    if FPS_RANGE.contains(&fps) {
        Ok(fps)
    } else {
        Err(format!(
            "frame rate {fps:?} is outside [{}, {}] frames per second",
            FPS_RANGE.start(),
            FPS_RANGE.end()
        ))
    }
}
