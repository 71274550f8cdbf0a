//! Fused spatial-softmax attention: `softmax_HW(q ⊙ k) ⊙ v` in one pass per
//! (sample, channel) row, forward and backward, instead of the ~7 forward and
//! ~20 backward elementwise ops (each a full pass over a `[B, C, H, W]` map)
//! that the composed version records.
//!
//! [`softmax_product`] is the entry point. `k` and `v` are optional, which
//! covers every R-LAtte variant: `softmax(q ⊙ k) ⊙ v` (full), `softmax(q ⊙ k)`
//! (Hadamard before the softmax), `softmax(q) ⊙ v` (Hadamard after). On the
//! CPU with f32 or f64 tensors it runs a candle custom op; elsewhere (CUDA,
//! other dtypes) it falls back to [`reference_softmax_product`], built from
//! candle's own ops, so results agree everywhere.
//!
//! Backward, per row with `A = softmax(s)`, `s = q ⊙ k` and output gradient
//! `g`: `gA = g ⊙ v`, `gv = g ⊙ A`, `gs = A ⊙ (gA − Σ gA ⊙ A)`,
//! `gq = gs ⊙ k`, `gk = gs ⊙ q`. `A` is recomputed from `q` and `k` rather
//! than stored.

use candle_core::{
    CpuStorage, CustomOp2, CustomOp3, DType, Error, Layout, Result, Shape, Storage, Tensor,
};
use rayon::prelude::*;

use crate::kernels::par_filled;
use crate::spatial_softmax::spatial_softmax;

/// `softmax_HW(q ⊙ k) ⊙ v` for maps `[B, C, H, W]` of one shape; the softmax
/// runs over the H·W positions of each sample and channel. `k = None` means
/// `softmax(q)`, `v = None` means no product after the softmax.
/// Differentiable with respect to every input.
pub fn softmax_product(q: &Tensor, k: Option<&Tensor>, v: Option<&Tensor>) -> Result<Tensor> {
    let (_, _, h, w) = q.dims4()?;
    for t in k.iter().chain(v.iter()) {
        if t.dims() != q.dims() {
            return Err(Error::Msg(format!(
                "softmax_product: shapes differ: q {:?}, got {:?}",
                q.dims(),
                t.dims()
            )));
        }
    }
    let fused = q.device().is_cpu()
        && matches!(q.dtype(), DType::F32 | DType::F64)
        && k.iter().chain(v.iter()).all(|t| t.dtype() == q.dtype());
    if !fused {
        return reference_softmax_product(q, k, v);
    }
    let op = SoftmaxProduct {
        n: h * w,
        has_k: k.is_some(),
        has_v: v.is_some(),
    };
    // candle records the backward only when some input tracks gradients;
    // the output has q's shape
    let q_c = q.contiguous()?;
    match (k, v) {
        (Some(k), Some(v)) => q_c.apply_op3(&k.contiguous()?, &v.contiguous()?, op),
        (Some(k), None) => q_c.apply_op2(&k.contiguous()?, op),
        (None, Some(v)) => q_c.apply_op2(&v.contiguous()?, op),
        (None, None) => reference_softmax_product(q, None, None),
    }
}

/// [`softmax_product`] from candle's own ops (the fallback, and the
/// reference the fused op is tested against).
pub fn reference_softmax_product(
    q: &Tensor,
    k: Option<&Tensor>,
    v: Option<&Tensor>,
) -> Result<Tensor> {
    let s = match k {
        Some(k) => q.mul(k)?,
        None => q.clone(),
    };
    let a = spatial_softmax(&s)?;
    match v {
        Some(v) => a.mul(v),
        None => Ok(a),
    }
}

/// The custom op: rows of `n` positions; which of k, v are present.
#[derive(Debug, Clone, Copy)]
struct SoftmaxProduct {
    n: usize,
    has_k: bool,
    has_v: bool,
}

/// Float types the fused ops run on.
pub(crate) trait Real:
    Copy
    + Send
    + Sync
    + PartialOrd
    + std::ops::Mul<Output = Self>
    + std::ops::Sub<Output = Self>
    + std::ops::Add<Output = Self>
    + std::ops::Div<Output = Self>
    + 'static
{
    const ZERO: Self;
    const ONE: Self;
    const NEG_INF: Self;
    const NAN: Self;
    fn exp(self) -> Self;
    /// `a[i] = exp(a[i] − m)` for every element; returns `Σ a[i]`.
    fn exp_shifted_sum(a: &mut [Self], m: Self) -> Self {
        let mut z = Self::ZERO;
        for x in a.iter_mut() {
            *x = (*x - m).exp();
            z = z + *x;
        }
        z
    }
    /// The largest element (−∞ for an empty slice).
    fn max_of(a: &[Self]) -> Self {
        a.iter()
            .fold(Self::NEG_INF, |m, &x| if x > m { x } else { m })
    }
}

impl Real for f32 {
    const ZERO: Self = 0.0;
    const ONE: Self = 1.0;
    const NEG_INF: Self = f32::NEG_INFINITY;
    const NAN: Self = f32::NAN;
    fn exp(self) -> Self {
        f32::exp(self)
    }
    fn exp_shifted_sum(a: &mut [Self], m: Self) -> Self {
        crate::kernels::fast_exp::exp_shifted_sum(a, m)
    }
    fn max_of(a: &[Self]) -> Self {
        crate::kernels::fast_exp::max_of(a)
    }
}

impl Real for f64 {
    const ZERO: Self = 0.0;
    const ONE: Self = 1.0;
    const NEG_INF: Self = f64::NEG_INFINITY;
    const NAN: Self = f64::NAN;
    fn exp(self) -> Self {
        f64::exp(self)
    }
}

/// `a[i] = softmax(q ⊙ k)[i]` for one row (k optional).
pub(crate) fn softmax_row<T: Real>(q: &[T], k: Option<&[T]>, a: &mut [T]) {
    match k {
        Some(k) => a
            .iter_mut()
            .zip(q.iter().zip(k))
            .for_each(|(a, (&q, &k))| *a = q * k),
        None => a.copy_from_slice(q),
    }
    let m = T::max_of(a);
    let z = T::exp_shifted_sum(a, m);
    let inv = T::ONE / z;
    a.iter_mut().for_each(|x| *x = *x * inv);
}

fn forward<T: Real>(n: usize, q: &[T], k: Option<&[T]>, v: Option<&[T]>) -> Vec<T> {
    if n == 0 || q.is_empty() {
        return Vec::new();
    }
    let fill = |y: &mut [std::mem::MaybeUninit<T>]| {
        y.par_chunks_mut(n).enumerate().for_each_init(
            || vec![T::ZERO; n],
            |a, (r, yr)| {
                // the row in an L1-resident scratch, then written out once
                let s = r * n..(r + 1) * n;
                softmax_row(&q[s.clone()], k.map(|k| &k[s.clone()]), a);
                match v {
                    Some(v) => yr
                        .iter_mut()
                        .zip(a.iter())
                        .zip(&v[s])
                        .for_each(|((y, &a), &v)| {
                            y.write(a * v);
                        }),
                    None => yr.iter_mut().zip(a.iter()).for_each(|(y, &a)| {
                        y.write(a);
                    }),
                }
            },
        );
    };
    // SAFETY: the rows of n cover all q.len() elements (the caller checked
    // that n divides it) and each is written in full
    unsafe { crate::kernels::written_by(q.len(), T::NAN, fill) }
}

/// Gradients `(gq, gk, gv)` (gk / gv only where k / v are present).
#[allow(clippy::type_complexity)]
fn backward<T: Real>(
    n: usize,
    q: &[T],
    k: Option<&[T]>,
    v: Option<&[T]>,
    g: &[T],
) -> (Vec<T>, Option<Vec<T>>, Option<Vec<T>>) {
    let len = q.len();
    let mut gq = par_filled(len, T::ZERO);
    let mut gk = k.map(|_| par_filled(len, T::ZERO));
    let mut gv = v.map(|_| par_filled(len, T::ZERO));
    // one row of gq, gk, gv per task: zip the optional outputs as row chunks
    let gk_rows: Vec<Option<&mut [T]>> = match gk.as_mut() {
        Some(b) => b.chunks_mut(n).map(Some).collect(),
        None => (0..len / n).map(|_| None).collect(),
    };
    let gv_rows: Vec<Option<&mut [T]>> = match gv.as_mut() {
        Some(b) => b.chunks_mut(n).map(Some).collect(),
        None => (0..len / n).map(|_| None).collect(),
    };
    gq.par_chunks_mut(n)
        .zip(gk_rows)
        .zip(gv_rows)
        .enumerate()
        .for_each_init(
            || vec![T::ZERO; n],
            |a, (r, ((gq_r, gk_r), gv_r))| {
                let s = r * n..(r + 1) * n;
                let (q_r, g_r) = (&q[s.clone()], &g[s.clone()]);
                let k_r = k.map(|k| &k[s.clone()]);
                let v_r = v.map(|v| &v[s]);
                softmax_row(q_r, k_r, a);
                // gA = g ⊙ v (into gq_r for now), gv = g ⊙ A
                match v_r {
                    Some(v_r) => {
                        for i in 0..n {
                            gq_r[i] = g_r[i] * v_r[i];
                        }
                    }
                    None => gq_r.copy_from_slice(g_r),
                }
                if let Some(gv_r) = gv_r {
                    for i in 0..n {
                        gv_r[i] = g_r[i] * a[i];
                    }
                }
                let mut dot = T::ZERO;
                for i in 0..n {
                    dot = dot + gq_r[i] * a[i];
                }
                // gs = A ⊙ (gA − dot) (into gq_r); then gq = gs ⊙ k, gk = gs ⊙ q
                for i in 0..n {
                    gq_r[i] = a[i] * (gq_r[i] - dot);
                }
                if let (Some(k_r), Some(gk_r)) = (k_r, gk_r) {
                    for i in 0..n {
                        gk_r[i] = gq_r[i] * q_r[i];
                        gq_r[i] = gq_r[i] * k_r[i];
                    }
                }
            },
        );
    (gq, gk, gv)
}

/// The contiguous CPU data of `s`/`l` as `T`.
pub(crate) fn slice<'a, T: candle_core::WithDType>(
    s: &'a CpuStorage,
    l: &Layout,
) -> Result<&'a [T]> {
    let (a, b) = l
        .contiguous_offsets()
        .ok_or_else(|| Error::Msg("fused op: operands must be contiguous".into()))?;
    Ok(&s.as_slice::<T>()?[a..b])
}

impl SoftmaxProduct {
    /// Splits the present operands into (q, k, v) roles.
    fn roles<'a, T>(&self, ops: &[&'a [T]]) -> (&'a [T], Option<&'a [T]>, Option<&'a [T]>) {
        let q = ops[0];
        let k = self.has_k.then(|| ops[1]);
        let v = self.has_v.then(|| ops[if self.has_k { 2 } else { 1 }]);
        (q, k, v)
    }

    fn cpu_forward(&self, ops: &[(&CpuStorage, &Layout)]) -> Result<(CpuStorage, Shape)> {
        let shape = ops[0].1.shape().clone();
        if ops.iter().any(|(_, l)| l.shape() != &shape)
            || !shape.elem_count().is_multiple_of(self.n)
        {
            return Err(Error::Msg("softmax_product: operand shapes differ".into()));
        }
        let out = match ops[0].0 {
            CpuStorage::F32(_) => {
                let s: Vec<&[f32]> = ops
                    .iter()
                    .map(|(s, l)| slice(s, l))
                    .collect::<Result<_>>()?;
                let (q, k, v) = self.roles(&s);
                CpuStorage::F32(forward(self.n, q, k, v))
            }
            CpuStorage::F64(_) => {
                let s: Vec<&[f64]> = ops
                    .iter()
                    .map(|(s, l)| slice(s, l))
                    .collect::<Result<_>>()?;
                let (q, k, v) = self.roles(&s);
                CpuStorage::F64(forward(self.n, q, k, v))
            }
            _ => return Err(Error::Msg("softmax_product: f32 or f64 only".into())),
        };
        Ok((out, shape))
    }

    /// Gradients for the present operands, in operand order.
    fn tensor_backward(&self, args: &[&Tensor], grad: &Tensor) -> Result<Vec<Option<Tensor>>> {
        let args: Vec<Tensor> = args.iter().map(|t| t.contiguous()).collect::<Result<_>>()?;
        let grad = grad.contiguous()?;
        let shape = args[0].shape().clone();
        let dev = args[0].device().clone();
        macro_rules! run {
            ($t:ty) => {{
                let guards: Vec<_> = args.iter().map(|t| t.storage_and_layout()).collect();
                let (gs, gl) = grad.storage_and_layout();
                let not_cpu = || Error::Msg("softmax_product: CPU only".into());
                let mut s: Vec<&[$t]> = Vec::with_capacity(guards.len());
                for (st, l) in &guards {
                    match &**st {
                        Storage::Cpu(c) => s.push(slice::<$t>(c, l)?),
                        _ => return Err(not_cpu()),
                    }
                }
                let g = match &*gs {
                    Storage::Cpu(c) => slice::<$t>(c, gl)?,
                    _ => return Err(not_cpu()),
                };
                let (q, k, v) = self.roles(&s);
                let (gq, gk, gv) = backward(self.n, q, k, v, g);
                let mut out = vec![Some(Tensor::from_vec(gq, shape.clone(), &dev)?)];
                if let Some(gk) = gk {
                    out.push(Some(Tensor::from_vec(gk, shape.clone(), &dev)?));
                }
                if let Some(gv) = gv {
                    out.push(Some(Tensor::from_vec(gv, shape.clone(), &dev)?));
                }
                out
            }};
        }
        let mut out = match args[0].dtype() {
            DType::F32 => run!(f32),
            DType::F64 => run!(f64),
            _ => return Err(Error::Msg("softmax_product: f32 or f64 only".into())),
        };
        for (o, a) in out.iter_mut().zip(&args) {
            if !a.track_op() {
                *o = None;
            }
        }
        Ok(out)
    }
}

impl CustomOp2 for SoftmaxProduct {
    fn name(&self) -> &'static str {
        "rlatte-softmax-product"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        self.cpu_forward(&[(s1, l1), (s2, l2)])
    }

    fn bwd(
        &self,
        a1: &Tensor,
        a2: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let mut g = self.tensor_backward(&[a1, a2], grad)?.into_iter();
        Ok((g.next().flatten(), g.next().flatten()))
    }
}

impl CustomOp3 for SoftmaxProduct {
    fn name(&self) -> &'static str {
        "rlatte-softmax-product"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        self.cpu_forward(&[(s1, l1), (s2, l2), (s3, l3)])
    }

    fn bwd(
        &self,
        a1: &Tensor,
        a2: &Tensor,
        a3: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let mut g = self.tensor_backward(&[a1, a2, a3], grad)?.into_iter();
        Ok((g.next().flatten(), g.next().flatten(), g.next().flatten()))
    }
}
