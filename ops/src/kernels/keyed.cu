// Keyed random numbers (ogd_ops::rng) fused into one pass: the keep mask of inverted dropout.
// The bits are rng.rs's: lowbias32 twice over the element's index mixed with the key, then
// u = f32((bits + 0.5) / 2^32) clamped to [lo, hi], keep = u >= p. rng::keep_at is the same in Rust
// (the CPU path), rng::keep_mask_composite the same in tensor ops (the reference both are held to).

__device__ __forceinline__ unsigned int lowbias32(unsigned int x) {
    x ^= x >> 16;
    x *= 0x7feb352du;
    x ^= x >> 15;
    x *= 0x846ca68bu;
    x ^= x >> 16;
    return x;
}

// keep[i] = 1 if element start + i is kept, for i in [0, n). Grid-stride: any grid covers any n.
extern "C" __global__ void keyed_keep_mask(unsigned char* keep, long long start, long long n, unsigned int k0,
                                           unsigned int k1, float p, float lo, float hi) {
    long long stride = (long long)gridDim.x * blockDim.x;
    for (long long i = (long long)blockIdx.x * blockDim.x + threadIdx.x; i < n; i += stride) {
        unsigned long long idx = (unsigned long long)(start + i);
        unsigned int b = lowbias32(lowbias32((unsigned int)idx ^ k0) ^ ((unsigned int)(idx >> 32) ^ k1));
        float u = __double2float_rn(((double)b + 0.5) * (1.0 / 4294967296.0));
        u = fminf(fmaxf(u, lo), hi);
        keep[i] = u >= p;
    }
}
