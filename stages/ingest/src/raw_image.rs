//! Uncompressed images as message schemas carry them (Foxglove `RawImage`,
//! ROS 2 `sensor_msgs/msg/Image`): a size, a row stride, an encoding name
//! and the bytes, turned into RGB8 colour or depth in metres. Sizes are
//! checked against the data before anything is allocated.

/// One uncompressed image message's pixels, borrowed.
#[derive(Debug, Clone, Copy)]
pub(crate) struct RawImageRef<'a> {
    pub width: u32,
    pub height: u32,
    /// Bytes from one row's start to the next's (0: rows are packed).
    pub step: u32,
    pub encoding: &'a str,
    /// Multi-byte pixels are big-endian (ROS `is_bigendian`).
    pub big_endian: bool,
    pub data: &'a [u8],
}

/// Colour encodings [`RawImageRef::to_rgb`] reads.
pub(crate) fn is_color_encoding(e: &str) -> bool {
    matches!(e, "rgb8" | "bgr8" | "rgba8" | "bgra8" | "mono8")
}

/// Depth encodings [`RawImageRef::to_depth`] reads (`mono16` is not one:
/// it is a 16-bit grey image, an infrared camera's, not a distance).
pub(crate) fn is_depth_encoding(e: &str) -> bool {
    matches!(e, "16UC1" | "32FC1")
}

impl<'a> RawImageRef<'a> {
    /// The `width * bpp` bytes of every row.
    fn rows(self, bpp: usize) -> Result<impl Iterator<Item = &'a [u8]>, String> {
        let (w, h, step) = (self.width as usize, self.height as usize, self.step as usize);
        if w == 0 || h == 0 {
            return Err(format!("empty {} image ({w}x{h})", self.encoding));
        }
        let row = w.checked_mul(bpp).ok_or_else(|| format!("width {w} is too large"))?;
        let step = if step == 0 { row } else { step };
        if step < row {
            return Err(format!("step {step} is shorter than a row of {w} {} pixels ({row} bytes)", self.encoding));
        }
        let need = step.checked_mul(h - 1).and_then(|n| n.checked_add(row)).unwrap_or(usize::MAX);
        if self.data.len() < need {
            return Err(format!(
                "{} bytes of data for a {w}x{h} {} image with step {step} ({need} needed)",
                self.data.len(),
                self.encoding
            ));
        }
        let data = self.data;
        Ok((0..h).map(move |y| &data[y * step..y * step + row]))
    }

    /// RGB8, row-major, from `rgb8`, `bgr8`, `rgba8`, `bgra8` or `mono8`.
    pub fn to_rgb(self) -> Result<Vec<u8>, String> {
        let bpp = match self.encoding {
            "rgb8" | "bgr8" => 3,
            "rgba8" | "bgra8" => 4,
            "mono8" => 1,
            other => {
                return Err(format!("colour encoding {other:?} is not supported (rgb8, bgr8, rgba8, bgra8, mono8)"))
            }
        };
        let bgr = self.encoding.starts_with("bgr");
        let rows = self.rows(bpp)?;
        let mut rgb = Vec::with_capacity(self.width as usize * self.height as usize * 3);
        for row in rows {
            for px in row.chunks_exact(bpp) {
                match (bpp, bgr) {
                    (1, _) => rgb.extend_from_slice(&[px[0], px[0], px[0]]),
                    (_, true) => rgb.extend_from_slice(&[px[2], px[1], px[0]]),
                    (_, false) => rgb.extend_from_slice(&px[..3]),
                }
            }
        }
        Ok(rgb)
    }

    /// z-depth in metres (0 = no measurement): `16UC1` / `mono16` times
    /// `scale` metres per unit, `32FC1` in metres (non-finite or
    /// non-positive values meaning none).
    pub fn to_depth(self, scale: f64) -> Result<Vec<f32>, String> {
        let be = self.big_endian;
        match self.encoding {
            "16UC1" => Ok(self
                .rows(2)?
                .flat_map(|row| {
                    row.chunks_exact(2).map(move |c| if be { u16::from_be_bytes([c[0], c[1]]) } else { u16::from_le_bytes([c[0], c[1]]) })
                })
                .map(|v| depth_from_units(v, scale))
                .collect()),
            "32FC1" => Ok(self
                .rows(4)?
                .flat_map(|row| {
                    row.chunks_exact(4).map(move |c| {
                        let b = [c[0], c[1], c[2], c[3]];
                        if be {
                            f32::from_be_bytes(b)
                        } else {
                            f32::from_le_bytes(b)
                        }
                    })
                })
                .map(|v| if v.is_finite() && v > 0.0 { v } else { 0.0 })
                .collect()),
            other => Err(format!(
                "depth encoding {other:?} has no known depth scale; expected 16UC1 (stages.ingest.depth_scale metres per unit, default 0.001) or 32FC1 (metres)"
            )),
        }
    }
}

/// One 16-bit depth sample in metres (0 stays 0: no measurement).
pub(crate) fn depth_from_units(v: u16, scale: f64) -> f32 {
    if v == 0 {
        0.0
    } else {
        (f64::from(v) * scale) as f32
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn img<'a>(w: u32, h: u32, step: u32, encoding: &'a str, big_endian: bool, data: &'a [u8]) -> RawImageRef<'a> {
        RawImageRef { width: w, height: h, step, encoding, big_endian, data }
    }

    #[test]
    fn colour_encodings_and_padded_rows() {
        // 2x2 bgr8 with a 2-byte pad per row.
        let data = [3, 2, 1, 6, 5, 4, 0, 0, 9, 8, 7, 12, 11, 10, 0, 0];
        assert_eq!(img(2, 2, 8, "bgr8", false, &data).to_rgb().unwrap(), [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12]);
        assert_eq!(img(2, 1, 0, "mono8", false, &[7, 9]).to_rgb().unwrap(), [7, 7, 7, 9, 9, 9]);
        let e = img(2, 2, 5, "rgb8", false, &data).to_rgb().unwrap_err();
        assert!(e.contains("step 5 is shorter"), "{e}");
        let e = img(2, 3, 8, "bgr8", false, &data).to_rgb().unwrap_err();
        assert!(e.contains("16 bytes of data") && e.contains("22 needed"), "{e}");
        assert!(img(1, 1, 0, "yuv422", false, &[0, 0]).to_rgb().unwrap_err().contains("yuv422"));
    }

    #[test]
    fn depth_in_both_byte_orders() {
        let le = img(2, 1, 0, "16UC1", false, &[0xe8, 0x03, 0, 0]).to_depth(0.001).unwrap();
        assert_eq!(le, [1.0, 0.0]);
        let be = img(2, 1, 0, "16UC1", true, &[0x03, 0xe8, 0, 0]).to_depth(0.001).unwrap();
        assert_eq!(be, le);
        let f = 1.5f32.to_be_bytes();
        let nan = f32::NAN.to_be_bytes();
        let data = [f, nan].concat();
        assert_eq!(img(2, 1, 8, "32FC1", true, &data).to_depth(1.0).unwrap(), [1.5, 0.0]);
        assert!(img(1, 1, 0, "mono16", false, &[1, 0]).to_depth(1.0).unwrap_err().contains("no known depth scale"));
    }
}
