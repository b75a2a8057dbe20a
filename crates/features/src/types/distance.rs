//! Distances between descriptor rows (no tch), the lowest layer of matching: the descriptor
//! types ([`crate::types`]) compare with them and the matchers ([`crate::matching`]) build on
//! them.
//!
//! * [`dot`]: `a.b = sum_i a_i b_i`, with `LANES` independent partial sums (lets the compiler
//!   vectorise; the summation order, and so the rounding, is fixed by `LANES`).
//! * [`l2_squared`]: `||a - b||^2 = sum_i (a_i - b_i)^2`, same lanes.
//! * [`hamming`]: the number of differing bits, `popcount(a XOR b)`, over 64-bit words
//!   (little-endian) plus the remaining bytes.

/// Independent accumulator lanes in the dot product (lets the compiler vectorise).
const LANES: usize = 16;

/// Dot product with `LANES` independent partial sums.
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; LANES];
    let (ca, cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for l in 0..LANES {
            acc[l] += x[l] * y[l];
        }
    }
    let tail: f32 = ra.iter().zip(rb).map(|(x, y)| x * y).sum();
    acc.iter().sum::<f32>() + tail
}

/// Squared Euclidean distance.
pub fn l2_squared(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; LANES];
    let (ca, cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for l in 0..LANES {
            let d = x[l] - y[l];
            acc[l] += d * d;
        }
    }
    let tail: f32 = ra.iter().zip(rb).map(|(x, y)| (x - y) * (x - y)).sum();
    acc.iter().sum::<f32>() + tail
}

/// Hamming distance between two bit strings of equal length.
pub fn hamming(a: &[u8], b: &[u8]) -> u32 {
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    let mut n = 0u32;
    for (x, y) in ca.zip(cb) {
        let mut wx = [0u8; 8];
        let mut wy = [0u8; 8];
        wx.copy_from_slice(x);
        wy.copy_from_slice(y);
        n += (u64::from_le_bytes(wx) ^ u64::from_le_bytes(wy)).count_ones();
    }
    n + ra
        .iter()
        .zip(rb)
        .map(|(x, y)| (x ^ y).count_ones())
        .sum::<u32>()
}
