//! [`Rssm`]: Dreamer's recurrent state-space model. The model state is a
//! deterministic part `h` (a GRU state) and a stochastic part `s` (a sample
//! of a diagonal Gaussian); the features the heads see are `[s, h]`.
//!
//! - prior (`img_step`): `x = elu(W₁[s, a])`, `h' = GRU(x, h)`,
//!   `(μ, σ̃) = W₃ elu(W₂ h')`, `σ = softplus(σ̃) + σ_min`, `s' ~ N(μ, σ)`;
//! - posterior (`obs_step`): the prior's `h'`, then
//!   `(μ, σ̃) = W₅ elu(W₄ [h', e])` with `e` the image embedding.
//!
//! Noise comes from the caller (`eps`, standard normal), so every random
//! draw is seeded and reproducible.

use candle_core::{DType, Device, Module, Tensor, D};
use candle_nn::VarBuilder;
use rand::Rng;
use rand_distr::StandardNormal;
use rlatte_nn::kernels::Kernels;
use rlatte_nn::{GruCell, GruCellConfig, Linear, LinearConfig, WeightInit};

use crate::config::DreamerConfig;
use crate::distributions::softplus;
use crate::error::Result;

/// One model state for a batch of `N`: every field `[N, ·]`.
#[derive(Debug, Clone)]
pub struct LatentState {
    /// Mean of the stochastic state's Gaussian, `[N, S]`.
    pub mean: Tensor,
    /// Its standard deviation, `[N, S]`.
    pub std: Tensor,
    /// The stochastic state (a sample), `[N, S]`.
    pub stoch: Tensor,
    /// The deterministic state, `[N, D]`.
    pub deter: Tensor,
}

impl LatentState {
    /// The zero state Dreamer starts every sequence from.
    pub fn zeros(cfg: &DreamerConfig, n: usize, device: &Device) -> Result<Self> {
        let z = Tensor::zeros((n, cfg.stoch_size), DType::F32, device)?;
        Ok(Self {
            mean: z.clone(),
            std: z.clone(),
            stoch: z,
            deter: Tensor::zeros((n, cfg.deter_size), DType::F32, device)?,
        })
    }

    /// The heads' input `[s, h]`, `[N, S + D]`.
    pub fn features(&self) -> candle_core::Result<Tensor> {
        Tensor::cat(&[&self.stoch, &self.deter], D::Minus1)
    }

    /// The same state cut from the graph (no gradient flows back through it).
    pub fn detach(&self) -> Self {
        Self {
            mean: self.mean.detach(),
            std: self.std.detach(),
            stoch: self.stoch.detach(),
            deter: self.deter.detach(),
        }
    }
}

/// `[rows, cols]` standard normal values drawn from `rng`, as an f32 tensor.
pub fn standard_normal(
    rng: &mut impl Rng,
    rows: usize,
    cols: usize,
    device: &Device,
) -> candle_core::Result<Tensor> {
    let v: Vec<f32> = (0..rows * cols)
        .map(|_| rng.sample(StandardNormal))
        .collect();
    Tensor::from_vec(v, (rows, cols), device)
}

/// The recurrent state-space model; parameters `img_in`, `cell`, `img_hidden`,
/// `img_out`, `obs_hidden`, `obs_out`.
#[derive(Debug, Clone)]
pub struct Rssm {
    img_in: Linear,
    cell: GruCell,
    img_hidden: Linear,
    img_out: Linear,
    obs_hidden: Linear,
    obs_out: Linear,
    stoch_size: usize,
    min_std: f64,
}

fn dense(i: usize, o: usize, kernels: Kernels, vb: VarBuilder) -> Result<Linear> {
    Ok(Linear::new(
        &LinearConfig {
            init: WeightInit::GlorotUniform,
            kernels,
            ..LinearConfig::new(i, o)
        },
        vb,
    )?)
}

impl Rssm {
    /// Build (or reuse from `vb`) the layers for `action_dim` actions and an
    /// image embedding of `embed_size`.
    pub fn new(
        cfg: &DreamerConfig,
        action_dim: usize,
        embed_size: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        let (s, d, h) = (cfg.stoch_size, cfg.deter_size, cfg.hidden_size);
        let k = cfg.compute.kernels;
        Ok(Self {
            img_in: dense(s + action_dim, h, k, vb.pp("img_in"))?,
            cell: GruCell::new(
                &GruCellConfig {
                    input_dim: h,
                    hidden_dim: d,
                    kernels: k,
                },
                vb.pp("cell"),
            )?,
            img_hidden: dense(d, h, k, vb.pp("img_hidden"))?,
            img_out: dense(h, 2 * s, k, vb.pp("img_out"))?,
            obs_hidden: dense(d + embed_size, h, k, vb.pp("obs_hidden"))?,
            obs_out: dense(h, 2 * s, k, vb.pp("obs_out"))?,
            stoch_size: s,
            min_std: cfg.min_latent_std,
        })
    }

    /// The same model with every parameter detached
    /// ([`rlatte_nn::Linear::detached`]): for imagining through the dynamics
    /// in the actor's loss, whose gradient must reach the actions and states
    /// but never train the model (and so need not be computed for it).
    pub fn detached(&self) -> Self {
        Self {
            img_in: self.img_in.detached(),
            cell: self.cell.detached(),
            img_hidden: self.img_hidden.detached(),
            img_out: self.img_out.detached(),
            obs_hidden: self.obs_hidden.detached(),
            obs_out: self.obs_out.detached(),
            stoch_size: self.stoch_size,
            min_std: self.min_std,
        }
    }

    fn gaussian(&self, out: &Tensor) -> candle_core::Result<(Tensor, Tensor)> {
        let s = self.stoch_size;
        let mean = out.narrow(D::Minus1, 0, s)?;
        let std = (softplus(&out.narrow(D::Minus1, s, s)?)? + self.min_std)?;
        Ok((mean, std))
    }

    /// The prior one step on: from `prev` and the action `a` taken in it
    /// (`[N, A]`), with `eps` (`[N, S]`) for the sample.
    pub fn img_step(
        &self,
        prev: &LatentState,
        action: &Tensor,
        eps: &Tensor,
    ) -> candle_core::Result<LatentState> {
        let x = self
            .img_in
            .forward_elu(&Tensor::cat(&[&prev.stoch, action], D::Minus1)?)?;
        let deter = self.cell.step(&x, &prev.deter)?;
        let out = self
            .img_out
            .forward(&self.img_hidden.forward_elu(&deter)?)?;
        let (mean, std) = self.gaussian(&out)?;
        let stoch = (&mean + (&std * eps)?)?;
        Ok(LatentState {
            mean,
            std,
            stoch,
            deter,
        })
    }

    /// Prior and posterior one step on, from `prev`, the action taken in it
    /// and the embedding of the frame that followed (`[N, E]`); `eps` draws the
    /// posterior's sample (the prior's sample is not needed and not drawn: its
    /// `stoch` is its mean). Returns `(posterior, prior)`.
    pub fn obs_step(
        &self,
        prev: &LatentState,
        action: &Tensor,
        embed: &Tensor,
        eps: &Tensor,
    ) -> candle_core::Result<(LatentState, LatentState)> {
        let x = self
            .img_in
            .forward_elu(&Tensor::cat(&[&prev.stoch, action], D::Minus1)?)?;
        let deter = self.cell.step(&x, &prev.deter)?;
        let out = self
            .img_out
            .forward(&self.img_hidden.forward_elu(&deter)?)?;
        let (p_mean, p_std) = self.gaussian(&out)?;
        let prior = LatentState {
            stoch: p_mean.clone(),
            mean: p_mean,
            std: p_std,
            deter: deter.clone(),
        };
        let hid = self
            .obs_hidden
            .forward_elu(&Tensor::cat(&[&deter, embed], D::Minus1)?)?;
        let (mean, std) = self.gaussian(&self.obs_out.forward(&hid)?)?;
        let stoch = (&mean + (&std * eps)?)?;
        Ok((
            LatentState {
                mean,
                std,
                stoch,
                deter,
            },
            prior,
        ))
    }
}
