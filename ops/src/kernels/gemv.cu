// The fused decode step's linears at a few rows (ogd_ops::gemv, `--decode-gemv`): y [m, n] = x [m, k]
// W [n, k]^T (+ bias [n]) (+ residual [m, n]), bf16 in and out, f32 sums, one rounding. At batch 1 a
// decode step is these matrix-vector products, bound by reading W once (cuBLAS's reached ~84% of the
// copy bandwidth in session 30's profile). Block b takes GEMV_ROWS rows of W; its 128 threads split k
// in 16-byte chunks, the loads of several chunks in flight per thread, and each chunk of x (a few KB,
// cached) serves all the block's rows. The block's partial sums meet by shuffles and shared memory.
// m <= GEMV_MAX_M; k a multiple of 8; x, W 16-byte aligned.
#define GEMV_MAX_M 4
#define GEMV_ROWS 4
#define GEMV_THREADS 128

// Eight bf16 products of two 16-byte chunks, summed in f32.
__device__ __forceinline__ float dot8(const uint4& a, const uint4& b) {
    const unsigned int aw[4] = {a.x, a.y, a.z, a.w}, bw[4] = {b.x, b.y, b.z, b.w};
    float s = 0.0f;
#pragma unroll
    for (int i = 0; i < 4; ++i) {
        s = fmaf(__uint_as_float(aw[i] << 16), __uint_as_float(bw[i] << 16), s);
        s = fmaf(__uint_as_float(aw[i] & 0xffff0000u), __uint_as_float(bw[i] & 0xffff0000u), s);
    }
    return s;
}

extern "C" __global__ void gemv_bf16(const unsigned short* __restrict__ x, const unsigned short* __restrict__ w,
                                     const unsigned short* __restrict__ bias, const unsigned short* __restrict__ residual,
                                     unsigned short* __restrict__ y, int m, int n, int k) {
    const int row0 = blockIdx.x * GEMV_ROWS, t = threadIdx.x;
    const int chunks = k / 8;
    const uint4* w4 = reinterpret_cast<const uint4*>(w);
    const uint4* x4 = reinterpret_cast<const uint4*>(x);
    float acc[GEMV_MAX_M][GEMV_ROWS];
#pragma unroll
    for (int i = 0; i < GEMV_MAX_M; ++i)
#pragma unroll
        for (int r = 0; r < GEMV_ROWS; ++r) acc[i][r] = 0.0f;
#pragma unroll 4
    for (int c = t; c < chunks; c += GEMV_THREADS) {
        uint4 wr[GEMV_ROWS];
#pragma unroll
        for (int r = 0; r < GEMV_ROWS; ++r) wr[r] = row0 + r < n ? __ldg(&w4[(long long)(row0 + r) * chunks + c]) : make_uint4(0u, 0u, 0u, 0u);
#pragma unroll
        for (int i = 0; i < GEMV_MAX_M; ++i) {
            if (i < m) {
                const uint4 xv = __ldg(&x4[(long long)i * chunks + c]);
#pragma unroll
                for (int r = 0; r < GEMV_ROWS; ++r) acc[i][r] += dot8(wr[r], xv);
            }
        }
    }
    __shared__ float red[GEMV_MAX_M * GEMV_ROWS][GEMV_THREADS / 32];
    const int warp = t >> 5, lane = t & 31;
#pragma unroll
    for (int i = 0; i < GEMV_MAX_M; ++i) {
        if (i < m) {
#pragma unroll
            for (int r = 0; r < GEMV_ROWS; ++r) {
                float v = acc[i][r];
                for (int o = 16; o > 0; o >>= 1) v += __shfl_xor_sync(0xffffffffu, v, o);
                if (lane == 0) red[i * GEMV_ROWS + r][warp] = v;
            }
        }
    }
    __syncthreads();
    if (t < m * GEMV_ROWS) {
        const int i = t / GEMV_ROWS, row = row0 + t % GEMV_ROWS;
        if (row < n) {
            float s = 0.0f;
#pragma unroll
            for (int q = 0; q < GEMV_THREADS / 32; ++q) s += red[t][q];
            if (bias) s += bf16_to_f32(bias[row]);
            if (residual) s += bf16_to_f32(residual[(long long)i * n + row]);
            y[(long long)i * n + row] = f32_to_bf16(s);
        }
    }
}
