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
    /// Anything else, with a message saying what to do.
    #[error("{0}")]
    Other(String),
}
