//! A thin wrapper over the `gemm` crate's f32 matrix product for row- or
//! column-strided matrices, used by the convolution kernels.

use gemm::Parallelism;

use super::SendPtr;

/// A read-only strided view of an `rows × cols` f32 matrix inside a slice.
#[derive(Clone, Copy)]
pub(crate) struct MatRef<'a> {
    pub data: &'a [f32],
    pub rows: usize,
    pub cols: usize,
    /// Distance between consecutive rows, in elements.
    pub rs: usize,
    /// Distance between consecutive columns, in elements.
    pub cs: usize,
}

impl<'a> MatRef<'a> {
    /// A dense row-major matrix.
    pub fn row_major(data: &'a [f32], rows: usize, cols: usize) -> Self {
        Self {
            data,
            rows,
            cols,
            rs: cols,
            cs: 1,
        }
    }

    /// The transpose of `self` (no copy).
    pub fn t(self) -> Self {
        Self {
            data: self.data,
            rows: self.cols,
            cols: self.rows,
            rs: self.cs,
            cs: self.rs,
        }
    }

    fn max_index(&self) -> usize {
        if self.rows == 0 || self.cols == 0 {
            0
        } else {
            (self.rows - 1) * self.rs + (self.cols - 1) * self.cs
        }
    }
}

/// `dst[m×n] = lhs[m×k] · rhs[k×n]` into fresh memory (`dst` dense
/// row-major, never read): the `accumulate = false` case of [`sgemm`] for
/// outputs that need no zero-fill first.
pub(crate) fn sgemm_into(
    dst: &mut [std::mem::MaybeUninit<f32>],
    lhs: MatRef<'_>,
    rhs: MatRef<'_>,
    par: Parallelism,
) {
    let (m, n) = (lhs.rows, rhs.cols);
    assert!(dst.len() >= m * n, "sgemm: destination too small");
    if lhs.cols == 0 {
        dst[..m * n].fill(std::mem::MaybeUninit::new(0.0));
        return;
    }
    // SAFETY: with `accumulate = false` the product only writes `dst`
    // (`MaybeUninit<f32>` has the layout of `f32`), so it may be uninitialised
    unsafe {
        product(
            dst.as_mut_ptr().cast(),
            dst.len(),
            rhs.cols,
            lhs,
            rhs,
            false,
            par,
        )
    }
}

/// `dst[m×n] (+)= lhs[m×k] · rhs[k×n]`, `dst` dense row-major. With
/// `accumulate`, the product is added to `dst`; otherwise `dst` is overwritten
/// (its previous contents are never read).
///
/// Shapes are checked with `assert!` (the callers derive them from validated
/// convolution geometry, so a failure is a bug here, not bad user input).
pub(crate) fn sgemm(
    dst: &mut [f32],
    lhs: MatRef<'_>,
    rhs: MatRef<'_>,
    accumulate: bool,
    par: Parallelism,
) {
    // SAFETY: `dst` is initialised, so it may be read when accumulating
    unsafe {
        product(
            dst.as_mut_ptr(),
            dst.len(),
            rhs.cols,
            lhs,
            rhs,
            accumulate,
            par,
        )
    }
}

/// [`sgemm_into`] with the columns of `rhs` (and of `dst`) split into
/// `chunks` blocks (multiples of 16) run in parallel by rayon, each a
/// single-threaded GEMM. For products with few rows and many columns (the
/// weight gradient of the 39,200 → 50 encoder head: 50 × 39,200), which the
/// `gemm` crate's own threading barely splits (docs/benchmarks.md).
pub(crate) fn sgemm_into_column_blocks(
    dst: &mut [std::mem::MaybeUninit<f32>],
    lhs: MatRef<'_>,
    rhs: MatRef<'_>,
    chunks: usize,
) {
    use rayon::prelude::*;
    let (m, n) = (lhs.rows, rhs.cols);
    assert!(dst.len() >= m * n, "sgemm: destination too small");
    let per = n.div_ceil(chunks.max(1)).next_multiple_of(16).max(16);
    let (len, base) = (dst.len(), SendPtr(dst.as_mut_ptr().cast::<f32>()));
    (0..n.div_ceil(per)).into_par_iter().for_each(|c| {
        let (c0, c1) = (c * per, ((c + 1) * per).min(n));
        let block = MatRef {
            data: &rhs.data[(c0 * rhs.cs).min(rhs.data.len())..],
            cols: c1 - c0,
            ..rhs
        };
        // SAFETY: block `c` writes only columns `[c0, c1)` of the rows of
        // `dst` (row stride n), disjoint from every other block's; with
        // `accumulate = false` nothing is read, so `dst` may be unfilled.
        unsafe {
            product(
                base.get().add(c0),
                len - c0,
                n,
                lhs,
                block,
                false,
                Parallelism::None,
            )
        };
    });
}

/// The product behind [`sgemm`] and [`sgemm_into`] on `dst_len` elements at
/// `dst`, rows `dst_rs` apart (shapes asserted).
///
/// # Safety
/// `dst` is valid for `dst_len` writes, and for reads when `accumulate`;
/// it does not overlap `lhs` or `rhs`.
unsafe fn product(
    dst: *mut f32,
    dst_len: usize,
    dst_rs: usize,
    lhs: MatRef<'_>,
    rhs: MatRef<'_>,
    accumulate: bool,
    par: Parallelism,
) {
    let (m, k, n) = (lhs.rows, lhs.cols, rhs.cols);
    assert_eq!(rhs.rows, k, "sgemm: inner dimensions differ");
    if m == 0 || n == 0 {
        return;
    }
    assert!(
        dst_rs >= n && dst_len >= (m - 1) * dst_rs + n,
        "sgemm: destination too small"
    );
    if k == 0 {
        if !accumulate {
            for i in 0..m {
                // SAFETY: row i's `n` elements lie inside the `dst_len`
                // elements at `dst` (asserted above)
                unsafe { std::ptr::write_bytes(dst.add(i * dst_rs), 0, n) };
            }
        }
        return;
    }
    assert!(lhs.max_index() < lhs.data.len(), "sgemm: lhs out of bounds");
    assert!(rhs.max_index() < rhs.data.len(), "sgemm: rhs out of bounds");
    // SAFETY: every index the product touches was bounds-checked above: dst is
    // m×n, rows `dst_rs` apart, inside the `dst_len` elements at `dst`, lhs and rhs stay
    // within their slices; the caller guarantees `dst` overlaps neither, and
    // with `accumulate = false` (`read_dst`) the GEMM never reads `dst`.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst,
            1,
            dst_rs as isize,
            accumulate,
            lhs.data.as_ptr(),
            lhs.cs as isize,
            lhs.rs as isize,
            rhs.data.as_ptr(),
            rhs.cs as isize,
            rhs.rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            par,
        );
    }
}
