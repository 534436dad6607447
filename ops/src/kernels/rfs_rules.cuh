// The RFS rules on the device, compiled before every kernel (ops/src/cuda.rs), after the constants
// that ogd_ops::metric::cuda_header generates from ops/src/metric.rs. References: rfs::speed_scale and
// rfs::local_heading; the kernels have no other copy of the metric's rules.

// clip(SCALE_MIN + (SCALE_MAX - SCALE_MIN) (v0 - SPEED_LO) / (SPEED_HI - SPEED_LO), SCALE_MIN, SCALE_MAX)
__device__ __forceinline__ double rfs_speed_scale(double v0) {
    double s = RFS_SCALE_MIN + (RFS_SCALE_MAX - RFS_SCALE_MIN) * (v0 - RFS_SPEED_LO) / (RFS_SPEED_HI - RFS_SPEED_LO);
    return fmin(fmax(s, RFS_SCALE_MIN), RFS_SCALE_MAX);
}

// Unit heading of trajectory q [RFS_STEPS, 2] at step t: the latest non-zero displacement up to t
// (the exact-zero carry; the first displacement is from the origin), (1, 0) when there is none.
template <typename T>
__device__ void rfs_heading(const T* q, int t, T& ux, T& uy) {
    for (int k = t; k >= 0; --k) {
        T px = k ? q[2 * (k - 1)] : T(0), py = k ? q[2 * (k - 1) + 1] : T(0);
        T dx = q[2 * k] - px, dy = q[2 * k + 1] - py;
        T n2 = dx * dx + dy * dy;
        if (n2 != T(0)) { T n = sqrt(n2); ux = dx / n; uy = dy / n; return; }
    }
    ux = T(1); uy = T(0);
}
