//! Counter-based random numbers: every draw is a pure function of a [`Key`] and the element's index,
//! computed with tensor ops on the device that receives it.
//!
//! Why not torch's generator: tch exposes only the process-wide one, so library code that seeds it
//! races with every other user of it (two threads, two tests, a loader), and a replay (the layer loop's
//! recompute in backward) cannot get the same numbers back without saving state. Here nothing is
//! stateful: the same key gives the same tensor on any thread, in any order, after any resume. Keys are
//! derived, never advanced: `Key::new(seed).fold(step).fold(layer)`.
//!
//! The bits come from two rounds of a 32-bit integer finaliser (Wellons' "lowbias32") over the index
//! mixed with the key, done in int64 arithmetic that never overflows (the multiply is split in 16-bit
//! halves), so CPU and CUDA give the same bits.

use tch::{Device, Kind, Tensor};

/// Only tch ops fail here; the plain tch error lets crates below ops' error type use this too.
type Result<T> = std::result::Result<T, tch::TchError>;

/// The name of one stream of random numbers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Key(pub u64);

/// SplitMix64's finaliser: a bijection of u64 that mixes every bit into every other.
fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

impl Key {
    pub fn new(seed: u64) -> Key {
        Key(mix64(seed ^ 0x9e37_79b9_7f4a_7c15))
    }

    /// A child stream, e.g. per step, per layer, per module.
    pub fn fold(self, tag: u64) -> Key {
        Key(mix64(self.0 ^ mix64(tag.wrapping_add(0x632b_e59b_d9b4_e019))))
    }

    /// A child stream named by a string (a tensor's key, a module path): FNV-1a of its bytes.
    pub fn fold_str(self, name: &str) -> Key {
        self.fold(name.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ b as u64).wrapping_mul(0x100_0000_01b3)))
    }
}

const M32: i64 = 0xffff_ffff;

/// (x * c) mod 2^32 for x in [0, 2^32), without int64 overflow.
fn mul32(x: &Tensor, c: u32) -> Result<Tensor> {
    let lo = x.f_mul_scalar((c & 0xffff) as i64)?;
    let hi = x.f_mul_scalar((c >> 16) as i64)?.f_bitwise_and(0xffff)?.f_bitwise_left_shift_tensor_scalar(16)?;
    Ok((lo + hi).f_bitwise_and(M32)?)
}

/// lowbias32: x in [0, 2^32) -> [0, 2^32).
fn hash32(x: &Tensor) -> Result<Tensor> {
    let x = x.f_bitwise_xor_tensor(&x.f_bitwise_right_shift_tensor_scalar(16)?)?;
    let x = mul32(&x, 0x7feb_352d)?;
    let x = x.f_bitwise_xor_tensor(&x.f_bitwise_right_shift_tensor_scalar(15)?)?;
    let x = mul32(&x, 0x846c_a68b)?;
    Ok(x.f_bitwise_xor_tensor(&x.f_bitwise_right_shift_tensor_scalar(16)?)?)
}

/// Elements drawn per pass, to bound the int64 temporaries (a 7B embedding is 5e8 elements).
const CHUNK: i64 = 1 << 24;

/// 32 random bits per element for indices [start, start + n), as int64 in [0, 2^32).
fn bits(key: Key, start: i64, n: i64, device: Device) -> Result<Tensor> {
    let (k0, k1) = ((key.0 & 0xffff_ffff) as i64, (key.0 >> 32) as i64);
    let idx = Tensor::f_arange_start(start, start + n, (Kind::Int64, device))?;
    let lo = idx.f_bitwise_and(M32)?.f_bitwise_xor(k0)?;
    let hi = idx.f_bitwise_right_shift_tensor_scalar(32)?.f_bitwise_xor(k1)?;
    hash32(&hash32(&lo)?.f_bitwise_xor_tensor(&hi)?)
}

/// Elements [start, start + n) as a 1-D tensor, chunk by chunk, each chunk `f(key, its start, its length)`.
fn draw(key: Key, start: i64, n: i64, kind: Kind, device: Device, f: impl Fn(Key, i64, i64) -> Result<Tensor>) -> Result<Tensor> {
    let out = Tensor::f_empty([n], (kind, device))?;
    let mut done = 0;
    while done < n {
        let len = CHUNK.min(n - done);
        out.f_narrow(0, done, len)?.f_copy_(&f(key, start + done, len)?)?;
        done += len;
    }
    Ok(out)
}

/// Uniform in the open interval (0, 1), f32 bits then `kind`.
pub fn uniform(key: Key, shape: &[i64], kind: Kind, device: Device) -> Result<Tensor> {
    draw(key, 0, shape.iter().product(), kind, device, |k, s, n| unit_on(k, s, n, device))?.f_view(shape)
}

/// `unit(bits(..))` for elements [start, start + n): on the host one threaded pass of native u32
/// arithmetic (bit for bit the tensor ops' value, as `keep_at`), elsewhere the tensor ops. The ~70
/// int64 passes of the tensor hash made `ogd model init` of an 8B model take tens of minutes.
fn unit_on(key: Key, start: i64, n: i64, device: Device) -> Result<Tensor> {
    match device {
        Device::Cpu => host_map(start, n, Kind::Float, |i| unit_at(key, i)),
        _ => unit(&bits(key, start, n, device)?),
    }
}

/// `unit` of element `idx` of stream `key`, in native arithmetic.
fn unit_at(key: Key, idx: u64) -> f32 {
    ((((bits_at(key, idx) as f64) + 0.5) * (1.0 / 4_294_967_296.0)) as f32).clamp(UNIT_LO as f32, UNIT_HI as f32)
}

/// A 1-D host tensor of `kind` (4-byte f32 or 1-byte bool, as T) with element k = f(start + k), filled
/// by threads over chunks.
fn host_map<T: Send + Copy>(start: i64, n: i64, kind: Kind, f: impl Fn(u64) -> T + Sync) -> Result<Tensor> {
    let out = Tensor::f_empty([n], (kind, Device::Cpu))?;
    assert_eq!(kind.elt_size_in_bytes(), std::mem::size_of::<T>(), "host_map: {kind:?} is not the element type");
    if n == 0 {
        return Ok(out);
    }
    // SAFETY: `out` is a fresh contiguous host tensor of n elements of T's size, written only here.
    let buf = unsafe { std::slice::from_raw_parts_mut(out.data_ptr() as *mut T, n as usize) };
    // Below ~64K elements a thread costs more than it saves.
    let threads = std::thread::available_parallelism().map_or(1, |t| t.get()).clamp(1, (n as usize).div_ceil(1 << 16));
    let per = (n as usize).div_ceil(threads);
    let f = &f;
    std::thread::scope(|scope| {
        for (c, chunk) in buf.chunks_mut(per).enumerate() {
            let first = start as u64 + (c * per) as u64;
            scope.spawn(move || chunk.iter_mut().zip(first..).for_each(|(x, i)| *x = f(i)));
        }
    });
    Ok(out)
}

/// (bits + 0.5) / 2^32, in f32: never 0 or 1 after the clamp (f32 rounds values near 1 up).
fn unit(b: &Tensor) -> Result<Tensor> {
    Ok(((b.f_to_kind(Kind::Double)? + 0.5) * (1.0 / 4_294_967_296.0)).f_to_kind(Kind::Float)?.f_clamp(UNIT_LO, UNIT_HI)?)
}

/// The clamp of [`unit`] (also the CUDA kernel's): log(u) and log(1 - u) stay finite.
pub(crate) const UNIT_LO: f64 = 1e-10;
pub(crate) const UNIT_HI: f64 = 1.0 - 6e-8;

/// The 32 bits of element `idx` of stream `key`: [`bits`] in native u32 arithmetic, as the kernel does it.
pub fn bits_at(key: Key, idx: u64) -> u32 {
    fn lowbias32(mut x: u32) -> u32 {
        x ^= x >> 16;
        x = x.wrapping_mul(0x7feb_352d);
        x ^= x >> 15;
        x = x.wrapping_mul(0x846c_a68b);
        x ^ (x >> 16)
    }
    lowbias32(lowbias32(idx as u32 ^ key.0 as u32) ^ ((idx >> 32) as u32 ^ (key.0 >> 32) as u32))
}

/// Whether element `idx` survives dropout with probability `p` (as f32, the dtype `unit` compares in).
pub fn keep_at(key: Key, idx: u64, p: f32) -> bool {
    unit_at(key, idx) >= p
}

/// The keep mask of inverted dropout with probability `p` for elements [start, start + n) of `key`, as
/// a 1-D Bool tensor on `device`: one pass of plain loops on the host (threads over chunks), one
/// kernel launch on CUDA (kernels/keyed.cu). Both equal [`keep_mask_composite`] bit for bit; the tensor
/// ops are ~40 int64 passes per element, which made LoRA dropout the largest cost of a training step.
pub fn keep_mask(key: Key, start: i64, n: i64, p: f64, device: Device) -> Result<Tensor> {
    match device {
        Device::Cpu => keep_mask_host(key, start, n, p as f32),
        Device::Cuda(ordinal) => match keep_mask_cuda(key, start, n, p as f32, ordinal) {
            Ok(t) => Ok(t),
            // No NVRTC beside libtorch: the same mask from tensor ops (slower; `ogd doctor` says why).
            Err(crate::OpsError::CudaUnavailable(_)) => keep_mask_composite(key, start, n, p, device),
            Err(e) => Err(tch::TchError::Torch(e.to_string())),
        },
        _ => keep_mask_composite(key, start, n, p, device),
    }
}

/// [`keep_mask`] by tensor ops on any device: the reference the host loop and the kernel are held to.
pub fn keep_mask_composite(key: Key, start: i64, n: i64, p: f64, device: Device) -> Result<Tensor> {
    draw(key, start, n, Kind::Bool, device, |k, s, len| unit(&bits(k, s, len, device)?)?.f_ge(p))
}

fn keep_mask_host(key: Key, start: i64, n: i64, p: f32) -> Result<Tensor> {
    host_map(start, n, Kind::Bool, |i| keep_at(key, i, p))
}

/// Standard normal (Box-Muller over two independent uniform streams of the key).
pub fn normal(key: Key, shape: &[i64], kind: Kind, device: Device) -> Result<Tensor> {
    draw(key, 0, shape.iter().product(), kind, device, |k, s, n| {
        // In place: the same kernels and values as the out-of-place ops, without four fresh buffers
        // a chunk (half the time of a large CPU draw went to their page faults).
        let mut u1 = unit_on(k.fold(1), s, n, device)?;
        let mut u2 = unit_on(k.fold(2), s, n, device)?;
        let _ = u1.f_log_()?.f_mul_scalar_(-2.0)?.f_sqrt_()?;
        let _ = u2.f_mul_scalar_(2.0 * std::f64::consts::PI)?.f_cos_()?;
        let _ = u1.f_mul_(&u2)?;
        Ok(u1)
    })?
    .f_view(shape)
}

/// Uniform in (lo, hi).
pub fn uniform_range(key: Key, shape: &[i64], lo: f64, hi: f64, kind: Kind, device: Device) -> Result<Tensor> {
    Ok((uniform(key, shape, Kind::Float, device)? * (hi - lo) + lo).f_to_kind(kind)?)
}

/// Inverted dropout: `x * keep / (1 - p)` with keep ~ Bernoulli(1 - p), the mask a function of the
/// keys ([`keep_mask_rows`]). Computed as [`kept`]`(x) / (1 - p)` (`where(keep, x, 0)`, then the
/// scale): the same values and gradients as the product (zeros unsigned), one pass fewer, and
/// autograd keeps the 1-byte mask rather than a copy in x's dtype.
pub fn dropout(x: &Tensor, p: f64, keys: &[Key]) -> Result<Tensor> {
    if p <= 0.0 {
        return Ok(x.shallow_clone());
    }
    // 0 / (1 - p) is 0 and a kept x / (1 - p) rounds as it would before the select: the same values.
    kept(x, p, keys)?.f_div_scalar(1.0 - p)
}

/// [`dropout`] without its scale: `where(keep, x, 0)`, the same mask, so `kept(x) / (1 - p)` is
/// `dropout(x)`. For a caller that multiplies the result by a matrix and can put `1 / (1 - p)` on the
/// smaller product (LoRA's A output is [tokens, r]): one pass over x fewer.
pub fn kept(x: &Tensor, p: f64, keys: &[Key]) -> Result<Tensor> {
    match keep_mask_rows(x, p, keys)? {
        None => Ok(x.shallow_clone()),
        Some(keep) => x.f_where_self(&keep, &Tensor::f_zeros([], (x.kind(), x.device()))?),
    }
}

/// Dropout's keep mask, shaped as `x` (None when p = 0). One key draws it over all of `x`; one key per
/// row of a packed micro-batch draws row b's as that key would over the row alone, so a sample keeps
/// its mask when packed (and, a row's mask being a function of the element's offset in it, when
/// right-padded). Other key counts are refused.
pub fn keep_mask_rows(x: &Tensor, p: f64, keys: &[Key]) -> Result<Option<Tensor>> {
    if p <= 0.0 {
        return Ok(None);
    }
    let shape = x.size();
    let masks = match keys {
        [key] => vec![keep_mask(*key, 0, x.numel() as i64, p, x.device())?],
        _ => {
            let rows = shape.first().copied().unwrap_or(0);
            if rows != keys.len() as i64 {
                return Err(tch::TchError::Shape(format!("dropout over a packed micro-batch: {} keys for an input of {rows} rows ({shape:?})", keys.len())));
            }
            let row = x.numel() as i64 / rows.max(1);
            keys.iter().map(|k| keep_mask(*k, 0, row, p, x.device())).collect::<Result<Vec<_>>>()?
        }
    };
    let keep = if masks.len() == 1 { masks.into_iter().next().expect("one mask") } else { Tensor::f_cat(&masks, 0)? };
    Ok(Some(keep.f_view(shape.as_slice())?))
}

/// Gumbel(0, 1) noise: argmax(logits + g) samples softmax(logits) (the Gumbel-max trick).
pub fn gumbel(key: Key, shape: &[i64], device: Device) -> Result<Tensor> {
    Ok(uniform(key, shape, Kind::Float, device)?.f_log()?.f_neg()?.f_log()?.f_neg()?)
}

// The CUDA launcher (kernels/keyed.cu), beside the host loop and the composite above.

/// [`keep_mask`] on device `ordinal`: one launch of `keyed_keep_mask` into a Bool tensor.
fn keep_mask_cuda(key: Key, start: i64, n: i64, p: f32, ordinal: usize) -> crate::Result<Tensor> {
    use crate::cuda::{Gpu, TensorSlice};
    use crate::OpsError;
    use cudarc::driver::{LaunchConfig, PushKernelArg};
    let gpu = Gpu::get(ordinal)?;
    let f = gpu.function("keyed", "keyed_keep_mask")?;
    let keep = Tensor::f_empty([n], (Kind::Bool, Device::Cuda(ordinal)))?;
    if n == 0 {
        return Ok(keep);
    }
    let ptr = TensorSlice::<bool>::new(&gpu, "keep", &keep)?.ptr();
    let (k0, k1) = (key.0 as u32, (key.0 >> 32) as u32);
    let (lo, hi) = (UNIT_LO as f32, UNIT_HI as f32);
    let mut launch = gpu.stream().launch_builder(&f);
    launch.arg(&ptr).arg(&start).arg(&n).arg(&k0).arg(&k1).arg(&p).arg(&lo).arg(&hi);
    let cfg = LaunchConfig { grid_dim: (crate::kernels::grid_for(&gpu, &f, n as usize)?, 1, 1), block_dim: (crate::kernels::THREADS, 1, 1), shared_mem_bytes: 0 };
    // SAFETY: arguments match keyed_keep_mask; `keep` holds n bytes on this device, alive past the
    // launch's queueing on torch's stream (the caller owns the returned tensor).
    unsafe { launch.launch(cfg) }.map_err(OpsError::driver("launching keyed_keep_mask"))?;
    Ok(keep)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_key_same_numbers_other_key_other_numbers() {
        let a = normal(Key::new(3).fold(7), &[1000], Kind::Float, Device::Cpu).unwrap();
        let b = normal(Key::new(3).fold(7), &[1000], Kind::Float, Device::Cpu).unwrap();
        let c = normal(Key::new(3).fold(8), &[1000], Kind::Float, Device::Cpu).unwrap();
        assert!(a.equal(&b));
        assert!(f64::try_from((&a - &c).abs().mean(Kind::Float)).unwrap() > 0.5);
    }

    #[test]
    fn moments_are_those_of_the_distributions() {
        let n = 200_000;
        let u = uniform(Key::new(1), &[n], Kind::Double, Device::Cpu).unwrap();
        let (mean, var) = (f64::try_from(u.mean(Kind::Double)).unwrap(), f64::try_from(u.var(false)).unwrap());
        assert!((mean - 0.5).abs() < 3e-3 && (var - 1.0 / 12.0).abs() < 2e-3, "uniform {mean} {var}");
        assert!(f64::try_from(u.min()).unwrap() > 0.0 && f64::try_from(u.max()).unwrap() < 1.0);
        let z = normal(Key::new(2), &[n], Kind::Double, Device::Cpu).unwrap();
        let (mean, var) = (f64::try_from(z.mean(Kind::Double)).unwrap(), f64::try_from(z.var(false)).unwrap());
        assert!(mean.abs() < 1e-2 && (var - 1.0).abs() < 2e-2, "normal {mean} {var}");
        // Neighbouring elements are uncorrelated.
        let c = f64::try_from((z.narrow(0, 0, n - 1) * z.narrow(0, 1, n - 1)).mean(Kind::Double)).unwrap();
        assert!(c.abs() < 1e-2, "lag-1 correlation {c}");
        // Dropout keeps 1 - p of the elements and preserves the mean.
        let x = Tensor::ones([n], (Kind::Float, Device::Cpu));
        let d = dropout(&x, 0.25, &[Key::new(4)]).unwrap();
        let kept = f64::try_from(d.gt(0.0).to_kind(Kind::Float).mean(Kind::Float)).unwrap();
        assert!((kept - 0.75).abs() < 5e-3, "kept {kept}");
    }

    #[test]
    fn the_host_mask_and_the_u32_twin_equal_the_composite() {
        // Low indices, a span across a chunk boundary, and indices past 2^32 (the key's high word).
        for (key, start, n, p) in [(Key::new(1), 0, 300_001, 0.05), (Key::new(2).fold(9), CHUNK - 7, 20, 0.5), (Key(u64::MAX), (1 << 32) - 5_000, 10_000, 0.3)] {
            let want = keep_mask_composite(key, start, n, p, Device::Cpu).unwrap();
            let got = keep_mask(key, start, n, p, Device::Cpu).unwrap();
            assert!(got.equal(&want), "host mask differs from the composite at start {start}");
            let twin: Vec<bool> = (0..n).map(|i| keep_at(key, (start + i) as u64, p as f32)).collect();
            assert_eq!(Vec::<bool>::try_from(&want).unwrap(), twin, "u32 twin differs at start {start}");
            let bits_twin: Vec<i64> = (0..n.min(64)).map(|i| bits_at(key, (start + i) as u64) as i64).collect();
            assert_eq!(Vec::<i64>::try_from(bits(key, start, n.min(64), Device::Cpu).unwrap()).unwrap(), bits_twin);
        }
        // p on the clamp's edges: everything kept at p <= UNIT_LO, nothing at p above UNIT_HI.
        assert!(bool::try_from(keep_mask(Key::new(3), 0, 1000, 1e-12, Device::Cpu).unwrap().all()).unwrap());
        assert!(!bool::try_from(keep_mask(Key::new(3), 0, 1000, 1.0, Device::Cpu).unwrap().any()).unwrap());
        assert_eq!(keep_mask(Key::new(3), 0, 0, 0.5, Device::Cpu).unwrap().numel(), 0);
    }

    #[test]
    fn the_host_uniforms_equal_the_tensor_ops() {
        // What `normal` and `uniform` draw on the host, against the tensor ops CUDA runs: bit for bit,
        // so a random model is the same whichever device drew it.
        for (key, start, n) in [(Key::new(5), 0, 200_003), (Key::new(6).fold(1), CHUNK - 9, 30), (Key(u64::MAX), (1 << 32) - 700, 1_400)] {
            let want = unit(&bits(key, start, n, Device::Cpu).unwrap()).unwrap();
            assert!(unit_on(key, start, n, Device::Cpu).unwrap().equal(&want), "host uniforms differ at start {start}");
        }
        // normal's in-place Box-Muller over them: the out-of-place tensor ops' values.
        let (key, n) = (Key::new(8), 100_000);
        let (u1, u2) = (unit(&bits(key.fold(1), 0, n, Device::Cpu).unwrap()).unwrap(), unit(&bits(key.fold(2), 0, n, Device::Cpu).unwrap()).unwrap());
        let want = (u1.log() * -2.0).sqrt() * (u2 * (2.0 * std::f64::consts::PI)).cos();
        assert!(normal(key, &[n], Kind::Float, Device::Cpu).unwrap().equal(&want), "normal differs from the tensor ops");
    }

    #[test]
    fn chunks_are_seamless() {
        // A draw longer than one chunk equals the same indices drawn in one piece.
        let n = CHUNK + 5;
        let u = uniform(Key::new(9), &[n], Kind::Float, Device::Cpu).unwrap();
        let tail = unit(&bits(Key::new(9), CHUNK - 3, 8, Device::Cpu).unwrap()).unwrap();
        assert!(u.narrow(0, CHUNK - 3, 8).equal(&tail));
    }

    /// [`dropout`] as the product it replaces: what the tests hold it to.
    pub fn dropout_product(x: &Tensor, p: f64, keys: &[Key]) -> Result<Tensor> {
        if p <= 0.0 {
            return Ok(x.shallow_clone());
        }
        let keep = keep_mask(keys[0], 0, x.numel() as i64, p, x.device())?.f_view(x.size().as_slice())?;
        Ok(x.f_mul(&keep.f_to_kind(x.kind())?)? / (1.0 - p))
    }

    /// A packed micro-batch's rows keep the masks each had alone, right-padding included; a key count
    /// other than the row count is refused.
    #[test]
    fn packed_rows_keep_their_own_masks() {
        let (p, keys) = (0.3, [Key::new(1), Key::new(2)]);
        let ones = |b: i64, t: i64| Tensor::ones([b, t, 5], (Kind::Float, Device::Cpu));
        let alone = |k: Key, t: i64| kept(&ones(1, t), p, &[k]).unwrap();
        // Row 0 is a 4-token sample, row 1 a 6-token one; both padded to 6.
        let packed = kept(&ones(2, 6), p, &keys).unwrap();
        assert!(packed.get(0).narrow(0, 0, 4).equal(&alone(keys[0], 4).get(0)));
        assert!(packed.get(1).equal(&alone(keys[1], 6).get(0)));
        assert!(!packed.get(0).equal(&packed.get(1)), "the rows draw different masks");
        // One key draws over the whole tensor, not row by row.
        let whole = keep_mask(keys[0], 0, 60, p, Device::Cpu).unwrap().view([2, 6, 5]);
        assert!(kept(&ones(2, 6), p, &keys[..1]).unwrap().ne(0.0).equal(&whole));
        let e = kept(&ones(3, 6), p, &keys).unwrap_err().to_string();
        assert!(e.contains("2 keys") && e.contains("3 rows"), "{e}");
    }

    /// The select form of dropout gives the product's values and gradients bit for bit (f32 and
    /// bf16; a dropped negative value is +0 here, -0 there, which compare equal).
    #[test]
    fn dropout_as_a_select_equals_the_product() {
        for kind in [Kind::Float, Kind::BFloat16] {
            let x = normal(Key::new(8), &[6, 333], Kind::Float, Device::Cpu).unwrap().to_kind(kind).set_requires_grad(true);
            let g = normal(Key::new(9), &[6, 333], Kind::Float, Device::Cpu).unwrap().to_kind(kind);
            let run = |f: fn(&Tensor, f64, &[Key]) -> Result<Tensor>| {
                let y = f(&x, 0.05, &[Key::new(4)]).unwrap();
                (&y * &g).sum(Kind::Float).backward();
                let dx = x.grad().copy();
                x.shallow_clone().zero_grad();
                (y.detach(), dx)
            };
            let ((y1, d1), (y2, d2)) = (run(dropout), run(dropout_product));
            assert!(y1.eq_tensor(&y2).all().int64_value(&[]) == 1 && d1.eq_tensor(&d2).all().int64_value(&[]) == 1, "{kind:?}");
            let dropped = f64::try_from(y1.eq(0.0).to_kind(Kind::Float).mean(Kind::Float)).unwrap();
            assert!(dropped > 0.02 && dropped < 0.09, "{kind:?}: {dropped} dropped at p 0.05");
        }
    }
}
