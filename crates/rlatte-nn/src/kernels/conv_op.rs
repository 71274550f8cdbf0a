//! [`FastConv2d`]: the candle `CustomOp3` (input, weight, bias) that runs the
//! fast CPU convolution forward and, in `bwd`, its fast backward.

use candle_core::{CpuStorage, CustomOp3, Error, Layout, Result, Shape, Storage, Tensor};

use super::conv_cpu::{backward, forward, ConvGrads, GradMask};
use super::im2col::ConvGeom;
use super::isa::CpuIsa;
use super::{ConvPrecision, InputElem};

/// The custom op: geometry fixed at construction, ReLU optionally fused.
#[derive(Debug, Clone, Copy)]
pub(crate) struct FastConv2d {
    pub geom: ConvGeom,
    pub relu: bool,
    pub input_grad: bool,
    /// Fixed when the op is built, so forward and backward agree.
    pub precision: ConvPrecision,
    /// Whether the direct kernels may run ([`super::Kernels::Fast`]);
    /// otherwise im2col + sgemm. Fixed when the op is built.
    pub direct: bool,
    /// Whether the fp32 3×3 stride-1 convolutions may run as Winograd
    /// ([`super::Kernels::Winograd`]; at the AVX2 level or above). Fixed
    /// when the op is built.
    pub winograd: bool,
    /// The instruction-set level of the kernels ([`super::isa`]), fixed
    /// when the op is built like `precision`.
    pub isa: CpuIsa,
}

/// The input of the op: f32, or raw u8 pixels (only built by
/// [`super::conv2d`] where the direct kernels take them: see
/// [`super::accepts_u8_input`]).
#[derive(Clone, Copy)]
pub(crate) enum Input<'a> {
    F32(&'a [f32]),
    U8(&'a [u8]),
}

impl Input<'_> {
    pub(crate) fn len(&self) -> usize {
        match self {
            Input::F32(x) => x.len(),
            Input::U8(x) => x.len(),
        }
    }
}

impl FastConv2d {
    /// The level the fp32 kernels get ([`super::conv_cpu::fp32_level`]).
    fn fp32_isa(&self) -> CpuIsa {
        super::conv_cpu::fp32_level(self.isa, self.direct)
    }

    /// The AMX kernels at this op's level (they fall back to the fp32 ones).
    #[cfg(target_arch = "x86_64")]
    fn amx_forward<T: InputElem>(&self, x: &[T], w: &[f32], b: &[f32]) -> Vec<f32> {
        super::amx::forward_at(self.isa, self.direct, &self.geom, x, w, b, self.relu)
    }

    /// The backward of [`FastConv2d::amx_forward`].
    #[cfg(target_arch = "x86_64")]
    fn amx_backward<T: InputElem>(
        &self,
        x: &[T],
        w: &[f32],
        y: &[f32],
        dy: &[f32],
        need: GradMask,
    ) -> ConvGrads {
        let (g, relu) = (&self.geom, self.relu);
        super::amx::backward_at(self.isa, self.direct, g, x, w, y, dy, relu, need)
    }

    /// The fp32 backward (direct kernels where `direct` and the geometry
    /// allow, im2col + sgemm otherwise).
    fn fp32_backward(
        &self,
        x: &[f32],
        w: &[f32],
        y: &[f32],
        dy: &[f32],
        need: GradMask,
    ) -> ConvGrads {
        if self.runs_winograd() {
            return super::winograd::backward(
                self.fp32_isa(),
                &self.geom,
                x,
                w,
                y,
                dy,
                self.relu,
                need,
            );
        }
        backward(self.fp32_isa(), &self.geom, x, w, y, dy, self.relu, need)
    }

    /// Whether the fp32 path of this op is Winograd ([`super::winograd`]).
    fn runs_winograd(&self) -> bool {
        self.winograd && self.fp32_isa() >= CpuIsa::Avx2 && super::winograd::supports(&self.geom)
    }

    // With `Bf16`, the AMX kernels take the op; they run the fp32 kernels
    // themselves where AMX cannot (geometry, CPU, tile permission). A u8
    // input (stride 2, no input gradient) goes to the AMX kernels with
    // `Bf16` and to the direct kernels otherwise.
    pub(crate) fn forward(&self, x: Input<'_>, w: &[f32], b: &[f32]) -> Result<Vec<f32>> {
        let x = match x {
            Input::F32(x) => x,
            Input::U8(x) => {
                #[cfg(target_arch = "x86_64")]
                if self.precision == ConvPrecision::Bf16 {
                    return Ok(self.amx_forward(x, w, b));
                }
                #[cfg(target_arch = "x86_64")]
                if super::direct::supports(&self.geom, self.fp32_isa()) {
                    if let Some(y) =
                        super::direct::forward(self.isa, &self.geom, x, w, b, self.relu)
                    {
                        return Ok(y);
                    }
                }
                // (not built this way below AVX2, see `super::conv2d`; the
                // conversion is there for a cap lowered in between)
                let x: Vec<f32> = x.iter().map(|&v| f32::from(v)).collect();
                return Ok(forward(self.fp32_isa(), &self.geom, &x, w, b, self.relu));
            }
        };
        #[cfg(target_arch = "x86_64")]
        if self.precision == ConvPrecision::Bf16 {
            return Ok(self.amx_forward(x, w, b));
        }
        if self.runs_winograd() {
            return Ok(super::winograd::forward(
                self.fp32_isa(),
                &self.geom,
                x,
                w,
                b,
                self.relu,
            ));
        }
        Ok(forward(self.fp32_isa(), &self.geom, x, w, b, self.relu))
    }

    pub(crate) fn backward(
        &self,
        x: Input<'_>,
        w: &[f32],
        y: &[f32],
        dy: &[f32],
        need: GradMask,
    ) -> Result<ConvGrads> {
        let x = match x {
            Input::F32(x) => x,
            Input::U8(x) => {
                let need = GradMask { dx: false, ..need };
                #[cfg(target_arch = "x86_64")]
                if self.precision == ConvPrecision::Bf16 {
                    return Ok(self.amx_backward(x, w, y, dy, need));
                }
                #[cfg(target_arch = "x86_64")]
                if super::direct::supports(&self.geom, self.fp32_isa()) {
                    if let Some(grads) =
                        super::direct::backward(self.isa, &self.geom, x, w, y, dy, self.relu, need)
                    {
                        return Ok(grads);
                    }
                }
                let x: Vec<f32> = x.iter().map(|&v| f32::from(v)).collect();
                return Ok(self.fp32_backward(&x, w, y, dy, need));
            }
        };
        #[cfg(target_arch = "x86_64")]
        if self.precision == ConvPrecision::Bf16 {
            return Ok(self.amx_backward(x, w, y, dy, need));
        }
        Ok(self.fp32_backward(x, w, y, dy, need))
    }
}

/// The contiguous f32 or u8 data of one op input.
pub(crate) fn input_slice<'a>(s: &'a CpuStorage, l: &Layout) -> Result<Input<'a>> {
    let (a, b) = l
        .contiguous_offsets()
        .ok_or_else(|| Error::Msg("fast conv2d: input must be contiguous".into()))?;
    match s {
        CpuStorage::F32(v) => Ok(Input::F32(&v[a..b])),
        CpuStorage::U8(v) => Ok(Input::U8(&v[a..b])),
        _ => Err(Error::Msg("fast conv2d: input must be f32 or u8".into())),
    }
}

pub(super) fn f32_slice<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(v) = s else {
        return Err(Error::Msg(format!("fast conv2d: {what} must be f32")));
    };
    let (a, b) = l
        .contiguous_offsets()
        .ok_or_else(|| Error::Msg(format!("fast conv2d: {what} must be contiguous")))?;
    Ok(&v[a..b])
}

/// Runs `f` on the contiguous f32 CPU data of `t`.
pub(super) fn with_cpu_f32<R>(
    t: &Tensor,
    what: &str,
    f: impl FnOnce(&[f32]) -> Result<R>,
) -> Result<R> {
    let (storage, layout) = t.storage_and_layout();
    match &*storage {
        Storage::Cpu(cs) => f(f32_slice(cs, layout, what)?),
        _ => Err(Error::Msg(format!(
            "fast conv2d: {what} must live on the CPU"
        ))),
    }
}

impl CustomOp3 for FastConv2d {
    fn name(&self) -> &'static str {
        "rlatte-fast-conv2d"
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
        let g = &self.geom;
        let x = input_slice(s1, l1)?;
        let w = f32_slice(s2, l2, "weight")?;
        let b = f32_slice(s3, l3, "bias")?;
        if x.len() != g.batch * g.in_len() || w.len() != g.c_out * g.kdim() || b.len() != g.c_out {
            return Err(Error::Msg(
                "fast conv2d: operand sizes do not match the geometry".into(),
            ));
        }
        let y = self.forward(x, w, b)?;
        Ok((
            CpuStorage::F32(y),
            Shape::from((g.batch, g.c_out, g.oh, g.ow)),
        ))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let g = &self.geom;
        let need = GradMask {
            dx: self.input_grad && x.track_op(),
            dw: w.track_op(),
            db: b.track_op(),
        };
        if !(need.dx || need.dw || need.db) {
            return Ok((None, None, None));
        }
        let grad = grad.contiguous()?;
        let res = res.contiguous()?;
        let (xs, xl) = x.storage_and_layout();
        let Storage::Cpu(xs) = &*xs else {
            return Err(Error::Msg("fast conv2d: input must live on the CPU".into()));
        };
        let xs = input_slice(xs, xl)?;
        let grads = {
            with_cpu_f32(w, "weight", |ws| {
                with_cpu_f32(&res, "output", |ys| {
                    with_cpu_f32(&grad, "output gradient", |dys| {
                        if dys.len() != g.batch * g.out_len() || ys.len() != dys.len() {
                            return Err(Error::Msg(
                                "fast conv2d: gradient size does not match the output".into(),
                            ));
                        }
                        self.backward(xs, ws, ys, dys, need)
                    })
                })
            })?
        };
        let dev = x.device();
        let dx = grads
            .dx
            .map(|v| Tensor::from_vec(v, (g.batch, g.c_in, g.h, g.w), dev))
            .transpose()?;
        let dw = grads
            .dw
            .map(|v| Tensor::from_vec(v, (g.c_out, g.c_in, g.k, g.k), dev))
            .transpose()?;
        let db = grads
            .db
            .map(|v| Tensor::from_vec(v, g.c_out, dev))
            .transpose()?;
        Ok((dx, dw, db))
    }
}
