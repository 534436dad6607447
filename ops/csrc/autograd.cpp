// The one piece of C++ in ogd: what tch cannot do from Rust (custom autograd functions; the CUDA
// allocator's memory counters; libtorch's deterministic-algorithms switch).
//
// `ogd_attach_grad(input, value, grad)` (and `ogd_attach_grad2` for two inputs) returns a tensor equal to `value` (a loss already computed by our
// kernel) whose backward gives `input` the gradient `grad * grad_output`, `grad` having been computed by
// the same kernel. So a fused forward+backward kernel plugs into tch autograd without a surrogate op
// that would read `input` again.
#include <ATen/ATen.h>
#include <c10/core/CachingDeviceAllocator.h>
#include <torch/csrc/autograd/custom_function.h>

#include <cstdlib>
#include <cstring>
#include <exception>
#include <stdexcept>
#include <string>

namespace {

// Our in-place scale kernel (kernels/scale.cu, set by Rust: ogd_ops::kernels::scale_unless_one):
// grad *= s unless s is exactly 1, s read on the device; null (no CUDA driver) or a malloc'ed message.
using ScaleKernelFn = char* (*)(at::Tensor* grad, at::Tensor* scale);
ScaleKernelFn g_scale_kernel = nullptr;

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
        const auto& up = grad_output[0];
        const auto kind = grad.scalar_type();
        // On CUDA the saved gradient (the kernel's, which nothing else holds) is scaled in place and
        // handed on: no pass over it when the scalar is 1 (loss.backward()'s seed), one otherwise,
        // never a second buffer. So it can be handed once: a second backward (retain_graph) is refused.
        if (g_scale_kernel && grad.is_cuda() && grad.is_contiguous() && up.numel() == 1 && up.device() == grad.device() &&
            (kind == at::kFloat || kind == at::kDouble || kind == at::kBFloat16)) {
            if (ctx->saved_data.count("handed") > 0) {
                throw std::runtime_error("a kernel's gradient was handed to the first backward in place: a second backward through it (retain_graph) is not supported");
            }
            ctx->saved_data["handed"] = true;
            auto s = up.reshape({});
            at::Tensor g = grad;
            char* err = g_scale_kernel(&g, &s);
            if (err) {
                std::string msg(err);
                free(err);
                throw std::runtime_error("scale kernel: " + msg);
            }
            return {grad, at::Tensor(), at::Tensor()};
        }
        return {grad.mul(up), at::Tensor(), at::Tensor()};
    }
};

// Two inputs' version of AttachGrad for an elementwise op of two tensors of one shape: `partials`
// [2, *value.shape] holds d value / d a and d value / d b, computed by the kernel with `value`; the
// backward is one broadcast multiply of both by the output's gradient (two views of its result).
struct AttachGrad2 : public torch::autograd::Function<AttachGrad2> {
    static at::Tensor forward(torch::autograd::AutogradContext* ctx, const at::Tensor& a, const at::Tensor& b,
                              const at::Tensor& value, const at::Tensor& partials) {
        (void)a;
        (void)b;
        ctx->save_for_backward({partials});
        return value;
    }

    static torch::autograd::variable_list backward(torch::autograd::AutogradContext* ctx,
                                                   torch::autograd::variable_list grad_output) {
        auto partials = ctx->get_saved_variables()[0];
        auto both = partials.mul(grad_output[0].unsqueeze(0));
        return {both.select(0, 0), both.select(0, 1), at::Tensor(), at::Tensor()};
    }
};

// RoPE over a sequence as one autograd node (ogd_ops::rope::apply_seq_grad): x [B, S, heads, d], the
// tables [S, d] or [B, 1, S, d] (cos and the signed sin sin' = [-sin_a, sin_b]); y = x cos + roll(x, d/2)
// sin'. Its backward is the rotation's transpose, dx = g cos + roll(g, d/2) (-sin'): sin' rolled by d/2
// is -sin' (its halves are equal), so each product is the one autograd's backward of the composite
// forms and the two partial gradients sum alike, bit for bit. Both ways our kernel on CUDA (set by
// Rust: kernels/rope.cu, one launch instead of autograd's strided multiplies over broadcast tables),
// else, or where the kernel declines, these tensor ops. The kernel: (x, cos, sin) -> out, a new heap
// tensor, or out null where it does not apply; null, or a malloc'ed message.
using RopeKernelFn = char* (*)(at::Tensor* x, at::Tensor* cos, at::Tensor* sin, at::Tensor** out);
RopeKernelFn g_rope_kernel = nullptr;

at::Tensor rope_seq(const at::Tensor& x_, const at::Tensor& cos, const at::Tensor& sin, bool composite) {
    if (!composite && g_rope_kernel && x_.is_cuda()) {
        at::Tensor x = x_.contiguous(), c = cos, s = sin;
        at::Tensor* out = nullptr;
        char* err = g_rope_kernel(&x, &c, &s, &out);
        if (err) {
            std::string msg(err);
            free(err);
            throw std::runtime_error("rope kernel: " + msg);
        }
        if (out) {
            at::Tensor y = *out;
            delete out;
            return y;
        }
    }
    // The tables over x's heads: [S, d] -> [S, 1, d]; [B, 1, S, d] -> [B, S, 1, d].
    auto heads = [](const at::Tensor& t) { return t.dim() == 2 ? t.unsqueeze(1) : t.transpose(1, 2); };
    const auto d = x_.size(3);
    return x_.mul(heads(cos)).add(x_.roll({d / 2}, {-1}).mul(heads(sin)));
}

struct RopeSeq : public torch::autograd::Function<RopeSeq> {
    static at::Tensor forward(torch::autograd::AutogradContext* ctx, const at::Tensor& x, const at::Tensor& cos,
                              const at::Tensor& sin, bool composite) {
        ctx->save_for_backward({cos, sin});
        ctx->saved_data["composite"] = composite;
        return rope_seq(x, cos, sin, composite);
    }

    static torch::autograd::variable_list backward(torch::autograd::AutogradContext* ctx,
                                                   torch::autograd::variable_list grad_output) {
        auto saved = ctx->get_saved_variables();
        // -sin' is a table of [S, d] (or [B, S, d]): one small launch, where the backward runs.
        auto dx = rope_seq(grad_output[0], saved[0], saved[1].neg(), ctx->saved_data["composite"].toBool());
        return {dx, at::Tensor(), at::Tensor(), at::Tensor()};
    }
};

// FP8 frozen weights (`lora.fp8_base`). Three operations, each our CUDA kernel (kernels/fp8.cu, set
// by Rust: ogd_ops::fp8) on CUDA and these tensor ops elsewhere, the two equal bit for bit:
// - quantize_rows: per row of x [rows, cols] (times col [cols] when given, f32), amax = max |v|,
//   q = e4m3(clamp(v * (448 / amax), +-448)), scale = amax / 448 [rows];
// - transpose_fp8: W^T, contiguous (cuBLAS's FP8 GEMM takes K-major operands only);
// - dequantize_rows: q * scale per row, in bf16 (the kernel) or f32 (the composite).
// A kernel: (a, b or null) -> (out1, out2 or null) as new heap tensors; null, or a malloc'ed message.
using Fp8KernelFn = char* (*)(at::Tensor* a, at::Tensor* b, at::Tensor** out1, at::Tensor** out2);
enum Fp8Op { kQuantizeRows = 0, kTranspose = 1, kDequantizeRows = 2, kFp8Ops = 3 };
Fp8KernelFn g_fp8_kernels[kFp8Ops] = {nullptr, nullptr, nullptr};

std::pair<at::Tensor, at::Tensor> quantize_rows_composite(const at::Tensor& x, const at::Tensor& col) {
    auto v = x.to(at::kFloat);
    if (col.defined()) v = v.mul(col);
    auto amax = v.abs().amax({-1}, true).clamp_min(1e-12);
    auto q = v.mul(at::full_like(amax, 448.0).div(amax)).clamp(-448.0, 448.0).to(at::kFloat8_e4m3fn);
    return {q, amax.div(448.0).squeeze(-1)};
}

// The composite of `op`.
std::pair<at::Tensor, at::Tensor> fp8_composite(Fp8Op op, const at::Tensor& a, const at::Tensor& b) {
    switch (op) {
        case kQuantizeRows: return quantize_rows_composite(a, b);
        case kTranspose: return {a.t().contiguous(), at::Tensor()};
        // f32, which the caller rounds to its dtype (the kernel's bf16 is this rounded once).
        default: return {a.to(at::kFloat).mul(b.reshape({-1, 1})), at::Tensor()};
    }
}

// `op` on 2-d a (and b): the kernel where one is set and a is CUDA (bf16 for the quantizer), else the
// composite.
std::pair<at::Tensor, at::Tensor> fp8_op(Fp8Op op, const at::Tensor& a_, const at::Tensor& b) {
    auto a = a_.contiguous();
    const bool kernel_dtype = op != kQuantizeRows || a.scalar_type() == at::kBFloat16;
    if (g_fp8_kernels[op] && a.is_cuda() && a.dim() == 2 && kernel_dtype) {
        at::Tensor *o1 = nullptr, *o2 = nullptr;
        at::Tensor b_arg = b;
        char* err = g_fp8_kernels[op](&a, b.defined() ? &b_arg : nullptr, &o1, &o2);
        if (err) {
            std::string msg(err);
            free(err);
            throw std::runtime_error("fp8 kernel: " + msg);
        }
        at::Tensor t1 = *o1, t2 = o2 ? *o2 : at::Tensor();
        delete o1;
        delete o2;
        return {t1, t2};
    }
    return fp8_composite(op, a, b);
}

std::pair<at::Tensor, at::Tensor> quantize_rows(const at::Tensor& x, const at::Tensor& col) { return fp8_op(kQuantizeRows, x, col); }

// a_q [M, K] (scale a_s [M]) times b_q [N, K] (scale b_s [N]) transposed, in `out`: cuBLAS's FP8 GEMM
// with row-wise scales in its epilogue on CUDA (b_q^T is column-major, as it wants); elsewhere the
// same products in f32 (fp8 values multiply exactly in f32), scaled, rounded once.
at::Tensor fp8_mm(const at::Tensor& a_q, const at::Tensor& a_s, const at::Tensor& b_q, const at::Tensor& b_s, at::ScalarType out) {
    if (a_q.is_cuda()) {
        return at::_scaled_mm(a_q, b_q.t(), a_s.reshape({-1, 1}).contiguous(), b_s.reshape({1, -1}).contiguous(), std::nullopt, std::nullopt, out, false);
    }
    return at::mm(a_q.to(at::kFloat), b_q.to(at::kFloat).t()).mul_(a_s.reshape({-1, 1})).mul_(b_s.reshape({1, -1})).to(out);
}

// A frozen linear with its LoRA adapter as one autograd node: y = x W^T (+ bias) + s (m(x) A^T) B^T,
// m(x) = where(keep, x, 0) under dropout (keep undefined: none), s = scaling / (1 - p). Autograd of the
// composite sums the base's and the adapter's input gradients in a pass of its own (and masks the
// adapter's in another); here the adapter's dx accumulates inside the GEMM of the base's (addmm), or,
// under dropout, in one masked add. W and the bias get no gradient: the caller routes a layer whose W
// trains to the composite.
//
// FP8 base (w_scale given: w is e4m3fn [out, in] with one scale per output row; fp8_gemms as
// ogd_ops::kernels::Fp8Gemms: 0 none, 1 forward, 2 all): x W^T is, from 1, the FP8 GEMM of x quantized
// per row; the input gradient dy W is, at 2, the FP8 GEMM of dy times W's scales quantized per row
// against W^T (transposed for the call: cuBLAS's FP8 GEMM takes K-major operands only); every other
// GEMM is a bf16 one against W dequantized.
struct LoraLinear : public torch::autograd::Function<LoraLinear> {
    // bias, keep and w_scale are optional (an undefined tensor cannot be an autograd input).
    static at::Tensor forward(torch::autograd::AutogradContext* ctx, const at::Tensor& x, const at::Tensor& w,
                              const std::optional<at::Tensor>& bias, const at::Tensor& a, const at::Tensor& b,
                              const std::optional<at::Tensor>& keep_, double scale,
                              const std::optional<at::Tensor>& w_scale, int64_t fp8_gemms) {
        const auto in = x.size(-1);
        auto x2 = x.reshape({-1, in});
        const at::Tensor keep = keep_.has_value() ? keep_->reshape({-1, in}) : at::Tensor();
        auto kept = keep.defined() ? at::where(keep, x2, at::zeros({}, x2.options())) : x2;
        at::Tensor y;
        if (w_scale.has_value() && fp8_gemms >= 1) {
            auto [x_q, x_s] = quantize_rows(x2, at::Tensor());
            y = fp8_mm(x_q, x_s, w, *w_scale, x.scalar_type());
            if (bias.has_value()) y.add_(*bias);
        } else if (w_scale.has_value()) {
            auto wd = fp8_op(kDequantizeRows, w, *w_scale).first.to(x.scalar_type());
            y = bias.has_value() ? at::addmm(*bias, x2, wd.t()) : at::mm(x2, wd.t());
        } else {
            y = bias.has_value() ? at::addmm(*bias, x2, w.t()) : at::mm(x2, w.t());
        }
        auto xa = at::mm(kept, a.t()).mul_(scale);
        y.addmm_(xa, b.t());
        ctx->save_for_backward({kept, xa, w, a, b});
        if (keep.defined()) {
            ctx->saved_data["keep"] = keep;
        }
        if (w_scale.has_value()) {
            ctx->saved_data["w_scale"] = *w_scale;
            ctx->saved_data["fp8_gemms"] = fp8_gemms;
        }
        ctx->saved_data["scale"] = scale;
        auto shape = x.sizes().vec();
        shape.back() = w.size(0);
        return y.view(shape);
    }

    static torch::autograd::variable_list backward(torch::autograd::AutogradContext* ctx,
                                                   torch::autograd::variable_list grad_output) {
        auto saved = ctx->get_saved_variables();
        auto kept = saved[0], xa = saved[1], w = saved[2], a = saved[3], b = saved[4];
        const bool masked = ctx->saved_data.count("keep") > 0;
        const double scale = ctx->saved_data["scale"].toDouble();
        const auto in = kept.size(-1);
        auto dy = grad_output[0].reshape({-1, w.size(0)});
        // d(kept A^T) = s dy B.
        auto dxa = at::mm(dy, b).mul_(scale);
        at::Tensor dx;
        if (ctx->needs_input_grad(0)) {
            if (ctx->saved_data.count("w_scale") > 0) {
                auto w_scale = ctx->saved_data["w_scale"].toTensor();
                if (ctx->saved_data["fp8_gemms"].toInt() >= 2) {
                    auto [dy_q, dy_s] = quantize_rows(dy, w_scale);
                    dx = fp8_mm(dy_q, dy_s, fp8_op(kTranspose, w, at::Tensor()).first, at::ones({in}, w_scale.options()), dy.scalar_type());
                } else {
                    dx = at::mm(dy, fp8_op(kDequantizeRows, w, w_scale).first.to(dy.scalar_type()));
                }
            } else {
                dx = at::mm(dy, w);
            }
            if (masked) {
                dx.add_(at::where(ctx->saved_data["keep"].toTensor(), at::mm(dxa, a), at::zeros({}, dx.options())));
            } else {
                dx.addmm_(dxa, a);
            }
            auto shape = grad_output[0].sizes().vec();
            shape.back() = in;
            dx = dx.view(shape);
        }
        auto da = at::mm(dxa.t(), kept);
        auto db = at::mm(dy.t(), xa);
        return {dx, at::Tensor(), at::Tensor(), da, db, at::Tensor(), at::Tensor(), at::Tensor(), at::Tensor()};
    }
};

}  // namespace

// keep, bias, w_scale: null for none (w_scale: w is FP8, see LoraLinear). Returns a new tensor, or
// null with a malloc'ed message.
extern "C" at::Tensor* ogd_lora_linear(at::Tensor* x, at::Tensor* w, at::Tensor* bias, at::Tensor* a, at::Tensor* b,
                                       at::Tensor* keep, double scale, at::Tensor* w_scale, int fp8_gemms, char** error) {
    try {
        *error = nullptr;
        std::optional<at::Tensor> bias_, keep_, w_scale_;
        if (bias) bias_ = *bias;
        if (keep) keep_ = *keep;
        if (w_scale) w_scale_ = *w_scale;
        return new at::Tensor(LoraLinear::apply(*x, *w, bias_, *a, *b, keep_, scale, w_scale_, static_cast<int64_t>(fp8_gemms)));
    } catch (const std::exception& e) {
        *error = strdup(e.what());
        return nullptr;
    }
}

// Our in-place scale kernel for AttachGrad's backward (ogd_ops::kernels), set once by Rust.
extern "C" void ogd_set_scale_kernel(ScaleKernelFn f) { g_scale_kernel = f; }

// Our CUDA kernel for FP8 operation `op` (ogd_ops::fp8), set once by Rust before the first FP8 node.
extern "C" void ogd_set_fp8_kernel(int op, Fp8KernelFn f) {
    if (op >= 0 && op < kFp8Ops) g_fp8_kernels[op] = f;
}

// FP8 operation `op` (0 quantize_rows, 1 transpose, 2 dequantize_rows) on a (b: the column or row
// scale; null for none); composite: 1 for the tensor ops whatever the device (the reference the
// kernels are held to). Returns 0, or -1 with a malloc'ed message; out2 null where the op has one output.
extern "C" int ogd_fp8_op(int op, at::Tensor* a, at::Tensor* b, int composite, at::Tensor** out1, at::Tensor** out2, char** error) {
    try {
        *error = nullptr;
        if (op < 0 || op >= kFp8Ops) throw std::runtime_error("unknown fp8 operation " + std::to_string(op));
        auto bt = b ? *b : at::Tensor();
        auto o = static_cast<Fp8Op>(op);
        auto [t1, t2] = composite ? fp8_composite(o, a->contiguous(), bt) : fp8_op(o, *a, bt);
        *out1 = new at::Tensor(t1);
        *out2 = t2.defined() ? new at::Tensor(t2) : nullptr;
        return 0;
    } catch (const std::exception& e) {
        *error = strdup(e.what());
        return -1;
    }
}

// Our RoPE kernel for RopeSeq (ogd_ops::rope), set once by Rust.
extern "C" void ogd_set_rope_kernel(RopeKernelFn f) { g_rope_kernel = f; }

// RopeSeq on x with the tables cos and sin'; composite: 1 for the tensor ops whatever the
// device (the reference the kernel is held to). Returns a new tensor, or null with a malloc'ed message.
extern "C" at::Tensor* ogd_rope_seq(at::Tensor* x, at::Tensor* cos, at::Tensor* sin, int composite, char** error) {
    try {
        *error = nullptr;
        return new at::Tensor(RopeSeq::apply(*x, *cos, *sin, composite != 0));
    } catch (const std::exception& e) {
        *error = strdup(e.what());
        return nullptr;
    }
}

// Causal attention over sequences packed one after another (q [total, heads, d], k and v [total, kv
// heads, d], cu_seqlens int32 [n + 1] on the device, the longest `max_len`): FlashAttention-2's
// variable-length forward, one launch for every sequence (at::_flash_attention_forward; CUDA, bf16 or
// f16). Returns the output [total, heads, d], or null with a malloc'ed message.
// Sequence i's queries are the last of its keys (FlashAttention-2's causal mask is aligned to the
// bottom right), so queries after a shared prefix attend to it and causally among themselves.
extern "C" at::Tensor* ogd_flash_varlen(at::Tensor* q, at::Tensor* k, at::Tensor* v, at::Tensor* cu_q, at::Tensor* cu_k, int64_t max_q, int64_t max_k, char** error) {
    try {
        *error = nullptr;
        auto out = at::_flash_attention_forward(*q, *k, *v, *cu_q, *cu_k, max_q, max_k, 0.0, /*is_causal=*/true, /*return_debug_mask=*/false);
        return new at::Tensor(std::get<0>(out));
    } catch (const std::exception& e) {
        *error = strdup(e.what());
        return nullptr;
    }
}

extern "C" at::Tensor* ogd_attach_grad2(at::Tensor* a, at::Tensor* b, at::Tensor* value, at::Tensor* partials, char** error) {
    try {
        *error = nullptr;
        return new at::Tensor(AttachGrad2::apply(*a, *b, *value, *partials));
    } catch (const std::exception& e) {
        *error = strdup(e.what());
        return nullptr;
    }
}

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
