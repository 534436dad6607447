// bf16 as its 16 bits, for every kernel (NVRTC finds no cuda_bf16.h here): widening is exact, and
// narrowing rounds to nearest even as c10::BFloat16 does, NaN kept NaN.

__device__ __forceinline__ float bf16_to_f32(unsigned short h) { return __uint_as_float(((unsigned int)h) << 16); }

__device__ __forceinline__ unsigned short f32_to_bf16(float f) {
    unsigned int b = __float_as_uint(f);
    if ((b & 0x7fffffffu) > 0x7f800000u) return (unsigned short)0x7fc0;
    b += 0x7fffu + ((b >> 16) & 1u);
    return (unsigned short)(b >> 16);
}
