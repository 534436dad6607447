// A kernel's own gradient (computed in its forward) times the upstream gradient's scalar, in place,
// unless that scalar is exactly 1, loss.backward()'s seed (reference: kernels::scale_unless_one's
// tensor ops). The scalar is read on the device, so the common case costs one launch whose blocks read
// 4 bytes and return, where grad * upstream was a pass over the gradient (a read and a write of it).
// Each product is the one torch's mul forms: f32 and f64 in their own precision, bf16 in f32 rounded
// once; so the result equals grad.mul(upstream) bit for bit whatever the scalar.

extern "C" __global__ void scale_unless_one_f32(float* g, const float* s, long long n) {
    const float k = *s;
    if (k == 1.0f) return;
    for (long long i = blockIdx.x * (long long)blockDim.x + threadIdx.x; i < n; i += (long long)gridDim.x * blockDim.x) g[i] *= k;
}

extern "C" __global__ void scale_unless_one_f64(double* g, const double* s, long long n) {
    const double k = *s;
    if (k == 1.0) return;
    for (long long i = blockIdx.x * (long long)blockDim.x + threadIdx.x; i < n; i += (long long)gridDim.x * blockDim.x) g[i] *= k;
}

extern "C" __global__ void scale_unless_one_bf16(unsigned short* g, const float* s, long long n) {
    const float k = *s;
    if (k == 1.0f) return;
    for (long long i = blockIdx.x * (long long)blockDim.x + threadIdx.x; i < n; i += (long long)gridDim.x * blockDim.x) g[i] = f32_to_bf16(bf16_to_f32(g[i]) * k);
}
