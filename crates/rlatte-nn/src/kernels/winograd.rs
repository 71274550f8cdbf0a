//! Winograd F(2×2, 3×3) for the 3×3 stride-1 fp32 convolutions: forward,
//! input gradient and weight gradient, each as 16 matrix products in the
//! transformed domain plus cheap tile transforms (Lavin and Gray 2016, "Fast
//! Algorithms for Convolutional Neural Networks", arXiv:1509.09308).
//!
//! The output is cut into 2×2 tiles; tile `t` reads the 4×4 input window at
//! twice its tile coordinates. With `U = G·w·Gᵀ` (per input/output channel
//! pair), `V = Bᵀ·d·B` (per input channel and tile) and
//! `M[ξ] = Σ_ci U[ξ][co][ci]·V[ξ][ci][t]` for each of the 16 positions `ξ` of
//! the 4×4 transformed tile, the output tile is `Aᵀ·M·A`. That is 16
//! multiplications per tile, channel pair and 4 outputs where the direct
//! convolution needs 36: 2.25× fewer. The backward runs the adjoints of the
//! same linear maps: `dM = A·dY·Aᵀ`, `dV[ξ] = U[ξ]ᵀ·dM[ξ]` then
//! `dx += B·dV·Bᵀ` (overlapping windows add), and `dU[ξ] = Σ_t V·dMᵀ` then
//! `dw = Gᵀ·dU·G`. The 16 products go to the `gemm` crate.
//!
//! Layout, per sample: the input is copied into zero-padded planes per
//! channel (`2·tiles + 2` rows and columns), split into even and odd columns
//! so that the windows of consecutive tiles of a row are consecutive in
//! both halves and the transforms run over 8 tiles at once (AVX2) with
//! plain loads and stores; the output and input-gradient rows are
//! interleaved back the same way. The tiles are taken a few tile rows at a
//! time (about [`CHUNK_TILES`]), so the transformed input and the product of
//! a chunk stay in the L2 cache. Samples run in parallel (rayon),
//! weight-gradient partial sums per task.
//!
//! fp32 rounding differs from the direct kernels' by a few units in the last
//! place times the transforms' small constants (the tests bound it against
//! the im2col path and check the gradients by finite differences).

// the transforms are unsafe functions of raw pointers throughout, as the
// direct kernels are
#![allow(unsafe_op_in_unsafe_fn)]

use gemm::Parallelism;
use rayon::prelude::*;

use super::conv_cpu::{ConvGrads, GradMask};
use super::im2col::ConvGeom;
use super::isa::CpuIsa;
use super::sgemm::{sgemm, MatRef};
use super::SendPtr;

/// Positions of the 4×4 transformed tile.
const XI: usize = 16;

/// Tiles per chunk, about: 16 × 32 channels × 128 tiles × 4 B = 256 KB for
/// the transformed input and as much for the product.
const CHUNK_TILES: usize = 128;

/// Whether [`forward`] and [`backward`] take this geometry: 3×3, stride 1,
/// any padding, at least 8 channels in and out (below that the transforms
/// outweigh the saved products), and at least one sample per thread (the
/// samples are the parallelism).
pub(crate) fn supports(g: &ConvGeom) -> bool {
    g.k == 3
        && g.stride == 1
        && g.oh > 0
        && g.ow > 0
        && g.c_in >= 8
        && g.c_out >= 8
        && g.batch >= rayon::current_num_threads().max(1)
}

/// The tile grid of a geometry and its padded, column-split input planes.
#[derive(Debug, Clone, Copy)]
struct Tiles {
    /// Tile rows and columns.
    th: usize,
    tw: usize,
    /// Rows of the padded input plane (its columns: `2·tw + 2`, split into
    /// `tw + 1` even and `tw + 1` odd ones).
    hp: usize,
    /// Tile rows per chunk.
    rows: usize,
}

impl Tiles {
    fn new(g: &ConvGeom) -> Self {
        let (th, tw) = (g.oh.div_ceil(2), g.ow.div_ceil(2));
        Tiles {
            th,
            tw,
            hp: 2 * th + 2,
            rows: (CHUNK_TILES / tw).clamp(1, th),
        }
    }

    /// Columns of each half of a padded input row.
    fn half(&self) -> usize {
        self.tw + 1
    }

    /// Elements of one half-plane (even or odd columns) of a padded input.
    fn plane(&self) -> usize {
        self.hp * self.half()
    }

    /// Elements of one half-plane of an output gradient (`2·th` rows).
    fn dy_plane(&self) -> usize {
        2 * self.th * self.tw
    }

    /// The chunks: ranges of tile rows.
    fn chunks(&self) -> impl Iterator<Item = (usize, usize)> {
        let (th, rows) = (self.th, self.rows);
        (0..th.div_ceil(rows)).map(move |c| (c * rows, ((c + 1) * rows).min(th)))
    }
}

/// `G·s` for one column `s` of a 3×3 kernel (the weight transform).
#[inline(always)]
fn g3(s: [f32; 3]) -> [f32; 4] {
    [
        s[0],
        0.5 * (s[0] + s[1] + s[2]),
        0.5 * (s[0] - s[1] + s[2]),
        s[2],
    ]
}

/// `Gᵀ·s`: the adjoint of [`g3`].
#[inline(always)]
fn g3_adj(s: [f32; 4]) -> [f32; 3] {
    [
        s[0] + 0.5 * (s[1] + s[2]),
        0.5 * (s[1] - s[2]),
        0.5 * (s[1] + s[2]) + s[3],
    ]
}

/// `U[ξ][co][ci] = (G·w[co][ci]·Gᵀ)[ξ]` for `w: [c_out][c_in][3][3]`.
fn transform_weights(g: &ConvGeom, w: &[f32]) -> Vec<f32> {
    let (nco, nci) = (g.c_out, g.c_in);
    let mut u = vec![0.0f32; XI * nco * nci];
    for co in 0..nco {
        for ci in 0..nci {
            let k = &w[(co * nci + ci) * 9..][..9];
            // columns first: s[r][c] = (G·k)[r][c]
            let mut s = [[0.0f32; 3]; 4];
            for c in 0..3 {
                let col = g3([k[c], k[3 + c], k[6 + c]]);
                for r in 0..4 {
                    s[r][c] = col[r];
                }
            }
            for (r, row) in s.iter().enumerate() {
                for (q, v) in g3(*row).into_iter().enumerate() {
                    u[((r * 4 + q) * nco + co) * nci + ci] = v;
                }
            }
        }
    }
    u
}

/// `dw[co][ci] = Gᵀ·dU[·][ci][co]·G` for the summed `dU: [ξ][c_in][c_out]`.
fn weight_gradient(g: &ConvGeom, du: &[f32]) -> Vec<f32> {
    let (nco, nci) = (g.c_out, g.c_in);
    let mut dw = vec![0.0f32; nco * nci * 9];
    for co in 0..nco {
        for ci in 0..nci {
            let at = |xi: usize| du[(xi * nci + ci) * nco + co];
            // rows: t[r] = dU[r][·]·G (4 rows of 3)
            let mut t = [[0.0f32; 3]; 4];
            for (r, row) in t.iter_mut().enumerate() {
                *row = g3_adj([at(r * 4), at(r * 4 + 1), at(r * 4 + 2), at(r * 4 + 3)]);
            }
            let k = &mut dw[(co * nci + ci) * 9..][..9];
            for c in 0..3 {
                let col = g3_adj([t[0][c], t[1][c], t[2][c], t[3][c]]);
                for (r, v) in col.into_iter().enumerate() {
                    k[r * 3 + c] = v;
                }
            }
        }
    }
    dw
}

/// The few vector operations the tile transforms are written in: 8 lanes
/// ([`Avx2`]) for whole groups of tiles, one ([`One`]) for the rest.
///
/// # Safety
/// The functions of an implementation need its CPU features; pointers must
/// be valid for [`Lane::N`] (stores of two vectors: `2·N`) elements.
trait Lane: Copy {
    /// Lanes per vector.
    const N: usize;
    /// A vector of `N` f32.
    type V: Copy;
    unsafe fn load(p: *const f32) -> Self::V;
    unsafe fn store(p: *mut f32, v: Self::V);
    unsafe fn splat(x: f32) -> Self::V;
    unsafe fn add(a: Self::V, b: Self::V) -> Self::V;
    unsafe fn sub(a: Self::V, b: Self::V) -> Self::V;
    unsafe fn neg(a: Self::V) -> Self::V;
    unsafe fn relu(a: Self::V) -> Self::V;
    /// `p[2j] = e[j]`, `p[2j + 1] = o[j]` for the `2·N` elements at `p`.
    unsafe fn store_interleaved(p: *mut f32, e: Self::V, o: Self::V);
}

/// Scalar lanes: tails of rows, and CPUs without AVX2.
#[derive(Clone, Copy)]
struct One;

impl Lane for One {
    const N: usize = 1;
    type V = f32;
    #[inline(always)]
    unsafe fn load(p: *const f32) -> f32 {
        *p
    }
    #[inline(always)]
    unsafe fn store(p: *mut f32, v: f32) {
        *p = v
    }
    #[inline(always)]
    unsafe fn splat(x: f32) -> f32 {
        x
    }
    #[inline(always)]
    unsafe fn add(a: f32, b: f32) -> f32 {
        a + b
    }
    #[inline(always)]
    unsafe fn sub(a: f32, b: f32) -> f32 {
        a - b
    }
    #[inline(always)]
    unsafe fn neg(a: f32) -> f32 {
        -a
    }
    #[inline(always)]
    unsafe fn relu(a: f32) -> f32 {
        a.max(0.0)
    }
    #[inline(always)]
    unsafe fn store_interleaved(p: *mut f32, e: f32, o: f32) {
        *p = e;
        *p.add(1) = o;
    }
}

#[cfg(target_arch = "x86_64")]
#[allow(unsafe_op_in_unsafe_fn)]
mod avx2 {
    use std::arch::x86_64::*;

    /// 8 lanes of AVX2.
    #[derive(Clone, Copy)]
    pub(super) struct Avx2;

    impl super::Lane for Avx2 {
        const N: usize = 8;
        type V = __m256;
        #[inline(always)]
        unsafe fn load(p: *const f32) -> __m256 {
            _mm256_loadu_ps(p)
        }
        #[inline(always)]
        unsafe fn store(p: *mut f32, v: __m256) {
            _mm256_storeu_ps(p, v)
        }
        #[inline(always)]
        unsafe fn splat(x: f32) -> __m256 {
            _mm256_set1_ps(x)
        }
        #[inline(always)]
        unsafe fn add(a: __m256, b: __m256) -> __m256 {
            _mm256_add_ps(a, b)
        }
        #[inline(always)]
        unsafe fn sub(a: __m256, b: __m256) -> __m256 {
            _mm256_sub_ps(a, b)
        }
        #[inline(always)]
        unsafe fn neg(a: __m256) -> __m256 {
            _mm256_sub_ps(_mm256_setzero_ps(), a)
        }
        #[inline(always)]
        unsafe fn relu(a: __m256) -> __m256 {
            _mm256_max_ps(a, _mm256_setzero_ps())
        }
        #[inline(always)]
        unsafe fn store_interleaved(p: *mut f32, e: __m256, o: __m256) {
            // lo = e0 o0 e1 o1 | e4 o4 e5 o5, hi = e2 o2 e3 o3 | e6 o6 e7 o7
            let (lo, hi) = (_mm256_unpacklo_ps(e, o), _mm256_unpackhi_ps(e, o));
            _mm256_storeu_ps(p, _mm256_permute2f128_ps::<0x20>(lo, hi));
            _mm256_storeu_ps(p.add(8), _mm256_permute2f128_ps::<0x31>(lo, hi));
        }
    }
}

/// `by_lanes!(L, n, f(args…))`: `f::<L>(args…, 0, full)` over the whole
/// vectors of `0..n`, then `f::<One>(args…, full, n)` over the rest (the
/// tile functions take the range of tiles they cover as their last two
/// arguments).
macro_rules! by_lanes {
    ($lane:ty, $n:expr, $f:ident ( $($arg:expr),* )) => {{
        let n = $n;
        let full = n / <$lane as Lane>::N * <$lane as Lane>::N;
        $f::<$lane>($($arg,)* 0, full);
        $f::<One>($($arg,)* full, n);
    }};
}

/// One row of tiles of the input transform: for tiles `a..b` of the row
/// whose windows start at the even/odd half-rows `e[r]`, `o[r]`
/// (`r = 0..4`), `out[ξ][t] = (Bᵀ·d·B)[ξ]`.
#[inline(always)]
unsafe fn input_tiles<L: Lane>(
    e: [*const f32; 4],
    o: [*const f32; 4],
    out: [*mut f32; XI],
    a: usize,
    b: usize,
) {
    // no closures or `array::from_fn` here: they would not be inlined
    // into the caller's target features, and neither would the intrinsics
    let z = L::splat(0.0);
    let mut t = a;
    while t < b {
        // the window: column c of row r is e[t], o[t], e[t + 1], o[t + 1]
        let mut d = [[z; 4]; 4];
        for r in 0..4 {
            d[r][0] = L::load(e[r].add(t));
            d[r][1] = L::load(o[r].add(t));
            d[r][2] = L::load(e[r].add(t + 1));
            d[r][3] = L::load(o[r].add(t + 1));
        }
        // m = Bᵀ·d (mixing rows), then each row of m times B
        let mut m = [[z; 4]; 4];
        for c in 0..4 {
            m[0][c] = L::sub(d[0][c], d[2][c]);
            m[1][c] = L::add(d[1][c], d[2][c]);
            m[2][c] = L::sub(d[2][c], d[1][c]);
            m[3][c] = L::sub(d[1][c], d[3][c]);
        }
        for (r, m) in m.iter().enumerate() {
            L::store(out[r * 4].add(t), L::sub(m[0], m[2]));
            L::store(out[r * 4 + 1].add(t), L::add(m[1], m[2]));
            L::store(out[r * 4 + 2].add(t), L::sub(m[2], m[1]));
            L::store(out[r * 4 + 3].add(t), L::sub(m[1], m[3]));
        }
        t += L::N;
    }
}

/// The vectors at tile `t` of the 16 rows `p[ξ]`.
#[inline(always)]
unsafe fn load_rows<L: Lane>(p: [*const f32; XI], t: usize) -> [L::V; XI] {
    let mut v = [L::splat(0.0); XI];
    for (v, p) in v.iter_mut().zip(p) {
        *v = L::load(p.add(t));
    }
    v
}

/// One row of tiles of the output transform: for tiles `a..b`,
/// `relu?(Aᵀ·m·A + bias)` from `m[ξ][t]`, its two rows interleaved (even
/// and odd columns) into `y0` and `y1` at column `2t`.
#[inline(always)]
unsafe fn output_tiles<L: Lane>(
    m: [*const f32; XI],
    bias: f32,
    relu: bool,
    y: [*mut f32; 2],
    a: usize,
    b: usize,
) {
    let (bv, z) = (L::splat(bias), L::splat(0.0));
    let mut t = a;
    while t < b {
        let mv = load_rows::<L>(m, t);
        // the two rows of Aᵀ·m (Aᵀ on each column q)
        let mut r = [[z; 4]; 2];
        for q in 0..4 {
            r[0][q] = L::add(L::add(mv[q], mv[4 + q]), mv[8 + q]);
            r[1][q] = L::sub(L::sub(mv[4 + q], mv[8 + q]), mv[12 + q]);
        }
        for (r, &yr) in r.iter().zip(&y) {
            let mut even = L::add(L::add(L::add(r[0], r[1]), r[2]), bv);
            let mut odd = L::add(L::sub(L::sub(r[1], r[2]), r[3]), bv);
            if relu {
                even = L::relu(even);
                odd = L::relu(odd);
            }
            L::store_interleaved(yr.add(2 * t), even, odd);
        }
        t += L::N;
    }
}

/// One row of tiles of the output-gradient transform: for tiles `a..b`,
/// `out[ξ][t] = (A·dY·Aᵀ)[ξ]` from the even/odd half-rows of the tile's two
/// gradient rows (`y[0]`, `y[1]`: even and odd of the first row; `y[2]`,
/// `y[3]` of the second).
#[inline(always)]
unsafe fn output_grad_tiles<L: Lane>(y: [*const f32; 4], out: [*mut f32; XI], a: usize, b: usize) {
    let mut t = a;
    while t < b {
        let (y00, y01, y10, y11) = (
            L::load(y[0].add(t)),
            L::load(y[1].add(t)),
            L::load(y[2].add(t)),
            L::load(y[3].add(t)),
        );
        // A on the columns: p[r] = (column 0, column 1) of row r of A·dY
        let p = [
            (y00, y01),
            (L::add(y00, y10), L::add(y01, y11)),
            (L::sub(y00, y10), L::sub(y01, y11)),
            (L::neg(y10), L::neg(y11)),
        ];
        for (r, (p0, p1)) in p.into_iter().enumerate() {
            L::store(out[r * 4].add(t), p0);
            L::store(out[r * 4 + 1].add(t), L::add(p0, p1));
            L::store(out[r * 4 + 2].add(t), L::sub(p0, p1));
            L::store(out[r * 4 + 3].add(t), L::neg(p1));
        }
        t += L::N;
    }
}

/// One row of tiles of the input-gradient scatter: for tiles `a..b`,
/// `dx += B·dv·Bᵀ` from `dv[ξ][t]` into the even/odd half-rows `e[r]`,
/// `o[r]` of the window (overlapping windows add, in order).
#[inline(always)]
unsafe fn scatter_tiles<L: Lane>(
    dv: [*const f32; XI],
    e: [*mut f32; 4],
    o: [*mut f32; 4],
    a: usize,
    b: usize,
) {
    let z = L::splat(0.0);
    let mut t = a;
    while t < b {
        let v = load_rows::<L>(dv, t);
        // the row transform's adjoint: er[r][c]
        let mut er = [[z; 4]; 4];
        for r in 0..4 {
            let (v0, v1, v2, v3) = (v[4 * r], v[4 * r + 1], v[4 * r + 2], v[4 * r + 3]);
            er[r][0] = v0;
            er[r][1] = L::add(L::sub(v1, v2), v3);
            er[r][2] = L::sub(L::add(v1, v2), v0);
            er[r][3] = L::neg(v3);
        }
        for r in 0..4 {
            // the column transform's adjoint: row r of the window's gradient
            let mut dd = [z; 4];
            for c in 0..4 {
                dd[c] = match r {
                    0 => er[0][c],
                    1 => L::add(L::sub(er[1][c], er[2][c]), er[3][c]),
                    2 => L::sub(L::add(er[1][c], er[2][c]), er[0][c]),
                    _ => L::neg(er[3][c]),
                };
            }
            // in order: the second pair overlaps the first by all but a lane
            for (p, v) in [
                (e[r].add(t), dd[0]),
                (o[r].add(t), dd[1]),
                (e[r].add(t + 1), dd[2]),
                (o[r].add(t + 1), dd[3]),
            ] {
                L::store(p, L::add(L::load(p), v));
            }
        }
        t += L::N;
    }
}

/// `dst[2j] = e[j]`, `dst[2j + 1] = o[j]` for the `n` elements of `dst`.
#[inline(always)]
unsafe fn interleave<L: Lane>(e: *const f32, o: *const f32, dst: *mut f32, n: usize) {
    let mut j = 0;
    while 2 * (j + L::N) <= n {
        L::store_interleaved(dst.add(2 * j), L::load(e.add(j)), L::load(o.add(j)));
        j += L::N;
    }
    for c in 2 * j..n {
        *dst.add(c) = if c.is_multiple_of(2) {
            *e.add(c / 2)
        } else {
            *o.add(c / 2)
        };
    }
}

/// `e[j] = src[2j]`, `o[j] = src[2j + 1]` (zero past `src`), `e` and `o` of
/// `⌈src.len() / 2⌉` elements.
fn split_row(isa: CpuIsa, src: &[f32], e: &mut [f32], o: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        super::direct::deinterleave(isa, src, e, o)
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = isa;
        for (j, (pe, po)) in e.iter_mut().zip(o.iter_mut()).enumerate() {
            *pe = src[2 * j];
            *po = src.get(2 * j + 1).copied().unwrap_or(0.0);
        }
    }
}

/// What every sample of one op shares.
struct Job<'a> {
    g: &'a ConvGeom,
    t: Tiles,
    isa: CpuIsa,
    /// `U[ξ][co][ci]` (empty when not needed).
    u: &'a [f32],
}

/// Scratch of one task, kept across its samples (padding stays zero: only
/// the interior is written).
struct Scratch {
    /// Padded input, even and odd columns: `[c_in][hp][tw + 1]` each.
    xe: Vec<f32>,
    xo: Vec<f32>,
    /// A chunk's transformed input (or its gradient), `[ξ][c_in][tiles]`.
    v: Vec<f32>,
    /// A chunk's product (or the output gradient's transform), `[ξ][c_out][tiles]`.
    m: Vec<f32>,
    /// Two output rows of whole tiles (forward); one masked gradient row
    /// (backward).
    row: Vec<f32>,
    /// The masked output gradient, even and odd columns, `[c_out][2·th][tw]`
    /// each (backward).
    ye: Vec<f32>,
    yo: Vec<f32>,
    /// The padded input gradient, even and odd columns (backward, with `dx`).
    dxe: Vec<f32>,
    dxo: Vec<f32>,
}

impl Scratch {
    fn new(job: &Job<'_>, backward: bool, dx: bool) -> Self {
        let (g, t) = (job.g, &job.t);
        let chunk = t.rows * t.tw;
        let sized = |on: bool, n: usize| vec![0.0f32; if on { n } else { 0 }];
        Scratch {
            xe: vec![0.0; g.c_in * t.plane()],
            xo: vec![0.0; g.c_in * t.plane()],
            v: vec![0.0; XI * g.c_in * chunk],
            m: vec![0.0; XI * g.c_out * chunk],
            row: vec![0.0; 4 * t.tw],
            ye: sized(backward, g.c_out * t.dy_plane()),
            yo: sized(backward, g.c_out * t.dy_plane()),
            dxe: sized(dx, g.c_in * t.plane()),
            dxo: sized(dx, g.c_in * t.plane()),
        }
    }
}

/// Where the columns of an input row sit in the padded even/odd halves:
/// input column `c` is padded column `c + pad`, so with an even `pad` the
/// even input columns land in the even half (`true`), with an odd one in the
/// odd half (`false`); and the offsets of input columns 0 (or 1) in the even
/// and in the odd half.
fn column_split(pad: usize) -> (bool, usize, usize) {
    if pad.is_multiple_of(2) {
        (true, pad / 2, pad / 2)
    } else {
        (false, pad.div_ceil(2), pad / 2)
    }
}

/// The input sample `[c_in][h][w]` into the padded even/odd planes.
fn split_input(job: &Job<'_>, x: &[f32], xe: &mut [f32], xo: &mut [f32]) {
    let (g, t) = (job.g, &job.t);
    let (half, pad, cw) = (t.half(), g.pad, g.w.div_ceil(2));
    let (first, e_off, o_off) = column_split(pad);
    for ci in 0..g.c_in {
        for i in 0..g.h {
            let src = &x[(ci * g.h + i) * g.w..][..g.w];
            let row = ci * t.plane() + (i + pad) * half;
            let (e, o) = (&mut xe[row..][..half], &mut xo[row..][..half]);
            if first {
                split_row(job.isa, src, &mut e[e_off..][..cw], &mut o[o_off..][..cw]);
            } else {
                split_row(job.isa, src, &mut o[o_off..][..cw], &mut e[e_off..][..cw]);
            }
        }
    }
}

/// The input transform of the tiles of rows `ty0..ty1` into `v`.
#[inline(always)]
unsafe fn transform_input<L: Lane>(job: &Job<'_>, s: &mut Scratch, (ty0, ty1): (usize, usize)) {
    let (g, t) = (job.g, &job.t);
    let (nt, half) = ((ty1 - ty0) * t.tw, t.half());
    let (xe, xo, v) = (s.xe.as_ptr(), s.xo.as_ptr(), s.v.as_mut_ptr());
    for ci in 0..g.c_in {
        for ty in ty0..ty1 {
            let base = ci * t.plane() + 2 * ty * half;
            let e = std::array::from_fn(|r| xe.add(base + r * half));
            let o = std::array::from_fn(|r| xo.add(base + r * half));
            let out = std::array::from_fn(|xi| v.add((xi * g.c_in + ci) * nt + (ty - ty0) * t.tw));
            by_lanes!(L, t.tw, input_tiles(e, o, out));
        }
    }
}

/// One sample's forward: `ys = relu?(conv(xs) + bias)`.
#[inline(always)]
unsafe fn sample_forward<L: Lane>(
    job: &Job<'_>,
    s: &mut Scratch,
    xs: &[f32],
    bias: &[f32],
    relu: bool,
    ys: &mut [f32],
) {
    let (g, t) = (job.g, &job.t);
    let (nci, nco, u) = (g.c_in, g.c_out, job.u);
    split_input(job, xs, &mut s.xe, &mut s.xo);
    for rows in t.chunks() {
        let nt = (rows.1 - rows.0) * t.tw;
        transform_input::<L>(job, s, rows);
        let v = &s.v;
        products(
            &mut s.m,
            nco * nt,
            |xi| MatRef::row_major(&u[xi * nco * nci..][..nco * nci], nco, nci),
            |xi| MatRef::row_major(&v[xi * nci * nt..][..nci * nt], nci, nt),
            false,
        );
        let (m, row) = (s.m.as_ptr(), s.row.as_mut_ptr());
        for (co, &b) in bias.iter().enumerate().take(nco) {
            for ty in rows.0..rows.1 {
                let inp =
                    std::array::from_fn(|xi| m.add((xi * nco + co) * nt + (ty - rows.0) * t.tw));
                let y = [row, row.add(2 * t.tw)];
                by_lanes!(L, t.tw, output_tiles(inp, b, relu, y));
                for a in 0..2 {
                    let i = 2 * ty + a;
                    if i < g.oh {
                        let dst = &mut ys[(co * g.oh + i) * g.ow..][..g.ow];
                        dst.copy_from_slice(&s.row[2 * a * t.tw..][..g.ow]);
                    }
                }
            }
        }
    }
}

/// The 16 products `dst[ξ] = lhs[ξ]·rhs[ξ]` of one chunk.
fn products<'a>(
    dst: &mut [f32],
    dst_len: usize,
    lhs: impl Fn(usize) -> MatRef<'a>,
    rhs: impl Fn(usize) -> MatRef<'a>,
    accumulate: bool,
) {
    for (xi, d) in dst.chunks_exact_mut(dst_len).take(XI).enumerate() {
        sgemm(d, lhs(xi), rhs(xi), accumulate, Parallelism::None);
    }
}

/// Per-task sums of the backward: `dU[ξ][ci][co]` and the bias gradient.
struct Partial {
    du: Vec<f32>,
    db: Vec<f64>,
}

/// One sample's backward: adds its weight and bias gradients to `p` and
/// writes its input gradient to `dxs` (when asked for).
#[allow(clippy::too_many_arguments)]
#[inline(always)]
unsafe fn sample_backward<L: Lane>(
    job: &Job<'_>,
    s: &mut Scratch,
    p: &mut Partial,
    xs: &[f32],
    ys: &[f32],
    dys: &[f32],
    relu: bool,
    need: GradMask,
    dxs: Option<&mut [f32]>,
) {
    let (g, t) = (job.g, &job.t);
    let (nci, nco, u) = (g.c_in, g.c_out, job.u);
    let (tw, half, cw) = (t.tw, t.half(), g.ow.div_ceil(2));
    // the masked output gradient, split into even and odd columns
    for co in 0..nco {
        let mut sum = 0.0f64;
        for i in 0..g.oh {
            let k = (co * g.oh + i) * g.ow;
            let (dy, y) = (&dys[k..][..g.ow], &ys[k..][..g.ow]);
            let row = &mut s.row[..g.ow];
            for ((r, &d), &v) in row.iter_mut().zip(dy).zip(y) {
                *r = if relu && v <= 0.0 { 0.0 } else { d };
            }
            sum += f64::from(row.iter().sum::<f32>());
            let at = co * t.dy_plane() + i * tw;
            split_row(job.isa, row, &mut s.ye[at..][..cw], &mut s.yo[at..][..cw]);
        }
        p.db[co] += sum;
    }
    if !(need.dx || need.dw) {
        return;
    }
    if need.dw {
        split_input(job, xs, &mut s.xe, &mut s.xo);
    }
    if need.dx {
        s.dxe.fill(0.0);
        s.dxo.fill(0.0);
    }
    for rows in t.chunks() {
        let nt = (rows.1 - rows.0) * tw;
        let (ye, yo, mp) = (s.ye.as_ptr(), s.yo.as_ptr(), s.m.as_mut_ptr());
        for co in 0..nco {
            for ty in rows.0..rows.1 {
                let r0 = co * t.dy_plane() + 2 * ty * tw;
                let y = [ye.add(r0), yo.add(r0), ye.add(r0 + tw), yo.add(r0 + tw)];
                let out =
                    std::array::from_fn(|xi| mp.add((xi * nco + co) * nt + (ty - rows.0) * tw));
                by_lanes!(L, tw, output_grad_tiles(y, out));
            }
        }
        if need.dw {
            transform_input::<L>(job, s, rows);
            let (v, m) = (&s.v, &s.m);
            // dU[ξ] (ci × co) += V[ξ] (ci × nt) · dM[ξ]ᵀ (nt × co)
            products(
                &mut p.du,
                nci * nco,
                |xi| MatRef::row_major(&v[xi * nci * nt..][..nci * nt], nci, nt),
                |xi| MatRef::row_major(&m[xi * nco * nt..][..nco * nt], nco, nt).t(),
                true,
            );
        }
        if need.dx {
            let m = &s.m;
            // dV[ξ] (ci × nt) = U[ξ]ᵀ (ci × co) · dM[ξ] (co × nt)
            products(
                &mut s.v,
                nci * nt,
                |xi| MatRef::row_major(&u[xi * nco * nci..][..nco * nci], nco, nci).t(),
                |xi| MatRef::row_major(&m[xi * nco * nt..][..nco * nt], nco, nt),
                false,
            );
            let (v, dxe, dxo) = (s.v.as_ptr(), s.dxe.as_mut_ptr(), s.dxo.as_mut_ptr());
            for ci in 0..nci {
                for ty in rows.0..rows.1 {
                    let base = ci * t.plane() + 2 * ty * half;
                    let dv =
                        std::array::from_fn(|xi| v.add((xi * nci + ci) * nt + (ty - rows.0) * tw));
                    let e = std::array::from_fn(|r| dxe.add(base + r * half));
                    let o = std::array::from_fn(|r| dxo.add(base + r * half));
                    by_lanes!(L, tw, scatter_tiles(dv, e, o));
                }
            }
        }
    }
    if let Some(dxs) = dxs {
        // the padded planes' interior, interleaved back into input rows
        let pad = g.pad;
        let (first, e_off, o_off) = column_split(pad);
        for ci in 0..nci {
            for i in 0..g.h {
                let row = ci * t.plane() + (i + pad) * half;
                let (e, o) = (
                    s.dxe.as_ptr().add(row + e_off),
                    s.dxo.as_ptr().add(row + o_off),
                );
                let dst = dxs[(ci * g.h + i) * g.w..][..g.w].as_mut_ptr();
                if first {
                    interleave::<L>(e, o, dst, g.w);
                } else {
                    interleave::<L>(o, e, dst, g.w);
                }
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn sample_forward_avx2(
    job: &Job<'_>,
    s: &mut Scratch,
    xs: &[f32],
    bias: &[f32],
    relu: bool,
    ys: &mut [f32],
) {
    sample_forward::<avx2::Avx2>(job, s, xs, bias, relu, ys)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn sample_backward_avx2(
    job: &Job<'_>,
    s: &mut Scratch,
    p: &mut Partial,
    xs: &[f32],
    ys: &[f32],
    dys: &[f32],
    relu: bool,
    need: GradMask,
    dxs: Option<&mut [f32]>,
) {
    sample_backward::<avx2::Avx2>(job, s, p, xs, ys, dys, relu, need, dxs)
}

/// Whether the AVX2 transforms may run at `isa` on this CPU.
fn avx2_at(isa: CpuIsa) -> bool {
    cfg!(target_arch = "x86_64") && isa.min(super::isa::detected_cpu_isa()) >= CpuIsa::Avx2
}

/// `relu?(conv(x, w) + b)` for the whole batch, `[batch, c_out, oh, ow]`,
/// the transforms at the vector level `isa` (lowered to what the CPU has).
pub(crate) fn forward(
    isa: CpuIsa,
    g: &ConvGeom,
    x: &[f32],
    w: &[f32],
    b: &[f32],
    relu: bool,
) -> Vec<f32> {
    let u = transform_weights(g, w);
    let job = Job {
        g,
        t: Tiles::new(g),
        isa,
        u: &u,
    };
    let mut y = super::par_filled(g.batch * g.out_len(), 0.0f32);
    let vector = avx2_at(isa);
    y.par_chunks_mut(g.out_len())
        .zip(x.par_chunks(g.in_len()))
        .for_each_init(
            || Scratch::new(&job, false, false),
            |s, (ys, xs)| {
                // SAFETY: AVX2 and FMA checked by `avx2_at`; the scratch
                // buffers are sized for this geometry by `Scratch::new`
                #[cfg(target_arch = "x86_64")]
                if vector {
                    return unsafe { sample_forward_avx2(&job, s, xs, b, relu, ys) };
                }
                let _ = vector;
                unsafe { sample_forward::<One>(&job, s, xs, b, relu, ys) }
            },
        );
    y
}

/// Gradients of [`forward`] (`y` is its output, for the ReLU mask), as
/// requested by `need`, the transforms at the vector level `isa`.
#[allow(clippy::too_many_arguments)]
pub(crate) fn backward(
    isa: CpuIsa,
    g: &ConvGeom,
    x: &[f32],
    w: &[f32],
    y: &[f32],
    dy: &[f32],
    relu: bool,
    need: GradMask,
) -> ConvGrads {
    let (nci, nco) = (g.c_in, g.c_out);
    let u = if need.dx {
        transform_weights(g, w)
    } else {
        Vec::new()
    };
    let job = Job {
        g,
        t: Tiles::new(g),
        isa,
        u: &u,
    };
    let mut dx = if need.dx {
        super::par_filled(g.batch * g.in_len(), 0.0f32)
    } else {
        Vec::new()
    };
    let dx_ptr = SendPtr(dx.as_mut_ptr());
    let vector = avx2_at(isa);
    let partial = (0..g.batch)
        .into_par_iter()
        .fold(
            || {
                let p = Partial {
                    du: vec![0.0; if need.dw { XI * nci * nco } else { 0 }],
                    db: vec![0.0; nco],
                };
                (p, Scratch::new(&job, true, need.dx))
            },
            |(mut p, mut s), n| {
                let (xs, ys, dys) = (
                    &x[n * g.in_len()..][..g.in_len()],
                    &y[n * g.out_len()..][..g.out_len()],
                    &dy[n * g.out_len()..][..g.out_len()],
                );
                // SAFETY: sample n's slice of `dx`, written by this task only
                let dxs = need.dx.then(|| unsafe {
                    std::slice::from_raw_parts_mut(dx_ptr.get().add(n * g.in_len()), g.in_len())
                });
                // SAFETY: as in `forward`
                #[cfg(target_arch = "x86_64")]
                if vector {
                    unsafe {
                        sample_backward_avx2(&job, &mut s, &mut p, xs, ys, dys, relu, need, dxs)
                    };
                    return (p, s);
                }
                let _ = vector;
                unsafe {
                    sample_backward::<One>(&job, &mut s, &mut p, xs, ys, dys, relu, need, dxs)
                };
                (p, s)
            },
        )
        .map(|(p, _)| p)
        .reduce_with(|mut a, b| {
            a.du.iter_mut().zip(&b.du).for_each(|(x, y)| *x += y);
            a.db.iter_mut().zip(&b.db).for_each(|(x, y)| *x += y);
            a
        });
    let p = partial.unwrap_or(Partial {
        du: vec![0.0; XI * nci * nco],
        db: vec![0.0; nco],
    });
    ConvGrads {
        dx: need.dx.then_some(dx),
        dw: need.dw.then(|| weight_gradient(g, &p.du)),
        db: need.db.then(|| p.db.iter().map(|&v| v as f32).collect()),
    }
}

#[cfg(test)]
mod tests {
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::super::conv_cpu;
    use super::super::isa::CpuIsa;
    use super::*;

    use crate::test_util::{max_rel_err as rel, uniform_vec as random};

    /// The vector levels of the transforms this CPU runs: scalar, and AVX2
    /// where it has it.
    fn levels() -> Vec<CpuIsa> {
        let mut v = vec![CpuIsa::Portable];
        if avx2_at(CpuIsa::Avx2) {
            v.push(CpuIsa::Avx2);
        }
        v
    }

    const ALL: GradMask = GradMask {
        dx: true,
        dw: true,
        db: true,
    };

    /// Forward and every gradient against the im2col path (itself checked
    /// against candle and by finite differences), on random shapes: odd and
    /// even sizes (edge tiles cut), padding 0–2, widths unlike heights,
    /// channel counts below and above the transforms' chunking, batch 1–3.
    #[test]
    fn matches_the_im2col_path_on_random_shapes() {
        for isa in levels() {
            let mut rng = ChaCha8Rng::seed_from_u64(2026);
            for i in 0..40 {
                let pad = rng.gen_range(0..=2usize);
                let h = rng.gen_range(3usize.saturating_sub(2 * pad).max(1)..=23);
                let w = rng.gen_range(3usize.saturating_sub(2 * pad).max(1)..=30);
                let batch = rng.gen_range(1..=3);
                let (c_in, c_out) = (rng.gen_range(1..=13), rng.gen_range(1..=17));
                let Some(g) = ConvGeom::new(batch, c_in, h, w, c_out, 3, 1, pad) else {
                    continue;
                };
                let x = random(&mut rng, batch * g.in_len());
                let wt = random(&mut rng, c_out * c_in * 9);
                let b = random(&mut rng, c_out);
                let relu = rng.gen_bool(0.5);
                let y_ref = conv_cpu::forward(CpuIsa::Portable, &g, &x, &wt, &b, relu);
                let y = forward(isa, &g, &x, &wt, &b, relu);
                let e = rel(&y, &y_ref);
                assert!(e <= 2e-6, "{i} {g:?}: forward rel err {e}");
                let dy = random(&mut rng, batch * g.out_len());
                let r = conv_cpu::backward(CpuIsa::Portable, &g, &x, &wt, &y_ref, &dy, relu, ALL);
                let d = backward(isa, &g, &x, &wt, &y_ref, &dy, relu, ALL);
                for (name, a, b) in [
                    ("dx", &d.dx, r.dx),
                    ("dw", &d.dw, r.dw),
                    ("db", &d.db, r.db),
                ] {
                    let e = rel(a.as_ref().unwrap(), &b.unwrap());
                    assert!(e <= 5e-6, "{i} {g:?}: {name} rel err {e}");
                }
                // each gradient alone is the same as with the others
                for need in [
                    GradMask {
                        dx: true,
                        dw: false,
                        db: false,
                    },
                    GradMask {
                        dx: false,
                        dw: true,
                        db: false,
                    },
                    GradMask {
                        dx: false,
                        dw: false,
                        db: true,
                    },
                ] {
                    let alone = backward(isa, &g, &x, &wt, &y_ref, &dy, relu, need);
                    assert_eq!(alone.dx.is_some(), need.dx);
                    assert_eq!(alone.dw.is_some(), need.dw);
                    assert_eq!(alone.db.is_some(), need.db);
                    for (a, b) in [(alone.dx, &d.dx), (alone.dw, &d.dw), (alone.db, &d.db)] {
                        if let Some(a) = a {
                            assert_eq!(&a, b.as_ref().unwrap(), "{i}: {need:?}");
                        }
                    }
                }
            }
        }
    }

    /// The encoders' full-size layer (32 → 32 channels, 41×41, batch 4):
    /// several chunks of tile rows per sample and an odd output (39×39).
    #[test]
    fn matches_the_im2col_path_on_the_encoder_layer() {
        for isa in levels() {
            let mut rng = ChaCha8Rng::seed_from_u64(41);
            let g = ConvGeom::new(4, 32, 41, 41, 32, 3, 1, 0).unwrap();
            assert!(Tiles::new(&g).chunks().count() > 1);
            let x = random(&mut rng, g.batch * g.in_len());
            let wt: Vec<f32> = random(&mut rng, 32 * 32 * 9)
                .iter()
                .map(|v| v * 0.1)
                .collect();
            let b = random(&mut rng, 32);
            let y_ref = conv_cpu::forward(CpuIsa::Portable, &g, &x, &wt, &b, true);
            let y = forward(isa, &g, &x, &wt, &b, true);
            assert!(rel(&y, &y_ref) <= 2e-6, "{}", rel(&y, &y_ref));
            let dy = random(&mut rng, g.batch * g.out_len());
            let r = conv_cpu::backward(CpuIsa::Portable, &g, &x, &wt, &y_ref, &dy, true, ALL);
            let d = backward(isa, &g, &x, &wt, &y_ref, &dy, true, ALL);
            for (name, a, b) in [("dx", d.dx, r.dx), ("dw", d.dw, r.dw), ("db", d.db, r.db)] {
                let e = rel(&a.unwrap(), &b.unwrap());
                assert!(e <= 5e-6, "{name} rel err {e}");
            }
        }
    }

    /// Central finite differences of `L = Σ r ⊙ conv(x, w) + b` (no ReLU, so
    /// `L` is linear in each input and the differences are exact up to
    /// rounding) against the backward, at random coordinates of x, w and b.
    #[test]
    fn gradients_match_finite_differences() {
        for isa in levels() {
            let mut rng = ChaCha8Rng::seed_from_u64(7);
            for pad in [0usize, 1] {
                let g = ConvGeom::new(2, 5, 9, 8, 6, 3, 1, pad).unwrap();
                let x = random(&mut rng, g.batch * g.in_len());
                let wt = random(&mut rng, g.c_out * g.c_in * 9);
                let b = random(&mut rng, g.c_out);
                let r = random(&mut rng, g.batch * g.out_len());
                let loss = |x: &[f32], w: &[f32], b: &[f32]| -> f64 {
                    forward(isa, &g, x, w, b, false)
                        .iter()
                        .zip(&r)
                        .map(|(y, r)| f64::from(*y) * f64::from(*r))
                        .sum()
                };
                let y = forward(isa, &g, &x, &wt, &b, false);
                let d = backward(isa, &g, &x, &wt, &y, &r, false, ALL);
                let eps = 0.25f32;
                let fd = |which: usize, k: usize| -> f64 {
                    let (mut xp, mut wp, mut bp) = (x.clone(), wt.clone(), b.clone());
                    let (mut xm, mut wm, mut bm) = (x.clone(), wt.clone(), b.clone());
                    match which {
                        0 => (xp[k] += eps, xm[k] -= eps),
                        1 => (wp[k] += eps, wm[k] -= eps),
                        _ => (bp[k] += eps, bm[k] -= eps),
                    };
                    (loss(&xp, &wp, &bp) - loss(&xm, &wm, &bm)) / (2.0 * f64::from(eps))
                };
                for (which, grad) in [(0, d.dx.unwrap()), (1, d.dw.unwrap()), (2, d.db.unwrap())] {
                    for _ in 0..12 {
                        let k = rng.gen_range(0..grad.len());
                        let (num, ana) = (fd(which, k), f64::from(grad[k]));
                        assert!(
                            (num - ana).abs() <= 1e-4 * (1.0 + ana.abs()),
                            "pad {pad}, input {which}, index {k}: {num} vs {ana}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn supports_only_3x3_stride_1_with_enough_channels_and_samples() {
        let threads = rayon::current_num_threads().max(1);
        let ok = |b, ci, co, k, s| {
            ConvGeom::new(b, ci, 20, 20, co, k, s, 0).is_some_and(|g| supports(&g))
        };
        assert!(ok(threads, 8, 8, 3, 1));
        assert!(ok(4 * threads, 32, 32, 3, 1));
        assert!(!ok(threads, 8, 8, 3, 2));
        assert!(!ok(threads, 8, 8, 5, 1));
        assert!(!ok(threads, 7, 8, 3, 1));
        assert!(!ok(threads, 8, 7, 3, 1));
        if threads > 1 {
            assert!(!ok(threads - 1, 8, 8, 3, 1));
        }
    }
}
