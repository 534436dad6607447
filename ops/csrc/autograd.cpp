// The one piece of C++ in ogd: what tch cannot do from Rust (a custom autograd function; the CUDA
// allocator's memory counters; libtorch's deterministic-algorithms switch).
//
// `ogd_attach_grad(input, value, grad)` returns a tensor equal to `value` (a loss already computed by our
// kernel) whose backward gives `input` the gradient `grad * grad_output`, `grad` having been computed by
// the same kernel. So a fused forward+backward kernel plugs into tch autograd without a surrogate op
// that would read `input` again.
#include <ATen/ATen.h>
#include <c10/core/CachingDeviceAllocator.h>
#include <torch/csrc/autograd/custom_function.h>

#include <cstring>
#include <exception>

namespace {

struct AttachGrad : public torch::autograd::Function<AttachGrad> {
    static at::Tensor forward(torch::autograd::AutogradContext* ctx, const at::Tensor& input,
                              const at::Tensor& value, const at::Tensor& grad) {
        (void)input;
        ctx->save_for_backward({grad});
        // An input returned as is becomes a view (no copy kernel): forward stays one launch, ours.
        return value;
    }

    static torch::autograd::variable_list backward(torch::autograd::AutogradContext* ctx,
                                                   torch::autograd::variable_list grad_output) {
        auto grad = ctx->get_saved_variables()[0];
        return {grad.mul(grad_output[0]), at::Tensor(), at::Tensor()};
    }
};

}  // namespace

extern "C" at::Tensor* ogd_attach_grad(at::Tensor* input, at::Tensor* value, at::Tensor* grad, char** error) {
    try {
        *error = nullptr;
        return new at::Tensor(AttachGrad::apply(*input, *value, *grad));
    } catch (const std::exception& e) {
        *error = strdup(e.what());
        return nullptr;
    }
}

// The CUDA caching allocator's byte counters (what torch.cuda.memory_allocated / max_memory_allocated /
// memory_reserved / max_memory_reserved report), through the device-generic allocator interface, so no
// CUDA header is needed. out: [allocated, peak allocated, reserved, peak reserved]. reset: first return
// the cached free blocks to the driver (torch.cuda.empty_cache) and start a new peak. Returns 0, or -1
// with a malloc'ed message when CUDA's allocator is not there.
extern "C" int ogd_cuda_memory_stats(int device, int reset, int64_t* out, char** error) {
    try {
        *error = nullptr;
        auto* alloc = c10::getDeviceAllocator(c10::DeviceType::CUDA);
        auto idx = static_cast<c10::DeviceIndex>(device);
        if (reset) {
            alloc->emptyCache();
            alloc->resetPeakStats(idx);
        }
        auto stats = alloc->getDeviceStats(idx);
        const auto agg = static_cast<size_t>(c10::CachingAllocator::StatType::AGGREGATE);
        out[0] = stats.allocated_bytes[agg].current;
        out[1] = stats.allocated_bytes[agg].peak;
        out[2] = stats.reserved_bytes[agg].current;
        out[3] = stats.reserved_bytes[agg].peak;
        return 0;
    } catch (const std::exception& e) {
        *error = strdup(e.what());
        return -1;
    }
}

// torch.use_deterministic_algorithms(on, warn_only): the flash-attention backward without atomics,
// deterministic scatter/index kernels, and a warning (warn_only) or an error for an op that has none.
extern "C" int ogd_set_deterministic(int on, int warn_only, char** error) {
    try {
        *error = nullptr;
        at::globalContext().setDeterministicAlgorithms(on != 0, warn_only != 0);
        return 0;
    } catch (const std::exception& e) {
        *error = strdup(e.what());
        return -1;
    }
}

// The SDPA backends libtorch may choose from (torch.backends.cuda.enable_*_sdp): each flag 0 or 1.
extern "C" int ogd_set_sdpa(int flash, int efficient, int cudnn, int math, char** error) {
    try {
        *error = nullptr;
        auto& ctx = at::globalContext();
        ctx.setSDPUseFlash(flash != 0);
        ctx.setSDPUseMemEfficient(efficient != 0);
        ctx.setSDPUseCuDNN(cudnn != 0);
        ctx.setSDPUseMath(math != 0);
        return 0;
    } catch (const std::exception& e) {
        *error = strdup(e.what());
        return -1;
    }
}

// Which SDPA backends are enabled, as bits: 1 flash, 2 efficient, 4 cudnn, 8 math.
extern "C" int ogd_sdpa() {
    auto& ctx = at::globalContext();
    return (ctx.userEnabledFlashSDP() ? 1 : 0) | (ctx.userEnabledMemEfficientSDP() ? 2 : 0) | (ctx.userEnabledCuDNNSDP() ? 4 : 0) | (ctx.userEnabledMathSDP() ? 8 : 0);
}

extern "C" int ogd_deterministic() {
    return at::globalContext().deterministicAlgorithms() ? 1 : 0;
}
