//! The subcommands, one file each. To add one: create `src/commands/<name>.rs`
//! with `#[derive(clap::Args)] pub struct <Name>Args` and
//! `pub fn run(args: &<Name>Args) -> anyhow::Result<()>`, then add one line to
//! the `commands!` call below.

pub mod agent;
pub mod common;
pub mod dreamer;
pub mod grid;
pub mod slurm;

macro_rules! commands {
    ($( $(#[$doc:meta])* $variant:ident => $module:ident :: $args:ident ),* $(,)?) => {
        $( pub mod $module; )*

        /// Every subcommand of `rlatte`.
        #[derive(Debug, clap::Subcommand)]
        pub enum Command {
            $( $(#[$doc])* $variant($module::$args), )*
        }

        impl Command {
            /// Run the chosen subcommand.
            pub fn run(&self) -> anyhow::Result<()> {
                match self {
                    $( Command::$variant(a) => $module::run(a), )*
                }
            }
        }
    };
}

commands! {
    /// Train an agent (default: R-LAtte on cartpole swingup with the paper's settings).
    Train => train::TrainArgs,
    /// Evaluate the latest checkpoint of a run; optionally write a GIF of one episode.
    Eval => eval::EvalArgs,
    /// Run an ablation variant and full R-LAtte on the same seeds.
    Ablate => ablate::AblateArgs,
    /// Run a grid of tasks × encoders × seeds, skipping finished runs and resuming unfinished ones.
    Sweep => sweep::SweepArgs,
    /// Plot learning curves (mean ± std across seeds) from run folders, as PNG and SVG.
    Plot => plot::PlotArgs,
    /// Draw the attention maps of a trained R-LAtte agent (the paper's Figure 5).
    Attention => attention::AttentionArgs,
    /// Roll out a task with uniform or given actions and write the trajectory as JSON lines.
    Rollout => rollout::RolloutArgs,
    /// Print the parameter counts of every encoder and variant.
    Params => params::ParamsArgs,
    /// Print the resolved configuration for the given flags, without running anything.
    Config => config::ConfigArgs,
    /// Collect a replay dataset with a trained agent (state or pixel expert, pixels rendered).
    Collect => collect::CollectArgs,
    /// Behaviour cloning from a collected dataset (the paper's Figure 4).
    Bc => bc::BcArgs,
}
