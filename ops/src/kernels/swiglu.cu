// SwiGLU's forward with its own gradient (ogd_ops::swiglu): h = silu(g) * u, and the partials
// dh/dg = u s (1 + g (1 - s)) (s = sigmoid(g)) and dh/du = silu(g), all from one read of g and u. The
// partials go to one [2, n] buffer so that backward is a single broadcast multiply by dh's gradient
// (csrc/autograd.cpp `AttachGrad2`): two kernels in all where autograd's silu-then-mul takes five, and
// two saved tensors instead of three. Math in f32, each output rounded once (bf16: to nearest even,
// as c10::BFloat16 rounds). swiglu.rs's composite is the same formula in tensor ops (the CPU path
// and the reference the kernel is held to).

// bf16_to_f32, f32_to_bf16: bf16.cuh (prepended to every kernel).

__device__ __forceinline__ void swiglu_one(float g, float u, float* h, float* dg, float* du) {
    const float s = 1.0f / (1.0f + expf(-g));
    const float silu = g * s;
    *h = silu * u;
    *du = silu;
    *dg = u * (s * (1.0f + g * (1.0f - s)));
}

// n elements of g and u; partials[0, i] = dh/dg, partials[n + i] = dh/du (null: h alone, for a pass
// without gradients). Grid-stride.
extern "C" __global__ void swiglu_forward_f32(const float* g, const float* u, float* h, float* partials, long long n) {
    const long long stride = (long long)gridDim.x * blockDim.x;
    for (long long i = (long long)blockIdx.x * blockDim.x + threadIdx.x; i < n; i += stride) {
        float y, dg, du;
        swiglu_one(g[i], u[i], &y, &dg, &du);
        h[i] = y;
        if (partials) {
            partials[i] = dg;
            partials[n + i] = du;
        }
    }
}

// The same in bf16, 8 elements (16 bytes) per thread and step where `vec` (every pointer 16-byte
// aligned and n a multiple of 8, which the launcher checks), one at a time otherwise.
extern "C" __global__ void swiglu_forward_bf16(const unsigned short* g, const unsigned short* u, unsigned short* h,
                                               unsigned short* partials, long long n, int vec) {
    const long long stride = (long long)gridDim.x * blockDim.x;
    const long long first = (long long)blockIdx.x * blockDim.x + threadIdx.x;
    if (vec) {
        const uint4* g8 = reinterpret_cast<const uint4*>(g);
        const uint4* u8 = reinterpret_cast<const uint4*>(u);
        uint4* h8 = reinterpret_cast<uint4*>(h);
        uint4* dg8 = reinterpret_cast<uint4*>(partials);
        uint4* du8 = partials ? reinterpret_cast<uint4*>(partials + n) : nullptr;
        for (long long i = first; i < n / 8; i += stride) {
            const uint4 gv = g8[i], uv = u8[i];
            const unsigned short* gs = reinterpret_cast<const unsigned short*>(&gv);
            const unsigned short* us = reinterpret_cast<const unsigned short*>(&uv);
            uint4 hv, dgv, duv;
            unsigned short* hs = reinterpret_cast<unsigned short*>(&hv);
            unsigned short* dgs = reinterpret_cast<unsigned short*>(&dgv);
            unsigned short* dus = reinterpret_cast<unsigned short*>(&duv);
#pragma unroll
            for (int j = 0; j < 8; ++j) {
                float y, dg, du;
                swiglu_one(bf16_to_f32(gs[j]), bf16_to_f32(us[j]), &y, &dg, &du);
                hs[j] = f32_to_bf16(y);
                dgs[j] = f32_to_bf16(dg);
                dus[j] = f32_to_bf16(du);
            }
            h8[i] = hv;
            if (partials) {
                dg8[i] = dgv;
                du8[i] = duv;
            }
        }
        return;
    }
    for (long long i = first; i < n; i += stride) {
        float y, dg, du;
        swiglu_one(bf16_to_f32(g[i]), bf16_to_f32(u[i]), &y, &dg, &du);
        h[i] = f32_to_bf16(y);
        if (partials) {
            partials[i] = f32_to_bf16(dg);
            partials[n + i] = f32_to_bf16(du);
        }
    }
}
