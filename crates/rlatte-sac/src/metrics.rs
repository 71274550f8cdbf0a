//! Typed metrics the agent and the training loop hand to the caller (who logs them).

use serde::{Deserialize, Serialize};

/// What one SAC update measured.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct UpdateMetrics {
    /// 0-based index of this update.
    pub update: u64,
    /// MSE(Q1, y) + MSE(Q2, y).
    pub critic_loss: f32,
    /// Mean Q1(s, a) over the batch.
    pub q1_mean: f32,
    /// Mean Q2(s, a) over the batch.
    pub q2_mean: f32,
    /// Mean bootstrap target y.
    pub target_q_mean: f32,
    /// Temperature α used in this update (before the α step).
    pub alpha: f32,
    /// Actor loss, when the actor was updated.
    pub actor_loss: Option<f32>,
    /// Temperature loss, when α was updated.
    pub alpha_loss: Option<f32>,
    /// −mean log π(a|s) of the actor's samples, when the actor was updated.
    pub entropy: Option<f32>,
    /// Whether the target critic was Polyak-updated.
    pub target_updated: bool,
    /// Mean |σ| of R-LAtte's adaptive scale in the critic's encoder after
    /// this update (σ starts at 0: how much the attention branch is used);
    /// `None` for encoders without σ.
    pub sigma_abs_mean: Option<f32>,
}

/// One finished training episode.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EpisodeMetrics {
    /// 0-based episode index.
    pub episode: u64,
    /// Sum of rewards.
    pub episode_return: f64,
    /// Agent steps in the episode.
    pub agent_steps: u64,
    /// Agent steps of the run so far.
    pub total_agent_steps: u64,
    /// Env steps of the run so far (agent steps × action repeat).
    pub total_env_steps: u64,
    /// Whether it ended by termination (otherwise truncation).
    pub terminated: bool,
    /// Agent steps per wall-clock second over this episode.
    pub agent_steps_per_sec: f64,
}

/// One evaluation (several deterministic episodes on the eval env).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalMetrics {
    /// Agent steps of training when it ran.
    pub agent_steps: u64,
    /// Env steps of training when it ran.
    pub env_steps: u64,
    /// Return of each evaluation episode.
    pub returns: Vec<f64>,
    /// Mean of `returns`.
    pub mean_return: f64,
}

impl EvalMetrics {
    /// Standard deviation of `returns` about `mean_return` (population, as
    /// eval.csv and TensorBoard report it); 0 without episodes.
    pub fn std_return(&self) -> f64 {
        let n = self.returns.len();
        if n == 0 {
            return 0.0;
        }
        let ss: f64 = self
            .returns
            .iter()
            .map(|r| (r - self.mean_return).powi(2))
            .sum();
        (ss / n as f64).sqrt()
    }
}

#[cfg(test)]
mod tests {
    use super::EvalMetrics;

    #[test]
    fn std_return_is_the_population_std_and_zero_without_episodes() {
        let m = |returns: Vec<f64>| EvalMetrics {
            agent_steps: 0,
            env_steps: 0,
            mean_return: returns.iter().sum::<f64>() / returns.len().max(1) as f64,
            returns,
        };
        assert_eq!(m(vec![1.0, 3.0]).std_return(), 1.0);
        assert_eq!(m(vec![5.0]).std_return(), 0.0);
        assert_eq!(m(vec![]).std_return(), 0.0);
        let s = m(vec![2.0, 4.0, 4.0, 4.0, 5.0, 5.0, 7.0, 9.0]).std_return();
        assert!((s - 2.0).abs() < 1e-12, "{s}");
    }
}
