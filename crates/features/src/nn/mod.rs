//! The inference backends of the SuperPoint family (feature `nn`, on tch / libtorch): the
//! networks, their executors and the extractor built on them.
//!
//! Maths: every executor computes the same function of the padded grey image `I8`
//! (`W8 x H8`, multiples of 8, [`input`]): a VGG-style encoder to 1/8 resolution, a detector
//! head of `65` logits per `8 x 8` cell, a descriptor head of `256` channels normalised to unit
//! length, and for `ssp` a semantic head (see [`net`]). They differ only in how the
//! convolutions run:
//! * [`net`]: tch `nn` modules, BatchNorm separate (the training path, and the only one on
//!   CUDA);
//! * [`onednn`]: BatchNorm folded (`W' = s W`, `b' = s (b − mean) + beta`,
//!   `s = gamma / sqrt(var + eps)`), f32 or bf16 on oneDNN, ReLU fused as a post-op;
//! * [`int8`]: the folded network with uint8 activations and int8 weights,
//!   `y[o] = s_x s_w[o] sum(Wq xq) + b[o]`, with calibrated scales.
//!
//! Layers, lowest first (each file imports only the ones before it):
//! [`shim`] (C++ entry points tch does not bind) and [`input`] (padding of the input),
//! [`net`], [`onednn`], [`int8`], then [`superpoint`] (the [`crate::Extractor`]: image →
//! executor → [`crate::postprocess`]) and [`precision`] (what `--precision auto` picks).
//! [`transplant`] converts Magic Leap's weights to the `sp` architecture with [`net`].

pub mod input;
pub mod int8;
pub mod net;
pub mod onednn;
pub mod precision;
pub mod shim;
pub mod superpoint;
pub mod transplant;
