//! Camera images: JPEG decoding (zune-jpeg, SIMD where the CPU has it).

use crate::{DataError, Result};

/// An RGB8 image, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Rgb {
    pub width: u32,
    pub height: u32,
    pub data: Vec<u8>,
}

fn bad(what: &str, e: impl std::fmt::Display) -> DataError {
    DataError::BadInput { what: what.to_string(), message: format!("not a decodable JPEG: {e}") }
}

/// Width and height from the JPEG header, without decoding the pixels.
pub fn jpeg_dimensions(bytes: &[u8], what: &str) -> Result<(u32, u32)> {
    let mut d = zune_jpeg::JpegDecoder::new(bytes);
    d.decode_headers().map_err(|e| bad(what, format!("{e:?}")))?;
    let (w, h) = d.dimensions().ok_or_else(|| bad(what, "no dimensions"))?;
    Ok((w as u32, h as u32))
}

/// Decode a JPEG to RGB8. `what` names the image in errors (frame and camera).
pub fn decode_jpeg(bytes: &[u8], what: &str) -> Result<Rgb> {
    let opts = zune_jpeg::zune_core::options::DecoderOptions::default()
        .jpeg_set_out_colorspace(zune_jpeg::zune_core::colorspace::ColorSpace::RGB);
    let mut d = zune_jpeg::JpegDecoder::new_with_options(bytes, opts);
    let data = d.decode().map_err(|e| bad(what, format!("{e:?}")))?;
    let (w, h) = d.dimensions().ok_or_else(|| bad(what, "no dimensions"))?;
    Ok(Rgb { width: w as u32, height: h as u32, data })
}
