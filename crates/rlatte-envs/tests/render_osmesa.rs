//! Rendering with the OSMesa backend (its own process: one process renders with one backend):
//! the frames of every DMC task against dm_control's EGL renders, and the EGL refusal.
#![cfg(feature = "mujoco")]

mod common;
mod render_common;

use render_common::*;
use rlatte_envs::render::{GlBackend, RenderConfig, Renderer, VisualMode};

#[test]
fn osmesa_frames_match_dm_control() {
    let mut worst = (0.0f64, "");
    for (task, domain) in TASKS {
        let r = load_reference(task);
        let (model, mut data) = reference_physics(domain, &r);
        let cfg = RenderConfig {
            width: r.width,
            height: r.height,
            backend: GlBackend::Osmesa,
            ..Default::default()
        };
        let mut renderer =
            Renderer::new(&model, &cfg).expect("OSMesa renderer (apt-get install libosmesa6)");
        assert_eq!(renderer.backend(), GlBackend::Osmesa);
        let mut out = Vec::new();
        renderer.render(&mut data, &mut out).unwrap();
        let mad = mean_abs_diff(&out, &r.chw);
        eprintln!("{task}: mean |osmesa - dm_control egl| = {mad:.4}/255");
        assert!(
            mad < 2.0,
            "{task}: OSMesa frame differs from dm_control's by {mad}/255"
        );
        if mad > worst.0 {
            worst = (mad, task);
        }
    }
    eprintln!("worst: {worst:?}");
}

#[test]
fn osmesa_fast_mode_renders() {
    let r = load_reference("cheetah_run");
    let (model, mut data) = reference_physics("cheetah", &r);
    let cfg = RenderConfig {
        width: r.width,
        height: r.height,
        backend: GlBackend::Osmesa,
        mode: VisualMode::Fast,
        ..Default::default()
    };
    let mut renderer = Renderer::new(&model, &cfg).unwrap();
    let mut out = Vec::new();
    renderer.render(&mut data, &mut out).unwrap();
    let mad = mean_abs_diff(&out, &r.chw);
    assert!(mad > 0.5 && mad < 40.0, "fast frame vs faithful: {mad}");
}

#[test]
fn egl_is_refused_once_osmesa_renders() {
    let (model, _) = load_model("hopper");
    let os = Renderer::new(
        &model,
        &RenderConfig {
            backend: GlBackend::Osmesa,
            ..Default::default()
        },
    );
    assert!(os.is_ok());
    let e = Renderer::new(
        &model,
        &RenderConfig {
            backend: GlBackend::Egl,
            ..Default::default()
        },
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("already renders with osmesa"), "{e}");
}
