//! The error type of rlatte-envs.

/// Everything that can go wrong creating or stepping an environment.
#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    /// The task name is not one of the known tasks.
    #[error("unknown task `{name}`; known tasks: {known}")]
    UnknownTask {
        /// The name asked for.
        name: String,
        /// Comma-separated list of the known tasks.
        known: String,
    },
    /// The action has the wrong number of dimensions.
    #[error("action has {got} dimensions, the task expects {expected}")]
    ActionLength {
        /// Dimensions expected by the spec.
        expected: usize,
        /// Dimensions received.
        got: usize,
    },
    /// The action holds NaN or infinity.
    #[error("action[{index}] is {value}, not a finite number")]
    NonFiniteAction {
        /// Index of the first bad value.
        index: usize,
        /// The bad value.
        value: f32,
    },
    /// `step` was called before `reset` or after the episode ended.
    #[error("step called {0}; call reset first")]
    NeedsReset(&'static str),
    /// The DeepMind Control model folder is missing or lacks a model file.
    #[error("DMC model file {path} not found ({reason}); run `cargo xtask setup` to fetch the models, or point RLATTE_DMC_MODELS / DmcConfig.models_dir at a folder holding <domain>.xml and common/")]
    ModelsMissing {
        /// The path looked for.
        path: std::path::PathBuf,
        /// Why it was not usable.
        reason: String,
    },
    /// MuJoCo could not compile the model file.
    #[error("MuJoCo could not load {path}: {message}")]
    ModelLoad {
        /// The model file.
        path: std::path::PathBuf,
        /// MuJoCo's message.
        message: String,
    },
    /// The model does not hold an element the task needs (a wrong or edited XML).
    #[error("model of task `{task}` has no {kind} named `{name}`")]
    MissingElement {
        /// The task.
        task: &'static str,
        /// Element kind (joint, geom, site, sensor, body).
        kind: &'static str,
        /// Element name.
        name: &'static str,
    },
    /// The simulation became invalid (MuJoCo raised a warning such as a bad
    /// acceleration); the episode is over, call reset.
    #[error("physics became unstable: MuJoCo warning {0}; call reset")]
    Physics(String),
    /// A physics state of the wrong size or for a different task.
    #[error("invalid physics state: {0}")]
    InvalidState(String),
    /// An argument is out of its domain (a reward helper's bounds, a rollout's inputs).
    #[error("invalid argument: {0}")]
    InvalidArgument(String),
    /// The renderer failed (backend start-up or drawing).
    #[error("render: {0}")]
    Render(String),
    /// Reading or writing a file or stream failed.
    #[error("I/O: {0}")]
    Io(#[from] std::io::Error),
    /// An episode ran past the spec's `max_episode_steps` without ending (an
    /// env that never truncates).
    #[error(
        "env `{env}` ran {steps} agent steps without ending an episode (max_episode_steps {max})"
    )]
    EpisodeTooLong {
        /// The env's name.
        env: String,
        /// Agent steps taken.
        steps: usize,
        /// The spec's limit.
        max: usize,
    },
    /// Anything else, with a message saying what to do.
    #[error("{0}")]
    Other(String),
}
