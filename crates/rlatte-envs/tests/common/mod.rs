//! Shared set-up of the integration tests.
#![allow(dead_code)]

use std::sync::Once;

static INIT: Once = Once::new();

/// Keep MuJoCo's messages (cheetah's "settotalmass is deprecated" compile
/// warning) on the console and out of a MUJOCO_LOG.TXT in the crate folder.
/// Every test calls this before it touches MuJoCo, so no other thread uses
/// MuJoCo while the global configuration changes.
pub fn init() {
    INIT.call_once(|| {
        // SAFETY: see above: all MuJoCo use in this binary waits for this Once.
        unsafe { rlatte_envs::dmc::physics::mujoco_log_console_only() };
    });
}
