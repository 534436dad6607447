// RMSNorm of each row for inference (ogd_ops::norm::rms_norm_rows): y = w * (x * rsqrt(mean(x^2) + eps)),
// f32 inside, rounded once, as libtorch's fused rms_norm computes it. One block per row: at a decode
// step's one row per sample libtorch's kernel takes ~8.5 us on an H200 (57 of them a token); this reads
// the row twice (the second time from cache, 16-byte loads) and writes it once.

// bf16_to_f32, f32_to_bf16: bf16.cuh; block_reduce: block.cuh (both prepended to every kernel).

// Row blockIdx.x of x [rows, cols] into y. `vec`: cols a multiple of 8 and every row 16-byte aligned
// (the launcher checks), 8 values a load; else one at a time.
extern "C" __global__ void rms_norm_rows_bf16(const unsigned short* x, const unsigned short* w, unsigned short* y,
                                              int cols, float eps, int vec) {
    const long long row = blockIdx.x;
    const unsigned short* xr = x + row * cols;
    unsigned short* yr = y + row * cols;
    if (vec) {
        const int n8 = cols / 8;
        const uint4* x8 = reinterpret_cast<const uint4*>(xr);
        const uint4* w8 = reinterpret_cast<const uint4*>(w);
        uint4* y8 = reinterpret_cast<uint4*>(yr);
        float ss = 0.0f;
        for (int i = threadIdx.x; i < n8; i += blockDim.x) {
            const uint4 v = x8[i];
            const unsigned short* s = reinterpret_cast<const unsigned short*>(&v);
#pragma unroll
            for (int j = 0; j < 8; ++j) {
                const float f = bf16_to_f32(s[j]);
                ss += f * f;
            }
        }
        const float inv = rsqrtf(block_reduce(ss, SumOp(), 0.0f) / (float)cols + eps);
        for (int i = threadIdx.x; i < n8; i += blockDim.x) {
            const uint4 v = x8[i], wv = w8[i];
            const unsigned short* s = reinterpret_cast<const unsigned short*>(&v);
            const unsigned short* ws = reinterpret_cast<const unsigned short*>(&wv);
            uint4 out;
            unsigned short* o = reinterpret_cast<unsigned short*>(&out);
#pragma unroll
            for (int j = 0; j < 8; ++j) o[j] = f32_to_bf16(bf16_to_f32(ws[j]) * (bf16_to_f32(s[j]) * inv));
            y8[i] = out;
        }
        return;
    }
    float ss = 0.0f;
    for (int i = threadIdx.x; i < cols; i += blockDim.x) {
        const float f = bf16_to_f32(xr[i]);
        ss += f * f;
    }
    const float inv = rsqrtf(block_reduce(ss, SumOp(), 0.0f) / (float)cols + eps);
    for (int i = threadIdx.x; i < cols; i += blockDim.x) yr[i] = f32_to_bf16(bf16_to_f32(w[i]) * (bf16_to_f32(xr[i]) * inv));
}
