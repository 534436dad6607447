// CUDA graphs through libtorch's own `at::cuda::CUDAGraph`, which tch does not expose: capture a
// sequence of tensor ops once, replay it with one launch. libtorch's graph gives the capture a private
// pool of the caching allocator, so the tensors an op allocates during capture keep their addresses
// for every replay and nothing outside the graph is handed that memory.
//
// Capture must run on a stream other than the legacy default one, so `ogd_graph_enter` makes a stream
// from torch's pool current (after a device synchronisation: entering happens once per graph, and the
// synchronisation orders the new stream after everything queued before) and `ogd_graph_exit` makes the
// old one current again. Replay launches on whatever stream is current, torch's default one normally.
//
// Only out-of-line libtorch functions are called here, so the shim needs the CUDA runtime headers to
// compile but links no CUDA library of its own (libtorch_cuda brings the runtime).
#include <ATen/ATen.h>
#include <ATen/cuda/CUDAGraph.h>
#include <c10/cuda/CUDAFunctions.h>
#include <c10/cuda/CUDAStream.h>

#include <cstring>
#include <exception>
#include <optional>

namespace {

struct Graph {
    c10::DeviceIndex device;
    at::cuda::CUDAGraph graph;
    std::optional<c10::cuda::CUDAStream> previous;
    explicit Graph(c10::DeviceIndex d) : device(d), graph(false) {}
};

template <typename F>
int guarded(char** error, F f) {
    try {
        *error = nullptr;
        f();
        return 0;
    } catch (const std::exception& e) {
        *error = strdup(e.what());
        return -1;
    }
}

}  // namespace

extern "C" void* ogd_graph_new(int device, char** error) {
    Graph* g = nullptr;
    guarded(error, [&] { g = new Graph(static_cast<c10::DeviceIndex>(device)); });
    return g;
}

extern "C" int ogd_graph_enter(void* handle, char** error) {
    return guarded(error, [&] {
        auto* g = static_cast<Graph*>(handle);
        TORCH_CHECK(!g->previous.has_value(), "the graph's side stream is current already");
        c10::cuda::device_synchronize();
        g->previous = c10::cuda::getCurrentCUDAStream(g->device);
        c10::cuda::setCurrentCUDAStream(c10::cuda::getStreamFromPool(false, g->device));
    });
}

extern "C" int ogd_graph_exit(void* handle, char** error) {
    return guarded(error, [&] {
        auto* g = static_cast<Graph*>(handle);
        TORCH_CHECK(g->previous.has_value(), "the graph's side stream is not current");
        c10::cuda::device_synchronize();
        c10::cuda::setCurrentCUDAStream(*g->previous);
        g->previous.reset();
    });
}

extern "C" int ogd_graph_capture_begin(void* handle, char** error) {
    return guarded(error, [&] { static_cast<Graph*>(handle)->graph.capture_begin(); });
}

extern "C" int ogd_graph_capture_end(void* handle, char** error) {
    return guarded(error, [&] { static_cast<Graph*>(handle)->graph.capture_end(); });
}

extern "C" int ogd_graph_replay(void* handle, char** error) {
    return guarded(error, [&] { static_cast<Graph*>(handle)->graph.replay(); });
}

extern "C" void ogd_graph_free(void* handle) {
    auto* g = static_cast<Graph*>(handle);
    if (g == nullptr) return;
    try {
        if (g->previous.has_value()) {
            c10::cuda::setCurrentCUDAStream(*g->previous);
        }
        delete g;
    } catch (...) {
    }
}

// libtorch's current stream on `device` (a cudaStream_t, the driver's CUstream): where a kernel of ours
// must go to be ordered with torch's ops and, during a capture, to join the graph.
extern "C" void* ogd_current_stream(int device) {
    return static_cast<void*>(c10::cuda::getCurrentCUDAStream(static_cast<c10::DeviceIndex>(device)).stream());
}
