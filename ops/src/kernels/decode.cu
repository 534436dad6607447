// The fused decode step's RoPE and KV-cache write in one launch (ogd_ops::decode::rope_kv): for each
// sample and each head of the step's stacked q / k / v projection y [B, heads + 2 kv, d], q's heads
// rotated into q [B, heads, d], k's rotated and v's copied into the caches [B, kv, slots, d] at the
// slot the step reads from device memory (so the launch replays in a CUDA graph). Where the composite
// takes a roll, two multiplies, an add and two index_copy launches a layer (~25 us at batch 1 on an
// H200), this is one. The rotation is the composite's x cos + roll(x, d/2) sin' with its roundings
// (each product and the sum rounded to the dtype, no fused multiply-add), so that the two agree bit for
// bit (doctor's rope-kv-kernel compares them).

// bf16_to_f32, f32_to_bf16: bf16.cuh (prepended to every kernel).

__device__ __forceinline__ float load(const float* p, long long i) { return p[i]; }
__device__ __forceinline__ float load(const unsigned short* p, long long i) { return bf16_to_f32(p[i]); }
__device__ __forceinline__ void store(float* p, long long i, float v) { p[i] = v; }
__device__ __forceinline__ void store(unsigned short* p, long long i, float v) { p[i] = f32_to_bf16(v); }
// v rounded to the storage type and back (what a tensor op's result holds).
__device__ __forceinline__ float round_to(const float*, float v) { return v; }
__device__ __forceinline__ float round_to(const unsigned short*, float v) { return bf16_to_f32(f32_to_bf16(v)); }

template <typename T>
__device__ void rope_kv(const T* y, const T* cos, const T* sin, const long long* slot, T* q, T* kc, T* vc, int heads,
                        int kv, int d, long long slots) {
    const int h = blockIdx.x, b = blockIdx.y;
    const int all = heads + 2 * kv, half = d / 2;
    const T* x = y + ((long long)b * all + h) * d;
    const long long s = slot[0];
    T* out;
    bool rotate = true;
    if (h < heads) {
        out = q + ((long long)b * heads + h) * d;
    } else if (h < heads + kv) {
        out = kc + (((long long)b * kv + (h - heads)) * slots + s) * d;
    } else {
        out = vc + (((long long)b * kv + (h - heads - kv)) * slots + s) * d;
        rotate = false;
    }
    for (int i = threadIdx.x; i < d; i += blockDim.x) {
        float v = load(x, i);
        if (rotate) {
            const long long t = (long long)b * d + i;
            const int j = i < half ? i + half : i - half;  // roll by d/2: out[i] reads x[(i - d/2) mod d]
            const float a = round_to(x, __fmul_rn(v, load(cos, t)));
            const float r = round_to(x, __fmul_rn(load(x, j), load(sin, t)));
            v = __fadd_rn(a, r);
        }
        store(out, i, v);
    }
}

extern "C" __global__ void decode_rope_kv_bf16(const unsigned short* y, const unsigned short* cos, const unsigned short* sin,
                                               const long long* slot, unsigned short* q, unsigned short* kc,
                                               unsigned short* vc, int heads, int kv, int d, long long slots) {
    rope_kv(y, cos, sin, slot, q, kc, vc, heads, kv, d, slots);
}

extern "C" __global__ void decode_rope_kv_f32(const float* y, const float* cos, const float* sin, const long long* slot,
                                              float* q, float* kc, float* vc, int heads, int kv, int d, long long slots) {
    rope_kv(y, cos, sin, slot, q, kc, vc, heads, kv, d, slots);
}
