//! The network input (feature `nn`), shared by every executor: the grey image padded on the
//! right and bottom to `W8 x H8`, the next multiples of 8 ([`crate::postprocess::padded_size`]),
//! by replicating its last column and row, so that no artificial edge appears at the padding:
//! `I8(x, y) = I(min(x, W - 1), min(y, H - 1))`.
//!
//! [`padded_input`] gives the float tensor of the tch and oneDNN executors
//! ([`crate::nn::superpoint`]), [`padded_map`] the same padding of any per-pixel function of the
//! grey value (the int8 executor's quantised input, [`crate::nn::int8`]).

use tch::Tensor;

use crate::error::Result;
use crate::postprocess::padded_size;
use crate::types::GrayImage;

/// The network input of `image`: grey values padded on the right and bottom to a multiple of 8
/// by replicating the last column and row, as `1 x 1 x H8 x W8`.
pub(crate) fn padded_input(image: &GrayImage) -> Result<Tensor> {
    let (padded, w8, h8) = padded_map(image, |v| v);
    Ok(Tensor::f_from_slice(&padded)?.f_view([1, 1, h8 as i64, w8 as i64])?)
}

/// `f` of every grey value of `image`, padded on the right and bottom to a multiple of 8 by
/// replicating the last column and row (row-major `w8 x h8`, with `(w8, h8)`): the padding of
/// [`padded_input`], in one pass, for any element type (the int8 executor's quantised input).
pub(crate) fn padded_map<T: Copy + Default>(
    image: &GrayImage,
    f: impl Fn(f32) -> T,
) -> (Vec<T>, usize, usize) {
    let (w, h) = (image.width(), image.height());
    let (w8, h8) = padded_size(w, h);
    let mut padded = vec![T::default(); w8 * h8];
    let src = image.data();
    for (y, dst) in padded.chunks_exact_mut(w8).enumerate() {
        let sy = y.min(h.saturating_sub(1));
        let row = &src[sy * w..(sy + 1) * w];
        for (d, &v) in dst.iter_mut().zip(row) {
            *d = f(v);
        }
        let last = row.last().map_or_else(T::default, |&v| f(v));
        dst[w..].fill(last);
    }
    (padded, w8, h8)
}
