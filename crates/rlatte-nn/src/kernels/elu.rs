//! ELU as one fused CPU pass: [`elu`], `x` for `x > 0`, `eˣ − 1` otherwise,
//! with its backward (`dy` where the output is positive, `dy·(y + 1)`
//! elsewhere, read from the output, so the op keeps no copy of its input).
//! Candle composes ELU from five element-wise ops and their backward from
//! more; Dreamer runs it on every hidden layer of the RSSM, the actor and
//! the heads, over thousands of rows per step. Contiguous f32 and f64 CPU
//! tensors take the fused op; anything else the same formula in candle ops.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, DType, Error, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// Elements per rayon task; smaller tensors run on the calling thread.
const CHUNK: usize = 1 << 15;

/// `elu(x) = x` for `x > 0`, `exp(x) − 1` otherwise (α = 1), differentiable.
pub fn elu(x: &Tensor) -> Result<Tensor> {
    if x.device().is_cpu() && matches!(x.dtype(), DType::F32 | DType::F64) {
        x.contiguous()?.apply_op1(Elu)
    } else {
        let neg = x.minimum(0.0)?;
        (x.relu()? + neg.exp()?)? - 1.0
    }
}

/// `f(chunk of src, same chunk of out)` over `src` into a fresh vector, in
/// parallel chunks for large inputs.
fn map_chunks<T: Copy + Send + Sync + Default>(
    src: &[T],
    f: impl Fn(&[T], &mut [T]) + Sync,
) -> Vec<T> {
    let mut out = vec![T::default(); src.len()];
    if src.len() > CHUNK {
        out.par_chunks_mut(CHUNK)
            .zip(src.par_chunks(CHUNK))
            .for_each(|(o, s)| f(s, o));
    } else {
        f(src, &mut out);
    }
    out
}

/// Apply `f` to every element of `src` into a fresh vector, in parallel for
/// large inputs.
fn map<T: Copy + Send + Sync + Default>(src: &[T], f: impl Fn(T) -> T + Sync) -> Vec<T> {
    map_chunks(src, |s, o| {
        o.iter_mut().zip(s).for_each(|(o, &v)| *o = f(v))
    })
}

/// Apply `f` to every pair of `a` and `b` into a fresh vector.
fn zip_map<T: Copy + Send + Sync + Default>(
    a: &[T],
    b: &[T],
    f: impl Fn(T, T) -> T + Sync,
) -> Vec<T> {
    let mut out = vec![T::default(); a.len()];
    if a.len() > CHUNK {
        out.par_chunks_mut(CHUNK)
            .zip(a.par_chunks(CHUNK).zip(b.par_chunks(CHUNK)))
            .for_each(|(o, (a, b))| {
                for ((o, &a), &b) in o.iter_mut().zip(a).zip(b) {
                    *o = f(a, b);
                }
            });
    } else {
        for ((o, &a), &b) in out.iter_mut().zip(a).zip(b) {
            *o = f(a, b);
        }
    }
    out
}

/// The contiguous part of `s` that `l` describes.
fn contiguous<'a, T>(v: &'a [T], l: &Layout) -> Result<&'a [T]> {
    let (a, b) = l
        .contiguous_offsets()
        .ok_or_else(|| Error::Msg("elu: operand must be contiguous".into()))?;
    Ok(&v[a..b])
}

/// The forward op; its backward is [`EluGrad`].
struct Elu;

impl CustomOp1 for Elu {
    fn name(&self) -> &'static str {
        "rlatte-elu"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let out = match s {
            CpuStorage::F32(v) => {
                // f32: the vectorised `exp − 1` (libm's scalar expf was most
                // of the op's time, and its expm1f slower still; the absolute
                // error near 0 stays at fp32 rounding); f64 keeps expm1 for
                // gradient checks
                CpuStorage::F32(map_chunks(contiguous(v, l)?, super::fast_exp::elu_into))
            }
            CpuStorage::F64(v) => {
                CpuStorage::F64(map(
                    contiguous(v, l)?,
                    |x| {
                        if x > 0.0 {
                            x
                        } else {
                            x.exp_m1()
                        }
                    },
                ))
            }
            _ => return Err(Error::Msg("elu: the fused op takes f32 or f64".into())),
        };
        Ok((out, l.shape().clone()))
    }

    fn bwd(&self, _arg: &Tensor, res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(
            res.contiguous()?
                .apply_op2_no_bwd(&grad.contiguous()?, &EluGrad)?,
        ))
    }
}

/// `dy · elu′(x)` from the output `y` and `dy`: `elu′ = 1` where `y > 0`,
/// `eˣ = y + 1` elsewhere.
struct EluGrad;

/// [`EluGrad`] on f32 slices (also the dense op's fused ELU backward).
pub(crate) fn grad_from_output(y: &[f32], g: &[f32]) -> Vec<f32> {
    zip_map(y, g, |y, g| if y > 0.0 { g } else { g * (y + 1.0) })
}

impl CustomOp2 for EluGrad {
    fn name(&self) -> &'static str {
        "rlatte-elu-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let out = match (s1, s2) {
            (CpuStorage::F32(y), CpuStorage::F32(g)) => {
                CpuStorage::F32(grad_from_output(contiguous(y, l1)?, contiguous(g, l2)?))
            }
            (CpuStorage::F64(y), CpuStorage::F64(g)) => {
                let (y, g) = (contiguous(y, l1)?, contiguous(g, l2)?);
                CpuStorage::F64(zip_map(
                    y,
                    g,
                    |y, g| if y > 0.0 { g } else { g * (y + 1.0) },
                ))
            }
            _ => return Err(Error::Msg("elu backward: mismatched dtypes".into())),
        };
        if l1.shape() != l2.shape() {
            return Err(Error::Msg("elu backward: gradient shape differs".into()));
        }
        Ok((out, l1.shape().clone()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::randn;
    use candle_core::{Device, Var};

    /// The formula in candle's own ops, as on other devices.
    fn composed(x: &Tensor) -> Tensor {
        let neg = x.minimum(0.0).unwrap();
        ((x.relu().unwrap() + neg.exp().unwrap()).unwrap() - 1.0).unwrap()
    }

    #[test]
    fn fused_f32_matches_the_composed_ops_forward_and_backward() {
        let dev = Device::Cpu;
        // small (one thread) and large (rayon chunks, a short last chunk)
        for (seed, shape) in [(1u64, (7usize, 5usize)), (2, (300, 211))] {
            let x = Var::from_tensor(&randn(seed, 0f32, 2.0, shape, &dev)).unwrap();
            let dy = randn(seed + 10, 0f32, 1.0, shape, &dev);
            let fused = elu(x.as_tensor()).unwrap();
            let reference = composed(x.as_tensor());
            let err = |a: &Tensor, b: &Tensor| {
                (a - b)
                    .unwrap()
                    .abs()
                    .unwrap()
                    .max_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap()
            };
            assert!(err(&fused, &reference) < 1e-6);
            let gf = (&fused * &dy)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            let gr = (&reference * &dy)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            let (gf, gr) = (gf.get(&x).unwrap(), gr.get(&x).unwrap());
            assert!(err(gf, gr) < 1e-5, "gradient differs by {}", err(gf, gr));
            // both branches were exercised
            let v = x
                .as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            assert!(v.iter().any(|&v| v > 0.0) && v.iter().any(|&v| v < 0.0));
        }
    }

    #[test]
    fn non_contiguous_input_and_other_dtypes() {
        let dev = Device::Cpu;
        let x = randn(3, 0f32, 1.0, (4, 6), &dev);
        let t = x.t().unwrap();
        let want = composed(&t.contiguous().unwrap());
        let got = elu(&t).unwrap();
        assert_eq!(got.dims(), &[6, 4]);
        // the composed form rounds x + 1 − 1 and exp(x) − 1; the fused one not
        let diff = (got - want)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(diff < 1e-6, "{diff}");
        // bf16 takes the composed ops
        let b = x.to_dtype(DType::BF16).unwrap();
        assert_eq!(elu(&b).unwrap().dtype(), DType::BF16);
    }
}
