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

// The fused decode step's attention over the KV cache, split over the cache's slots (flash-decoding;
// `--decode-attention split`, ogd_ops::decode::attend_split): libtorch's attention kernel tiles batch x
// kv head x 64 queries and so runs on a few SMs at batch 1, and the two-GEMM path takes four kernels a
// layer; this is two. decode_attention_split: block (split, bh) takes DECODE_CHUNK slots of one sample's
// kv head: the scores of its g query rows (q k / sqrt(d) + the additive mask, f32), their max and
// exp-sum, and the probabilities times v, written as partials [bh, split, g] (m, l) and [bh, split, g, d]
// (acc). decode_attention_combine: block bh rescales the splits' partials to their common max and
// writes o [bh, g, d] in bf16. Probabilities stay f32 (the GEMM path rounds them to bf16 for its second
// GEMM): the two agree within a bf16 rounding.
#define DECODE_CHUNK 64
#define DECODE_MAX_G 16
#define DECODE_NEG_INF __int_as_float(0xff800000)

// blockDim.x == d (a multiple of 32, at most 256); q [bh, g, d], k, v [bh, slots, d] bf16; mask [bh, g,
// slots] f32; g <= DECODE_MAX_G.
extern "C" __global__ void decode_attention_split(const unsigned short* q, const unsigned short* k, const unsigned short* v,
                                                  const float* mask, float* part_m, float* part_l, float* part_acc,
                                                  int g, int d, int slots, int splits, float scale) {
    __shared__ float qs[DECODE_MAX_G * 256];
    __shared__ float p[DECODE_MAX_G][DECODE_CHUNK];
    __shared__ float stat[2][DECODE_MAX_G];
    const int split = blockIdx.x, bh = blockIdx.y, t = threadIdx.x;
    const int s0 = split * DECODE_CHUNK;
    const int n = min(DECODE_CHUNK, slots - s0);
    for (int i = t; i < g * d; i += blockDim.x) qs[i] = bf16_to_f32(q[(long long)bh * g * d + i]) * scale;
    __syncthreads();
    // Scores: thread t takes slots s0 + t, s0 + t + blockDim.x, ..., each whole k row against every
    // query row.
    for (int c = t; c < n; c += blockDim.x) {
        const long long slot = s0 + c;
        const unsigned short* kr = k + ((long long)bh * slots + slot) * d;
        float acc[DECODE_MAX_G];
#pragma unroll
        for (int j = 0; j < DECODE_MAX_G; ++j) acc[j] = 0.0f;
        for (int i = 0; i < d; i += 8) {
            const uint4 kv8 = *reinterpret_cast<const uint4*>(kr + i);
            const unsigned short* ks = reinterpret_cast<const unsigned short*>(&kv8);
#pragma unroll
            for (int e = 0; e < 8; ++e) {
                const float kf = bf16_to_f32(ks[e]);
#pragma unroll
                for (int j = 0; j < DECODE_MAX_G; ++j)
                    if (j < g) acc[j] += qs[j * d + i + e] * kf;
            }
        }
#pragma unroll
        for (int j = 0; j < DECODE_MAX_G; ++j)
            if (j < g) p[j][c] = acc[j] + mask[((long long)bh * g + j) * slots + slot];
    }
    __syncthreads();
    // Each query row's max and exp-sum over the chunk, one warp a row.
    const int warp = t >> 5, lane = t & 31, warps = blockDim.x >> 5;
    for (int j = warp; j < g; j += warps) {
        float m = DECODE_NEG_INF;
        for (int s = lane; s < n; s += 32) m = fmaxf(m, p[j][s]);
        for (int o = 16; o > 0; o >>= 1) m = fmaxf(m, __shfl_xor_sync(0xffffffffu, m, o));
        float l = 0.0f;
        for (int s = lane; s < n; s += 32) {
            const float e = m == DECODE_NEG_INF ? 0.0f : expf(p[j][s] - m);
            p[j][s] = e;
            l += e;
        }
        for (int o = 16; o > 0; o >>= 1) l += __shfl_xor_sync(0xffffffffu, l, o);
        if (lane == 0) {
            stat[0][j] = m;
            stat[1][j] = l;
        }
    }
    __syncthreads();
    // The probabilities times v: thread t owns dimension t of every query row.
    float acc[DECODE_MAX_G];
#pragma unroll
    for (int j = 0; j < DECODE_MAX_G; ++j) acc[j] = 0.0f;
    const unsigned short* vr = v + ((long long)bh * slots + s0) * d + t;
    for (int s = 0; s < n; ++s) {
        const float vf = bf16_to_f32(vr[(long long)s * d]);
#pragma unroll
        for (int j = 0; j < DECODE_MAX_G; ++j)
            if (j < g) acc[j] += p[j][s] * vf;
    }
    const long long row = (long long)bh * splits + split;
#pragma unroll
    for (int j = 0; j < DECODE_MAX_G; ++j)
        if (j < g) part_acc[(row * g + j) * d + t] = acc[j];
    if (t < g) {
        part_m[row * g + t] = stat[0][t];
        part_l[row * g + t] = stat[1][t];
    }
}

// blockDim.x == d; block bh. o [bh, g, d] bf16.
extern "C" __global__ void decode_attention_combine(const float* part_m, const float* part_l, const float* part_acc,
                                                    unsigned short* o, int g, int d, int splits) {
    const int bh = blockIdx.x, t = threadIdx.x;
    for (int j = 0; j < g; ++j) {
        float m = DECODE_NEG_INF;
        for (int s = 0; s < splits; ++s) m = fmaxf(m, part_m[((long long)bh * splits + s) * g + j]);
        float l = 0.0f, acc = 0.0f;
        for (int s = 0; s < splits; ++s) {
            const long long r = ((long long)bh * splits + s) * g + j;
            const float ms = part_m[r];
            if (ms == DECODE_NEG_INF) continue;
            const float w = expf(ms - m);
            l += part_l[r] * w;
            acc += part_acc[r * d + t] * w;
        }
        o[((long long)bh * g + j) * d + t] = f32_to_bf16(acc / l);
    }
}
