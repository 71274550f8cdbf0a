//! [`EncoderTrunk`]: everything of an encoder before its head — the conv stack
//! of the `pixel` encoder, or p, f, g, q, v, h and σ of R-LAtte — and the
//! intermediate [`AttentionMaps`] for attention pictures.
//!
//! Observations are `[B, 3k, H, W]` with the k RGB frames stacked on channels,
//! **oldest frame first** (channels 0..3 are the oldest frame, the last three the
//! newest), holding raw pixel values 0..=255 (u8 or f32); the trunk converts to
//! its dtype and scales by 1/255 (folded into the first conv's weights). All convs are 3×3 without padding (1×1 for
//! q, v, h) and start delta-orthogonal with the ReLU gain √2 (RAD applies its
//! conv init to every conv, the 1×1 ones included), biases zero, σ zero.

use candle_core::{DType, Module, Tensor};
use candle_nn::VarBuilder;
use rlatte_nn::kernels::Compute;
use rlatte_nn::{
    attention_block, attention_block_flat, forward_chain, scaled_residual, softmax_product,
    spatial_softmax, AttentionParams, Conv2d, Conv2dConfig,
};

use crate::config::{EncoderConfig, PixelEncoderConfig, RLatteConfig, Variant};
use crate::error::{EncoderError, Result};

pub use rlatte_envs::{PixelShape, FRAME_CHANNELS};

/// The intermediate maps of an R-LAtte trunk, each `[B, C, H', W']`
/// (`x` has 2C channels for `concat`).
#[derive(Debug, Clone)]
pub struct AttentionMaps {
    /// Output of stream f.
    pub x_f: Tensor,
    /// Output of stream g.
    pub x_g: Tensor,
    /// Attention mask A (sums to 1 over H'·W' for each sample and channel).
    pub attention: Tensor,
    /// Attended features x̂_f.
    pub x_hat_f: Tensor,
    /// Combined features x (what the head sees, before flattening).
    pub x: Tensor,
}

#[allow(clippy::too_many_arguments)]
fn conv_cfg(
    in_c: usize,
    out_c: usize,
    kernel: usize,
    stride: usize,
    relu: bool,
    input_grad: bool,
    compute: Compute,
) -> Conv2dConfig {
    Conv2dConfig {
        in_channels: in_c,
        out_channels: out_c,
        kernel,
        stride,
        padding: 0,
        relu,
        input_grad,
        compute,
        ..Conv2dConfig::default()
    }
}

/// Spatial size after each conv of a stack, or an error naming the field.
fn check_sizes(obs: PixelShape, convs: &[Conv2dConfig]) -> Result<(usize, usize)> {
    let (mut h, mut w) = (obs.height, obs.width);
    for (i, c) in convs.iter().enumerate() {
        match (c.output_size(h), c.output_size(w)) {
            (Some(nh), Some(nw)) if nh > 0 && nw > 0 => {
                h = nh;
                w = nw;
            }
            _ => {
                return Err(EncoderError::config(
                    "obs_shape",
                    format!(
                        "input {}x{} is too small for the conv stack: conv {i} ({}x{} kernel, stride {}) gets a {h}x{w} map",
                        obs.height, obs.width, c.kernel, c.kernel, c.stride
                    ),
                ))
            }
        }
    }
    Ok((h, w))
}

fn nonzero(field: &'static str, v: usize) -> Result<()> {
    if v == 0 {
        return Err(EncoderError::config(field, "must be at least 1"));
    }
    Ok(())
}

fn check_obs(obs: &Tensor, shape: PixelShape) -> Result<()> {
    let d = obs.dims();
    if d.len() != 4 || d[1] != shape.channels || d[2] != shape.height || d[3] != shape.width {
        return Err(EncoderError::ObsShape {
            got: d.to_vec(),
            channels: shape.channels,
            height: shape.height,
            width: shape.width,
        });
    }
    Ok(())
}

/// Observations as the first conv takes them, still 0..=255 (that conv
/// takes the 1/255 scale in its weights, see [`Conv2d::forward_scaled`]):
/// raw `u8` pixels stay `u8` (`kernels::conv2d` reads them directly where
/// its kernels can, and converts them otherwise), anything else is cast to
/// the first conv's dtype.
fn obs_dtype(obs: &Tensor, like: &Tensor) -> Result<Tensor> {
    if obs.dtype() == DType::U8 {
        return Ok(obs.clone());
    }
    Ok(obs.to_dtype(like.dtype())?)
}

/// Pixel values 0..=255 → 0..=1.
const PIXEL_SCALE: f64 = 1.0 / 255.0;

/// The SAC-AE / RAD conv stack.
#[derive(Debug, Clone)]
pub struct PixelTrunk {
    convs: Vec<Conv2d>,
    obs: PixelShape,
    out: [usize; 3],
}

impl PixelTrunk {
    /// Build `convs.0` … `convs.{n-1}` under `vb`, computed with `compute`.
    pub fn new(
        cfg: &PixelEncoderConfig,
        obs: PixelShape,
        compute: Compute,
        vb: VarBuilder,
    ) -> Result<Self> {
        nonzero("num_filters", cfg.num_filters)?;
        nonzero("num_layers", cfg.num_layers)?;
        nonzero("feature_dim", cfg.feature_dim)?;
        nonzero("obs_shape.channels", obs.channels)?;
        let f = cfg.num_filters;
        let cfgs: Vec<Conv2dConfig> = (0..cfg.num_layers)
            .map(|i| {
                if i == 0 {
                    conv_cfg(obs.channels, f, 3, 2, true, false, compute)
                } else {
                    conv_cfg(f, f, 3, 1, true, true, compute)
                }
            })
            .collect();
        let (h, w) = check_sizes(obs, &cfgs)?;
        let convs = cfgs
            .iter()
            .enumerate()
            .map(|(i, c)| Conv2d::new(c, vb.pp(format!("convs.{i}"))))
            .collect::<std::result::Result<Vec<_>, _>>()?;
        Ok(Self {
            convs,
            obs,
            out: [f, h, w],
        })
    }

    /// The conv map `[B, F, H', W']`.
    pub fn forward_map(&self, obs: &Tensor) -> Result<Tensor> {
        self.chain(obs, false)
    }

    /// The conv map flattened, `[B, F·H'·W']` (one op: no reshape node in
    /// the graph).
    pub fn forward_flat(&self, obs: &Tensor) -> Result<Tensor> {
        self.chain(obs, true)
    }

    /// The whole stack as one [`forward_chain`] op (the same values as the
    /// layers one by one, without a gradient accumulator between them).
    fn chain(&self, obs: &Tensor, flat: bool) -> Result<Tensor> {
        check_obs(obs, self.obs)?;
        let x = obs_dtype(obs, self.convs[0].weight())?;
        Ok(forward_chain(&self.convs, &x, PIXEL_SCALE, flat)?)
    }
}

/// The R-LAtte trunk: p (or the stacked conv), f, g, q, v, h and σ.
#[derive(Debug, Clone)]
pub struct RLatteTrunk {
    variant: Variant,
    frames: usize,
    p: Conv2d,
    f: Vec<Conv2d>,
    g: Vec<Conv2d>,
    q: Conv2d,
    v: Option<Conv2d>,
    h: Conv2d,
    sigma: Option<Tensor>,
    compute: Compute,
    obs: PixelShape,
    out: [usize; 3],
}

impl RLatteTrunk {
    /// Build `p`, `f.{i}`, `g.{i}`, `q`, `v` (absent for `hadamard-before`),
    /// `h` and `sigma` (absent for `add` and `concat`) under `vb`, every op
    /// computed with `compute`.
    pub fn new(
        cfg: &RLatteConfig,
        obs: PixelShape,
        compute: Compute,
        vb: VarBuilder,
    ) -> Result<Self> {
        nonzero("frame_filters", cfg.frame_filters)?;
        nonzero("num_filters", cfg.num_filters)?;
        nonzero("num_layers", cfg.num_layers)?;
        nonzero("feature_dim", cfg.feature_dim)?;
        let not_rgb_frames = obs.channels == 0 || !obs.channels.is_multiple_of(FRAME_CHANNELS);
        if not_rgb_frames {
            return Err(EncoderError::config(
                "obs_shape.channels",
                format!(
                    "{} channels is not a positive multiple of 3 (RGB frames)",
                    obs.channels
                ),
            ));
        }
        let k = obs.channels / FRAME_CHANNELS;
        let nf = cfg.num_filters;
        let stacked = k * cfg.frame_filters;
        let p_cfg = match cfg.variant {
            Variant::StackThenEncode => conv_cfg(obs.channels, stacked, 3, 2, true, false, compute),
            _ => conv_cfg(
                FRAME_CHANNELS,
                cfg.frame_filters,
                3,
                2,
                true,
                false,
                compute,
            ),
        };
        let stream: Vec<Conv2dConfig> = (0..cfg.num_layers)
            .map(|i| {
                let c_in = if i == 0 { stacked } else { nf };
                conv_cfg(c_in, nf, 3, 1, true, true, compute)
            })
            .collect();
        let mut all = vec![p_cfg];
        all.extend_from_slice(&stream);
        let (h, w) = check_sizes(obs, &all)?;
        let p = Conv2d::new(&p_cfg, vb.pp("p"))?;
        let build_stream = |name: &str| -> Result<Vec<Conv2d>> {
            stream
                .iter()
                .enumerate()
                .map(|(i, c)| Ok(Conv2d::new(c, vb.pp(format!("{name}.{i}")))?))
                .collect()
        };
        let f = build_stream("f")?;
        let g = build_stream("g")?;
        let one = conv_cfg(nf, nf, 1, 1, false, true, compute);
        let q = Conv2d::new(&one, vb.pp("q"))?;
        let v = match cfg.variant {
            Variant::HadamardBefore => None,
            _ => Some(Conv2d::new(&one, vb.pp("v"))?),
        };
        let hh = Conv2d::new(&one, vb.pp("h"))?;
        let sigma = if cfg.variant.has_sigma() {
            Some(rlatte_nn::init::zeros(&vb, &[nf], "sigma")?)
        } else {
            None
        };
        let out_c = if cfg.variant == Variant::Concat {
            2 * nf
        } else {
            nf
        };
        Ok(Self {
            variant: cfg.variant,
            frames: k,
            p,
            f,
            g,
            q,
            v,
            h: hh,
            sigma,
            compute,
            obs,
            out: [out_c, h, w],
        })
    }

    /// The variant this trunk computes.
    pub fn variant(&self) -> Variant {
        self.variant
    }

    /// σ (`[C]`), for the variants that have it.
    pub fn sigma(&self) -> Option<&Tensor> {
        self.sigma.as_ref()
    }

    /// The stacked per-frame features `[B, k·F, H', W']` of raw 0..=255 pixels `x` (p, with the 1/255 scale in its weights, applied to each
    /// frame with shared weights; one conv over the stack for `stack-then-encode`).
    fn encode_frames(&self, x: &Tensor) -> Result<Tensor> {
        if self.variant == Variant::StackThenEncode {
            return Ok(self.p.forward_scaled(x, PIXEL_SCALE)?);
        }
        let (b, c, hh, ww) = x.dims4()?;
        let per_frame = x.reshape((b * self.frames, c / self.frames, hh, ww))?;
        let y = self.p.forward_scaled(&per_frame, PIXEL_SCALE)?;
        let (_, fc, h2, w2) = y.dims4()?;
        Ok(y.reshape((b, self.frames * fc, h2, w2))?)
    }

    /// The final map `x` alone, for training and acting: the same value as
    /// [`RLatteTrunk::forward_maps`]`.x`, without keeping the attention mask.
    /// The full block (`full` and `stack-then-encode`) runs as the one fused
    /// [`attention_block`] op; the other variants use the fused
    /// [`softmax_product`] (one pass forward and backward instead of one per
    /// elementwise op).
    pub fn forward_map(&self, obs: &Tensor) -> Result<Tensor> {
        self.map(obs, false)
    }

    /// [`RLatteTrunk::forward_map`] flattened, `[B, C·H'·W']` (for `full`
    /// and `stack-then-encode` by the fused block itself: no reshape node).
    pub fn forward_flat(&self, obs: &Tensor) -> Result<Tensor> {
        self.map(obs, true)
    }

    fn map(&self, obs: &Tensor, flat: bool) -> Result<Tensor> {
        let (x_f, x_g) = self.streams(obs)?;
        if let (Variant::Full | Variant::StackThenEncode, Some(v), Some(sigma)) =
            (self.variant, &self.v, &self.sigma)
        {
            // the whole block q, v, softmax, h, σ as one op
            let p = AttentionParams {
                q: (self.q.weight(), self.q.bias()),
                v: (v.weight(), v.bias()),
                h: (self.h.weight(), self.h.bias()),
                sigma,
                compute: self.compute,
            };
            return Ok(if flat {
                attention_block_flat(&x_f, &x_g, p)?
            } else {
                attention_block(&x_f, &x_g, p)?
            });
        }
        let v = || self.v_of(&x_f);
        let attended = match self.variant {
            Variant::HadamardBefore => softmax_product(&self.q.forward(&x_f)?, Some(&x_g), None)?,
            Variant::HadamardAfter => softmax_product(&self.q.forward(&x_g)?, None, Some(&v()?))?,
            _ => softmax_product(&self.q.forward(&x_f)?, Some(&x_g), Some(&v()?))?,
        };
        let x_hat_f = self.h.forward(&attended)?;
        let x = self.combine(&x_f, &x_hat_f)?;
        Ok(if flat { x.flatten_from(1)? } else { x })
    }

    /// The two stream outputs `(x_f, x_g)` for the observations `obs`.
    fn streams(&self, obs: &Tensor) -> Result<(Tensor, Tensor)> {
        check_obs(obs, self.obs)?;
        let x = obs_dtype(obs, self.p.weight())?;
        let stacked = self.encode_frames(&x)?;
        // each stream as one op (no gradient accumulator between its layers)
        let x_f = forward_chain(&self.f, &stacked, 1.0, false)?;
        let x_g = forward_chain(&self.g, &stacked, 1.0, false)?;
        Ok((x_f, x_g))
    }

    /// `v(x_f)`, for the variants that have v.
    fn v_of(&self, x_f: &Tensor) -> Result<Tensor> {
        match &self.v {
            Some(v) => Ok(v.forward(x_f)?),
            None => Err(EncoderError::config("variant", "this variant has no v")),
        }
    }

    /// `x` from `x_f` and `x̂_f` as the variant combines them.
    fn combine(&self, x_f: &Tensor, x_hat_f: &Tensor) -> Result<Tensor> {
        Ok(match (self.variant, &self.sigma) {
            (Variant::Add, _) => (x_f + x_hat_f)?,
            (Variant::Concat, _) => Tensor::cat(&[x_f, x_hat_f], 1)?,
            (_, Some(s)) => scaled_residual(x_f, x_hat_f, s)?,
            (_, None) => {
                return Err(EncoderError::config(
                    "variant",
                    "variant with σ built without σ",
                ))
            }
        })
    }

    /// Every intermediate map for the observations `obs` (composed from
    /// candle's ops, so the attention mask `A` is at hand for the pictures).
    pub fn forward_maps(&self, obs: &Tensor) -> Result<AttentionMaps> {
        let (x_f, x_g) = self.streams(obs)?;
        let v = || self.v_of(&x_f);
        let (attention, attended) = match self.variant {
            Variant::HadamardBefore => {
                let a = spatial_softmax(&self.q.forward(&x_f)?.mul(&x_g)?)?;
                (a.clone(), a)
            }
            Variant::HadamardAfter => {
                let a = spatial_softmax(&self.q.forward(&x_g)?)?;
                let av = a.mul(&v()?)?;
                (a, av)
            }
            _ => {
                let a = spatial_softmax(&self.q.forward(&x_f)?.mul(&x_g)?)?;
                let av = a.mul(&v()?)?;
                (a, av)
            }
        };
        let x_hat_f = self.h.forward(&attended)?;
        let x = self.combine(&x_f, &x_hat_f)?;
        Ok(AttentionMaps {
            x_f,
            x_g,
            attention,
            x_hat_f,
            x,
        })
    }
}

/// The conv trunk of either encoder family.
///
/// Cloning a trunk clones tensor handles, not data: the clone uses the same
/// variables. That is how the SAC actor shares the critic's trunk (see
/// [`crate::Encoder::with_shared_trunk`]).
#[derive(Debug, Clone)]
pub enum EncoderTrunk {
    /// The SAC-AE / RAD conv stack.
    Pixel(PixelTrunk),
    /// The R-LAtte trunk.
    RLatte(Box<RLatteTrunk>),
}

impl EncoderTrunk {
    /// Build the trunk of `cfg` for observations of shape `obs`, validating
    /// both; every op computed with `compute`.
    pub fn new(
        cfg: &EncoderConfig,
        obs: PixelShape,
        compute: Compute,
        vb: VarBuilder,
    ) -> Result<Self> {
        Ok(match cfg {
            EncoderConfig::Pixel(c) => EncoderTrunk::Pixel(PixelTrunk::new(c, obs, compute, vb)?),
            EncoderConfig::RLatte(c) => {
                EncoderTrunk::RLatte(Box::new(RLatteTrunk::new(c, obs, compute, vb)?))
            }
        })
    }

    /// How the trunk's ops are computed (given at construction).
    pub fn compute(&self) -> Compute {
        match self {
            EncoderTrunk::Pixel(t) => t.convs[0].config().compute,
            EncoderTrunk::RLatte(t) => t.compute,
        }
    }

    /// The observation shape the trunk was built for.
    pub fn obs_shape(&self) -> PixelShape {
        match self {
            EncoderTrunk::Pixel(t) => t.obs,
            EncoderTrunk::RLatte(t) => t.obs,
        }
    }

    /// Shape `[C, H', W']` of the final conv map.
    pub fn map_shape(&self) -> [usize; 3] {
        match self {
            EncoderTrunk::Pixel(t) => t.out,
            EncoderTrunk::RLatte(t) => t.out,
        }
    }

    /// Length D of the flattened output.
    pub fn output_dim(&self) -> usize {
        self.map_shape().iter().product()
    }

    /// The final conv map `[B, C, H', W']`.
    pub fn forward_map(&self, obs: &Tensor) -> Result<Tensor> {
        match self {
            EncoderTrunk::Pixel(t) => t.forward_map(obs),
            EncoderTrunk::RLatte(t) => t.forward_map(obs),
        }
    }

    /// Flattened conv features `[B, D]` of raw observations `[B, 3k, H, W]` (0..=255).
    pub fn forward(&self, obs: &Tensor) -> Result<Tensor> {
        match self {
            EncoderTrunk::Pixel(t) => t.forward_flat(obs),
            EncoderTrunk::RLatte(t) => t.forward_flat(obs),
        }
    }

    /// R-LAtte's per-channel scale σ (`[C]`), for the variants that have it;
    /// `None` for `pixel`, `add` and `concat`.
    pub fn sigma(&self) -> Option<&Tensor> {
        match self {
            EncoderTrunk::Pixel(_) => None,
            EncoderTrunk::RLatte(t) => t.sigma(),
        }
    }

    /// The intermediate maps (R-LAtte only; `pixel` gives [`EncoderError::NoAttention`]).
    pub fn forward_maps(&self, obs: &Tensor) -> Result<AttentionMaps> {
        match self {
            EncoderTrunk::Pixel(_) => Err(EncoderError::NoAttention("pixel")),
            EncoderTrunk::RLatte(t) => t.forward_maps(obs),
        }
    }
}

impl Module for EncoderTrunk {
    fn forward(&self, obs: &Tensor) -> candle_core::Result<Tensor> {
        EncoderTrunk::forward(self, obs).map_err(candle_core::Error::wrap)
    }
}
