// Row-wise FP8 (e4m3fn) quantization (ogd_ops::fp8): for each row of x [rows, cols] (bf16), optionally
// times a per-column scale c (f32), amax = max |x c|, scale = amax / 448 and q = e4m3(x c * (448 /
// amax)), clamped to +-448. What the FP8 frozen-weight GEMMs (`lora.fp8_base`) feed cuBLAS with
// row-wise scales: one read of the row (a second from cache) and a byte written per element, where
// the tensor-op composite (fp8.rs, csrc `quantize_rows`) takes five passes. The composite's f32 ops
// and libtorch's float -> float8_e4m3fn rounding (to nearest even) are emulated so that the two agree
// bit for bit (doctor's `fp8-linear`; not yet confirmed on a GPU since the scale's rounding was fixed).

// bf16_to_f32, f32_to_bf16: bf16.cuh; block_reduce: block.cuh (both prepended to every kernel).

// f32 -> e4m3fn bits, to nearest even, for |f| <= 448 (the caller clamps): c10's conversion.
__device__ __forceinline__ unsigned char f32_to_e4m3(float f) {
    unsigned int bits = __float_as_uint(f);
    const unsigned int sign = bits & 0x80000000u;
    bits ^= sign;
    unsigned char out;
    if (bits < (121u << 23)) {
        // Below e4m3's smallest normal (2^-6): adding 2^14 as a float rounds to its ulp, 2^-9, e4m3's
        // smallest subnormal; the low bits are then the subnormal's.
        const unsigned int denorm = 141u << 23;
        const unsigned int sum = __float_as_uint(__uint_as_float(bits) + __uint_as_float(denorm));
        out = (unsigned char)(sum - denorm);
    } else {
        const unsigned int odd = (bits >> 20) & 1u;
        bits += ((unsigned int)(7 - 127) << 23) + 0x7ffffu + odd;
        out = (unsigned char)(bits >> 20);
    }
    return out | (unsigned char)(sign >> 24);
}

// The smallest amax a row is scaled by (an all-zero row gets scale 1e-12 / 448 and q = 0).
#define OGD_FP8_MIN_AMAX 1e-12f

__device__ __forceinline__ unsigned char quantize_one(float v, float inv) {
    return f32_to_e4m3(fminf(fmaxf(v * inv, -448.0f), 448.0f));
}

// Row blockIdx.x. col_scale: null for none. `vec`: cols a multiple of 8 and every row of x 16-byte and
// of q 8-byte aligned (the launcher checks): 8 values a load.
extern "C" __global__ void quantize_rows_e4m3_bf16(const unsigned short* x, const float* col_scale, unsigned char* q,
                                                   float* row_scale, int cols, int vec) {
    const long long row = blockIdx.x;
    const unsigned short* xr = x + row * cols;
    unsigned char* qr = q + row * cols;
    float m = 0.0f;
    if (vec) {
        const uint4* x8 = reinterpret_cast<const uint4*>(xr);
        for (int i = threadIdx.x; i < cols / 8; i += blockDim.x) {
            const uint4 v = x8[i];
            const unsigned short* s = reinterpret_cast<const unsigned short*>(&v);
#pragma unroll
            for (int j = 0; j < 8; ++j) {
                const float c = col_scale ? col_scale[i * 8 + j] : 1.0f;
                m = fmaxf(m, fabsf(bf16_to_f32(s[j]) * c));
            }
        }
    } else {
        for (int i = threadIdx.x; i < cols; i += blockDim.x) {
            const float c = col_scale ? col_scale[i] : 1.0f;
            m = fmaxf(m, fabsf(bf16_to_f32(xr[i]) * c));
        }
    }
    const float amax = fmaxf(block_reduce(m, MaxOp(), 0.0f), OGD_FP8_MIN_AMAX);
    const float inv = 448.0f / amax;
    // amax * (1 / 448), as libtorch divides by a scalar (its reciprocal, then a multiply).
    if (threadIdx.x == 0) row_scale[row] = amax * (1.0f / 448.0f);
    if (vec) {
        const uint4* x8 = reinterpret_cast<const uint4*>(xr);
        uint2* q8 = reinterpret_cast<uint2*>(qr);
        for (int i = threadIdx.x; i < cols / 8; i += blockDim.x) {
            const uint4 v = x8[i];
            const unsigned short* s = reinterpret_cast<const unsigned short*>(&v);
            uint2 out;
            unsigned char* o = reinterpret_cast<unsigned char*>(&out);
#pragma unroll
            for (int j = 0; j < 8; ++j) {
                const float c = col_scale ? col_scale[i * 8 + j] : 1.0f;
                o[j] = quantize_one(bf16_to_f32(s[j]) * c, inv);
            }
            q8[i] = out;
        }
        return;
    }
    for (int i = threadIdx.x; i < cols; i += blockDim.x) {
        const float c = col_scale ? col_scale[i] : 1.0f;
        qr[i] = quantize_one(bf16_to_f32(xr[i]) * c, inv);
    }
}

// W^T of a byte matrix in [rows, cols] (FP8 weights: cuBLAS's FP8 GEMM takes K-major operands only,
// so the input gradient's GEMM needs the frozen weight transposed). 64 x 64 tiles through shared
// memory, block (16, 16): 4-byte loads and stores along rows, the tile padded to 65 bytes a row so
// that the transposed reads fall in different banks. rows and cols multiples of 4 (the launcher checks).
extern "C" __global__ void transpose_u8(const unsigned char* in, unsigned char* out, int rows, int cols) {
    __shared__ unsigned char tile[64][65];
    const int r0 = blockIdx.y * 64, c0 = blockIdx.x * 64;
    const int tx = threadIdx.x, ty = threadIdx.y;
    for (int j = ty; j < 64; j += 16) {
        const int r = r0 + j, c = c0 + 4 * tx;
        if (r < rows && c < cols) {
            const uchar4 v = *reinterpret_cast<const uchar4*>(in + (long long)r * cols + c);
            tile[j][4 * tx] = v.x;
            tile[j][4 * tx + 1] = v.y;
            tile[j][4 * tx + 2] = v.z;
            tile[j][4 * tx + 3] = v.w;
        }
    }
    __syncthreads();
    // Output row c0 + j holds input column c0 + j; its 4 bytes at 4 tx.. are input rows r0 + 4 tx...
    for (int j = ty; j < 64; j += 16) {
        const int orow = c0 + j, ocol = r0 + 4 * tx;
        if (orow < cols && ocol < rows) {
            const uchar4 v = make_uchar4(tile[4 * tx][j], tile[4 * tx + 1][j], tile[4 * tx + 2][j], tile[4 * tx + 3][j]);
            *reinterpret_cast<uchar4*>(out + (long long)orow * rows + ocol) = v;
        }
    }
}

// e4m3fn bits -> f32, exactly (sign, 4 exponent bits of bias 7, 3 mantissa bits; 0x7f NaN).
__device__ __forceinline__ float e4m3_to_f32(unsigned char b) {
    const unsigned int e = (b >> 3) & 0xfu, m = b & 0x7u;
    float v;
    if ((b & 0x7fu) == 0x7fu) {
        v = __uint_as_float(0x7fc00000u);
    } else if (e == 0) {
        v = (float)m * 0.001953125f;  // m * 2^-9
    } else {
        v = __uint_as_float(((e + 120u) << 23) | (m << 20));  // (1 + m / 8) 2^(e - 7)
    }
    return (b & 0x80u) ? -v : v;
}

// out = bf16(f32(q) * scale[row]) for q [rows, cols]: the bf16 weight an FP8 one stands for (the input
// gradient's bf16 GEMM, `lora.fp8_base = "forward"`), in one pass. `vec`: cols a multiple of 8 and the
// pointers aligned (the launcher checks): 8 values a step. Grid-stride.
extern "C" __global__ void dequantize_rows_e4m3_bf16(const unsigned char* q, const float* scale, unsigned short* out,
                                                     long long n, int cols, int vec) {
    const long long stride = (long long)gridDim.x * blockDim.x;
    const long long first = (long long)blockIdx.x * blockDim.x + threadIdx.x;
    if (vec) {
        const uint2* q8 = reinterpret_cast<const uint2*>(q);
        uint4* o8 = reinterpret_cast<uint4*>(out);
        for (long long i = first; i < n / 8; i += stride) {
            const uint2 v = q8[i];
            const unsigned char* b = reinterpret_cast<const unsigned char*>(&v);
            const float s = scale[(i * 8) / cols];
            uint4 o;
            unsigned short* os = reinterpret_cast<unsigned short*>(&o);
#pragma unroll
            for (int j = 0; j < 8; ++j) os[j] = f32_to_bf16(e4m3_to_f32(b[j]) * s);
            o8[i] = o;
        }
        return;
    }
    for (long long i = first; i < n; i += stride) out[i] = f32_to_bf16(e4m3_to_f32(q[i]) * scale[i / cols]);
}
