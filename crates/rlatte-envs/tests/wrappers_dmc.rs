//! The wrappers over a real rendering DmcEnv: pixels once per agent step, frame stack shape,
//! and the crop / resize ops on its frames.
#![cfg(feature = "mujoco")]

mod common;

use rlatte_envs::render::{GlBackend, RenderConfig};
use rlatte_envs::wrappers::image_ops::{area_resize, center_crop};
use rlatte_envs::wrappers::{ActionRepeat, FrameStack};
use rlatte_envs::{DmcConfig, DmcEnv, Env, Task};

fn rendering_env(task: Task) -> DmcEnv {
    common::init();
    let render = RenderConfig {
        width: 100,
        height: 100,
        backend: GlBackend::Egl,
        ..Default::default()
    };
    DmcEnv::new(&DmcConfig {
        task,
        models_dir: None,
        render: Some(render),
    })
    .unwrap()
}

#[test]
fn action_repeat_and_frame_stack_over_dmc() {
    let mut env = FrameStack::new(
        ActionRepeat::new(rendering_env(Task::CheetahRun), 4).unwrap(),
        3,
    )
    .unwrap();
    let shape = env.spec().pixels.unwrap();
    assert_eq!((shape.channels, shape.height, shape.width), (9, 100, 100));
    assert_eq!(env.spec().max_episode_steps, 250);
    let first = env.reset(7).unwrap();
    let px = first.observation.pixels.unwrap();
    assert_eq!(px.len(), 9 * 100 * 100);
    assert_eq!(
        px[..30000],
        px[30000..60000],
        "reset fills the stack with the first frame"
    );
    let mut last = px;
    for _ in 0..3 {
        let s = env.step(&[0.5; 6]).unwrap();
        let px = s.observation.pixels.unwrap();
        // The newest frame moved to the middle slot.
        assert_eq!(px[30000..60000], last[60000..90000]);
        last = px;
    }
    assert_eq!(env.inner().inner().steps_taken(), 12);
    assert_ne!(
        last[..30000],
        last[60000..90000],
        "the cheetah moved over 8 control steps"
    );

    // Agent-side ops on one frame.
    let frame = &last[60000..90000];
    assert_eq!(
        area_resize(frame, 3, 100, 100, 84, 84).unwrap().len(),
        3 * 84 * 84
    );
    assert_eq!(
        center_crop(frame, 3, 100, 100, 84, 84).unwrap().len(),
        3 * 84 * 84
    );
}

#[test]
fn set_render_off_gives_no_pixels() {
    let mut env = rendering_env(Task::ReacherEasy);
    env.reset(0).unwrap();
    env.set_render(false);
    assert!(env.step(&[0.0, 0.0]).unwrap().observation.pixels.is_none());
    env.set_render(true);
    assert_eq!(
        env.step(&[0.0, 0.0])
            .unwrap()
            .observation
            .pixels
            .unwrap()
            .len(),
        30000
    );
}
