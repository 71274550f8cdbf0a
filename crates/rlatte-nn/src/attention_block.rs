//! The whole R-LAtte attention block as one op:
//! `x = x_f + σ ⊙ h(softmax_HW(q(x_f) ⊙ x_g) ⊙ v(x_f))`, with q, v, h 1×1
//! convolutions `C → C` (weight `[C, C, 1, 1]`, bias `[C]`) and σ `[C]`.
//!
//! Composed from separate ops (three 1×1 convs, [`softmax_product`],
//! [`scaled_residual`]) every intermediate is a `[B, C, H, W]` tensor that
//! goes through memory several times, and candle's backward zero-fills and
//! adds a gradient buffer for each of them. [`attention_block`] instead runs
//! one sample at a time with all its maps in cache: forward
//! `q, v → A ⊙ v → x̂ → x`, and a backward that recomputes the forward of the
//! sample and then runs the chain rule through it, with per-task partial sums
//! for the parameter gradients. Only `x_f`, `x_g` and one packed parameter
//! vector are graph inputs.
//!
//! On the CPU with f32 tensors, fast kernels ([`AttentionParams::compute`])
//! and a batch of at least 2 it runs the custom op; otherwise (other devices and dtypes, and batch 1, where the composed
//! ops split a single sample across threads) it runs the composed ops, which
//! are also the reference the fused op is tested against.

use candle_core::{CpuStorage, CustomOp3, DType, Error, Layout, Result, Shape, Tensor};
use gemm::Parallelism;
use rayon::prelude::*;

use crate::kernels::conv2d as conv;
use crate::kernels::sgemm::{sgemm, MatRef};
use crate::kernels::{pointwise, samples_per_task};
use crate::kernels::{Compute, ConvParams};
use crate::scaled_residual::scaled_residual;
use crate::spatial_attention::{slice, softmax_product, softmax_row};

/// The parameters of one attention block (each a plain tensor or a `Var`).
#[derive(Debug, Clone, Copy)]
pub struct AttentionParams<'a> {
    /// q's weight `[C, C, 1, 1]` and bias `[C]`.
    pub q: (&'a Tensor, &'a Tensor),
    /// v's weight and bias.
    pub v: (&'a Tensor, &'a Tensor),
    /// h's weight and bias.
    pub h: (&'a Tensor, &'a Tensor),
    /// The per-channel scale σ `[C]`.
    pub sigma: &'a Tensor,
    /// How the block is computed: with fast kernels the fused op (CPU, f32,
    /// batch ≥ 2), with [`crate::kernels::Kernels::Reference`] the composed
    /// ops on candle's own kernels.
    pub compute: Compute,
}

/// `x_f + σ ⊙ h(softmax_HW(q(x_f) ⊙ x_g) ⊙ v(x_f))` for `x_f, x_g:
/// [B, C, H, W]`; differentiable with respect to the maps and every
/// parameter.
pub fn attention_block(x_f: &Tensor, x_g: &Tensor, p: AttentionParams<'_>) -> Result<Tensor> {
    block(x_f, x_g, p, false)
}

/// [`attention_block`] flattened to `[B, C·H·W]` by the op itself (no
/// reshape node, and so no gradient accumulator, in front of an encoder
/// head).
pub fn attention_block_flat(x_f: &Tensor, x_g: &Tensor, p: AttentionParams<'_>) -> Result<Tensor> {
    block(x_f, x_g, p, true)
}

fn block(x_f: &Tensor, x_g: &Tensor, p: AttentionParams<'_>, flat: bool) -> Result<Tensor> {
    let (b, c, h, w) = x_f.dims4()?;
    if x_g.dims() != x_f.dims() {
        return Err(Error::Msg(format!(
            "attention_block: shapes differ: x_f {:?}, x_g {:?}",
            x_f.dims(),
            x_g.dims()
        )));
    }
    for (name, (wt, bias)) in [("q", p.q), ("v", p.v), ("h", p.h)] {
        if wt.dims() != [c, c, 1, 1] || bias.dims() != [c] {
            return Err(Error::Msg(format!(
                "attention_block: {name} must be a 1×1 conv {c} → {c}, got weight {:?}, bias {:?}",
                wt.dims(),
                bias.dims()
            )));
        }
    }
    if p.sigma.dims() != [c] {
        return Err(Error::Msg(format!(
            "attention_block: σ must be [{c}], got {:?}",
            p.sigma.dims()
        )));
    }
    let tensors = [x_f, x_g, p.q.0, p.q.1, p.v.0, p.v.1, p.h.0, p.h.1, p.sigma];
    let fused = b >= 2
        && p.compute.kernels.fast()
        && tensors
            .iter()
            .all(|t| t.device().is_cpu() && t.dtype() == DType::F32);
    if !fused {
        let y = reference_attention_block(x_f, x_g, p)?;
        return if flat { y.flatten_from(1) } else { Ok(y) };
    }
    // one packed parameter vector: [wq, bq, wv, bv, wh, bh, σ]
    let parts: Vec<Tensor> = tensors[2..]
        .iter()
        .map(|t| t.flatten_all())
        .collect::<Result<_>>()?;
    let params = Tensor::cat(&parts, 0)?;
    x_f.contiguous()?.apply_op3(
        &x_g.contiguous()?,
        &params,
        AttentionBlock {
            b,
            c,
            n: h * w,
            flat,
        },
    )
}

/// [`attention_block`] from the separate ops (the fallback, and the
/// reference of the tests).
pub fn reference_attention_block(
    x_f: &Tensor,
    x_g: &Tensor,
    p: AttentionParams<'_>,
) -> Result<Tensor> {
    let one = |(w, b): (&Tensor, &Tensor), x: &Tensor| {
        conv(
            x,
            w,
            Some(b),
            ConvParams {
                stride: 1,
                padding: 0,
                relu: false,
                input_grad: true,
                compute: p.compute,
            },
        )
    };
    let attended = softmax_product(&one(p.q, x_f)?, Some(x_g), Some(&one(p.v, x_f)?))?;
    scaled_residual(x_f, &one(p.h, &attended)?, p.sigma)
}

/// The custom op: batch `b`, `c` channels of `n` positions.
#[derive(Debug, Clone, Copy)]
struct AttentionBlock {
    b: usize,
    c: usize,
    n: usize,
    /// Output `[B, C·H·W]` instead of the input's `[B, C, H, W]`.
    flat: bool,
}

/// Views into the packed parameter vector.
struct Params<'a> {
    wq: &'a [f32],
    bq: &'a [f32],
    wv: &'a [f32],
    bv: &'a [f32],
    wh: &'a [f32],
    bh: &'a [f32],
    sigma: &'a [f32],
}

impl AttentionBlock {
    fn params_len(&self) -> usize {
        3 * self.c * self.c + 4 * self.c
    }

    fn split<'a>(&self, p: &'a [f32]) -> Params<'a> {
        let (cc, c) = (self.c * self.c, self.c);
        let (wq, r) = p.split_at(cc);
        let (bq, r) = r.split_at(c);
        let (wv, r) = r.split_at(cc);
        let (bv, r) = r.split_at(c);
        let (wh, r) = r.split_at(cc);
        let (bh, sigma) = r.split_at(c);
        Params {
            wq,
            bq,
            wv,
            bv,
            wh,
            bh,
            sigma,
        }
    }

    /// `dst[c×n] = W · src + bias` for a 1×1 conv weight `W` given
    /// transposed (`wt = Wᵀ`, `[c_in, c_out]`).
    fn pointwise(&self, dst: &mut [f32], wt: &[f32], bias: &[f32], src: &[f32]) {
        let c_in = src.len() / self.n;
        pointwise(
            crate::kernels::vector_isa(),
            wt,
            c_in,
            dst.len() / self.n,
            bias,
            src,
            self.n,
            dst,
        );
    }

    /// The forward of one sample: fills `s.q`, `s.v`, `s.a` (the mask A),
    /// `s.att` (A ⊙ v) and `s.xh` (x̂ = h(att)).
    fn sample_forward(&self, p: &Params<'_>, xf: &[f32], xg: &[f32], s: &mut Scratch) {
        let n = self.n;
        self.pointwise(&mut s.q, &s.wt.q, p.bq, xf);
        self.pointwise(&mut s.v, &s.wt.v, p.bv, xf);
        for r in 0..self.c {
            let row = r * n..(r + 1) * n;
            softmax_row(
                &s.q[row.clone()],
                Some(&xg[row.clone()]),
                &mut s.a[row.clone()],
            );
            for i in row {
                s.att[i] = s.a[i] * s.v[i];
            }
        }
        self.pointwise(&mut s.xh, &s.wt.h, p.bh, &s.att);
    }

    fn forward(&self, xf: &[f32], xg: &[f32], params: &[f32]) -> Vec<f32> {
        let p = self.split(params);
        let (c, n) = (self.c, self.n);
        let len = c * n;
        let per = samples_per_task(self.b);
        let fill = |out: &mut [std::mem::MaybeUninit<f32>]| {
            out.par_chunks_mut(per * len)
                .enumerate()
                .for_each(|(t, out_t)| {
                    let mut s = Scratch::new(len, false, &p);
                    for (k, o) in out_t.chunks_exact_mut(len).enumerate() {
                        let i = (t * per + k) * len;
                        let (xf_s, xg_s) = (&xf[i..i + len], &xg[i..i + len]);
                        self.sample_forward(&p, xf_s, xg_s, &mut s);
                        for r in 0..c {
                            let sg = p.sigma[r];
                            for j in r * n..(r + 1) * n {
                                o[j].write(xf_s[j] + sg * s.xh[j]);
                            }
                        }
                    }
                });
        };
        // SAFETY: the task chunks cover the output and every sample's
        // c·n elements are written
        unsafe { crate::kernels::written_by(self.b * len, f32::NAN, fill) }
    }

    /// Gradients `(dx_f, dx_g, dparams)` given the output gradient `g`.
    fn backward(
        &self,
        xf: &[f32],
        xg: &[f32],
        params: &[f32],
        g: &[f32],
        need: (bool, bool, bool),
    ) -> Grads {
        let p = self.split(params);
        let (c, n) = (self.c, self.n);
        let len = c * n;
        let per = samples_per_task(self.b);
        let tasks = self.b.div_ceil(per);
        // (every element of both is written below; filled by all threads)
        let mut dxf = need
            .0
            .then(|| crate::kernels::par_filled(self.b * len, 0.0f32));
        let mut dxg = need
            .1
            .then(|| crate::kernels::par_filled(self.b * len, 0.0f32));
        // per-task chunks of the optional outputs
        let (cf, cg) = (
            task_chunks(&mut dxf, per * len, tasks),
            task_chunks(&mut dxg, per * len, tasks),
        );
        let partials: Vec<Vec<f32>> = cf
            .into_par_iter()
            .zip(cg)
            .enumerate()
            .map(|(t, (mut dxf_t, mut dxg_t))| {
                let mut dp = vec![0.0f32; self.params_len()];
                let mut s = Scratch::new(len, true, &p);
                let first = t * per;
                for k in 0..per.min(self.b - first) {
                    let i = (first + k) * len;
                    let o = k * len;
                    self.sample_backward(
                        &p,
                        &xf[i..i + len],
                        &xg[i..i + len],
                        &g[i..i + len],
                        &mut s,
                        &mut dp,
                        dxf_t.as_deref_mut().map(|d| &mut d[o..o + len]),
                        dxg_t.as_deref_mut().map(|d| &mut d[o..o + len]),
                    );
                }
                dp
            })
            .collect();
        let dparams = need.2.then(|| {
            let mut acc = vec![0.0f32; self.params_len()];
            for part in &partials {
                acc.iter_mut().zip(part).for_each(|(a, b)| *a += b);
            }
            acc
        });
        (dxf, dxg, dparams)
    }

    #[allow(clippy::too_many_arguments)]
    fn sample_backward(
        &self,
        p: &Params<'_>,
        xf: &[f32],
        xg: &[f32],
        g: &[f32],
        s: &mut Scratch,
        dp: &mut [f32],
        dxf: Option<&mut [f32]>,
        dxg: Option<&mut [f32]>,
    ) {
        let (c, n) = (self.c, self.n);
        let (cc, len) = (c * c, c * n);
        self.sample_forward(p, xf, xg, s);
        // offsets of the packed gradient: [wq, bq, wv, bv, wh, bh, σ]
        let (o_wq, o_bq, o_wv, o_bv, o_wh, o_bh, o_s) = (
            0,
            cc,
            cc + c,
            2 * cc + c,
            2 * cc + 2 * c,
            3 * cc + 2 * c,
            3 * cc + 3 * c,
        );
        // x = x_f + σ ⊙ x̂: dσ, and dx̂ = σ ⊙ g (into s.dx)
        for r in 0..c {
            let sg = p.sigma[r];
            let (mut dot, mut sum) = (0.0f32, 0.0f32);
            let row = r * n..(r + 1) * n;
            for ((dx, &g), &xh) in s.dx[row.clone()]
                .iter_mut()
                .zip(&g[row.clone()])
                .zip(&s.xh[row])
            {
                dot += g * xh;
                let d = sg * g;
                *dx = d;
                sum += d;
            }
            dp[o_s + r] += dot;
            dp[o_bh + r] += sum;
        }
        fn cm(d: &[f32], c: usize, n: usize) -> MatRef<'_> {
            MatRef::row_major(d, c, n)
        }
        let cm = |d| cm(d, c, n);
        // x̂ = Wh · att + bh: dWh += dx̂ · attᵀ, datt = Whᵀ · dx̂ (into s.datt)
        sgemm(
            &mut dp[o_wh..o_wh + cc],
            cm(&s.dx),
            cm(&s.att).t(),
            true,
            Parallelism::None,
        );
        // (Whᵀ given transposed is Wh itself)
        self.pointwise(&mut s.datt, p.wh, &[], &s.dx);
        // att = A ⊙ v, A = softmax(q ⊙ x_g): dv (into s.dv), dq (into s.dq), dx_g
        let mut dxg = dxg;
        for r in 0..c {
            let row = r * n..(r + 1) * n;
            let mut dot = 0.0f32;
            for j in row.clone() {
                dot += s.datt[j] * s.v[j] * s.a[j];
            }
            let (mut sq, mut sv) = (0.0f32, 0.0f32);
            for j in row {
                let a = s.a[j];
                s.dqv[len + j] = s.datt[j] * a;
                let ds = a * (s.datt[j] * s.v[j] - dot);
                s.dqv[j] = ds * xg[j];
                if let Some(d) = dxg.as_deref_mut() {
                    d[j] = ds * s.q[j];
                }
                sq += s.dqv[j];
                sv += s.dqv[len + j];
            }
            dp[o_bq + r] += sq;
            dp[o_bv + r] += sv;
        }
        // q = Wq · x_f + bq, v = Wv · x_f + bv
        let (dq, dv) = s.dqv.split_at(len);
        sgemm(
            &mut dp[o_wq..o_wq + cc],
            cm(dq),
            cm(xf).t(),
            true,
            Parallelism::None,
        );
        sgemm(
            &mut dp[o_wv..o_wv + cc],
            cm(dv),
            cm(xf).t(),
            true,
            Parallelism::None,
        );
        if let Some(d) = dxf {
            // dx_f = g + [Wq; Wv]ᵀ · [dq; dv]: one 1×1 conv of the stacked
            // gradients, whose transposed weight is [Wq; Wv] itself
            self.pointwise(d, &s.wt.qv, &[], &s.dqv);
            d.iter_mut().zip(g).for_each(|(d, &g)| *d += g);
        }
    }
}

/// `(dx_f, dx_g, dparams)`, each where requested.
type Grads = (Option<Vec<f32>>, Option<Vec<f32>>, Option<Vec<f32>>);

/// Per-task buffers, one sample's maps each (`len = C·H·W`), and the
/// weights in the layouts the 1×1 kernels take.
struct Scratch {
    q: Vec<f32>,
    v: Vec<f32>,
    a: Vec<f32>,
    att: Vec<f32>,
    xh: Vec<f32>,
    dx: Vec<f32>,
    datt: Vec<f32>,
    /// `[dq; dv]`, `2·len`.
    dqv: Vec<f32>,
    wt: Transposed,
}

/// `Wᵀ` of q, v and h (`[c_in, c_out]`), and `[Wq; Wv]` (`[2C, C]`, the
/// transposed weight of `(x₁, x₂) ↦ Wqᵀ·x₁ + Wvᵀ·x₂`).
struct Transposed {
    q: Vec<f32>,
    v: Vec<f32>,
    h: Vec<f32>,
    qv: Vec<f32>,
}

fn transpose(w: &[f32], c: usize) -> Vec<f32> {
    let mut t = vec![0.0f32; c * c];
    for o in 0..c {
        for i in 0..c {
            t[i * c + o] = w[o * c + i];
        }
    }
    t
}

impl Scratch {
    fn new(len: usize, backward: bool, p: &Params<'_>) -> Self {
        let bwd = if backward { len } else { 0 };
        let c = p.bq.len();
        Self {
            q: vec![0.0; len],
            v: vec![0.0; len],
            a: vec![0.0; len],
            att: vec![0.0; len],
            xh: vec![0.0; len],
            dx: vec![0.0; bwd],
            datt: vec![0.0; bwd],
            dqv: vec![0.0; 2 * bwd],
            wt: Transposed {
                q: transpose(p.wq, c),
                v: transpose(p.wv, c),
                h: transpose(p.wh, c),
                qv: if backward {
                    [p.wq, p.wv].concat()
                } else {
                    Vec::new()
                },
            },
        }
    }
}

/// `v` in chunks of `size` (one per task), or `tasks` empty slots.
fn task_chunks(v: &mut Option<Vec<f32>>, size: usize, tasks: usize) -> Vec<Option<&mut [f32]>> {
    match v {
        Some(v) => v.chunks_mut(size).map(Some).collect(),
        None => (0..tasks).map(|_| None).collect(),
    }
}

impl CustomOp3 for AttentionBlock {
    fn name(&self) -> &'static str {
        "rlatte-attention-block"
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
        let len = self.b * self.c * self.n;
        let (xf, xg, p) = (
            slice::<f32>(s1, l1)?,
            slice::<f32>(s2, l2)?,
            slice::<f32>(s3, l3)?,
        );
        if xf.len() != len || xg.len() != len || p.len() != self.params_len() {
            return Err(Error::Msg("attention_block: operand sizes differ".into()));
        }
        let shape = if self.flat {
            Shape::from((self.b, self.c * self.n))
        } else {
            l1.shape().clone()
        };
        Ok((CpuStorage::F32(self.forward(xf, xg, p)), shape))
    }

    fn bwd(
        &self,
        x_f: &Tensor,
        x_g: &Tensor,
        params: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let need = (x_f.track_op(), x_g.track_op(), params.track_op());
        if !(need.0 || need.1 || need.2) {
            return Ok((None, None, None));
        }
        let grad = grad.contiguous()?;
        let (sf, lf) = x_f.storage_and_layout();
        let (sg, lg) = x_g.storage_and_layout();
        let (sp, lp) = params.storage_and_layout();
        let (sgr, lgr) = grad.storage_and_layout();
        use candle_core::Storage::Cpu;
        let (Cpu(cf), Cpu(cg), Cpu(cp), Cpu(cgr)) = (&*sf, &*sg, &*sp, &*sgr) else {
            return Err(Error::Msg("attention_block: CPU only".into()));
        };
        let (dxf, dxg, dp) = self.backward(
            slice::<f32>(cf, lf)?,
            slice::<f32>(cg, lg)?,
            slice::<f32>(cp, lp)?,
            slice::<f32>(cgr, lgr)?,
            need,
        );
        let dev = x_f.device();
        Ok((
            dxf.map(|v| Tensor::from_vec(v, x_f.shape(), dev))
                .transpose()?,
            dxg.map(|v| Tensor::from_vec(v, x_g.shape(), dev))
                .transpose()?,
            dp.map(|v| Tensor::from_vec(v, params.shape(), dev))
                .transpose()?,
        ))
    }
}
