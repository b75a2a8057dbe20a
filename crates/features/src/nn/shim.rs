//! The C++ shim (`csrc/shim.cpp`, feature `nn`): libtorch entry points that tch 0.26 does
//! not bind, reached through the dispatcher by operator name (so a libtorch without them gives
//! an error message at run time instead of a link failure).
//!
//! * oneDNN's quantised convolution, its weight prepacking and the uint8 max-pool, for the int8
//!   executor ([`crate::nn::int8`]);
//! * oneDNN's convolution with a fused ReLU post-op (`mkldnn::_convolution_pointwise`), for the
//!   channels-last f32/bf16 executor ([`crate::nn::onednn`]): `relu(W * x + b)` in one primitive;
//! * CPU autocast to bfloat16 ([`CpuAutocastBf16`]), for mixed-precision training.
//!
//! Interop: tch's `C_tensor*` is an `at::Tensor*`; inputs are borrowed, outputs are heap tensors
//! owned by the caller. No C++ exception crosses into Rust: a failing call returns null and a
//! `malloc`ed message, turned into [`FeatureError::Int8Op`] here.

use std::ffi::CStr;
use std::os::raw::{c_char, c_int};

use tch::Tensor;
use torch_sys::C_tensor;

use crate::error::{FeatureError, Result};

/// Stride and dilation 1 on both axes.
const ONE: [i64; 2] = [1, 1];

pub(crate) mod ffi {
    use super::{c_char, c_int, C_tensor};

    extern "C" {
        pub fn ssp_int8_free_error(err: *mut c_char);
        pub fn ssp_int8_available(err: *mut *mut c_char) -> c_int;
        pub fn ssp_conv_pointwise_available(err: *mut *mut c_char) -> c_int;
        pub fn ssp_cpu_autocast_bf16(enabled: c_int);
        #[allow(clippy::too_many_arguments)]
        pub fn ssp_conv_pointwise(
            x: *const C_tensor,
            weight: *const C_tensor,
            bias: *const C_tensor,
            padding: *const i64,
            stride: *const i64,
            dilation: *const i64,
            nd: usize,
            groups: i64,
            attr: *const c_char,
            err: *mut *mut c_char,
        ) -> *mut C_tensor;
        pub fn ssp_qconv_prepack(
            weight: *const C_tensor,
            w_scales: *const C_tensor,
            x_scale: f64,
            x_zp: i64,
            stride: *const i64,
            padding: *const i64,
            dilation: *const i64,
            nd: usize,
            groups: i64,
            x_shape: *const i64,
            x_shape_len: usize,
            err: *mut *mut c_char,
        ) -> *mut C_tensor;
        #[allow(clippy::too_many_arguments)]
        pub fn ssp_qconv_pointwise(
            qx: *const C_tensor,
            x_scale: f64,
            x_zp: i64,
            packed: *const C_tensor,
            w_scales: *const C_tensor,
            w_zps: *const C_tensor,
            bias: *const C_tensor,
            stride: *const i64,
            padding: *const i64,
            dilation: *const i64,
            nd: usize,
            groups: i64,
            out_scale: f64,
            out_zp: i64,
            out_float: c_int,
            attr: *const c_char,
            err: *mut *mut c_char,
        ) -> *mut C_tensor;
        pub fn ssp_quantized_max_pool2d(
            qx: *const C_tensor,
            kernel: *const i64,
            stride: *const i64,
            padding: *const i64,
            dilation: *const i64,
            nd: usize,
            ceil_mode: c_int,
            err: *mut *mut c_char,
        ) -> *mut C_tensor;
    }
}

/// Takes the message of the shim (and frees it).
pub(crate) fn shim_error(err: *mut c_char) -> FeatureError {
    let msg = if err.is_null() {
        "unknown error".to_string()
    } else {
        // SAFETY: the shim sets `err` to a NUL-terminated malloc'ed string or leaves it null.
        let m = unsafe { CStr::from_ptr(err) }
            .to_string_lossy()
            .into_owned();
        // SAFETY: freed once, with the shim's own `free`.
        unsafe { ffi::ssp_int8_free_error(err) };
        m
    };
    FeatureError::Int8Op(msg)
}

/// Wraps a tensor returned by the shim (owned, `new at::Tensor`), or its error.
pub(crate) fn take(ptr: *mut C_tensor, err: *mut c_char) -> Result<Tensor> {
    if ptr.is_null() {
        return Err(shim_error(err));
    }
    // SAFETY: a non-null result is a heap `at::Tensor*` that nobody else owns.
    Ok(unsafe { Tensor::from_ptr(ptr) })
}

/// CPU autocast to bfloat16 on the calling thread while this guard lives (mixed-precision
/// training: convolutions and matrix products run in bf16 on AMX/AVX-512, the variables and
/// their gradients stay f32, reductions and losses stay f32 as libtorch's autocast lists say).
/// Dropping it leaves the region and clears the cache of cast weights. Backward passes run
/// after the guard is dropped, as with Python's `torch.autocast`.
#[derive(Debug)]
pub struct CpuAutocastBf16 {
    _not_send: std::marker::PhantomData<*const ()>,
}

impl CpuAutocastBf16 {
    /// Enters the autocast region (thread-local, as libtorch's autocast state).
    pub fn enter() -> Self {
        // SAFETY: sets libtorch's thread-local autocast state; no pointers involved.
        unsafe { ffi::ssp_cpu_autocast_bf16(1) };
        Self {
            _not_send: std::marker::PhantomData,
        }
    }
}

impl Drop for CpuAutocastBf16 {
    fn drop(&mut self) {
        // SAFETY: as in `enter`; the guard is not `Send`, so this runs on the entering thread.
        unsafe { ffi::ssp_cpu_autocast_bf16(0) };
    }
}

/// Whether this libtorch has oneDNN's fused convolution (`mkldnn::_convolution_pointwise`).
pub(crate) fn fused_conv_available() -> bool {
    let mut err = std::ptr::null_mut();
    // SAFETY: `err` is a valid out-pointer.
    let ok = unsafe { ffi::ssp_conv_pointwise_available(&mut err) } == 1;
    if !ok {
        tracing::debug!("no fused convolution: {}", shim_error(err));
    }
    ok
}

/// oneDNN's stride-1 convolution `relu?(x * w + b)` with the ReLU fused as a post-op
/// (`mkldnn::_convolution_pointwise`), f32 or bf16, same padding on both axes.
pub(crate) fn conv_pointwise(
    x: &Tensor,
    w: &Tensor,
    b: &Tensor,
    padding: i64,
    relu: bool,
) -> Result<Tensor> {
    let pad = [padding, padding];
    let attr: &[u8] = if relu { b"relu\0" } else { b"none\0" };
    let mut err = std::ptr::null_mut();
    // SAFETY: the tensors are live for the call; the arrays hold `nd` = 2 values; `attr` is
    // NUL-terminated; the result is owned by the caller (`take`).
    let ptr = unsafe {
        ffi::ssp_conv_pointwise(
            x.as_ptr(),
            w.as_ptr(),
            b.as_ptr(),
            pad.as_ptr(),
            ONE.as_ptr(),
            ONE.as_ptr(),
            2,
            1,
            attr.as_ptr().cast(),
            &mut err,
        )
    };
    take(ptr, err)
}
