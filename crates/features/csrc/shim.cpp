// shim.cpp: libtorch operators and state that tch 0.26 does not bind, reachable from Rust
// (crates/features/src/shim.rs): the three operators of the int8 SuperPoint executor
// (crates/features/src/int8.rs), the fused convolution + ReLU of the f32/bf16 executor
// (crates/features/src/onednn.rs) and CPU autocast for mixed-precision training.
//
// Why a shim: tch 0.26 binds the `aten::` operators only. The quantised convolution of
// oneDNN is registered as `onednn::qconv_prepack` / `onednn::qconv_pointwise` and the uint8
// max-pool as `quantized::max_pool2d`; they have no C entry points. This file looks them up in
// the dispatcher by name (so a libtorch built without oneDNN gives an error message at load
// instead of a link failure) and calls them boxed (arguments as IValues, so no C++ signature
// has to match the kernels' exactly).
//
// Interop with tch: tch's `C_tensor*` is an `at::Tensor*` (torch-sys' torch_api.h:
// `typedef torch::Tensor *tensor`). Inputs are borrowed; outputs are `new at::Tensor`, owned by
// the caller (tch's `Tensor::from_ptr`, freed by tch with `delete`).
//
// Errors: no C++ exception crosses into Rust. Every function returns null on failure and sets
// `*err` to a `malloc`ed message that the caller frees with `ssp_int8_free_error`.

#include <ATen/autocast_mode.h>
#include <ATen/core/dispatch/Dispatcher.h>
#include <ATen/core/ivalue.h>
#include <ATen/core/Tensor.h>
#include <ATen/core/stack.h>

#include <cstdlib>
#include <cstring>
#include <exception>
#include <stdexcept>
#include <string>
#include <vector>

namespace {

char* copy_message(const std::string& s) {
  char* out = static_cast<char*>(std::malloc(s.size() + 1));
  if (out != nullptr) {
    std::memcpy(out, s.c_str(), s.size() + 1);
  }
  return out;
}

// Runs `f`, turning any exception into `*err`; returns f's tensor as a heap copy, or null.
template <typename F>
at::Tensor* guarded(char** err, const char* what, F f) {
  *err = nullptr;
  try {
    return new at::Tensor(f());
  } catch (const c10::Error& e) {
    *err = copy_message(std::string(what) + ": " + e.what_without_backtrace());
  } catch (const std::exception& e) {
    *err = copy_message(std::string(what) + ": " + e.what());
  } catch (...) {
    *err = copy_message(std::string(what) + ": unknown C++ exception");
  }
  return nullptr;
}

c10::OperatorHandle op(const char* name, const char* overload) {
  return c10::Dispatcher::singleton().findSchemaOrThrow(name, overload);
}

std::vector<int64_t> ints(const int64_t* p, size_t n) {
  return std::vector<int64_t>(p, p + n);
}

// An optional tensor argument: the tensor, or None for a null pointer.
void push_optional(torch::jit::Stack& s, const at::Tensor* t) {
  if (t != nullptr) {
    s.emplace_back(*t);
  } else {
    s.emplace_back(c10::IValue());
  }
}

at::Tensor run(const c10::OperatorHandle& h, torch::jit::Stack& stack) {
  h.callBoxed(&stack);
  if (stack.size() != 1 || !stack[0].isTensor()) {
    throw std::runtime_error("operator did not return one tensor");
  }
  return stack[0].toTensor();
}

}  // namespace

extern "C" {

// Frees a message set by one of the functions below.
void ssp_int8_free_error(char* err) { std::free(err); }

// 1 if the three operators are registered in this libtorch, else 0 with `*err` naming the
// missing one.
int ssp_int8_available(char** err) {
  *err = nullptr;
  const char* names[3][2] = {{"onednn::qconv_prepack", ""},
                             {"onednn::qconv_pointwise", ""},
                             {"quantized::max_pool2d", ""}};
  for (auto& n : names) {
    try {
      if (!c10::Dispatcher::singleton().findSchema({n[0], n[1]}).has_value()) {
        *err = copy_message(std::string("libtorch has no operator ") + n[0] +
                            " (a build without oneDNN / quantisation?)");
        return 0;
      }
    } catch (...) {
      *err = copy_message(std::string("cannot look up operator ") + n[0]);
      return 0;
    }
  }
  return 1;
}

// onednn::qconv_prepack(weight int8 OIHW, w_scales f32 [O], x_scale, x_zp, stride, padding,
// dilation, groups, x_shape) -> packed weight. `x_shape` may be null (no shape hint).
at::Tensor* ssp_qconv_prepack(const at::Tensor* weight, const at::Tensor* w_scales,
                              double x_scale, int64_t x_zp, const int64_t* stride,
                              const int64_t* padding, const int64_t* dilation, size_t nd,
                              int64_t groups, const int64_t* x_shape, size_t x_shape_len,
                              char** err) {
  return guarded(err, "onednn::qconv_prepack", [&]() {
    auto h = op("onednn::qconv_prepack", "");
    torch::jit::Stack s;
    s.emplace_back(*weight);
    s.emplace_back(*w_scales);
    s.emplace_back(x_scale);
    s.emplace_back(x_zp);
    s.emplace_back(ints(stride, nd));
    s.emplace_back(ints(padding, nd));
    s.emplace_back(ints(dilation, nd));
    s.emplace_back(groups);
    if (x_shape != nullptr) {
      s.emplace_back(ints(x_shape, x_shape_len));
    } else {
      s.emplace_back(c10::IValue());
    }
    return run(h, s);
  });
}

// onednn::qconv_pointwise on a uint8 activation (made channels-last here): `out_float` != 0
// gives a float32 output (output_scale 1, zero point 0), else uint8 with `out_scale`; `attr` is
// "relu" or "none". Zero points are 0; bias may be null.
at::Tensor* ssp_qconv_pointwise(const at::Tensor* qx, double x_scale, int64_t x_zp,
                                const at::Tensor* packed, const at::Tensor* w_scales,
                                const at::Tensor* w_zps, const at::Tensor* bias,
                                const int64_t* stride, const int64_t* padding,
                                const int64_t* dilation, size_t nd, int64_t groups,
                                double out_scale, int64_t out_zp, int out_float,
                                const char* attr, char** err) {
  return guarded(err, "onednn::qconv_pointwise", [&]() {
    auto h = op("onednn::qconv_pointwise", "");
    torch::jit::Stack s;
    s.emplace_back(qx->contiguous(c10::MemoryFormat::ChannelsLast));
    s.emplace_back(x_scale);
    s.emplace_back(x_zp);
    s.emplace_back(*packed);
    s.emplace_back(*w_scales);
    s.emplace_back(*w_zps);
    push_optional(s, bias);
    s.emplace_back(ints(stride, nd));
    s.emplace_back(ints(padding, nd));
    s.emplace_back(ints(dilation, nd));
    s.emplace_back(groups);
    s.emplace_back(out_float != 0 ? 1.0 : out_scale);
    s.emplace_back(out_float != 0 ? int64_t{0} : out_zp);
    s.emplace_back(out_float != 0 ? at::ScalarType::Float : at::ScalarType::Byte);
    s.emplace_back(std::string(attr));
    s.emplace_back(c10::List<std::optional<at::Scalar>>());
    s.emplace_back(std::string());
    return run(h, s);
  });
}

// 1 if libtorch registers mkldnn::_convolution_pointwise (the fused convolution of
// ssp_conv_pointwise), else 0 with `*err` set.
int ssp_conv_pointwise_available(char** err) {
  *err = nullptr;
  try {
    if (c10::Dispatcher::singleton().findSchema({"mkldnn::_convolution_pointwise", ""}).has_value()) {
      return 1;
    }
    *err = copy_message("libtorch has no operator mkldnn::_convolution_pointwise");
  } catch (...) {
    *err = copy_message("cannot look up operator mkldnn::_convolution_pointwise");
  }
  return 0;
}

// mkldnn::_convolution_pointwise: oneDNN's convolution with a fused post-op, on dense f32 or
// bf16 tensors (channels-last in and out when the input is channels-last). `attr` is "relu" or
// "none"; bias may be null. This is the operator PyTorch's inductor emits for conv + ReLU on
// CPU; eager PyTorch runs the ReLU as a separate pass over the activation.
at::Tensor* ssp_conv_pointwise(const at::Tensor* x, const at::Tensor* weight,
                               const at::Tensor* bias, const int64_t* padding,
                               const int64_t* stride, const int64_t* dilation, size_t nd,
                               int64_t groups, const char* attr, char** err) {
  return guarded(err, "mkldnn::_convolution_pointwise", [&]() {
    auto h = op("mkldnn::_convolution_pointwise", "");
    torch::jit::Stack s;
    s.emplace_back(*x);
    s.emplace_back(*weight);
    push_optional(s, bias);
    s.emplace_back(ints(padding, nd));
    s.emplace_back(ints(stride, nd));
    s.emplace_back(ints(dilation, nd));
    s.emplace_back(groups);
    s.emplace_back(std::string(attr));
    s.emplace_back(c10::List<std::optional<at::Scalar>>());
    s.emplace_back(std::string());
    return run(h, s);
  });
}

// CPU autocast to bfloat16 on this thread (what Python's `torch.autocast("cpu",
// dtype=torch.bfloat16)` sets): `enabled` != 0 enters the region, 0 leaves it and clears the
// cache of cast weights, as the Python context manager does when its outermost region ends.
void ssp_cpu_autocast_bf16(int enabled) {
  if (enabled != 0) {
    at::autocast::set_autocast_dtype(at::kCPU, at::kBFloat16);
    at::autocast::set_autocast_enabled(at::kCPU, true);
    at::autocast::increment_nesting();
  } else {
    at::autocast::set_autocast_enabled(at::kCPU, false);
    if (at::autocast::decrement_nesting() == 0) {
      at::autocast::clear_cache();
    }
  }
}

// quantized::max_pool2d on a plain uint8 channels-last tensor.
at::Tensor* ssp_quantized_max_pool2d(const at::Tensor* qx, const int64_t* kernel,
                                     const int64_t* stride, const int64_t* padding,
                                     const int64_t* dilation, size_t nd, int ceil_mode,
                                     char** err) {
  return guarded(err, "quantized::max_pool2d", [&]() {
    auto h = op("quantized::max_pool2d", "");
    torch::jit::Stack s;
    s.emplace_back(*qx);
    s.emplace_back(ints(kernel, nd));
    s.emplace_back(ints(stride, nd));
    s.emplace_back(ints(padding, nd));
    s.emplace_back(ints(dilation, nd));
    s.emplace_back(ceil_mode != 0);
    return run(h, s);
  });
}

}  // extern "C"
