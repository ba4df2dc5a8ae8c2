//! Camera pixel formats converted to the runtime's RGB24.
//!
//! Owns [`PixelFormat`] (the formats a V4L2 camera may deliver and the
//! runtime reads: RGB24, BGR24, YUYV, UYVY, MJPEG), the Y'CbCr matrices
//! ([`YuvMatrix`]: BT.601, BT.709, BT.2020 and SMPTE 240M, limited or full
//! range, chosen from what the driver reports as V4L2 defines its
//! defaults) and [`Converter`], which writes one frame into a buffer the
//! caller owns, honouring the driver's row stride.
//!
//! Pure: no I/O, no clock, never panics. The uncompressed formats allocate
//! nothing per frame (integer arithmetic, 16 fractional bits, rounded).
//! MJPEG is decoded by `zune-jpeg` straight into the caller's buffer, but
//! the decoder allocates its own working memory per frame (its tables and
//! component rows); that happens on the camera's reader thread, never on
//! the tick, and is the one allocation per frame of the camera path (see
//! the README's limits). A frame that is short, or a JPEG that is broken
//! or of the wrong size, is an error naming it, and the buffer's previous
//! contents are not to be trusted after one.

use crate::io::v4l2::{PixFormat, fourcc, fourcc_name};

/// A pixel format the runtime converts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PixelFormat {
    /// `RGB3`: R, G, B bytes.
    Rgb24,
    /// `BGR3`: B, G, R bytes.
    Bgr24,
    /// `YUYV`: 4:2:2, Y0 U Y1 V per two pixels.
    Yuyv,
    /// `UYVY`: 4:2:2, U Y0 V Y1 per two pixels.
    Uyvy,
    /// `MJPG` (or `JPEG`): one JPEG image per frame.
    Mjpeg,
}

impl PixelFormat {
    /// Every format, in the order a camera's are preferred: no conversion,
    /// then the cheap ones, then decoding.
    pub const ALL: [PixelFormat; 5] = [
        PixelFormat::Rgb24,
        PixelFormat::Bgr24,
        PixelFormat::Yuyv,
        PixelFormat::Uyvy,
        PixelFormat::Mjpeg,
    ];

    /// Its V4L2 four-character codes (MJPEG has two).
    pub fn fourccs(self) -> &'static [u32] {
        const RGB3: [u32; 1] = [fourcc(b"RGB3")];
        const BGR3: [u32; 1] = [fourcc(b"BGR3")];
        const YUYV: [u32; 1] = [fourcc(b"YUYV")];
        const UYVY: [u32; 1] = [fourcc(b"UYVY")];
        const MJPG: [u32; 2] = [fourcc(b"MJPG"), fourcc(b"JPEG")];
        match self {
            PixelFormat::Rgb24 => &RGB3,
            PixelFormat::Bgr24 => &BGR3,
            PixelFormat::Yuyv => &YUYV,
            PixelFormat::Uyvy => &UYVY,
            PixelFormat::Mjpeg => &MJPG,
        }
    }

    /// The format of a four-character code.
    pub fn from_fourcc(code: u32) -> Option<PixelFormat> {
        PixelFormat::ALL
            .into_iter()
            .find(|f| f.fourccs().contains(&code))
    }

    /// The name in `--camera` (`rgb24`, `yuyv`, `mjpeg`, …).
    pub fn name(self) -> &'static str {
        match self {
            PixelFormat::Rgb24 => "rgb24",
            PixelFormat::Bgr24 => "bgr24",
            PixelFormat::Yuyv => "yuyv",
            PixelFormat::Uyvy => "uyvy",
            PixelFormat::Mjpeg => "mjpeg",
        }
    }

    /// The format a `--camera` name names.
    pub fn parse(name: &str) -> Option<PixelFormat> {
        PixelFormat::ALL
            .into_iter()
            .find(|f| f.name().eq_ignore_ascii_case(name))
    }

    /// Bytes per pixel of a packed format (`None` for MJPEG).
    pub fn bytes_per_pixel(self) -> Option<usize> {
        match self {
            PixelFormat::Rgb24 | PixelFormat::Bgr24 => Some(3),
            PixelFormat::Yuyv | PixelFormat::Uyvy => Some(2),
            PixelFormat::Mjpeg => None,
        }
    }
}

/// Y'CbCr to R'G'B', in 16-bit fixed point.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct YuvMatrix {
    /// Luma black level (16 limited, 0 full).
    y_black: i32,
    /// Luma gain.
    y: i32,
    /// V's weight in R.
    rv: i32,
    /// U's weight in G (negative).
    gu: i32,
    /// V's weight in G (negative).
    gv: i32,
    /// U's weight in B.
    bu: i32,
    /// The encoding's name, for the log.
    pub name: &'static str,
}

const ONE: f64 = 65536.0;

impl YuvMatrix {
    /// The matrix of luma weights `kr`, `kb`, limited (16–235, 16–240) or
    /// full range.
    pub fn new(kr: f64, kb: f64, full_range: bool, name: &'static str) -> YuvMatrix {
        let kg = 1.0 - kr - kb;
        let (ys, cs) = if full_range {
            (1.0, 1.0)
        } else {
            (255.0 / 219.0, 255.0 / 224.0)
        };
        let q = |v: f64| (v * ONE).round() as i32;
        YuvMatrix {
            y_black: if full_range { 0 } else { 16 },
            y: q(ys),
            rv: q(2.0 * (1.0 - kr) * cs),
            gu: q(-2.0 * kb * (1.0 - kb) / kg * cs),
            gv: q(-2.0 * kr * (1.0 - kr) / kg * cs),
            bu: q(2.0 * (1.0 - kb) * cs),
            name,
        }
    }

    /// The matrix a V4L2 format says it uses, its defaults resolved as
    /// `V4L2_MAP_YCBCR_ENC_DEFAULT` and `V4L2_MAP_QUANTIZATION_DEFAULT` do.
    pub fn for_format(pix: &PixFormat) -> Result<YuvMatrix, String> {
        const CS_SMPTE240M: u32 = 2;
        const CS_REC709: u32 = 3;
        const CS_JPEG: u32 = 7;
        const CS_BT2020: u32 = 10;
        const CS_DCI_P3: u32 = 12;
        let enc = match pix.ycbcr_enc {
            0 => match pix.colorspace {
                CS_REC709 | CS_DCI_P3 => 2,
                CS_BT2020 => 6,
                CS_SMPTE240M => 8,
                _ => 1,
            },
            e => e,
        };
        let full = match pix.quantization {
            0 => pix.colorspace == CS_JPEG,
            1 => true,
            _ => false,
        };
        Ok(match enc {
            // 601, xvYCC 601, sYCC (601 weights).
            1 | 3 | 5 => YuvMatrix::new(0.299, 0.114, full, "BT.601"),
            2 | 4 => YuvMatrix::new(0.2126, 0.0722, full, "BT.709"),
            6 => YuvMatrix::new(0.2627, 0.0593, full, "BT.2020"),
            8 => YuvMatrix::new(0.212, 0.087, full, "SMPTE 240M"),
            e => {
                return Err(format!(
                    "Y'CbCr encoding {e} (constant-luminance BT.2020 or newer) is not converted"
                ));
            }
        })
    }

    /// Whether the matrix is full range.
    pub fn full_range(&self) -> bool {
        self.y_black == 0
    }

    /// One pixel.
    #[inline]
    fn rgb(&self, y: u8, u: u8, v: u8) -> [u8; 3] {
        let y = (i32::from(y) - self.y_black) * self.y + (1 << 15);
        let (u, v) = (i32::from(u) - 128, i32::from(v) - 128);
        let c = |x: i32| (x >> 16).clamp(0, 255) as u8;
        [
            c(y + self.rv * v),
            c(y + self.gu * u + self.gv * v),
            c(y + self.bu * u),
        ]
    }
}

/// Writes one camera frame as RGB24 into the caller's buffer.
#[derive(Debug)]
pub struct Converter {
    format: PixelFormat,
    width: usize,
    height: usize,
    /// Bytes from one source row to the next.
    stride: usize,
    matrix: YuvMatrix,
}

impl Converter {
    /// A converter for frames of `pix` (its size, format, stride and
    /// colour encoding).
    pub fn new(pix: &PixFormat) -> Result<Converter, String> {
        let format = PixelFormat::from_fourcc(pix.pixelformat).ok_or_else(|| {
            format!(
                "pixel format {} is not converted",
                fourcc_name(pix.pixelformat)
            )
        })?;
        let (width, height) = (pix.width as usize, pix.height as usize);
        if width == 0 || height == 0 {
            return Err(format!("a {width}x{height} frame"));
        }
        let stride = match format.bytes_per_pixel() {
            Some(bpp) => {
                if matches!(format, PixelFormat::Yuyv | PixelFormat::Uyvy) && width % 2 != 0 {
                    return Err(format!(
                        "{} needs an even width, not {width}",
                        format.name()
                    ));
                }
                (pix.bytesperline as usize).max(width * bpp)
            }
            None => 0,
        };
        Ok(Converter {
            format,
            width,
            height,
            stride,
            matrix: YuvMatrix::for_format(pix)?,
        })
    }

    /// The format converted.
    pub fn format(&self) -> PixelFormat {
        self.format
    }

    /// The matrix used for Y'CbCr formats.
    pub fn matrix(&self) -> &YuvMatrix {
        &self.matrix
    }

    /// Convert `src` (one frame as the driver delivered it) into `dst`
    /// (`width × height × 3` bytes).
    pub fn convert(&self, src: &[u8], dst: &mut [u8]) -> Result<(), String> {
        let (w, h) = (self.width, self.height);
        if dst.len() != w * h * 3 {
            return Err(format!(
                "the RGB buffer is {} bytes, not {}",
                dst.len(),
                w * h * 3
            ));
        }
        if let Some(bpp) = self.format.bytes_per_pixel() {
            // The last row need not carry its padding.
            let need = self.stride * (h - 1) + w * bpp;
            if src.len() < need {
                return Err(format!(
                    "a {} frame of {} bytes, {need} expected for {w}x{h}",
                    self.format.name(),
                    src.len()
                ));
            }
        }
        let rows = dst.chunks_exact_mut(w * 3);
        match self.format {
            PixelFormat::Rgb24 => {
                for (r, out) in rows.enumerate() {
                    let row = &src[r * self.stride..r * self.stride + w * 3];
                    out.copy_from_slice(row);
                }
            }
            PixelFormat::Bgr24 => {
                for (r, out) in rows.enumerate() {
                    let row = &src[r * self.stride..r * self.stride + w * 3];
                    for (o, i) in out.chunks_exact_mut(3).zip(row.chunks_exact(3)) {
                        o.copy_from_slice(&[i[2], i[1], i[0]]);
                    }
                }
            }
            PixelFormat::Yuyv | PixelFormat::Uyvy => {
                // Byte offsets of Y0, U, Y1, V in a macropixel.
                let [y0, u, y1, v] = if self.format == PixelFormat::Yuyv {
                    [0, 1, 2, 3]
                } else {
                    [1, 0, 3, 2]
                };
                let m = &self.matrix;
                for (r, out) in rows.enumerate() {
                    let row = &src[r * self.stride..r * self.stride + w * 2];
                    for (o, i) in out.chunks_exact_mut(6).zip(row.chunks_exact(4)) {
                        o[..3].copy_from_slice(&m.rgb(i[y0], i[u], i[v]));
                        o[3..].copy_from_slice(&m.rgb(i[y1], i[u], i[v]));
                    }
                }
            }
            PixelFormat::Mjpeg => self.decode_jpeg(src, dst)?,
        }
        Ok(())
    }

    fn decode_jpeg(&self, src: &[u8], dst: &mut [u8]) -> Result<(), String> {
        use zune_jpeg::zune_core::bytestream::ZCursor;
        use zune_jpeg::zune_core::colorspace::ColorSpace;
        use zune_jpeg::zune_core::options::DecoderOptions;
        let options = DecoderOptions::default()
            .jpeg_set_out_colorspace(ColorSpace::RGB)
            .set_max_width(self.width)
            .set_max_height(self.height)
            .set_strict_mode(true);
        let mut d = zune_jpeg::JpegDecoder::new_with_options(ZCursor::new(src), options);
        d.decode_headers()
            .map_err(|e| format!("a broken JPEG frame ({e:?})"))?;
        match d.dimensions() {
            Some((w, h)) if (w, h) == (self.width, self.height) => {}
            Some((w, h)) => {
                return Err(format!(
                    "a {w}x{h} JPEG frame in a {}x{} stream",
                    self.width, self.height
                ));
            }
            None => return Err("a JPEG frame without a size".into()),
        }
        d.decode_into(dst)
            .map_err(|e| format!("a broken JPEG frame ({e:?})"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn pix(format: &[u8; 4], w: u32, h: u32, stride: u32) -> PixFormat {
        PixFormat {
            width: w,
            height: h,
            pixelformat: fourcc(format),
            bytesperline: stride,
            ..PixFormat::default()
        }
    }

    /// The textbook conversion in floating point.
    fn reference(m: (f64, f64, bool), y: u8, u: u8, v: u8) -> [f64; 3] {
        let (kr, kb, full) = m;
        let kg = 1.0 - kr - kb;
        let (yn, un, vn) = if full {
            (
                f64::from(y) / 255.0,
                (f64::from(u) - 128.0) / 255.0,
                (f64::from(v) - 128.0) / 255.0,
            )
        } else {
            (
                (f64::from(y) - 16.0) / 219.0,
                (f64::from(u) - 128.0) / 224.0,
                (f64::from(v) - 128.0) / 224.0,
            )
        };
        let r = yn + 2.0 * (1.0 - kr) * vn;
        let b = yn + 2.0 * (1.0 - kb) * un;
        let g = (yn - kr * r - kb * b) / kg;
        [r, g, b].map(|c| (c * 255.0).clamp(0.0, 255.0))
    }

    proptest! {
        #[test]
        fn fixed_point_yuv_is_within_one_of_the_textbook(y: u8, u: u8, v: u8, which in 0usize..4, full: bool) {
            let (kr, kb) = [(0.299, 0.114), (0.2126, 0.0722), (0.2627, 0.0593), (0.212, 0.087)][which];
            let m = YuvMatrix::new(kr, kb, full, "test");
            let got = m.rgb(y, u, v);
            let want = reference((kr, kb, full), y, u, v);
            for c in 0..3 {
                prop_assert!((f64::from(got[c]) - want[c]).abs() <= 1.0, "{got:?} vs {want:?}");
            }
        }

        #[test]
        fn packed_formats_with_padded_rows_convert_every_pixel(w in 1usize..12, h in 1usize..6, pad in 0usize..9, seed: u64) {
            let w = w * 2;
            let mut x = seed | 1;
            let mut byte = || { x ^= x << 13; x ^= x >> 7; x ^= x << 17; x as u8 };
            // RGB24 and BGR24: the same pixels, channels swapped.
            let stride = w * 3 + pad;
            let src: Vec<u8> = (0..stride * h).map(|_| byte()).collect();
            let mut rgb = vec![0u8; w * h * 3];
            let mut bgr = vec![0u8; w * h * 3];
            Converter::new(&pix(b"RGB3", w as u32, h as u32, stride as u32)).unwrap().convert(&src, &mut rgb).unwrap();
            Converter::new(&pix(b"BGR3", w as u32, h as u32, stride as u32)).unwrap().convert(&src, &mut bgr).unwrap();
            for r in 0..h {
                for c in 0..w {
                    let s = &src[r * stride + c * 3..][..3];
                    prop_assert_eq!(&rgb[(r * w + c) * 3..][..3], s);
                    prop_assert_eq!(&bgr[(r * w + c) * 3..][..3], &[s[2], s[1], s[0]]);
                }
            }
            // YUYV and UYVY: the same samples, reordered, give the same image,
            // and each pixel is its own sample pair's conversion.
            let stride = w * 2 + pad;
            let yuyv: Vec<u8> = (0..stride * h).map(|_| byte()).collect();
            let mut uyvy = yuyv.clone();
            for r in 0..h {
                for m in uyvy[r * stride..r * stride + w * 2].chunks_exact_mut(2) {
                    m.swap(0, 1);
                }
            }
            let (mut a, mut b) = (vec![0u8; w * h * 3], vec![0u8; w * h * 3]);
            let ca = Converter::new(&pix(b"YUYV", w as u32, h as u32, stride as u32)).unwrap();
            ca.convert(&yuyv, &mut a).unwrap();
            Converter::new(&pix(b"UYVY", w as u32, h as u32, stride as u32)).unwrap().convert(&uyvy, &mut b).unwrap();
            prop_assert_eq!(&a, &b);
            let m = ca.matrix();
            for r in 0..h {
                for c in 0..w {
                    let mp = &yuyv[r * stride + (c / 2) * 4..][..4];
                    let y = if c % 2 == 0 { mp[0] } else { mp[2] };
                    prop_assert_eq!(&a[(r * w + c) * 3..][..3], &m.rgb(y, mp[1], mp[3]));
                }
            }
        }
    }

    #[test]
    fn limited_range_black_and_white_are_exact() {
        let m = YuvMatrix::new(0.299, 0.114, false, "BT.601");
        assert_eq!(m.rgb(16, 128, 128), [0, 0, 0]);
        assert_eq!(m.rgb(235, 128, 128), [255, 255, 255]);
        // 75 % colour bars as a camera sends them (BT.601 limited):
        // yellow Y 162 Cb 44 Cr 142 is R = G = 191, B = 0.
        let [r, g, b] = m.rgb(162, 44, 142);
        assert!(
            r.abs_diff(191) <= 1 && g.abs_diff(191) <= 1 && b <= 1,
            "{r} {g} {b}"
        );
    }

    #[test]
    fn driver_defaults_choose_the_matrix_v4l2_does() {
        let mut p = pix(b"YUYV", 2, 2, 0);
        p.colorspace = 8; // sRGB: BT.601, limited
        let m = YuvMatrix::for_format(&p).unwrap();
        assert_eq!((m.name, m.full_range()), ("BT.601", false));
        p.colorspace = 3; // Rec. 709
        assert_eq!(YuvMatrix::for_format(&p).unwrap().name, "BT.709");
        p.colorspace = 7; // JPEG: BT.601, full range
        let m = YuvMatrix::for_format(&p).unwrap();
        assert_eq!((m.name, m.full_range()), ("BT.601", true));
        p.quantization = 2; // explicit limited
        assert!(!YuvMatrix::for_format(&p).unwrap().full_range());
        p.ycbcr_enc = 7; // BT.2020 constant luminance
        assert!(
            YuvMatrix::for_format(&p)
                .unwrap_err()
                .contains("constant-luminance")
        );
    }

    #[test]
    fn short_frames_odd_widths_and_unknown_formats_are_named() {
        let c = Converter::new(&pix(b"YUYV", 4, 2, 0)).unwrap();
        let mut dst = vec![0u8; 4 * 2 * 3];
        let e = c.convert(&[0u8; 15], &mut dst).unwrap_err();
        assert!(e.contains("15 bytes, 16 expected"), "{e}");
        let e = c.convert(&[0u8; 16], &mut [0u8; 5]).unwrap_err();
        assert!(e.contains("RGB buffer"), "{e}");
        let e = Converter::new(&pix(b"YUYV", 3, 2, 0)).unwrap_err();
        assert!(e.contains("even width"), "{e}");
        let e = Converter::new(&pix(b"NV12", 4, 2, 0)).unwrap_err();
        assert!(e.contains("NV12"), "{e}");
        assert_eq!(PixelFormat::parse("MJPEG"), Some(PixelFormat::Mjpeg));
        assert_eq!(
            PixelFormat::from_fourcc(fourcc(b"JPEG")),
            Some(PixelFormat::Mjpeg)
        );
    }

    #[test]
    fn mjpeg_frames_decode_into_the_buffer_and_bad_ones_are_refused() {
        // A smooth image, JPEG-encoded at high quality, decodes close to it.
        let (w, h) = (48usize, 32usize);
        let img: Vec<u8> = (0..w * h)
            .flat_map(|i| {
                let (x, y) = (i % w, i / w);
                [(x * 5) as u8, (y * 7) as u8, 128]
            })
            .collect();
        let mut jpeg = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 95)
            .encode(&img, w as u32, h as u32, image::ExtendedColorType::Rgb8)
            .unwrap();
        let c = Converter::new(&pix(b"MJPG", w as u32, h as u32, 0)).unwrap();
        let mut dst = vec![0u8; w * h * 3];
        c.convert(&jpeg, &mut dst).unwrap();
        let worst = dst
            .iter()
            .zip(&img)
            .map(|(a, b)| a.abs_diff(*b))
            .max()
            .unwrap();
        assert!(worst <= 12, "worst channel error {worst}");
        // Another size, a cut stream and garbage are errors.
        let other = Converter::new(&pix(b"MJPG", 32, 32, 0)).unwrap();
        let mut d2 = vec![0u8; 32 * 32 * 3];
        assert!(other.convert(&jpeg, &mut d2).is_err());
        assert!(c.convert(&jpeg[..jpeg.len() / 3], &mut dst).is_err());
        let e = c.convert(b"not a jpeg", &mut dst).unwrap_err();
        assert!(e.contains("broken JPEG"), "{e}");
    }
}
