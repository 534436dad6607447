// Worst-axis loss, forward and backward in one launch (reference: worst_axis::worst_axis_cpu).
//
// One thread per (sample b, waypoint t), or per two consecutive waypoints (`_x2`), grid-stride. Each
// thread reads its pred and target points (8 or 16 bytes, coalesced, one vector access each when
// aligned), the sample's speed, and for `path` axes walks back over the target to
// the latest non-zero displacement (the exact-zero carry); it writes the subgradient of its point and
// adds its L0 to a per-thread sum. Blocks reduce in a fixed order into `partials`; the last block to
// finish (an atomic ticket) sums the partials in a fixed order, all its threads at once, and writes the
// mean, then resets the ticket, so the result is deterministic and the whole loss takes one launch.

// RFS_* constants, rfs_speed_scale and rfs_heading: the generated header and rfs_rules.cuh.
#define STEPS RFS_STEPS

struct Tau {            // tolerances at the 20 steps, before speed scaling
    double lat[STEPS];
    double lng[STEPS];
};

template <typename T> __device__ __forceinline__ T sign0(T x) { return (x > T(0)) - (x < T(0)); }

// PER consecutive points (x, y) of one array in one access when the arrays allow it (`vec`: every
// pointer aligned to 2 * PER elements, checked once per launch; PER = 2 only for f32: one 16-byte
// access), else one element at a time. A sample's 20 points never split between two accesses.
template <typename T, int PER> struct Vec;
template <> struct Vec<float, 1> { typedef float2 V; };
template <> struct Vec<double, 1> { typedef double2 V; };
template <> struct Vec<float, 2> { typedef float4 V; };
template <typename T, int PER> __device__ __forceinline__ void load_points(const T* a, long long i, bool vec, T* x, T* y) {
    typedef typename Vec<T, PER>::V V;
    if (vec) {
        const V v = reinterpret_cast<const V*>(a)[i / PER];
        const T* e = reinterpret_cast<const T*>(&v);
#pragma unroll
        for (int j = 0; j < PER; ++j) { x[j] = e[2 * j]; y[j] = e[2 * j + 1]; }
    } else {
#pragma unroll
        for (int j = 0; j < PER; ++j) { x[j] = a[2 * (i + j)]; y[j] = a[2 * (i + j) + 1]; }
    }
}
template <typename T, int PER> __device__ __forceinline__ void store_points(T* a, long long i, bool vec, const T* x, const T* y) {
    typedef typename Vec<T, PER>::V V;
    if (vec) {
        V v;
        T* e = reinterpret_cast<T*>(&v);
#pragma unroll
        for (int j = 0; j < PER; ++j) { e[2 * j] = x[j]; e[2 * j + 1] = y[j]; }
        reinterpret_cast<V*>(a)[i / PER] = v;
    } else {
#pragma unroll
        for (int j = 0; j < PER; ++j) { a[2 * (i + j)] = x[j]; a[2 * (i + j) + 1] = y[j]; }
    }
}

// PER points a thread per iteration (1, or 2 for f32: `worst_axis_f32_x2`, twice the bytes per access
// and half the loop's iterations; RFS_STEPS is even, so a pair is always one sample's).
template <typename T, int PER>
__device__ void worst_axis(const T* __restrict__ pred, const T* __restrict__ target, const T* __restrict__ v0,
                           T* __restrict__ grad, double* __restrict__ partials, unsigned int* __restrict__ ticket,
                           T* __restrict__ loss, long long batch, const Tau& tau, int path_axes, int speed_scaling) {
    static_assert(STEPS % PER == 0, "a thread's points are one sample's");
    // The tolerance table, indexed by t, lives in shared memory (a by-value kernel parameter indexed at
    // run time would be copied to local memory by every thread).
    __shared__ double tau_lat[STEPS], tau_lng[STEPS];
    if (threadIdx.x < STEPS) { tau_lat[threadIdx.x] = tau.lat[threadIdx.x]; tau_lng[threadIdx.x] = tau.lng[threadIdx.x]; }
    __syncthreads();
    const long long n = batch * STEPS;
    const double inv_norm = 1.0 / (double)n;
    const unsigned long long align = 2 * PER * sizeof(T) - 1;
    const bool vec = (((unsigned long long)pred | (unsigned long long)target | (unsigned long long)grad) & align) == 0;
    double acc = 0.0;
    for (long long u = blockIdx.x * (long long)blockDim.x + threadIdx.x; u < n / PER; u += (long long)gridDim.x * blockDim.x) {
        const long long i = u * PER;
        const long long b = i / STEPS;
        const int t0 = (int)(i - b * STEPS);
        T px[PER], py[PER], qx[PER], qy[PER], gx[PER], gy[PER];
        load_points<T, PER>(pred, i, vec, px, py);
        load_points<T, PER>(target, i, vec, qx, qy);
        const double s = speed_scaling ? rfs_speed_scale((double)v0[b]) : 1.0;
#pragma unroll
        for (int j = 0; j < PER; ++j) {
            const int t = t0 + j;
            const T ex = px[j] - qx[j], ey = py[j] - qy[j];
            T ux = T(1), uy = T(0);
            if (path_axes) rfs_heading<T>(target + 2 * b * STEPS, t, ux, uy);
            const T e_lng = ex * ux + ey * uy;
            const T e_lat = ey * ux - ex * uy;
            const T tl = (T)(tau_lat[t] * s), tg = (T)(tau_lng[t] * s);
            const T r_lat = fabs(e_lat) / tl, r_lng = fabs(e_lng) / tg;
            if (r_lat >= r_lng) {      // ties go to the lateral axis
                acc += (double)r_lat;
                const T g = sign0(e_lat) / (tl * (T)n);
                gx[j] = -g * uy; gy[j] = g * ux;
            } else {
                acc += (double)r_lng;
                const T g = sign0(e_lng) / (tg * (T)n);
                gx[j] = g * ux; gy[j] = g * uy;
            }
        }
        store_points<T, PER>(grad, i, vec, gx, gy);
    }
    // Block reduction in a fixed order: warps by shuffle, then warp sums in shared memory.
    __shared__ double warp_sums[32];
    for (int off = 16; off > 0; off >>= 1) acc += __shfl_down_sync(0xffffffffu, acc, off);
    const int lane = threadIdx.x & 31, warp = threadIdx.x >> 5;
    if (lane == 0) warp_sums[warp] = acc;
    __syncthreads();
    __shared__ bool last;
    if (threadIdx.x == 0) {
        double block = 0.0;
        for (int w = 0; w < (blockDim.x + 31) / 32; ++w) block += warp_sums[w];
        partials[blockIdx.x] = block;
        __threadfence();
        last = atomicAdd(ticket, 1u) == gridDim.x - 1;
    }
    __syncthreads();
    if (!last) return;
    // The last block sums the partials with all its threads (a serial sum of ~1,000 partials by one
    // thread was a tail of dependent L2 reads): thread k takes partials k, k + blockDim, ... in order,
    // then the same fixed-order warp and block reduction as above, so the result is deterministic.
    __threadfence();
    double part = 0.0;
    for (unsigned int k = threadIdx.x; k < gridDim.x; k += blockDim.x) part += ((volatile double*)partials)[k];
    for (int off = 16; off > 0; off >>= 1) part += __shfl_down_sync(0xffffffffu, part, off);
    __syncthreads();  // every warp has read warp_sums above before it is reused
    if (lane == 0) warp_sums[warp] = part;
    __syncthreads();
    if (threadIdx.x == 0) {
        double total = 0.0;
        for (int w = 0; w < (blockDim.x + 31) / 32; ++w) total += warp_sums[w];
        *loss = (T)(total * inv_norm);
        *ticket = 0u;  // ready for the next launch
    }
}

extern "C" __global__ void worst_axis_f32(const float* pred, const float* target, const float* v0, float* grad,
                                          double* partials, unsigned int* ticket, float* loss, long long batch,
                                          Tau tau, int path_axes, int speed_scaling) {
    worst_axis<float, 1>(pred, target, v0, grad, partials, ticket, loss, batch, tau, path_axes, speed_scaling);
}

extern "C" __global__ void worst_axis_f32_x2(const float* pred, const float* target, const float* v0, float* grad,
                                             double* partials, unsigned int* ticket, float* loss, long long batch,
                                             Tau tau, int path_axes, int speed_scaling) {
    worst_axis<float, 2>(pred, target, v0, grad, partials, ticket, loss, batch, tau, path_axes, speed_scaling);
}

extern "C" __global__ void worst_axis_f64(const double* pred, const double* target, const double* v0, double* grad,
                                          double* partials, unsigned int* ticket, double* loss, long long batch,
                                          Tau tau, int path_axes, int speed_scaling) {
    worst_axis<double, 1>(pred, target, v0, grad, partials, ticket, loss, batch, tau, path_axes, speed_scaling);
}
