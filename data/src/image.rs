//! Camera images: JPEG decoding (zune-jpeg, SIMD where the CPU has it), and InternVL's preprocessing:
//! the dynamic tile grid, PIL's bicubic resize reproduced exactly (fixed-point, horizontal pass then
//! vertical, 8-bit in between, as Pillow's Resample.c does), and ImageNet normalisation to CHW f32.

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

/// Side of an InternVL tile.
pub const TILE: u32 = 448;
/// ImageNet normalisation.
pub const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
pub const STD: [f32; 3] = [0.229, 0.224, 0.225];

/// InternVL's grid (columns, rows) for a `w` x `h` image with at most `max_tiles` tiles: the grid whose
/// aspect ratio is closest to the image's; on a tie the larger grid wins only if the image has more than
/// half its pixels.
pub fn tile_grid(w: u32, h: u32, min_tiles: u32, max_tiles: u32) -> (u32, u32) {
    let mut grids: Vec<(u32, u32)> = Vec::new();
    for n in min_tiles..=max_tiles {
        for i in 1..=n {
            for j in 1..=n {
                if i * j >= min_tiles && i * j <= max_tiles && !grids.contains(&(i, j)) {
                    grids.push((i, j));
                }
            }
        }
    }
    grids.sort_by_key(|&(i, j)| i * j); // stable: same-product grids keep the nested-loop order
    let aspect = w as f64 / h as f64;
    let area = w as f64 * h as f64;
    let mut best = (1, 1);
    let mut best_diff = f64::INFINITY;
    for (i, j) in grids {
        let diff = (aspect - i as f64 / j as f64).abs();
        if diff < best_diff {
            best_diff = diff;
            best = (i, j);
        } else if diff == best_diff && area > 0.5 * (TILE * TILE) as f64 * (i * j) as f64 {
            best = (i, j);
        }
    }
    best
}

fn bicubic(x: f64) -> f64 {
    const A: f64 = -0.5;
    let x = x.abs();
    if x < 1.0 {
        ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        (((x - 5.0) * x + 8.0) * x - 4.0) * A
    } else {
        0.0
    }
}

const PRECISION_BITS: u32 = 32 - 8 - 2;

/// Per output pixel: first input index and fixed-point weights (Pillow's precompute_coeffs).
fn coefficients(in_size: u32, out_size: u32) -> Vec<(usize, Vec<i32>)> {
    let scale = in_size as f64 / out_size as f64;
    let filterscale = scale.max(1.0);
    let support = 2.0 * filterscale;
    (0..out_size)
        .map(|xx| {
            let center = (xx as f64 + 0.5) * scale;
            let ss = 1.0 / filterscale;
            let xmin = ((center - support + 0.5) as i64).max(0) as usize;
            let xmax = ((center + support + 0.5) as i64).min(in_size as i64) as usize;
            let mut w: Vec<f64> = (xmin..xmax).map(|x| bicubic((x as f64 - center + 0.5) * ss)).collect();
            let total: f64 = w.iter().sum();
            if total != 0.0 {
                w.iter_mut().for_each(|v| *v /= total);
            }
            let fixed = w
                .iter()
                .map(|&v| {
                    let f = v * (1u32 << PRECISION_BITS) as f64;
                    (if f < 0.0 { f - 0.5 } else { f + 0.5 }) as i32
                })
                .collect();
            (xmin, fixed)
        })
        .collect()
}

fn clip8(v: i64) -> u8 {
    (v >> PRECISION_BITS).clamp(0, 255) as u8
}

/// Resize like Pillow's `Image.resize((w, h), BICUBIC)`, bit for bit.
pub fn resize_bicubic(img: &Rgb, w: u32, h: u32) -> Rgb {
    let mut cur = img.clone();
    if w != cur.width {
        let coeffs = coefficients(cur.width, w);
        let mut out = vec![0u8; (w * cur.height * 3) as usize];
        let (iw, ow) = (cur.width as usize * 3, w as usize * 3);
        for (row, dst) in cur.data.chunks_exact(iw).zip(out.chunks_exact_mut(ow)) {
            for ((xmin, k), px) in coeffs.iter().zip(dst.chunks_exact_mut(3)) {
                let src = &row[xmin * 3..(xmin + k.len()) * 3];
                // i32 like Pillow: 255 x sum|k| x 2^22 stays below 2^31.
                let mut ss = [1i32 << (PRECISION_BITS - 1); 3];
                for (p, &kv) in src.chunks_exact(3).zip(k) {
                    ss[0] += p[0] as i32 * kv;
                    ss[1] += p[1] as i32 * kv;
                    ss[2] += p[2] as i32 * kv;
                }
                px.copy_from_slice(&ss.map(|v| clip8(v as i64)));
            }
        }
        cur = Rgb { width: w, height: cur.height, data: out };
    }
    if h != cur.height {
        let coeffs = coefficients(cur.height, h);
        let stride = cur.width as usize * 3;
        let mut out = vec![0u8; stride * h as usize];
        // Whole rows at a time: the inner loop runs along the row and vectorises.
        let mut acc = vec![0i32; stride];
        for ((ymin, k), dst) in coeffs.iter().zip(out.chunks_exact_mut(stride)) {
            acc.fill(1 << (PRECISION_BITS - 1));
            for (t, &kv) in k.iter().enumerate() {
                let src = &cur.data[(ymin + t) * stride..(ymin + t + 1) * stride];
                for (a, &p) in acc.iter_mut().zip(src) {
                    *a = a.wrapping_add(p as i32 * kv);
                }
            }
            for (d, &a) in dst.iter_mut().zip(&acc) {
                *d = clip8(a as i64);
            }
        }
        cur = Rgb { width: cur.width, height: h, data: out };
    }
    cur
}

/// An image resized for tiling: the grid (columns, rows), the image at 448 x grid, and the thumbnail
/// (the whole image at 448 x 448) when the grid has more than one tile.
pub struct Resized {
    pub cols: u32,
    pub rows: u32,
    pub grid: Rgb,
    pub thumbnail: Option<Rgb>,
}

/// The resize step of tiling. `dynamic`: InternVL's grid of up to `max_tiles` tiles plus a thumbnail;
/// otherwise the whole image to one tile.
pub fn resize_for_tiles(img: &Rgb, dynamic: bool, max_tiles: u32) -> Resized {
    let (cols, rows) = if dynamic { tile_grid(img.width, img.height, 1, max_tiles) } else { (1, 1) };
    let grid = resize_bicubic(img, TILE * cols, TILE * rows);
    let thumbnail = (cols * rows > 1).then(|| resize_bicubic(img, TILE, TILE));
    Resized { cols, rows, grid, thumbnail }
}

/// The normalise step: tiles in row-major order, the thumbnail last, as [N, 3, 448, 448] f32 (flat).
pub fn normalise_tiles(r: &Resized) -> (usize, Vec<f32>) {
    let t = TILE as usize;
    let n = (r.cols * r.rows) as usize + usize::from(r.thumbnail.is_some());
    let mut out = Vec::with_capacity(n * 3 * t * t);
    let mut push_tile = |src: &Rgb, col: usize, row: usize| {
        for c in 0..3 {
            for y in 0..t {
                let line = &src.data[((row * t + y) * src.width as usize + col * t) * 3..];
                out.extend((0..t).map(|x| (line[x * 3 + c] as f32 / 255.0 - MEAN[c]) / STD[c]));
            }
        }
    };
    for k in 0..(r.cols * r.rows) as usize {
        push_tile(&r.grid, k % r.cols as usize, k / r.cols as usize);
    }
    if let Some(th) = &r.thumbnail {
        push_tile(th, 0, 0);
    }
    (n, out)
}

/// Tiles of one image: `resize_for_tiles` then `normalise_tiles`.
pub fn tiles(img: &Rgb, dynamic: bool, max_tiles: u32) -> (usize, Vec<f32>) {
    normalise_tiles(&resize_for_tiles(img, dynamic, max_tiles))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn procedural(w: u32, h: u32) -> Rgb {
        let mut data = Vec::with_capacity((w * h * 3) as usize);
        for y in 0..h {
            for x in 0..w {
                for c in 0..3 {
                    data.push(((7 * x + 13 * y + 50 * c + 3 * ((x * y) % 31)) % 256) as u8);
                }
            }
        }
        Rgb { width: w, height: h, data }
    }

    fn fnv1a64(b: &[u8]) -> String {
        let mut h: u64 = 0xCBF2_9CE4_8422_2325;
        for &x in b {
            h = (h ^ x as u64).wrapping_mul(0x0000_0100_0000_01B3);
        }
        format!("{h:016x}")
    }

    /// Bit-exact against Pillow (tests/fixtures/pil_bicubic.json, from scripts/reference/resize_fixture.py).
    #[test]
    fn resize_equals_pillow_bicubic() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../tests/fixtures/pil_bicubic.json");
        let cases: Vec<serde_json::Value> = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
        for case in cases {
            let dim = |k: &str, i: usize| case[k][i].as_u64().unwrap() as u32;
            let img = procedural(dim("in", 0), dim("in", 1));
            let out = resize_bicubic(&img, dim("out", 0), dim("out", 1));
            let first: Vec<u8> = case["first_row"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as u8).collect();
            assert_eq!(&out.data[..first.len()], &first[..], "{case}: first row");
            assert_eq!(fnv1a64(&out.data), case["fnv1a64"].as_str().unwrap(), "in {} out {}", case["in"], case["out"]);
        }
    }

    #[test]
    fn grids_of_the_spec() {
        assert_eq!(tile_grid(800, 600, 1, 12), (4, 3));
        assert_eq!(tile_grid(1920, 1080, 1, 12), (4, 2));
        assert_eq!(tile_grid(1000, 1000, 1, 12), (3, 3));
        assert_eq!(tile_grid(448, 448, 1, 12), (1, 1));
        let img = Rgb { width: 800, height: 600, data: vec![128; 800 * 600 * 3] };
        let (n, v) = tiles(&img, true, 12);
        assert_eq!((n, v.len()), (13, 13 * 3 * 448 * 448));
    }
}
