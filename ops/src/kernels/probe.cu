// The smallest kernel that proves the path every ogd kernel takes: NVRTC compiles it at run time,
// cudarc launches it on libtorch's stream, and it writes straight into a tch tensor's memory.
// Reference: out[i] = scale * i + offset (see `cuda::probe_fill_cpu`).
extern "C" __global__ void ogd_probe_fill(float* out, int n, float scale, float offset) {
    int i = blockIdx.x * blockDim.x + threadIdx.x;
    if (i < n) out[i] = scale * (float)i + offset;
}
