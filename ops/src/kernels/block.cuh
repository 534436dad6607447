// Reductions over a thread block, for every kernel: each warp by xor shuffles, then the warps' values
// by warp 0; every thread gets the result. blockDim.x a multiple of 32, at most 1024.

struct SumOp {
    __device__ __forceinline__ float operator()(float a, float b) const { return a + b; }
};
struct MaxOp {
    __device__ __forceinline__ float operator()(float a, float b) const { return fmaxf(a, b); }
};

// `identity`: what a lane past the last warp contributes (0 for a sum, 0 for a max of magnitudes).
template <typename Op>
__device__ __forceinline__ float block_reduce(float v, Op op, float identity) {
    __shared__ float warps[32];
    for (int o = 16; o > 0; o >>= 1) v = op(v, __shfl_xor_sync(0xffffffffu, v, o));
    const int lane = threadIdx.x & 31, warp = threadIdx.x >> 5;
    if (lane == 0) warps[warp] = v;
    __syncthreads();
    const int n = blockDim.x >> 5;
    v = lane < n ? warps[lane] : identity;
    if (warp == 0) {
        for (int o = 16; o > 0; o >>= 1) v = op(v, __shfl_xor_sync(0xffffffffu, v, o));
        if (lane == 0) warps[0] = v;
    }
    __syncthreads();
    return warps[0];
}
