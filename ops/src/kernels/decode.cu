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
// layer; this is two. decode_attention_split: block (split, bh), 128 threads, takes DECODE_CHUNK slots
// of one sample's kv head. Every load a thread makes is issued before any arithmetic, so a block waits
// one memory latency, not one a slot: for the scores, two threads a slot, each half a k row (one shuffle
// sums the halves: no reduction across a warp per slot); for the values, each thread two dimensions of
// a quarter or half of the slots, summed through shared memory. Session 32 measured the two earlier
// forms on a GPU: one thread a slot with its loads one after another (10x slower than the GEMMs), and a
// warp a slot with a 5-shuffle sum per slot and head (shuffle-bound, still slower). Scores and
// probabilities stay f32 (the GEMM path rounds the probabilities to bf16 for its second GEMM): the two
// agree within a bf16 rounding. Partials: [bh, split, g] (m, l) and [bh, split, g, d] (acc).
// decode_attention_combine: block (j, bh) rescales the splits' partials of query row j to their common
// max and writes o [bh, g, d] in bf16.
#define DECODE_CHUNK 64
#define DECODE_MAX_G 8
#define DECODE_MAX_SPLITS 256
#define DECODE_NEG_INF __int_as_float(0xff800000)

// The two bf16 values of a 32-bit word (little-endian: the first is the low half).
__device__ __forceinline__ float bf16_lo(unsigned int w) { return __uint_as_float(w << 16); }
__device__ __forceinline__ float bf16_hi(unsigned int w) { return __uint_as_float(w & 0xffff0000u); }

// q [bh, g, D], k, v [bh, slots, D] bf16 (k, v 16-byte aligned); mask [bh, g, slots] f32;
// g <= DECODE_MAX_G; blockDim.x == 128.
template <int D>
__device__ void attention_split(const unsigned short* q, const unsigned short* k, const unsigned short* v, const float* mask,
                                float* part_m, float* part_l, float* part_acc, int g, int slots, int splits, float scale) {
    constexpr int C = DECODE_CHUNK, G = DECODE_MAX_G;
    constexpr int HALF = D / 2, K16 = HALF / 8;          // scores: a thread's half row, in 16-byte loads
    constexpr int PAIRS = D / 2, GROUPS = 128 / PAIRS;   // values: dimension pairs x slot groups
    constexpr int PER = C / GROUPS;                      // slots a group
    __shared__ float qs[G][D];
    __shared__ float p[G][C];
    __shared__ float stat_m[G], stat_l[G];
    __shared__ float2 red[GROUPS][G][PAIRS];
    const int t = threadIdx.x, split = blockIdx.x, bh = blockIdx.y;
    const int s0 = split * C, n = min(C, slots - s0);
    const int a_slot = t >> 1, a_half = t & 1;          // scores: slot s0 + a_slot, its half a_half
    const int pair = t % PAIRS, group = t / PAIRS;       // values: dimensions 2 pair, 2 pair + 1
    // The mask first: a chunk every query row of which is masked (a running batch's row before its
    // first key, the columns past the write column) is written as an empty partial (max -inf, sum 0,
    // acc 0: what its arithmetic would give) without reading its keys and values.
    float mk[G];
#pragma unroll
    for (int j = 0; j < G; ++j) mk[j] = j < g && a_slot < n ? mask[((long long)bh * g + j) * slots + s0 + a_slot] : DECODE_NEG_INF;
    bool live = false;
#pragma unroll
    for (int j = 0; j < G; ++j) live |= mk[j] != DECODE_NEG_INF;
    if (!__syncthreads_or(live)) {
        const long long row = (long long)bh * splits + split;
        for (int idx = t; idx < g * D; idx += blockDim.x) part_acc[row * g * D + idx] = 0.0f;
        if (t < g) {
            part_m[row * g + t] = DECODE_NEG_INF;
            part_l[row * g + t] = 0.0f;
        }
        return;
    }
    uint4 kr[K16];
    if (a_slot < n) {
        const uint4* src = reinterpret_cast<const uint4*>(k + ((long long)bh * slots + s0 + a_slot) * D + a_half * HALF);
#pragma unroll
        for (int i = 0; i < K16; ++i) kr[i] = src[i];
    }
    unsigned int vr[PER];
#pragma unroll
    for (int i = 0; i < PER; ++i) {
        const int sl = group * PER + i;
        vr[i] = sl < n ? *reinterpret_cast<const unsigned int*>(v + ((long long)bh * slots + s0 + sl) * D + 2 * pair) : 0u;
    }
    // q's rows into shared memory, the loads issued together as well (a loop would wait on each).
    constexpr int QR = G * D / 128;
    unsigned short qv[QR];
#pragma unroll
    for (int r = 0; r < QR; ++r) qv[r] = t + r * 128 < g * D ? q[(long long)bh * g * D + t + r * 128] : 0;
#pragma unroll
    for (int r = 0; r < QR; ++r)
        if (t + r * 128 < g * D) qs[(t + r * 128) / D][(t + r * 128) % D] = bf16_to_f32(qv[r]) * scale;
    __syncthreads();
    // Scores: each thread's half of the dot products, the pair's halves summed by one shuffle.
    float dot[G];
#pragma unroll
    for (int j = 0; j < G; ++j) dot[j] = 0.0f;
#pragma unroll
    for (int i = 0; i < K16; ++i) {
        const unsigned int w[4] = {kr[i].x, kr[i].y, kr[i].z, kr[i].w};
#pragma unroll
        for (int h = 0; h < 4; ++h) {
            const int e = a_half * HALF + i * 8 + h * 2;
            const float k0 = bf16_lo(w[h]), k1 = bf16_hi(w[h]);
#pragma unroll
            for (int j = 0; j < G; ++j) {
                if (j < g) {
                    const float2 qq = *reinterpret_cast<const float2*>(&qs[j][e]);
                    dot[j] += qq.x * k0 + qq.y * k1;
                }
            }
        }
    }
#pragma unroll
    for (int j = 0; j < G; ++j) {
        dot[j] += __shfl_xor_sync(0xffffffffu, dot[j], 1);
        if (a_half == 0 && j < g) p[j][a_slot] = a_slot < n ? dot[j] + mk[j] : DECODE_NEG_INF;
    }
    __syncthreads();
    // Each query row's max and exp-sum over the chunk, a warp a row (C == 64: two values a lane).
    const int warp = t >> 5, lane = t & 31;
    for (int j = warp; j < g; j += 4) {
        const float a0 = p[j][lane], a1 = p[j][lane + 32];
        float m = fmaxf(a0, a1);
        for (int o = 16; o > 0; o >>= 1) m = fmaxf(m, __shfl_xor_sync(0xffffffffu, m, o));
        const float e0 = m == DECODE_NEG_INF ? 0.0f : expf(a0 - m), e1 = m == DECODE_NEG_INF ? 0.0f : expf(a1 - m);
        p[j][lane] = e0;
        p[j][lane + 32] = e1;
        float l = e0 + e1;
        for (int o = 16; o > 0; o >>= 1) l += __shfl_xor_sync(0xffffffffu, l, o);
        if (lane == 0) {
            stat_m[j] = m;
            stat_l[j] = l;
        }
    }
    __syncthreads();
    // The probabilities times v: each thread its two dimensions over its group's slots.
    float acc[G][2];
#pragma unroll
    for (int j = 0; j < G; ++j) acc[j][0] = acc[j][1] = 0.0f;
#pragma unroll
    for (int i = 0; i < PER; ++i) {
        const int sl = group * PER + i;
        const float v0 = bf16_lo(vr[i]), v1 = bf16_hi(vr[i]);
#pragma unroll
        for (int j = 0; j < G; ++j) {
            if (j < g) {
                const float pj = p[j][sl];
                acc[j][0] += pj * v0;
                acc[j][1] += pj * v1;
            }
        }
    }
#pragma unroll
    for (int j = 0; j < G; ++j)
        if (j < g) red[group][j][pair] = make_float2(acc[j][0], acc[j][1]);
    __syncthreads();
    const long long row = (long long)bh * splits + split;
    for (int idx = t; idx < g * PAIRS; idx += blockDim.x) {
        const int j = idx / PAIRS, c = idx % PAIRS;
        float2 a = make_float2(0.0f, 0.0f);
#pragma unroll
        for (int gr = 0; gr < GROUPS; ++gr) {
            a.x += red[gr][j][c].x;
            a.y += red[gr][j][c].y;
        }
        *reinterpret_cast<float2*>(&part_acc[(row * g + j) * D + 2 * c]) = a;
    }
    if (t < g) {
        part_m[row * g + t] = stat_m[t];
        part_l[row * g + t] = stat_l[t];
    }
}

extern "C" __global__ void decode_attention_split_d64(const unsigned short* q, const unsigned short* k, const unsigned short* v,
                                                      const float* mask, float* part_m, float* part_l, float* part_acc,
                                                      int g, int slots, int splits, float scale) {
    attention_split<64>(q, k, v, mask, part_m, part_l, part_acc, g, slots, splits, scale);
}

extern "C" __global__ void decode_attention_split_d128(const unsigned short* q, const unsigned short* k, const unsigned short* v,
                                                       const float* mask, float* part_m, float* part_l, float* part_acc,
                                                       int g, int slots, int splits, float scale) {
    attention_split<128>(q, k, v, mask, part_m, part_l, part_acc, g, slots, splits, scale);
}

// Block (j, bh), a multiple of 32 threads (d of them: one dimension each); splits <= DECODE_MAX_SPLITS.
// o [bh, g, d] bf16. The first DECODE_COMBINE_HELD splits' partials are loaded before the reductions
// (their loads in flight together), the rest after them.
#define DECODE_COMBINE_HELD 32
extern "C" __global__ void decode_attention_combine(const float* part_m, const float* part_l, const float* part_acc,
                                                    unsigned short* o, int g, int d, int splits) {
    __shared__ float weight[DECODE_MAX_SPLITS];
    const int j = blockIdx.x, bh = blockIdx.y, t = threadIdx.x;
    const long long first = (long long)bh * splits * g + j;  // split s of row j: first + s * g
    float held[DECODE_COMBINE_HELD];
#pragma unroll
    for (int s = 0; s < DECODE_COMBINE_HELD; ++s) held[s] = s < splits && t < d ? part_acc[(first + (long long)s * g) * d + t] : 0.0f;
    // Thread s holds split s's (m, l) for the reductions; more splits than threads loop.
    float m = DECODE_NEG_INF;
    for (int s = t; s < splits; s += blockDim.x) m = fmaxf(m, part_m[first + (long long)s * g]);
    m = block_reduce(m, MaxOp(), DECODE_NEG_INF);
    float l = 0.0f;
    for (int s = t; s < splits; s += blockDim.x) {
        const float ms = part_m[first + (long long)s * g];
        const float f = ms == DECODE_NEG_INF ? 0.0f : expf(ms - m);
        weight[s] = f;
        l += part_l[first + (long long)s * g] * f;
    }
    __syncthreads();  // block_reduce's shared slots, read by the max above, are written again below
    l = block_reduce(l, SumOp(), 0.0f);  // ends with a barrier: every weight is written
    if (t >= d) return;
    float a = 0.0f;
#pragma unroll
    for (int s = 0; s < DECODE_COMBINE_HELD; ++s)
        if (s < splits) a += held[s] * weight[s];
    for (int s = DECODE_COMBINE_HELD; s < splits; ++s) a += part_acc[(first + (long long)s * g) * d + t] * weight[s];
    o[((long long)bh * g + j) * d + t] = f32_to_bf16(a / l);
}

// The GEMM attention's softmax over a step's scores and its rounding to bf16 in one pass
// (ogd_ops::decode::softmax_rows_bf16): libtorch's takes two launches a layer (the softmax in f32,
// then a copy to bf16), and its softmax runs a warp a row, ~400 GB/s over a running batch's 896 rows
// of 2,048 scores (ncu, H100). Block a row, each thread holding DECODE_SOFTMAX_HELD of its values in
// registers (a longer row reads the rest again); y = exp(x - max) / sum(exp(x - max)) as libtorch's
// (expf, f32), summed in another order, so within a bf16 rounding of it (doctor decode-softmax-kernel).
#define DECODE_SOFTMAX_HELD 8
extern "C" __global__ void decode_softmax_bf16(const float* x, unsigned short* y, int cols) {
    const long long row = blockIdx.x;
    const float* xr = x + row * cols;
    unsigned short* yr = y + row * cols;
    const int t = threadIdx.x, n = blockDim.x;
    float held[DECODE_SOFTMAX_HELD];
    float m = DECODE_NEG_INF;
#pragma unroll
    for (int i = 0; i < DECODE_SOFTMAX_HELD; ++i) {
        const int c = t + i * n;
        held[i] = c < cols ? xr[c] : DECODE_NEG_INF;
        m = fmaxf(m, held[i]);
    }
    for (int c = t + DECODE_SOFTMAX_HELD * n; c < cols; c += n) m = fmaxf(m, xr[c]);
    m = block_reduce(m, MaxOp(), DECODE_NEG_INF);
    float l = 0.0f;
#pragma unroll
    for (int i = 0; i < DECODE_SOFTMAX_HELD; ++i)
        if (t + i * n < cols) l += expf(held[i] - m);
    for (int c = t + DECODE_SOFTMAX_HELD * n; c < cols; c += n) l += expf(xr[c] - m);
    __syncthreads();  // block_reduce's shared slots, read by the max above, are written again below
    l = block_reduce(l, SumOp(), 0.0f);
#pragma unroll
    for (int i = 0; i < DECODE_SOFTMAX_HELD; ++i) {
        const int c = t + i * n;
        if (c < cols) yr[c] = f32_to_bf16(expf(held[i] - m) / l);
    }
    for (int c = t + DECODE_SOFTMAX_HELD * n; c < cols; c += n) yr[c] = f32_to_bf16(expf(xr[c] - m) / l);
}
