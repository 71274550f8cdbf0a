//! `GlBackend::Auto` follows `MUJOCO_GL` as dm_control spells it (its own process: the test sets
//! the variable, so it is the only test of this binary).
#![cfg(feature = "mujoco")]

mod common;
mod render_common;

use render_common::load_model;
use rlatte_envs::render::{GlBackend, RenderConfig, Renderer};

#[test]
fn auto_follows_mujoco_gl() {
    let (model, mut data) = load_model("finger");
    data.forward();
    let cfg = RenderConfig {
        width: 32,
        height: 32,
        ..Default::default()
    };
    assert_eq!(cfg.backend, GlBackend::Auto);

    std::env::set_var("MUJOCO_GL", "glfw");
    let e = Renderer::new(&model, &cfg).unwrap_err().to_string();
    assert!(
        e.contains("MUJOCO_GL=glfw is not supported") && e.contains("osmesa"),
        "{e}"
    );

    std::env::set_var("MUJOCO_GL", "osmesa");
    let mut r = Renderer::new(&model, &cfg).unwrap();
    assert_eq!(r.backend(), GlBackend::Osmesa);
    assert!(r.gl_info().starts_with("OSMesa"), "{}", r.gl_info());
    let mut out = Vec::new();
    r.render(&mut data, &mut out).unwrap();
    assert_eq!(out.len(), 3 * 32 * 32);
    std::env::remove_var("MUJOCO_GL");
}
