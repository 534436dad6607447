// RoPE over a whole sequence in one launch (ogd_ops::rope::apply_seq): x [B, S, heads, d] (the
// projections' own layout, contiguous) rotated by cos and sin' [Bc, S, d] (Bc = 1: one table for every
// sample; Bc = B: each sample's positions), out[i] = x[i] cos[i] + x[(i + d/2) mod d] sin'[i], sin' the
// signed sin of Rope::sin_signed. The composite's roll, two multiplies and an add are four launches a
// tensor, the multiplies over broadcast tables (not vectorized); this is one. Each product and the sum
// rounded to bf16 as the composite rounds them, no fused multiply-add, so that the two agree bit for
// bit (doctor's rope-seq-kernel compares them).

// bf16_to_f32, f32_to_bf16: bf16.cuh (prepended to every kernel).

__device__ __forceinline__ float rope_round(float v) { return bf16_to_f32(f32_to_bf16(v)); }

__device__ __forceinline__ unsigned short rope_one(unsigned short x, unsigned short xj, unsigned short c, unsigned short s) {
    const float a = rope_round(__fmul_rn(bf16_to_f32(x), bf16_to_f32(c)));
    const float r = rope_round(__fmul_rn(bf16_to_f32(xj), bf16_to_f32(s)));
    return f32_to_bf16(__fadd_rn(a, r));
}

// rows = B * S rows of `heads` heads of d; seq = S; per_sample: the tables have B rows of S (else one).
// vec: 8 elements (16 bytes) a thread where d is a multiple of 16 and every pointer 16-byte aligned
// (the launcher checks), one element otherwise. Grid-stride over the work items.
extern "C" __global__ void rope_seq_bf16(const unsigned short* x, const unsigned short* cos, const unsigned short* sin,
                                         unsigned short* out, long long rows, int heads, int d, long long seq,
                                         int per_sample, int vec) {
    const int half = d / 2;
    const int width = vec ? 8 : 1;
    const int groups = d / width;
    const long long items = rows * heads * groups;
    const long long stride = (long long)gridDim.x * blockDim.x;
    for (long long w = (long long)blockIdx.x * blockDim.x + threadIdx.x; w < items; w += stride) {
        const int g = (int)(w % groups);
        const long long rh = w / groups;  // row * heads + head
        const long long row = rh / heads;
        const long long t = (per_sample ? row : row % seq) * d;  // the table's row for this token
        const long long base = rh * d;
        const int i = g * width;
        const int j = i < half ? i + half : i - half;
        if (vec) {
            const uint4 xv = *reinterpret_cast<const uint4*>(x + base + i);
            const uint4 jv = *reinterpret_cast<const uint4*>(x + base + j);
            const uint4 cv = *reinterpret_cast<const uint4*>(cos + t + i);
            const uint4 sv = *reinterpret_cast<const uint4*>(sin + t + i);
            const unsigned short* xs = reinterpret_cast<const unsigned short*>(&xv);
            const unsigned short* js = reinterpret_cast<const unsigned short*>(&jv);
            const unsigned short* cs = reinterpret_cast<const unsigned short*>(&cv);
            const unsigned short* ss = reinterpret_cast<const unsigned short*>(&sv);
            uint4 ov;
            unsigned short* os = reinterpret_cast<unsigned short*>(&ov);
#pragma unroll
            for (int k = 0; k < 8; ++k) os[k] = rope_one(xs[k], js[k], cs[k], ss[k]);
            *reinterpret_cast<uint4*>(out + base + i) = ov;
        } else {
            out[base + i] = rope_one(x[base + i], x[base + j], cos[t + i], sin[t + i]);
        }
    }
}
