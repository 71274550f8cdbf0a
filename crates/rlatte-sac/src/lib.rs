//! Soft actor-critic from pixels and from state: agent, replay that stores each frame once, augmentations, training loop, checkpoints.
